"""The EMS decision-rule option ``rule: analytical | map`` (adaptive.py, map_rule.py): the compiled one-step
minimiser against the plant's own numpy maps and against the offline ``ecms`` method's candidate table."""
from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from hev_ems_ros.core.cycles import compute_demand, load_cycle
from hev_ems_ros.core.errors import UserError
from hev_ems_ros.core.plant import BATTERY_LIMIT, SOE_LIMIT, Plant, battery_current_a
from hev_ems_ros.core.strategies import dp
from hev_ems_ros.core.strategies.adaptive import (
    PARAMETERS,
    OnlineEms,
    governed_sensitivity,
    synthetic_trips,
    validate_params,
)
from hev_ems_ros.core.strategies.ecms import ecms_step
from hev_ems_ros.core.strategies.map_rule import FOUND, NEAREST, TRACE_MISS, MapRule
from hev_ems_ros.core.strategies.plant_window import battery_power_window
from hev_ems_ros.core.strategies.start_governor import StartGovernor
from hev_ems_ros.core.trace_miss import find_trace_miss
from hev_ems_ros.core.vehicle import load_vehicle
from hev_ems_ros.core.vehicle.loader import builtin_vehicle_path
from hev_ems_ros.core.vehicle.maps import Grid

SLOW = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _loss_map_vehicle(v):
    """``v`` with its machine given as a loss map (P_e - P_mech of its eta maps on a grid): the other machine rule."""
    em = v.machine
    w = np.linspace(0.0, em.max_speed_radps, 9)
    t = np.linspace(float(np.min(em.min_torque.y)), float(np.max(em.max_torque.y)), 21)
    ww, tt = np.meshgrid(w, t, indexing="ij")
    loss = em.electric_power_w(ww, tt) - ww * tt
    return replace(v, machine=replace(em, eta_motoring=None, eta_generating=None, loss_map=Grid(w, t, loss)))


_VEHICLES: dict[str, object] = {}


def _vehicle(name: str):
    if name not in _VEHICLES:
        from pathlib import Path

        if name == "default":
            _VEHICLES[name] = load_vehicle()
        elif name == "insight":
            _VEHICLES[name] = load_vehicle(builtin_vehicle_path("insight"))
        elif name == "small_pack":
            _VEHICLES[name] = load_vehicle(Path(__file__).parent / "data" / "vehicle_small_pack.yaml")
        else:
            _VEHICLES[name] = _loss_map_vehicle(load_vehicle())
    return _VEHICLES[name]


_RULES: dict[tuple, MapRule] = {}


def _rule(name: str, **kw) -> MapRule:
    key = (name, tuple(sorted(kw.items())))
    if key not in _RULES:
        _RULES[key] = MapRule(_vehicle(name), **kw)
    return _RULES[key]


def _offline_step(v, w, t, gear, dt, soe, s, onoff, n_torque, n_brake):
    """The offline ``ecms`` method's choice for one step (``dp.candidate_controls`` + ``ecms.ecms_step``, numpy):
    (trace-miss step?, (engine_on, T_i, T_e, T_brake, P_batt, fuel g), H)."""
    one = SimpleNamespace(shaft_speed_radps=np.array([w]), shaft_torque_nm=np.array([t]), gear=np.array([gear]),
                          dt_s=np.array([dt]), time_s=np.array([0.0]))
    miss = find_trace_miss(v, one, soe)
    table = dp.candidate_controls(v, one, onoff, n_torque, n_brake, True, True, miss)
    fuel, power, cnt = table.compact()
    bat = v.battery
    tabs = (np.asarray(x, dtype=float) for x in bat.scalar_tables())
    lo, hi = bat.soe_limits
    lhv = v.engine.fuel_lhv_j_per_g
    args = (*tabs, float(bat.voltage_min_v), float(bat.voltage_max_v), float(lo), float(hi), float(bat.energy_j))
    arg, p, f, te_x, _ = ecms_step(0, s, soe, fuel, power, cnt, dt, *args, lhv, True, table.extremes.args())
    c = dp.controls_from_indices(table, np.array([arg], np.int64), cnt, np.array([te_x]), onoff)[0]
    ocv = float(bat.ocv_v(soe))
    h = f + s * ocv * float(battery_current_a(bat, soe, p)) * dt / lhv
    return bool(miss.mask[0]), (bool(c.engine_on[0]), float(c.engine_torque_nm[0]), float(c.motor_torque_nm[0]),
                                float(c.brake_torque_nm[0]), float(p), float(f)), h


