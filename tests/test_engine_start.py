"""Engine starts (PLANT.md, Engine starts): the vehicle's start model, the plant's accounting of
starts and min-time breaches, and the strategies' sequences against the min times."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from dp_enumeration import plant_extremes

from hev_ems_ros.core.cycles import Cycle, compute_demand
from hev_ems_ros.core.errors import UserError
from hev_ems_ros.core.evaluate import evaluate
from hev_ems_ros.core.plant import Controls, Plant, engine_starts, min_time_violations
from hev_ems_ros.core.vehicle import EngineStart, default_engine_start, load_vehicle
from hev_ems_ros.core.vehicle.loader import DATA_DIR

DEFAULT_YAML = DATA_DIR / "default.yaml"


def _vehicle_with(tmp_path: Path, start_text: str | None) -> Path:
    """default.yaml with its engine.start section replaced by ``start_text`` (None: removed)."""
    lines = DEFAULT_YAML.read_text().splitlines()
    i = next(n for n, ln in enumerate(lines) if ln.startswith("  start:"))
    j = i + 1
    while j < len(lines) and lines[j].startswith("    "):
        j += 1
    new = lines[:i] + ([] if start_text is None else start_text.splitlines()) + lines[j:]
    path = tmp_path / "car.yaml"
    path.write_text("\n".join(new) + "\n")
    return path


def test_default_vehicle_has_its_written_out_start(vehicle):
    st = vehicle.start
    assert st is not None and st.source == "file"
    assert (st.fuel_g, st.electric_energy_j, st.min_on_s, st.min_off_s) == (0.21, 675.0, 3.0, 3.0)


def test_default_rule_by_hand(vehicle):
    """3 s of idle fuel; (0.5 J w^2 + 0.5 t_r w T_f) / 0.85 with T_f = 0.4 H_f m_f,idle / w."""
    eng = vehicle.engine
    w = eng.idle_speed_radps
    idle = float(eng.fuel_rate_gps(w, 0.0))
    st = default_engine_start(eng)
    assert st.source == "default"
    assert st.fuel_g == pytest.approx(3.0 * idle, rel=1e-12)
    t_f = 0.4 * 42600.0 * idle / w
    assert st.electric_energy_j == pytest.approx((0.5 * 0.1 * w * w + 0.5 * 0.3 * w * t_f) / 0.85, rel=1e-12)
    # the written-out default.yaml figures are this rule, rounded
    assert st.fuel_g == pytest.approx(vehicle.start.fuel_g, abs=0.005)
    assert st.electric_energy_j == pytest.approx(vehicle.start.electric_energy_j, abs=0.5)
    assert (st.min_on_s, st.min_off_s) == (3.0, 3.0)


def test_absent_section_gets_the_default(tmp_path):
    v = load_vehicle(_vehicle_with(tmp_path, None))
    assert v.start == default_engine_start(v.engine)


def test_insight_gets_the_default(shared_dir):
    v = load_vehicle(shared_dir / "vehicles" / "vehicle_insight.yaml")
    assert v.start is not None and v.start.source == "default"
    assert v.start.fuel_g == pytest.approx(3.0 * float(v.engine.fuel_rate_gps(v.engine.idle_speed_radps, 0.0)))
    assert 500.0 < v.start.electric_energy_j < 1000.0


def test_start_none_switches_it_off(tmp_path, vehicle):
    v = load_vehicle(_vehicle_with(tmp_path, "  start: none"))
    assert v.start is None
    assert vehicle.without_start_cost().start is None
    assert vehicle.without_start_cost().engine.fuel_map is vehicle.engine.fuel_map


@pytest.mark.parametrize("text, field, reason", [
    ("  start:\n    fuel_g: 0.2\n    electric_energy_j: 600\n    min_on_s: 2", "engine.start.min_off_s",
     "required field is missing"),
    ("  start:\n    fuel_g: -0.2\n    electric_energy_j: 600\n    min_on_s: 2\n    min_off_s: 2",
     "engine.start.fuel_g", "must be >= 0"),
    ("  start:\n    fuel_g: x\n    electric_energy_j: 600\n    min_on_s: 2\n    min_off_s: 2",
     "engine.start.fuel_g", "expected a number"),
    ("  start:\n    fuel_g: 0.2\n    electric_energy: 600\n    min_on_s: 2\n    min_off_s: 2",
     "engine.start.electric_energy", "unknown key"),
    ("  start: 3", "engine.start", "expected a mapping"),
    ("  start:", "engine.start", "expected a mapping"),
])
def test_bad_start_section_names_the_field(tmp_path, text, field, reason):
    path = _vehicle_with(tmp_path, text)
    with pytest.raises(UserError) as info:
        load_vehicle(path)
    msg = str(info.value)
    assert str(path) in msg and field in msg and reason in msg, msg


# ------------------------------------------------------------------------------------------------
# the plant's accounting, by hand



def _with_start(vehicle, start):
    import dataclasses

    return dataclasses.replace(vehicle, engine=dataclasses.replace(vehicle.engine, start=start))


def _cruise(vehicle, n=10, kmh=40.0):
    cycle = Cycle("cruise", np.arange(n + 1, dtype=float), np.full(n + 1, kmh / 3.6), None, "test")
    return compute_demand(cycle, vehicle)


def test_starts_and_violations_by_hand():
    on = np.array([1, 1, 0, 0, 0, 1, 0, 1, 1, 1, 1, 0, 1], dtype=bool)
    dt = np.ones(on.size)
    assert np.flatnonzero(engine_starts(on)).tolist() == [0, 5, 7, 12]
    assert np.flatnonzero(engine_starts(on, engine_was_on=True)).tolist() == [5, 7, 12]
    st = EngineStart(0.2, 500.0, 3.0, 2.0)
    # runs: on 2 (< 3: 1), off 3 (ok), on 1 (< 3: 2), off 1 (< 2: 3), on 4 (ok), off 1 (< 2: 4), on 1 (last: exempt)
    assert min_time_violations(on, dt, st) == 4
    assert min_time_violations(on, dt, None) == 0
    # an off-run before the first start is exempt, a too-short first on-run is not
    assert min_time_violations(np.array([0, 1, 1, 1, 0, 0, 1], dtype=bool), dt[:7], st) == 0
    assert min_time_violations(np.array([1, 0, 0, 1], dtype=bool), dt[:4], st) == 1
    # durations are cycle time: two steps of 1.5 s make a 3 s run
    assert min_time_violations(np.array([1, 1, 0, 0, 1], dtype=bool), np.array([1.5, 1.5, 1.0, 1.0, 1.0]), st) == 0


def test_plant_charges_start_fuel_and_cranking_energy(vehicle):
    st = EngineStart(fuel_g=0.5, electric_energy_j=4000.0, min_on_s=2.0, min_off_s=2.0)
    veh = _with_start(vehicle, st)
    free = vehicle.without_start_cost()
    demand = _cruise(veh)
    t = demand.shaft_torque_nm
    on = np.array([1, 1, 1, 0, 0, 1, 1, 1, 1, 0], dtype=bool)
    ti = np.where(on, t, 0.0)
    te = np.where(on, 0.0, t)
    c = Controls.from_arrays(on, ti, te)
    with_start = Plant(veh).simulate(demand, c, 0.5)
    without = Plant(free).simulate(demand, c, 0.5)
    assert np.flatnonzero(with_start.engine_start).tolist() == [0, 5]
    assert with_start.start_fuel_g.tolist() == [0.5, 0, 0, 0, 0, 0.5, 0, 0, 0, 0]
    # map fuel unchanged, battery power higher by E / dt exactly at the starts
    np.testing.assert_array_equal(with_start.fuel_rate_gps, without.fuel_rate_gps)
    extra = with_start.battery_power_w - without.battery_power_w
    np.testing.assert_allclose(extra, np.where(with_start.engine_start, 4000.0, 0.0), atol=1e-6)
    # the SoE drop of a start step: SoE' = SoE - OCV i dt / E_max with i from P_e + P_aux + E / dt
    k = 5
    bat = veh.battery
    s0 = with_start.soe_start[k]
    p = without.battery_power_w[k] + 4000.0
    ocv, r = float(bat.ocv_v(s0)), float(bat.r_dis_ohm(s0) if p > 0 else bat.r_chg_ohm(s0))
    i = (ocv - math.sqrt(ocv * ocv - 4 * r * p)) / (2 * r)
    assert with_start.soe[k] == pytest.approx(s0 - ocv * i * 1.0 / bat.energy_j, abs=1e-13)
    score, _ = evaluate(veh, demand, c, 0.5)
    free_score, _ = evaluate(free, demand, c, 0.5)
    assert score.engine_starts == 2 and free_score.engine_starts == 2
    assert score.start_fuel_g == pytest.approx(1.0) and free_score.start_fuel_g == 0.0
    assert score.fuel_g == pytest.approx(free_score.fuel_g + 1.0, rel=1e-12)
    assert score.min_time_violations == 0 and score.feasible
    # on 3, off 2, on 1 (< 2 s), off 2, on 1 (< 2 s), off 1 (last): two breaches, not feasible
    on2 = on.copy()
    on2[5:9] = [True, False, False, True]
    c2 = Controls.from_arrays(on2, np.where(on2, t, 0.0), np.where(on2, 0.0, t))
    s2, _ = evaluate(veh, demand, c2, 0.5)
    assert s2.min_time_violations == 2 and not s2.feasible and s2.engine_starts == 3


def test_step_tracks_the_previous_engine_state(vehicle):
    st = EngineStart(fuel_g=0.5, electric_energy_j=4000.0, min_on_s=2.0, min_off_s=2.0)
    veh = _with_start(vehicle, st)
    demand = _cruise(veh)
    plant = Plant(veh)
    t = float(demand.shaft_torque_nm[0])
    a = plant.step(demand, 0, 0.5, True, t, 0.0, engine_was_on=False)
    b = plant.step(demand, 0, 0.5, True, t, 0.0, engine_was_on=True)
    assert a.engine_start and a.start_fuel_g == 0.5 and not b.engine_start and b.start_fuel_g == 0.0
    assert a.battery_power_w == pytest.approx(b.battery_power_w + 4000.0, abs=1e-6)
    off = plant.step(demand, 0, 0.5, False, 0.0, t, engine_was_on=False)
    assert not off.engine_start and off.start_fuel_g == 0.0


# ------------------------------------------------------------------------------------------------
# DP with the engine state against an enumeration on the plant

def _small_battery(vehicle, scale):
    import dataclasses

    return dataclasses.replace(vehicle, battery=dataclasses.replace(vehicle.battery,
                                                                    capacity_ah=vehicle.battery.capacity_ah / scale))


def _demand(vehicle, kmh):
    kmh = np.asarray(kmh, dtype=float)
    return compute_demand(Cycle("tiny", np.arange(kmh.size, dtype=float), kmh / 3.6, None, "test"), vehicle)


def _enumerate(vehicle, demand, soe0, kw, extremes=True):
    """Minimum fuel (map + starts) over every sequence of the DP's engine-off and engine-on controls
    (with ``extremes`` also the battery-limited ones at the SoE reached, found with the plant's torque rule)
    that is clean on the plant, keeps the min times (PLANT.md) and ends at SoE >= SoE_0."""
    from hev_ems_ros.core.strategies import dp

    off_t = dp.candidate_controls(vehicle, demand, True, **kw)
    on_t = dp.candidate_controls(vehicle, demand, False, **kw)
    plant = Plant(vehicle)
    st = vehicle.start
    dt = demand.dt_s
    best = [np.inf, None]

    def rec(k, soe, fuel, seq):
        if k == demand.steps:
            on = np.array([s[0] for s in seq], dtype=bool)
            if soe >= soe0 and fuel < best[0] and min_time_violations(on, dt, st) == 0:
                best[:] = [fuel, on]
            return
        was_on = bool(seq[-1][0]) if seq else False
        for table, want_on in ((off_t, False), (on_t, True)):
            cands = [(want_on, float(table.engine_torque_nm[k, u]), float(table.motor_torque_nm[k, u]),
                      float(table.brake_torque_nm[k, u]))
                     for u in np.flatnonzero(table.valid[k] & (table.engine_on[k] == want_on))]
            if extremes:
                extra = st.electric_energy_j / float(dt[k]) if want_on and not was_on else 0.0
                cands += [c for c in plant_extremes(vehicle, demand, table, k, soe, plant, extra) if c[0] == want_on]
            for u, c in enumerate(cands):
                r = plant.step(demand, k, soe, *c, engine_was_on=was_on)
                if r.flags == 0:
                    rec(k + 1, r.soe, fuel + r.fuel_rate_gps * float(dt[k]) + r.start_fuel_g, seq + [(want_on, u)])

    rec(0, soe0, 0.0, [])
    return best


@pytest.mark.parametrize("scale, speeds, soe0, start", [
    (100, [30, 35, 40, 42, 44, 45, 45], 0.5, EngineStart(0.05, 3000.0, 2.0, 2.0)),
    (50, [0, 0, 5, 15, 25, 30, 30], 0.5, EngineStart(0.02, 1000.0, 3.0, 2.0)),
    (300, [60, 55, 50, 52, 54, 56, 58], 0.4, EngineStart(0.2, 600.0, 2.0, 3.0)),
    (200, [40, 36, 30, 26, 30, 36, 40], 0.45, EngineStart(0.1, 700.0, 2.0, 2.0)),
])
@pytest.mark.parametrize("extremes", [True, False])
def test_engine_state_dp_matches_enumeration(vehicle, scale, speeds, soe0, start, extremes):
    from hev_ems_ros.core.strategies import dp

    veh = _small_battery(_with_start(vehicle, start), scale)
    demand = _demand(veh, speeds)
    kw = {"n_torque": 3, "n_brake": 1, "map_knots": False}
    best, best_on = _enumerate(veh, demand, soe0, kw, extremes)
    assert np.isfinite(best)
    res = dp.solve_dp(veh, demand, soe0=soe0, n_soe=2000, progress=False, battery_extremes=extremes, **kw)
    score, _ = evaluate(veh, demand, res.controls, soe0)
    assert score.min_time_violations == 0 and score.feasible
    assert res.info["engine_states"] == dp_engine_states(start)
    assert score.fuel_g >= best - 1e-9  # never better than the enumeration (same controls and constraints)
    assert score.fuel_g <= best * (1 + 1e-6) + 1e-9
    assert res.info["dp_cost_g"] == pytest.approx(score.fuel_g, rel=1e-12)
    assert res.info["dp_plant_soe_mismatch"] < 1e-12


def dp_engine_states(start, dt=1.0):
    return max(1, math.ceil(start.min_on_s / dt - 1e-9)) + max(1, math.ceil(start.min_off_s / dt - 1e-9))


def test_start_cost_changes_the_dp(vehicle, nedc):
    """NEDC: the start-aware DP keeps the min times, starts less than the paper's DP and is cheaper
    than the paper's DP sequence once its starts are paid for; without a start model nothing changes."""
    from hev_ems_ros.core.strategies import dp

    demand = compute_demand(nedc, vehicle)
    aware = dp.solve_dp(vehicle, demand, n_soe=500, progress=False)
    paper = dp.solve_dp(vehicle.without_start_cost(), demand, n_soe=500, progress=False)
    s_aware, _ = evaluate(vehicle, demand, aware.controls, 0.5)
    s_paper, _ = evaluate(vehicle, demand, paper.controls, 0.5)  # the paper's sequence, starts paid
    assert s_aware.min_time_violations == 0 and s_paper.min_time_violations > 0
    assert s_aware.engine_starts < s_paper.engine_starts
    assert s_aware.start_fuel_g == pytest.approx(s_aware.engine_starts * vehicle.start.fuel_g)
    assert s_aware.fuel_g < s_paper.fuel_g
    assert s_aware.soe_final >= 0.5 - 1e-9


def test_engine_always_on_pays_one_start(vehicle):
    from hev_ems_ros.core.strategies import dp

    demand = _demand(vehicle, [0, 10, 20, 30, 30, 20, 0])
    with_start = dp.solve_dp(vehicle, demand, engine_onoff=False, n_soe=400, progress=False)
    s, r = evaluate(vehicle, demand, with_start.controls, 0.5)
    assert s.engine_starts == 1 and r.engine_start[0] and s.start_fuel_g == pytest.approx(vehicle.start.fuel_g)
    assert with_start.info["dp_plant_soe_mismatch"] < 1e-12
    assert with_start.info["dp_cost_g"] == pytest.approx(s.fuel_g, rel=1e-12)


# ------------------------------------------------------------------------------------------------
# the paper's setting stays: --no-start-cost and start: none reproduce the results before start models

# NEDC, default vehicle, engine on/off, SoE 0.5, default grids: the figures of docs/results.json as
# committed before the start model existed (commit 8130651).
PAPER_NEDC_ONOFF = {"pmp": (260.39984682470754, 0.46851601241768487), "cvx": (260.2742104611106, 0.46816541526692756),
                    "dp": (269.73423916405574, 0.500334745275075)}


def test_no_start_cost_reproduces_the_paper_setting(vehicle, nedc):
    from hev_ems_ros.core.offline import solve_offline

    demand = compute_demand(nedc, vehicle)
    # the DP at the grid of then (2000 SoE points; the default is now finer for a large pack, issue 9)
    run = solve_offline(vehicle.without_start_cost(), demand, progress=False, dp_options={"n_soe": 2000})
    for method, (fuel, soe) in PAPER_NEDC_ONOFF.items():
        r = run.runs[method].summary()
        assert r["fuel_g"] == pytest.approx(fuel, rel=1e-6), method
        assert r["soe_final"] == pytest.approx(soe, abs=1e-6), method
        assert r["start_fuel_g"] == 0.0 and r["min_time_violations"] == 0 and r["engine_starts"] > 0


def test_start_none_file_equals_no_start_cost(tmp_path, vehicle, capsys):
    import json

    from hev_ems_ros import cli

    path = _vehicle_with(tmp_path, "  start: none")
    assert cli.main(["solve", "--vehicle", str(path), "--method", "pmp", "--json"]) == 0
    from_file = json.loads(capsys.readouterr().out)
    assert cli.main(["solve", "--method", "pmp", "--no-start-cost", "--json"]) == 0
    from_flag = json.loads(capsys.readouterr().out)
    assert from_file["start_model"] is None and from_flag["start_model"] is None
    for key in ("fuel_g", "soe_final", "engine_starts", "start_fuel_g"):
        assert from_file["results"]["pmp"][key] == from_flag["results"]["pmp"][key], key
    assert from_flag["results"]["pmp"]["fuel_g"] == pytest.approx(PAPER_NEDC_ONOFF["pmp"][0], rel=1e-6)


# ------------------------------------------------------------------------------------------------
# the online EMS: start governor

def _governor(vehicle, **params):
    """A StartGovernor of ``vehicle`` with the whole start cost as both thresholds (hand-checkable)."""
    from hev_ems_ros.core.convex_model import fit_convex_model
    from hev_ems_ros.core.strategies.pmp import ScalarPmpRule
    from hev_ems_ros.core.strategies.start_governor import StartGovernor

    g = StartGovernor(vehicle, ScalarPmpRule(fit_convex_model(vehicle), vehicle))
    g.configure(**{"start_factor": 1.0, "stop_factor": 1.0, "braking_stop_factor": 0.5, "stop_at_standstill": True,
                   "stop_headroom": 0.0, "stop_reserve_accel_mps2": 0.0, "amortised_start_factor": 0.0,
                   "run_prior_s": 10.0, "run_weight": 0.25, **params})
    return g


def test_governor_starts_when_the_lost_hamiltonian_reaches_the_start_cost(vehicle):
    """The switching rule (``start_governor.switch``) on scripted Hamiltonians (W), 1 s steps."""
    st = EngineStart(fuel_g=0.1, electric_energy_j=1000.0, min_on_s=3.0, min_off_s=2.0)
    veh = _with_start(vehicle, st)
    g = _governor(veh)
    s = 2.0
    cost = veh.engine.fuel_lhv_j_per_g * 0.1 + s * 1000.0  # 6260 J with 42.6 kJ/g -> 7 steps of 1 kJ
    assert g.start_cost_j(s) == pytest.approx(cost)
    steps = math.ceil(cost / 1000.0)
    seq = [g.switch_step(0.0, 1000.0, True, s, 1.0) for _ in range(steps + 2)]  # on better by 1 kW
    assert seq == [False] * (steps - 1) + [True] * 3 and g.starts == 1 and g.forced_breaches == 0
    # off better by 10 kW: held on until min_on_s (3 s) has passed, then 10 kJ >= C at once
    g2 = _governor(veh)
    g2.set_state(True, 1.0)  # started one step ago
    assert [g2.switch_step(10000.0, 0.0, True, s, 1.0) for _ in range(4)] == [True, True, False, False]
    # off better by 2.5 kW: 2.5, 5.0, 7.5 kJ -> stops at the third step (7.5 kJ >= 6.26 kJ)
    g2b = _governor(veh)
    g2b.set_state(True, 3.0)
    assert [g2b.switch_step(2500.0, 0.0, True, s, 1.0) for _ in range(3)] == [True, True, False]
    # while braking the threshold is braking_stop_factor C = 3.13 kJ: 2.5, 5.0 -> second step
    g2c = _governor(veh)
    g2c.set_state(True, 3.0)
    assert [g2c.switch_step(2500.0, 0.0, True, s, 1.0, braking=True) for _ in range(2)] == [True, False]
    # the accumulator restarts when the other state is better again
    g2d = _governor(veh)
    g2d.set_state(True, 3.0)
    seq = [g2d.switch_step(h, 0.0, True, s, 1.0) for h in (5000.0, -1.0, 5000.0, 5000.0)]
    assert seq == [True, True, True, False]
    # standing with the engine on: stops once min_on_s has passed, whatever the accumulated Hamiltonian
    g3 = _governor(veh)
    g3.set_state(True, 3.0)
    assert g3.switch_step(1.0, 0.0, True, s, 1.0, standstill=True) is False
    g3.set_state(True, 2.0)
    assert g3.switch_step(1.0, 0.0, True, s, 1.0, standstill=True) is True  # min on first
    # off infeasible (the demand needs the engine): starts at once, even inside min_off_s, and says so
    g4 = _governor(veh)
    g4.set_state(False, 1.0)
    assert g4.switch_step(0.0, 0.0, False, s, 1.0) is True and g4.forced_breaches == 1
    # ... but not counted as forced once min_off_s has passed
    g5 = _governor(veh)
    g5.set_state(False, 2.0)
    assert g5.switch_step(0.0, 0.0, False, s, 1.0) is True and g5.forced_breaches == 0
    # inside min_off_s the engine stays off however much better on would be (a hard constraint)
    g6 = _governor(veh)
    g6.set_state(False, 0.0)
    assert [g6.switch_step(0.0, 1e9, True, s, 1.0) for _ in range(3)] == [False, False, True]


def test_governor_amortised_start_and_run_lengths(vehicle):
    """Amortised start: (H_off - H_on) x the expected on-run >= f C starts at once; the expected runs are
    moving averages of the runs so far (prior 10 s, weight 0.25), by hand."""
    st = EngineStart(fuel_g=0.1, electric_energy_j=1000.0, min_on_s=3.0, min_off_s=2.0)
    veh = _with_start(vehicle, st)
    s = 2.0
    cost = veh.engine.fuel_lhv_j_per_g * 0.1 + s * 1000.0
    g = _governor(veh, start_factor=100.0, amortised_start_factor=2.0)  # the accumulator alone never starts
    g.reset()
    g.set_state(False, 5.0)
    adv = 2.0 * cost / 10.0  # advantage x prior 10 s = 2 C exactly
    assert g.switch_step(0.0, 0.99 * adv, True, s, 1.0) is False
    assert g.switch_step(0.0, 1.01 * adv, True, s, 1.0) is True
    # the 6 s off-run that just ended moved the off average: 10 + 0.25 (6 - 10) = 9 s; on stays at its prior
    assert g._state[5] == pytest.approx(10.0) and g._state[6] == pytest.approx(9.0)
    # stay on 4 steps (min on 3 s), then a stop: the on average becomes 10 + 0.25 (4 - 10) = 8.5 s
    g.configure(start_factor=100.0, stop_factor=0.0, braking_stop_factor=0.0, stop_at_standstill=True,
                stop_headroom=0.0, stop_reserve_accel_mps2=0.0, amortised_start_factor=2.0, run_prior_s=10.0,
                run_weight=0.25)
    seq = [g.switch_step(1.0, 0.0, True, s, 1.0) for _ in range(3)]
    assert seq == [True, True, False] and g._state[5] == pytest.approx(10.0 + 0.25 * (3.0 - 10.0))
    # with a shorter expected on-run the same advantage no longer starts at once
    g.set_state(False, 5.0)
    assert g.switch_step(0.0, 1.01 * adv, True, s, 1.0) is False
    # off (the rule alone, factor 0) the amortised test is not used
    g0 = _governor(veh, start_factor=100.0)
    g0.set_state(False, 5.0)
    assert g0.switch_step(0.0, 1e5, True, s, 1.0) is False  # 100 kJ < 100 C; 1 MJ over 10 s >= 2 C


def test_governor_stop_reserve(vehicle):
    """No stop while pure electric gives less than (1 + headroom) x the torque that holds the speed while
    accelerating at stop_reserve_accel_mps2; the reserve torque by hand: (m g c_rr + 0.5 rho A c_d v^2 + m a) r / i."""
    veh = _with_start(vehicle, EngineStart(fuel_g=0.1, electric_energy_j=1000.0, min_on_s=3.0, min_off_s=2.0))
    g = _governor(veh, stop_headroom=0.1, stop_reserve_accel_mps2=0.5)
    b, tr = veh.body, veh.transmission
    gear, w = 3, 200.0
    ratio = float(tr.gear_ratios[gear - 1])
    v = w / ratio * b.wheel_radius_m
    force = (b.mass_kg * b.gravity_mps2 * b.rolling_resistance_coeff
             + 0.5 * b.air_density_kg_m3 * b.frontal_area_m2 * b.drag_coefficient * v * v + b.mass_kg * 0.5)
    reserve = force * b.wheel_radius_m / ratio
    assert g.road_load_nm(w, gear, 0.5) == pytest.approx(reserve, rel=1e-12)
    assert g.road_load_nm(w, 0, 0.5) == 0.0 and g.road_load_nm(0.0, gear, 0.5) == 0.0
    # off better by 1 MW (the stop is due at once), but pure electric gives only 1.05 x the reserve: kept on
    g.set_state(True, 5.0)
    assert g.switch_step(1e6, 0.0, True, 2.0, 1.0, ev_max_nm=1.05 * reserve, reserve_nm=reserve) is True
    assert g.switch_step(1e6, 0.0, True, 2.0, 1.0, ev_max_nm=1.2 * reserve, reserve_nm=reserve) is False


def test_braking_stop_at_a_speed_pure_electric_cannot_hold_waits_for_the_stop_factor(vehicle):
    """``braking_stop_needs_cruise``: while braking at a speed whose road load pure electric cannot give, the stop
    waits for the (cruise) stop factor instead of the braking factor; where pure electric holds it, the braking
    factor. By hand: C = LHV fuel_g + s E_el, braking factor 0.5 C, stop factor 1.0 C, idle advantage 0.3 C/s."""
    veh = _with_start(vehicle, EngineStart(fuel_g=0.1, electric_energy_j=1000.0, min_on_s=3.0, min_off_s=2.0))
    s = 2.0
    for check in (True, False):
        g = _governor(veh, braking_cruise_check=check)
        cost = g.start_cost_j(s)
        road = g.road_load_nm(200.0, 3)
        loss = 0.3 * cost  # W, over 1 s steps
        # pure electric cannot hold the speed: 0.3 C, 0.6 C (>= braking factor), 0.9 C, 1.2 C (>= stop factor)
        g.set_state(True, 10.0)
        seq = [g.switch_step(loss, 0.0, True, s, 1.0, braking=True, ev_max_nm=0.5 * road, reserve_nm=road)
               for _ in range(4)]
        assert seq == ([True, True, True, False] if check else [True, False, False, False]), (check, seq)
        # pure electric holds it: the braking factor either way
        g.set_state(True, 10.0)
        seq = [g.switch_step(loss, 0.0, True, s, 1.0, braking=True, ev_max_nm=2.0 * road, reserve_nm=road)
               for _ in range(2)]
        assert seq == [True, False], (check, seq)
    # the EMS passes its parameter (default true) and the closed loop reserves the road load while braking
    from hev_ems_ros.core.strategies.adaptive import OnlineEms
    from hev_ems_ros.core.strategies.start_governor import P_BRAKING_CRUISE

    assert OnlineEms(veh).governor._par[P_BRAKING_CRUISE] == 1.0
    assert OnlineEms(veh, params={"braking_stop_needs_cruise": False}).governor._par[P_BRAKING_CRUISE] == 0.0


def test_governed_step_matches_the_rule_without_start_model(vehicle, nedc):
    """Without a start model the governed kernel is the plain rule (same candidates, Eq. 31), step by step."""
    from hev_ems_ros.core.convex_model import fit_convex_model
    from hev_ems_ros.core.strategies.pmp import ScalarPmpRule
    from hev_ems_ros.core.strategies.start_governor import StartGovernor

    veh = vehicle.without_start_cost()
    r = ScalarPmpRule(fit_convex_model(veh), veh)
    g = StartGovernor(veh, r)
    demand = compute_demand(nedc, veh)
    for k in range(0, demand.steps, 7):
        w, t, gear = float(demand.shaft_speed_radps[k]), float(demand.shaft_torque_nm[k]), int(demand.gear[k])
        a = r.decide_step(w, t, gear, 2.5, True, (-2e4, 2e4))
        b = g.decide(w, t, gear, 2.5, (-2e4, 2e4), 1.0)
        g.accept()
        assert a.engine_on == b.engine_on
        np.testing.assert_allclose(a[1:], b[1:], rtol=1e-12, atol=1e-9)


def test_online_ems_keeps_min_times_and_starts_less(vehicle, nedc):
    from hev_ems_ros.core.online_eval import simulate_online
    from hev_ems_ros.core.strategies.adaptive import OnlineEms

    demand = compute_demand(nedc, vehicle)
    governed, _, _ = simulate_online(vehicle, demand, OnlineEms(vehicle), 0.5)
    plain, _, _ = simulate_online(vehicle, demand, OnlineEms(vehicle, params={"start_governor": False}), 0.5)
    paper, _, _ = simulate_online(vehicle.without_start_cost(), demand, OnlineEms(vehicle.without_start_cost()), 0.5)
    assert governed.min_time_violations == 0 and governed.feasible
    assert plain.min_time_violations > 0 and not plain.feasible
    assert governed.engine_starts * 3 < plain.engine_starts
    # the plain rule is the paper-setting EMS (its starts now pay their energy: a few decisions move)
    assert abs(plain.engine_starts - paper.engine_starts) <= 5 and paper.start_fuel_g == 0.0
    assert governed.start_fuel_g == pytest.approx(governed.engine_starts * vehicle.start.fuel_g)


@pytest.mark.parametrize("vehicle_name, cycle_name", [(None, "wltc_class3b"), ("insight", "nedc"),
                                                       ("insight", "artemis_motorway_130")])
def test_online_ems_breaches_min_times_only_where_the_demand_needs_the_engine(vehicle_name, cycle_name):
    """Closed loop on the plant: every short run the plant counts (``min_time_violations``) is a start the
    governor was forced into (pure electric could not meet the demand inside min_off_s), none chosen."""
    from hev_ems_ros.core.cycles import load_cycle
    from hev_ems_ros.core.online_eval import simulate_online
    from hev_ems_ros.core.plant import engine_runs
    from hev_ems_ros.core.strategies.adaptive import OnlineEms

    veh = load_vehicle(vehicle_name)
    demand = compute_demand(load_cycle(cycle_name), veh)
    ems = OnlineEms(veh)
    score, result, _ = simulate_online(veh, demand, ems, 0.5)
    assert score.min_time_violations == ems.governor.forced_breaches
    assert ems.governor.starts == score.engine_starts
    st = veh.engine.start
    runs = engine_runs(result.engine_on, demand.dt_s)
    assert all(dur >= st.min_on_s - 1e-9 for on, _, _, dur in runs[:-1] if on)  # on-runs: never cut short
    for on, first, n, dur in runs[1:-1]:
        if not on and dur < st.min_off_s - 1e-9:  # a short off-run ends in a step pure electric could not do
            k = first + n
            assert demand.shaft_torque_nm[k] > 0.0


def test_check_reports_starts_with_and_without_start_cost():
    from hev_ems_ros.core.check import check_bag

    bag = Path(__file__).resolve().parents[1] / "bags" / "reference_nedc_short.mcap"
    if not bag.is_file():
        pytest.skip("reference bag missing")
    with_cost = check_bag(bag, methods=("pmp",))
    free = check_bag(bag, methods=("pmp",), start_cost=False)
    ems, ems_free = with_cost["ems"], free["ems"]
    assert with_cost["start_model"] is not None and free["start_model"] is None
    assert ems["engine_starts"] == ems_free["engine_starts"] > 0
    # the state's running count (the message's last field) agrees with the recorded engine states
    assert with_cost["consistency"]["engine_starts_recorded"] == ems["engine_starts"]
    assert with_cost["consistency"]["engine_starts_resim"] == ems["engine_starts"]
    assert ems["start_fuel_g"] == pytest.approx(ems["engine_starts"] * with_cost["start_model"]["fuel_g"])
    assert ems_free["start_fuel_g"] == 0.0 and ems["min_time_violations"] == 0
    assert ems["fuel_g"] == pytest.approx(ems_free["fuel_g"] + ems["start_fuel_g"], rel=1e-12)


def test_start_aware_pmp_and_convex_keep_the_min_times(vehicle, nedc):
    """PMP: Viterbi over the engine states per s; convex: that sequence fixed, its cranking power in the
    battery constraint. Both keep the min times, s_ref is the start-aware PMP's, the model meets the target."""
    from hev_ems_ros.core.offline import solve_offline

    demand = compute_demand(nedc, vehicle)
    run = solve_offline(vehicle, demand, methods=("pmp", "cvx"), progress=False)
    pmp, cvx = run.runs["pmp"], run.runs["cvx"]
    assert pmp.strategy.info["start_aware"] and run.s_ref == pytest.approx(pmp.strategy.info["equivalence_factor"])
    for r in (pmp, cvx):  # NEDC: the plant's SoE reaches soe_min under the PMP's sequence (model ~0.025 above it)
        assert r.score.min_time_violations == 0 and r.unmet_steps == 0  # ... where the engine is started (issue 10)
        assert r.score.start_fuel_g == pytest.approx(r.score.engine_starts * vehicle.start.fuel_g)
    np.testing.assert_array_equal(pmp.strategy.controls.engine_on, cvx.strategy.controls.engine_on)
    assert cvx.strategy.info["soe_final_model"] == pytest.approx(0.5, abs=1e-6)
    if pmp.strategy.info["battery_empty_repair_steps"]:  # the engine started on the plant's empty battery: more charge
        assert pmp.strategy.info["soe_final_model"] >= 0.5 - 1e-4
    else:
        assert pmp.strategy.info["soe_final_model"] == pytest.approx(0.5, abs=1e-4)
    paper = solve_offline(vehicle.without_start_cost(), demand, methods=("pmp",), progress=False)
    assert pmp.score.engine_starts < paper.runs["pmp"].score.engine_starts


def test_stop_headroom_runs_on_the_road_load(vehicle):
    """``stop_headroom`` > 0: no stop while pure electric gives less than (1 + headroom) x the road load."""
    from hev_ems_ros.core.cycles import load_cycle
    from hev_ems_ros.core.online_eval import simulate_online
    from hev_ems_ros.core.strategies.adaptive import OnlineEms

    demand = compute_demand(load_cycle("artemis_motorway_130"), vehicle)
    ems = OnlineEms(vehicle, params={"stop_headroom": 0.2})
    governor = ems.governor  # the road load it compares with: steady speed, positive, grows with speed
    low, high = governor.road_load_nm(100.0, 5), governor.road_load_nm(300.0, 5)
    assert 0.0 < low < high
    assert governor.road_load_nm(100.0, 0) == 0.0
    # the option used to raise AttributeError (no road_load_nm); it runs the whole cycle now. Measured: it does
    # NOT reduce the min-time breaches here (12 with 0.2 against 6 without), which is why it stays off by default.
    with_headroom, _, _ = simulate_online(vehicle, demand, ems, 0.5)
    lo, hi = vehicle.battery.soe_limits
    assert lo - 1e-9 <= with_headroom.soe_min and with_headroom.soe_max <= hi + 1e-9
