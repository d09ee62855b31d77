"""Map-exact ECMS with engine starts (strategies/ecms_starts.py) and the shared on/off Viterbi."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hev_ems_ros.core.cycles import Cycle, compute_demand
from hev_ems_ros.core.evaluate import evaluate
from hev_ems_ros.core.plant import Plant, engine_starts, min_time_violations
from hev_ems_ros.core.strategies import ecms
from hev_ems_ros.core.strategies.ecms_starts import StartRule
from hev_ems_ros.core.strategies.pmp_starts import viterbi_onoff
from hev_ems_ros.core.vehicle import EngineStart


def _with_start(vehicle, start):
    return dataclasses.replace(vehicle, engine=dataclasses.replace(vehicle.engine, start=start))


def _head(cycle, n: int) -> Cycle:
    """The first n steps of a cycle (n + 1 samples)."""
    gear = None if cycle.gear is None else cycle.gear[: n + 1]
    return Cycle(f"{cycle.name}[:{n}]", cycle.time_s[: n + 1], cycle.speed_mps[: n + 1], gear, cycle.source)


# ------------------------------------------------------------------------------------------------
# the Viterbi (one implementation for PMP and ECMS), by hand


@pytest.mark.parametrize("c_off, c_on, c_start, n_off, n_on, want, cost", [
    # one good step: a 3-step run pays 1 + 1 around it and the start 0.5: -3 + 2 + 0.5 = -0.5 < 0
    ([0] * 6, [1, 1, -3, 1, 1, 1], [0.5] * 6, 2, 3, [0, 0, 1, 1, 1, 0], -0.5),
    # a dear start at step 2: start at step 1 (0.2 - 3 + 1 + 0.5 = -1.3; from step 0: 1.5 + 0.2 - 3 + 0.5 = -0.8)
    ([0] * 6, [1.5, 0.2, -3, 1, 1, 1], [0.5, 0.5, 10, 0.5, 0.5, 0.5], 2, 3, [0, 1, 1, 1, 0, 0], -1.3),
    # min off 2: the runs {0} and {2} may not both be taken (gap 1); {2} alone is the best (-2.5)
    ([0, 0, 0], [-2, 5, -3], [0.5] * 3, 2, 1, [0, 0, 1], -2.5),
    # min off 1: both (-2 + 0.5 - 3 + 0.5)
    ([0, 0, 0], [-2, 5, -3], [0.5] * 3, 1, 1, [1, 0, 1], -4.0),
    # the last run is exempt from the min on time: a start at the last step
    ([0] * 4, [1, 1, 1, -2], [0.5] * 4, 1, 3, [0, 0, 0, 1], -1.5),
    # off not allowed (inf) at step 1: the engine on there, and for its min time
    ([0, np.inf, 0, 0, 0], [2, 1, 1, 1, 1], [0.5] * 5, 1, 3, [0, 1, 1, 1, 0], 3.5),
])
def test_viterbi_by_hand(c_off, c_on, c_start, n_off, n_on, want, cost):
    on, total = viterbi_onoff(np.array(c_off, float), np.array(c_on, float), np.array(c_start, float), n_off, n_on)
    assert on.astype(int).tolist() == want
    assert total == pytest.approx(cost, abs=1e-12)
    assert min_time_violations(on, np.ones(on.size), EngineStart(0.0, 0.0, float(n_on), float(n_off))) == 0


# ------------------------------------------------------------------------------------------------
# the start-aware ECMS


@pytest.fixture(scope="module")
def ece(nedc, vehicle):
    """NEDC's first 400 s (two ECE-15 parts) for the default vehicle."""
    return compute_demand(_head(nedc, 400), vehicle)


@pytest.mark.parametrize("start", [EngineStart(0.21, 675.0, 3.0, 3.0), EngineStart(0.3, 1500.0, 6.0, 4.0)])
def test_ecms_keeps_min_times_and_its_accounting_is_the_plants(vehicle, ece, start):
    """The sequence keeps the min times; the rule's own SoE (cranking power at each start) and fuel (map + start
    fuel) are the plant's."""
    veh = _with_start(vehicle, start)
    res = ecms.solve_ecms(veh, ece, soe0=0.5)
    info = res.info
    assert info["start_aware"] and info["min_on_steps"] == int(start.min_on_s) and \
        info["min_off_steps"] == int(start.min_off_s)
    pl = Plant(veh).simulate(ece, res.controls, 0.5)
    on = res.controls.engine_on
    assert min_time_violations(on, ece.dt_s, start) == 0
    assert int(np.count_nonzero(pl.engine_start)) == info["starts"] == int(np.count_nonzero(engine_starts(on)))
    assert info["starts"] > 0
    assert float(np.sum(pl.start_fuel_g)) == pytest.approx(info["starts"] * start.fuel_g, rel=1e-12)
    assert pl.soe[-1] == pytest.approx(info["soe_final_rule"], abs=1e-9)
    assert bool(pl.demand_met.all())
    score, _ = evaluate(veh, ece, res.controls, 0.5)
    assert score.min_time_violations == 0 and score.engine_starts == info["starts"]