def _step_strategy():
    return st.tuples(st.sampled_from(["default", "insight", "small_pack", "loss_map"]),
                     st.floats(0.0, 1.05), st.floats(-1.2, 1.3), st.integers(0, 5), st.floats(0.0, 1.0),
                     st.floats(0.5, 5.0), st.booleans(), st.sampled_from([0.1, 1.0]))


def _draw(v, x):
    """(w, t, gear, soe, s) of a hypothesis draw scaled to vehicle v."""
    _, fw, ft, gear, fs, s, _, _ = x
    w = fw * v.engine.max_speed_radps
    t = ft * float(v.engine.max_torque_nm(min(w, v.engine.max_speed_radps)))
    lo, hi = v.battery.soe_limits
    return w, t, gear, lo + fs * (hi - lo), s


def test_rule_parameter_is_declared_and_validated():
    default, description, bounds = PARAMETERS["rule"]
    assert default == "analytical" and bounds is None and "map" in description
    assert validate_params({"rule": "map"}) == [] and validate_params({"rule": "analytical"}) == []
    problems = validate_params({"rule": "exact"})
    assert problems and problems[0].startswith("rule: must be one of analytical, map")
    assert validate_params({"rule": 1.0})


@SLOW
@given(_step_strategy())
def test_the_chosen_split_re_evaluated_by_the_plant_gives_its_fuel_and_battery_power(x):
    """Fuel and P_batt of the compiled rule's split, re-evaluated by the plant's own numpy maps (Grid.__call__,
    ElectricMachine.electric_power_w) and by Plant.simulate, match to ~1e-9; a split inside the battery window
    is applied as commanded (no battery flag), meets the demand and has the H the rule reports."""
    name, *_, onoff, dt = x
    v = _vehicle(name)
    w, t, gear, soe, s = _draw(v, x)
    r = _rule(name).step(w, t, gear, dt, soe, s, onoff)
    eng, em = v.engine, v.machine
    k = em.speed_ratio_to_engine
    coupled = eng.idle_speed_radps <= w <= eng.max_speed_radps
    w_eng = w if coupled else eng.idle_speed_radps
    fuel = float(eng.fuel_rate_gps(np.array([w_eng]), np.array([r.engine_torque_nm]))[0]) * dt if r.engine_on else 0.0
    p_batt = float(em.electric_power_w(np.array([k * w]), np.array([r.motor_torque_nm]))[0]) + v.accessory_power_w
    assert r.fuel_g == pytest.approx(fuel, rel=1e-9, abs=1e-12)
    if np.isfinite(r.hamiltonian_g):  # (else the nearest candidate, P_batt clipped to the window)
        assert r.battery_power_w == pytest.approx(p_batt, rel=1e-9, abs=1e-9)
    one = SimpleNamespace(shaft_speed_radps=np.array([w]), shaft_torque_nm=np.array([t]), gear=np.array([gear]),
                          dt_s=np.array([dt]))
    from hev_ems_ros.core.plant import Controls

    out = Plant(v).simulate(one, Controls.from_arrays([r.engine_on], [r.engine_torque_nm], [r.motor_torque_nm],
                                                      [r.brake_torque_nm]), soe, engine_was_on=True)
    if not np.isfinite(r.hamiltonian_g):  # no candidate inside the battery window: the plant saturates the nearest
        assert r.status in (NEAREST, TRACE_MISS)
        return
    assert not out.flags[0] & (BATTERY_LIMIT | SOE_LIMIT)
    assert bool(out.demand_met[0]) == (r.status == FOUND)  # a trace-miss step cannot be met
    assert float(out.fuel_rate_gps[0]) * dt == pytest.approx(r.fuel_g, rel=1e-9, abs=1e-12)
    assert float(out.battery_power_w[0]) == pytest.approx(r.battery_power_w, rel=1e-9, abs=1e-9)
    h = r.fuel_g + s * float(v.battery.ocv_v(soe)) * float(out.battery_current_a[0]) * dt / eng.fuel_lhv_j_per_g
    assert r.hamiltonian_g == pytest.approx(h, rel=1e-9, abs=1e-12)
    if r.status == FOUND:
        assert r.engine_torque_nm + k * r.motor_torque_nm + r.brake_torque_nm == pytest.approx(
            t, abs=1e-6 * max(1, abs(t))) or (not out.engine_coupled[0] and t >= 0.0 and r.engine_on)


