"""The DP is never beaten (issue 9): a seeded parametric vehicle family x bundled and random cycles.

For every (vehicle, cycle) the four offline methods run and are scored on the plant with one charge
correction; the DP's corrected fuel must not be above min(PMP, cvx, ECMS) by more than
OPTIMALITY_TOLERANCE_PCT, and ``optimality_warning`` must be None. The vehicles have voltage limits
that bind (``vehicle/family.py``); cycles include trace misses (the rule is the same for every method).
The quick part runs 3 pairs; the ``slow`` part 20 vehicles x 1 cycle each (even vehicles a bundled cycle
in turn, odd ones a seeded 500 s random cycle): 20 pairs, a few minutes.
"""
from __future__ import annotations

import numpy as np
import pytest

from hev_ems_ros.core.cycles import bundled_cycle_names, compute_demand, load_cycle
from hev_ems_ros.core.offline import OPTIMALITY_TOLERANCE_PCT, solve_offline
from hev_ems_ros.core.random_cycles import RandomCycleSpec, random_cycle
from hev_ems_ros.core.strategies.dp import default_n_soe
from hev_ems_ros.core.vehicle.family import family_definition, family_vehicle, vehicle_family

FAMILY_SEED = 2026
N_VEHICLES = 20


def dp_margin_pct(vehicle, cycle) -> tuple[float, dict]:
    """(100 (DP - min(others)) / DP, the solve's JSON) for one pair; every method must have run."""
    # the DP at twice its default SoE grid: the ECMS certificate is within the default grid's error of it
    # (family vehicle 0 on NEDC with its start model: DP +0.053 % above ECMS at the default 6492 points,
    # within 0.005 % at 13000), and the test is about the DP's method, not its grid
    run = solve_offline(vehicle, compute_demand(cycle, vehicle), progress=False,
                        dp_options={"n_soe": 2 * default_n_soe(vehicle)})
    data = run.to_dict()
    assert not run.errors, run.errors
    dp = run.runs["dp"].score.fuel_corrected_g
    # a method that leaves demand unmet beyond the trace-miss steps delivers less: not a comparison
    # and one far from the SoE target is not compared (its linear charge correction is only indicative)
    others = [run.runs[m].score.fuel_corrected_g for m in ("pmp", "cvx", "ecms") if run.comparable(m)]
    return (100.0 * (dp - min(others)) / dp if others else -np.inf), data


def check_pair(vehicle, cycle) -> float:
    margin, data = dp_margin_pct(vehicle, cycle)
    assert margin <= OPTIMALITY_TOLERANCE_PCT, (vehicle.description, cycle.name, data["results"])
    assert data["optimality_warning"] is None
    assert data["results"]["dp"]["feasible"]
    return margin


def test_family_is_seeded_and_spans_the_ranges():
    a, b = family_definition(FAMILY_SEED, 3), family_definition(FAMILY_SEED, 3)
    assert a == b and a != family_definition(FAMILY_SEED + 1, 3)
    fam = vehicle_family(N_VEHICLES, FAMILY_SEED)
    assert [v.name for v in fam[:5]] == [v.name for v in vehicle_family(5, FAMILY_SEED)]
    mass = [v.body.mass_kg for v in fam]
    pack = [v.battery.energy_j / 3.6e6 for v in fam]
    machine = [float(np.max(v.machine.max_torque_nm(np.linspace(100, 600, 50)) * np.linspace(100, 600, 50)))
               for v in fam]
    assert 900 <= min(mass) and max(mass) <= 2000 and max(mass) - min(mass) > 500
    assert 0.4 <= min(pack) and max(pack) <= 5.5
    assert 4e3 <= min(machine) and max(machine) <= 61e3
    assert {v.transmission.n_gears for v in fam} == {5, 6}
    assert {"Li-ion" in v.description for v in fam} == {True, False}
    for v in fam:  # the voltage limits bind at mid SoE (charge or discharge below the machine's power)
        lo, hi = v.battery.power_limits_w(0.5)
        p_m = float(np.max(v.machine.max_torque_nm(np.linspace(50, 680, 200)) * np.linspace(50, 680, 200)))
        assert -lo < 0.95 * p_m or hi < 1.02 * p_m, v.description


def test_random_cycle_is_seeded_and_plausible():
    c1, c2 = random_cycle(7), random_cycle(7)
    assert np.array_equal(c1.speed_mps, c2.speed_mps) and not np.array_equal(c1.speed_mps, random_cycle(8).speed_mps)
    spec = RandomCycleSpec(duration_s=600, max_speed_kmh=90)
    c = random_cycle(3, spec)
    assert c.speed_mps[0] == 0.0 and c.speed_mps[-1] == 0.0 and c.duration_s >= 600
    assert c.speed_mps.max() <= 90 / 3.6 + 1e-9
    a = np.diff(c.speed_mps)
    assert a.max() <= 2.2 + 1e-9 and a.min() >= -2.8 - 1e-9


@pytest.mark.parametrize("index, cycle", [(0, "us06"), (7, "artemis_urban"), (11, "random")])
def test_dp_is_not_beaten_quick(index, cycle):
    veh = family_vehicle(FAMILY_SEED, index)
    cyc = random_cycle(index, RandomCycleSpec(duration_s=400)) if cycle == "random" else load_cycle(cycle)
    check_pair(veh, cyc)


@pytest.mark.slow
def test_dp_is_not_beaten_on_the_family():
    names = bundled_cycle_names()
    worst = []
    for i, veh in enumerate(vehicle_family(N_VEHICLES, FAMILY_SEED)):
        cyc = (load_cycle(names[(i // 2) % len(names)]) if i % 2 == 0
               else random_cycle(100 + i, RandomCycleSpec(duration_s=500)))
        worst.append((check_pair(veh, cyc), veh.name, cyc.name))
    print("largest DP - min(others), %:", max(worst))


def test_a_method_far_from_the_soe_target_is_noted_not_compared():
    # the linear charge correction is trusted only near the target: a method 0.02 off is not held against the
    # DP (no optimality warning however low its corrected fuel), and a note names it
    import dataclasses

    from hev_ems_ros.core.offline import CORRECTION_TRUSTED_SOE
    from hev_ems_ros.core.vehicle import load_vehicle

    veh = load_vehicle()
    cyc = random_cycle(5, RandomCycleSpec(duration_s=150))
    run = solve_offline(veh, compute_demand(cyc, veh), ("pmp", "dp"), progress=False)
    assert run.comparable("pmp") == (abs(run.runs["pmp"].score.soe_final - run.soe0) <= CORRECTION_TRUSTED_SOE)
    pmp = run.runs["pmp"]
    cheap = dataclasses.replace(pmp.score, soe_final=run.soe0 - 0.02,
                                fuel_corrected_g=0.5 * run.runs["dp"].score.fuel_corrected_g)
    run.runs["pmp"] = dataclasses.replace(pmp, score=cheap)
    assert not run.comparable("pmp") and run.optimality_warning is None
    assert any(n.startswith("pmp ends at SoE") for n in run.to_dict()["notes"])
    run.runs["pmp"] = dataclasses.replace(pmp, score=dataclasses.replace(cheap, soe_final=run.soe0))
    assert run.comparable("pmp") and "pmp" in (run.optimality_warning or "")