def test_zero_cost_start_is_the_start_free_rule(vehicle, ece):
    """A start that costs nothing with min times of one step: at any s the start-aware rule (Viterbi on the
    map-exact H_off / H_on, then the run) makes the same run as the start-free rule (argmin over all). (Inside
    the SoE window: on its edge the Viterbi's H, taken at the reference SoE, can differ from the run's.)"""
    free = ecms._Rule(vehicle.without_start_cost(), ece, 0.5, True, 31, 7, True)
    aware = StartRule(_with_start(vehicle, EngineStart(0.0, 0.0, 1.0, 1.0)), ece, 0.5, 31, 7, True)
    ecms.warm_up()
    finals = set()
    for s in (2.6, 2.8, 2.9, 3.0):
        f_free, out_free = free.run(s)
        f_aware, out_aware = aware.run(s)
        assert f_aware == pytest.approx(f_free, abs=1e-12)
        np.testing.assert_allclose(out_aware[2], out_free[2], rtol=0, atol=1e-12)  # fuel per step
        np.testing.assert_allclose(out_aware[3], out_free[3], rtol=0, atol=1e-12)  # SoE per step
        finals.add(round(f_free, 6))
    assert len(finals) == 4  # four different runs, not one trivial one


def test_no_start_cost_is_todays_ecms(vehicle, ece):
    """``start: none`` / --no-start-cost: the start-free rule, not the start-aware one."""
    res = ecms.solve_ecms(vehicle.without_start_cost(), ece, soe0=0.5)
    assert "start_aware" not in res.info
    rule = ecms._Rule(vehicle.without_start_cost(), ece, 0.5, True, ecms.DEFAULT_N_TORQUE, ecms.DEFAULT_N_BRAKE, True)
    s_star, _, _, _, final, out = ecms._search(rule, 0.5)
    assert res.info["equivalence_factor"] == s_star and res.info["soe_final_rule"] == final
    np.testing.assert_array_equal(res.controls.motor_torque_nm, rule.controls(out).motor_torque_nm)


def test_start_aware_ecms_is_near_the_start_aware_dp(vehicle, ece):
    """On two ECE parts: never below the start-aware DP by more than 0.05 % (corrected; the DP is the optimum),
    and close above it."""
    from hev_ems_ros.core.offline import solve_offline

    run = solve_offline(vehicle, ece, methods=("ecms", "dp"), progress=False)
    gap = run.gap_to_dp_pct("ecms")
    assert gap is not None and -0.05 <= gap <= 0.5, gap
    assert run.runs["ecms"].score.min_time_violations == 0 and run.runs["ecms"].feasible
    assert run.optimality_warning is None


def test_realistic_table_has_the_ecms_column(vehicle, ece):
    """reproduce's realistic section on one (short) cycle: the ECMS-with-starts gap and starts are in the row, and the
    envelope model's PMP/CVX gap (with the battery losses) against the same DP and s_ref."""
    from hev_ems_ros.core.offline import solve_offline
    from hev_ems_ros.core.reproduce import _realistic_section, envelope_gap_pct, envelope_run

    real = {"ece": solve_offline(vehicle, ece, progress=False)}
    paper = {("ece", True): solve_offline(vehicle.without_start_cost(), ece, methods=("dp",), progress=False)}
    env = {"ece": envelope_run(vehicle, real["ece"])}
    md = _realistic_section(vehicle, real, paper, ["ece"], env)
    head = next(line for line in md if line.startswith("| cycle"))
    assert "ECMS gap %" in head and "ECMS starts" in head
    row = next(line for line in md if line.startswith("| ece |")).strip("|").split("|")
    cols = [c.strip() for c in head.strip("|").split("|")]
    ecms_run = real["ece"].runs["ecms"]
    assert float(row[cols.index("ECMS gap %")]) == pytest.approx(real["ece"].gap_to_dp_pct("ecms"), abs=1e-3)
    assert int(row[cols.index("ECMS starts")]) == ecms_run.score.engine_starts
    assert ecms_run.strategy.info["start_aware"]
    gap = envelope_gap_pct(real["ece"], env["ece"], "cvx")
    assert "envelope + losses: PMP/CVX gap %" in cols
    assert float(row[cols.index("envelope + losses: PMP/CVX gap %")]) == pytest.approx(gap, abs=1e-3)
    assert env["ece"].runs["pmp"].strategy.info["variant"] == "battery_losses"
    assert any(line.startswith("Largest |gap| to the start-aware DP with the envelope model") for line in md)