@SLOW
@given(_step_strategy())
@example(("insight", 0.02746944097690287, 0.03125, 1, 0.0, 1.0, False, 0.1))  # a battery-limited extreme at P = 0
def test_same_candidates_as_the_offline_ecms_table_same_choice(x):
    """Without the refinement and with ecms's grid (101 / 21 points) the compiled rule's candidate set is the
    offline method's (dp.candidate_controls + the battery-limited extremes), so it picks the same split (the
    extremes' torque to the inversion's tolerance, ~1e-7 N m, hence their battery power to dP/dT times that: 1 mW
    covers dP/dT up to 10 kW per N m). Trace-miss steps by the best-SoE capability
    (find_trace_miss) are left out: there the offline rule knows the cycle's reachable SoE, one step does not."""
    name, *_, onoff, dt = x
    v = _vehicle(name)
    w, t, gear, soe, s = _draw(v, x)
    miss, ref, h_ref = _offline_step(v, w, t, gear, dt, soe, s, onoff, 101, 21)
    if miss:
        return
    r = _rule(name, n_torque=101, n_brake=21, refine=False).step(w, t, gear, dt, soe, s, onoff)
    assert r.status != TRACE_MISS
    assert r.engine_on == ref[0]
    got = (r.engine_torque_nm, r.motor_torque_nm, r.brake_torque_nm, r.battery_power_w, r.fuel_g)
    for a, b, tol in zip(got, ref[1:], (1e-6, 1e-6, 1e-6, 1e-3, 1e-6), strict=True):  # N m, N m, N m, W, g
        assert a == pytest.approx(b, rel=1e-6, abs=tol)
    if np.isfinite(r.hamiltonian_g):
        assert r.hamiltonian_g == pytest.approx(h_ref, rel=1e-9, abs=1e-9)


@SLOW
@given(_step_strategy())
# two steps where 41 uniform points + the refinement were 5e-5 and 1e-5 worse (H not unimodal in the bracket)
@example(("insight", 0.04205246044139085, 0.5757452563951675, 5, 0.9245587055811921, 2.14131687352341, False, 0.1))
@example(("insight", 0.08521280985289234, 0.24099771652829882, 4, 0.014312429881937594, 2.4325196785270333, False,
          1.0))
def test_the_online_rule_is_never_worse_than_the_offline_table(x):
    """The online default (the offline table's 101 uniform points + the golden-section refinement) finds an H no
    higher than the offline method's 101-point table, within 1e-7 relative (the battery-limited extremes' torque
    inversion: 3e-8 at most on 58 000 random steps)."""
    name, *_, onoff, dt = x
    v = _vehicle(name)
    w, t, gear, soe, s = _draw(v, x)
    miss, ref, h_ref = _offline_step(v, w, t, gear, dt, soe, s, onoff, 101, 21)
    r = _rule(name).step(w, t, gear, dt, soe, s, onoff)
    if miss or not np.isfinite(r.hamiltonian_g):
        return
    assert r.hamiltonian_g <= h_ref + 1e-7 * abs(h_ref) + 1e-12


def test_map_rule_minimises_the_true_hamiltonian_and_balances(vehicle):
    """On random traction steps the map rule's split meets the demand, and no other split of a dense grid on
    the TRUE maps has a lower H (fuel + s OCV i dt / H_f at the step's SoE) within the battery bounds."""
    v = vehicle
    rule = MapRule(v, n_torque=201)
    plant = Plant(v)
    rng = np.random.default_rng(5)
    k = v.machine.speed_ratio_to_engine
    checked = 0
    for _ in range(25):
        w = float(rng.uniform(v.engine.idle_speed_radps * 1.05, 0.8 * v.engine.max_speed_radps))
        t = float(rng.uniform(0.0, 0.9) * v.engine.max_torque_nm(w))
        soe, s, dt = float(rng.uniform(0.35, 0.7)), float(rng.uniform(2.0, 3.5)), 1.0
        on, ti, te, tb, p = rule.decide(w, t, 1, dt, soe, s)
        out = plant.step_values(w, t, 1, dt, soe, on, ti, te, tb)
        assert out.demand_met
        assert ti + k * te + tb == pytest.approx(t, abs=1e-6 * max(1.0, t))
        # H of the answer vs a dense grid of engine-on splits and pure electric (plant-evaluated)
        def h(on_, ti_, te_, w=w, t=t, dt=dt, soe=soe, s=s):
            o = plant.step_values(w, t, 1, dt, soe, on_, ti_, te_, 0.0)
            if not o.demand_met:
                return np.inf
            chem = v.battery.ocv_v(soe) * o.battery_current_a
            return o.fuel_rate_gps * dt + s * chem * dt / v.engine.fuel_lhv_j_per_g

        h_rule = h(on, ti, te)
        te_hi = min(float(v.machine.max_torque_nm(k * w)), t / k)
        grid = np.linspace(float(v.machine.min_torque_nm(k * w)), te_hi, 400)
        best = min([h(True, t - k * x, x) for x in grid if 0.0 <= t - k * x <= float(v.engine.max_torque_nm(w))]
                   + [h(False, 0.0, t / k)])
        assert h_rule <= best + 1e-6 * abs(best) + 1e-9
        checked += 1
    assert checked == 25


@pytest.mark.slow
def test_online_map_rule_runs_a_cycle_through_the_adaptive_loop(vehicle):
    v = vehicle
    d = compute_demand(load_cycle("nedc"), v)
    ems = OnlineEms(v, "adaptive", {"rule": "map"})
    assert ems.s0 == pytest.approx(ems.map_s0) and ems.map_s0 > 0.0
    ems.reset(0.5)
    soe = 0.5
    plant = Plant(v)
    for k in range(0, 400):
        dec = ems.decide(k, float(d.dt_s[k]), float(d.shaft_speed_radps[k]), float(d.shaft_torque_nm[k]),
                         int(d.gear[k]), soe, float(d.speed_mps[k]))
        assert dec.status in ("OK", "SATURATED")
        out = plant.step_values(float(d.shaft_speed_radps[k]), float(d.shaft_torque_nm[k]), int(d.gear[k]),
                                float(d.dt_s[k]), soe, dec.engine_on, dec.engine_torque_nm, dec.motor_torque_nm,
                                dec.brake_torque_nm)
        assert out.demand_met
        soe = out.soe
    with pytest.raises(UserError, match="rule: must be one of"):
        ems.set_params({"rule": "nope"})


@pytest.mark.slow
def test_map_rule_governor_switches_on_the_map_exact_hamiltonians():
    """``rule: map`` with the start governor: on every traction step the engine state is the governor's switching
    rule (``StartGovernor.switch_step``) on the map-exact Hamiltonians, recomputed here from the map rule with the
    engine on and pure electric on the plant's machine map and battery (not on the convex model's ones, which
    differ: the Insight's fuel fit). A shadow governor takes the EMS's state before each step."""
    v = _vehicle("insight")
    d = compute_demand(load_cycle("nedc"), v)
    ems = OnlineEms(v, "adaptive", {"rule": "map"})
    ems.reset(0.5)
    gov, plant = ems.governor, Plant(v)
    shadow = StartGovernor(v, ems.rule)
    shadow.configure(*(ems.params[n] for n in ("start_cost_factor", "stop_cost_factor", "braking_stop_cost_factor",
                                               "stop_at_standstill", "stop_headroom", "stop_reserve_accel_mps2",
                                               "amortised_start_factor", "expected_run_prior_s",
                                               "expected_run_weight", "braking_stop_needs_cruise")))
    windows: list = []  # the battery power window the EMS gives its map switch (less the margin, maybe tightened)
    inner = ems._map_switch
    ems._map_switch = lambda *a: (windows.append(a[6]), inner(*a))[1]
    k, lhv, bat = v.machine.speed_ratio_to_engine, v.engine.fuel_lhv_j_per_g, v.battery
    soe, was_on, checked, differs = 0.5, False, 0, 0
    for i in range(d.steps):
        w, t, gear, dt = (float(d.shaft_speed_radps[i]), float(d.shaft_torque_nm[i]), int(d.gear[i]),
                          float(d.dt_s[i]))
        shadow._state[:] = gov._state
        windows.clear()
        dec = ems.decide(i, dt, w, t, gear, soe, float(d.speed_mps[i]))
        if t > 0.0 and w > 0.0 and gear > 0:
            s = dec.equivalence_factor
            h_on = ems.map_rule.step(w, t, gear, dt, soe, s, False).hamiltonian_g * lhv / dt
            p_lo, p_hi = windows[-1]
            assert p_hi <= battery_power_window(ems._pack, soe, dt, ems.margin).p_hi_w + 1e-9
            te = t / k
            p_off = float(v.machine.electric_power_w(k * w, te)) + v.accessory_power_w
            off_ok = te <= float(v.machine.max_torque_nm(k * w)) and p_lo <= p_off <= p_hi
            h_off = s * float(bat.ocv_v(soe)) * float(battery_current_a(bat, soe, p_off)) if off_ok else np.inf
            if off_ok and dec.engine_on != (h_on < h_off):
                differs += 1  # the switching rule (start cost, min times) overrides the plain comparison
            assert dec.engine_on == shadow.switch_step(h_on, h_off, off_ok, s, dt), i
            checked += 1
        out = plant.step_values(w, t, gear, dt, soe, dec.engine_on, dec.engine_torque_nm, dec.motor_torque_nm,
                                dec.brake_torque_nm, engine_was_on=was_on)
        was_on, soe = bool(out.engine_on), out.soe
    assert checked > 500 and differs > 0


def _traction_stops(v, params: dict, steps: int = 600) -> int:
    """Engine on -> off switches on traction steps while moving, in a closed-loop NEDC run of the EMS."""
    d = compute_demand(load_cycle("nedc"), v)
    ems = OnlineEms(v, "adaptive", params)
    ems.reset(0.5)
    plant = Plant(v)
    soe, was_on, stops = 0.5, False, 0
    for i in range(steps):
        w, t, gear, dt = (float(d.shaft_speed_radps[i]), float(d.shaft_torque_nm[i]), int(d.gear[i]),
                          float(d.dt_s[i]))
        dec = ems.decide(i, dt, w, t, gear, soe, float(d.speed_mps[i]))
        out = plant.step_values(w, t, gear, dt, soe, dec.engine_on, dec.engine_torque_nm, dec.motor_torque_nm,
                                dec.brake_torque_nm, engine_was_on=was_on)
        stops += int(was_on and not out.engine_on and t > 0.0 and w > 0.0)
        was_on, soe = bool(out.engine_on), out.soe
    return stops


_LIMIT_EMS: dict[str, OnlineEms] = {}


@SLOW
@given(_step_strategy())
def test_map_traction_limits_are_the_analytical_decisions(x):
    """The torque limits the map rule's governed traction path puts into its decision (``rule.limits_one``, without
    the analytical decision) are those the analytical rule's decision reports at the same step."""
    from hev_ems_ros.core.strategies.rule import limits_one

    name = x[0] if x[0] != "loss_map" else "default"
    if name not in _LIMIT_EMS:
        _LIMIT_EMS[name] = OnlineEms(_vehicle(name))
    r = _LIMIT_EMS[name].rule
    w, t, gear, _, s = _draw(_vehicle(name), x)
    d = r.decide_step(w, abs(t), gear, s, True, (-2e4, 2e4))
    got = limits_one(r.k, w, gear, r._limit_tables)
    np.testing.assert_array_equal(got, (d.machine_min_torque_nm, d.machine_max_torque_nm, d.engine_max_torque_nm))


@pytest.mark.slow
def test_map_switch_keeps_the_stop_reserve():
    """The map switch passes the stop reserve to the governor (pure electric's most torque on the true maps against
    the road load): with a reserve no pure-electric drive can give, the engine never stops while driving."""
    v = _vehicle("insight")
    assert _traction_stops(v, {"rule": "map"}) > 0
    assert _traction_stops(v, {"rule": "map", "stop_headroom": 100.0, "stop_reserve_accel_mps2": 1.0}) == 0


def _governed_mean_power_w(v, params: dict, s: float) -> float:
    """Mean plant battery power of the EMS in mode fixed at ``s`` over the synthetic trips, SoE held at the middle
    of the window (the test's own loop, for ``governed_sensitivity``)."""
    ems = OnlineEms(v, "fixed", {**params, "s_fixed": s})
    lo, hi = v.battery.soe_limits
    soe = 0.5 * (lo + hi)
    ems.reset(soe)
    d = compute_demand(synthetic_trips(v), v)
    plant = Plant(v)
    was_on, energy = False, 0.0
    for k in range(d.steps):
        args = (float(d.shaft_speed_radps[k]), float(d.shaft_torque_nm[k]), int(d.gear[k]))
        dec = ems.decide(k, float(d.dt_s[k]), *args, soe, float(d.speed_mps[k]))
        out = plant.step_values(*args, float(d.dt_s[k]), soe, dec.engine_on, dec.engine_torque_nm,
                                dec.motor_torque_nm, dec.brake_torque_nm, engine_was_on=was_on)
        was_on = bool(out.engine_on)
        energy += out.battery_power_w * float(d.dt_s[k])
    return energy / float(np.sum(d.dt_s))


@pytest.mark.slow
def test_map_rule_loop_gain_is_the_sensitivity_of_the_governed_ems(vehicle):
    """With the start governor the map rule's loop gain is E_max / (G tau) with G the slope of the EMS as it runs
    (map split, governor's engine state) around its charge-sustaining s on the synthetic trips; computed once per
    set of split/governor parameters, not for a change of the loop's own parameters, not in mode fixed."""
    v = vehicle
    ems = OnlineEms(v, "adaptive", {"rule": "map"})
    s_star, g = governed_sensitivity(ems)
    assert ems.map_sensitivity_w == pytest.approx(g)
    assert ems.kp == pytest.approx(ems.tuning.energy_j / (g * ems.time_constant_s))
    assert ems.s0 == pytest.approx(ems.tuning.s0)  # the governor's s0 (the analytical rule's)
    lo, hi = 0.8 * s_star, 1.2 * s_star
    p_lo, p_hi = _governed_mean_power_w(v, {"rule": "map"}, lo), _governed_mean_power_w(v, {"rule": "map"}, hi)
    assert p_lo > 0.0 > p_hi  # s* is where the governed EMS is charge-sustaining
    secant = (p_lo - p_hi) / (hi - lo)
    assert 0.5 * secant < g < 2.0 * secant
    n = len(ems._map_cache)
    ems.set_params({"time_constant_s": 50.0, "regen_anticipation": 0.5})
    assert len(ems._map_cache) == n and ems.map_sensitivity_w == pytest.approx(g)
    ems.set_params({"stop_cost_factor": 1.0})
    assert len(ems._map_cache) == n + 1
    fixed = OnlineEms(v, "fixed", {"rule": "map"})
    assert not fixed._map_cache  # no loop, no sensitivity run


def test_rule_is_a_declared_ros_parameter_of_the_ems_node(rclpy_context, vehicle):
    from rclpy.parameter import Parameter

    from hev_ems_ros.ros.ems_node import EmsNode

    node = EmsNode(context=rclpy_context, vehicle=vehicle)
    try:
        desc = node.describe_parameters(["rule"])[0]
        assert "analytical" in desc.description and "map" in desc.description
        assert node.get_parameter("rule").value == "analytical"
        bad = node.set_parameters([Parameter("rule", value="exact")])[0]
        assert not bad.successful and "rule" in bad.reason
        assert node.set_parameters([Parameter("rule", value="map")])[0].successful
        assert node.core.rule_name == "map"
    finally:
        node.destroy_node()
