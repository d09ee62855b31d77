"""The online EMS core (strategies/adaptive.py) and its ROS-free closed loop (online_eval.py)."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from hev_ems_ros.core.convex_model import fit_convex_model
from hev_ems_ros.core.cycles import compute_demand, load_cycle
from hev_ems_ros.core.errors import UserError
from hev_ems_ros.core.online_eval import simulate_online
from hev_ems_ros.core.plant import Controls
from hev_ems_ros.core.strategies.adaptive import (
    FALLBACK,
    PARAMETERS,
    Decision,
    OnlineEms,
    derive_tuning,
    synthetic_trips,
    validate_params,
)
from hev_ems_ros.core.strategies.base import StrategyResult
from hev_ems_ros.core.strategies.pmp import solve_pmp
from hev_ems_ros.core.vehicle import load_vehicle


@pytest.fixture(scope="module")
def model(vehicle):
    return fit_convex_model(vehicle)


@pytest.fixture(scope="module")
def tuning(vehicle, model):
    return derive_tuning(vehicle, model)


@pytest.fixture
def ems(vehicle, model, tuning):
    return OnlineEms(vehicle, model=model, tuning=tuning)


@pytest.fixture(scope="module")
def demand(vehicle):
    return compute_demand(load_cycle("artemis_urban"), vehicle)


def make(vehicle, model, tuning, **params):
    return OnlineEms(vehicle, params=params, model=model, tuning=tuning)


# -- tuning from the vehicle ------------------------------------------------------------------


def test_tuning_is_derived_from_the_vehicle(vehicle, model, tuning, insight_yaml):
    assert tuning.source == "trips"
    assert 1.0 < tuning.s0 < 10.0 and tuning.sensitivity_w > 0.0
    # the trips' stops give free energy back: their charge-sustaining s is below the steady-speed one
    assert tuning.s0 < tuning.s0_steady
    # G(v): one value per speed node, none negative, small at a crawl (engine seldom on), large at speed
    g = np.asarray(tuning.gain_sensitivity_w)
    assert g.size == len(tuning.gain_speeds_mps) >= 2 and np.all(g >= 0.0)
    assert g[0] < 0.2 * tuning.sensitivity_w < g[-1]
    assert tuning.energy_j == pytest.approx(vehicle.battery.energy_j)
    # the stop table grows with speed and never gives back more than the kinetic energy
    soe = np.asarray(tuning.regen_soe)
    v = np.asarray(tuning.regen_speeds_mps)
    assert np.all(np.diff(soe) >= 0.0) and soe[0] == 0.0
    assert np.all(soe <= 0.5 * vehicle.body.mass_kg * v**2 / vehicle.battery.energy_j + 1e-12)
    # another vehicle gets its own figures (nothing is a constant of the default vehicle)
    other = load_vehicle(insight_yaml)
    t2 = derive_tuning(other)
    assert t2.energy_j != tuning.energy_j and t2.sensitivity_w != pytest.approx(tuning.sensitivity_w, rel=0.1)
    assert t2.s0 != pytest.approx(tuning.s0, rel=0.02)
    # a heavier body needs more energy per stop: the stop table follows the body
    heavy = replace(vehicle, body=replace(vehicle.body, mass_kg=1.3 * vehicle.body.mass_kg))
    assert derive_tuning(heavy, model).regen_soe[-1] > tuning.regen_soe[-1]


# -- the equivalence factor -------------------------------------------------------------------


def test_synthetic_trips_are_stop_and_go():
    trips = synthetic_trips()
    v = trips.speed_mps
    assert v[0] == 0.0 and v[-1] == 0.0 and v.max() == pytest.approx(130.0 / 3.6)
    assert np.all(np.abs(np.diff(v)) <= 1.0 + 1e-9)  # at most 1 m/s^2 both ways
    stops = np.count_nonzero((v[1:] == 0.0) & (v[:-1] > 0.0))
    assert stops == 25  # one per cruise speed 10..130 km/h


def test_s_moves_the_right_way_with_the_soe_error(vehicle, model, tuning):
    ems = make(vehicle, model, tuning, integral_time_s=0.0, regen_anticipation=0.0)
    ems.reset(0.5)
    for v in (0.0, 15.0, 35.0):
        s_mid = ems.update_factor(0.5, 1.0, v)
        assert s_mid == pytest.approx(ems.s0)
        s_low = ems.update_factor(0.49, 1.0, v)  # SoE below target: electric energy is dearer
        s_high = ems.update_factor(0.51, 1.0, v)
        assert s_low > s_mid > s_high
        assert s_low - s_mid == pytest.approx(ems.kp_at(v) * 0.01)
    # nominal gain from the time constant: Kp = E_max / (G tau)
    tau = ems.time_constant_s  # time_constant_s, or governed_time_constant_s with the start governor
    assert ems.kp == pytest.approx(tuning.energy_j / (tuning.sensitivity_w * tau))


def test_gain_is_scheduled_on_speed(vehicle, model, tuning):
    ems = make(vehicle, model, tuning, gain_schedule=True)
    tau, floor = ems.time_constant_s, PARAMETERS["gain_floor_rel"].default
    # at each node Kp(v) = E_max / (G(v) tau), G floored: weak sensitivity (low speed) -> high gain
    for v, g in zip(tuning.gain_speeds_mps, tuning.gain_sensitivity_w):
        g_used = max(g, floor * tuning.sensitivity_w)
        assert ems.kp_at(v) == pytest.approx(tuning.energy_j / (g_used * tau))
        assert ems.kp_at(v) <= ems.kp / floor * (1 + 1e-12)
    assert ems.kp_at(2.0) > ems.kp > ems.kp_at(130.0 / 3.6)
    flat = make(vehicle, model, tuning, gain_schedule=False, governed_gain_schedule=False)
    assert flat.kp_at(2.0) == flat.kp_at(30.0) == pytest.approx(ems.kp)


def test_governed_loop_keeps_the_speed_schedule(vehicle, model, tuning):
    """With the start governor deciding the engine state the gain is the speed schedule's (governed_gain_schedule,
    true by default) even with gain_schedule false; without the governor gain_schedule alone decides."""
    assert vehicle.engine.start is not None  # the default vehicle has a start model
    sched = make(vehicle, model, tuning, gain_schedule=True)
    governed = make(vehicle, model, tuning, gain_schedule=False)
    assert governed.gain_scheduled
    for v in (0.0, 2.0, 8.0, 20.0, 36.0):
        assert governed.kp_at(v) == pytest.approx(sched.kp_at(v))
    assert governed.kp_at(2.0) > governed.kp_at(30.0)
    for params in ({"start_governor": False}, {"engine_onoff": False}, {"governed_gain_schedule": False}):
        flat = make(vehicle, model, tuning, gain_schedule=False, **params)
        assert not flat.gain_scheduled
        assert flat.kp_at(2.0) == flat.kp_at(30.0) == pytest.approx(flat.kp)
    no_start = replace(vehicle, engine=replace(vehicle.engine, start=None))
    paper = OnlineEms(no_start, params={"gain_schedule": False}, model=model, tuning=tuning)
    assert not paper.gain_scheduled and paper.kp_at(2.0) == paper.kp_at(30.0)
    # switched at run time like every parameter
    governed.set_params({"governed_gain_schedule": False})
    assert governed.kp_at(2.0) == governed.kp_at(30.0)


def test_integral_accumulates_and_anti_windup_holds(vehicle, model, tuning):
    ems = make(vehicle, model, tuning, integral_time_s=100.0, regen_anticipation=0.0, guard_band_soe=0.0)
    ems.reset(0.5)
    s1 = ems.update_factor(0.49, 1.0, 30.0)
    s2 = ems.update_factor(0.49, 1.0, 30.0)
    assert ems.s_min < s1 < s2 < ems.s_max  # integral acts
    ems.reset(0.5)
    v, e = 30.0, 0.05  # an error whose proportional part alone stays inside the bounds
    kp = ems.kp_at(v)
    assert ems.s0 + kp * e < ems.s_max
    for _ in range(100_000):  # a persistent deficit: s saturates, the integral stops growing
        s = ems.update_factor(0.5 - e, 1.0, v)
        assert ems.s_min - 1e-12 <= s <= ems.s_max + 1e-12
    assert s == pytest.approx(ems.s_max)
    assert abs(ems.integral) <= ems.s_max - ems.s_min + 1e-12
    wound = ems.integral
    # conditional integration: clamped at s_max with e > 0, the integral did not wind beyond what it needed
    assert 0.0 < wound <= ems.s_max - ems.s0 - kp * e + kp / 100.0 * e + 1e-9
    # when the error reverses, s leaves the bound at once (no wound-up integral holding it there)
    s_back = ems.update_factor(0.5 + e, 1.0, v)
    assert s_back < ems.s_max


def test_guard_raises_s_near_the_lower_limit(vehicle, model, tuning):
    ems = make(vehicle, model, tuning)
    lo, hi = vehicle.battery.soe_limits
    band = PARAMETERS["guard_band_soe"].default
    base = 2.0
    assert ems.guard(base, 0.5) == base
    assert ems.guard(base, lo + band) == pytest.approx(base)
    s_half, s_edge = ems.guard(base, lo + band / 2), ems.guard(base, lo)
    assert base < s_half < s_edge and s_edge == pytest.approx(base * (1 + PARAMETERS["guard_gain"].default))
    assert ems.guard(base, hi) < ems.guard(base, hi - band / 2) < base


def test_no_future_knowledge(vehicle, model, tuning, demand):
    """The decisions of the first half do not depend on what the demand is afterwards."""
    half = demand.steps // 2
    other = replace(demand, shaft_torque_nm=np.concatenate([demand.shaft_torque_nm[:half],
                                                            np.full(demand.steps - half, 50.0)]))
    runs = []
    for d in (demand, other):
        ems = make(vehicle, model, tuning)
        runs.append(simulate_online(vehicle, d, ems)[2])
    a, b = runs
    for name in ("engine_on", "engine_torque_nm", "motor_torque_nm", "brake_torque_nm", "equivalence_factor"):
        assert np.array_equal(getattr(a, name)[:half], getattr(b, name)[:half]), name
    assert not np.array_equal(a.motor_torque_nm[half:], b.motor_torque_nm[half:])  # the change did arrive


def test_decisions_balance_the_demand(vehicle, model, tuning, demand):
    ems = make(vehicle, model, tuning)
    score, _, log = simulate_online(vehicle, demand, ems)
    moving = demand.shaft_speed_radps > 0
    k = vehicle.machine.speed_ratio_to_engine
    total = k * log.motor_torque_nm + np.where(log.engine_on, log.engine_torque_nm, 0.0) + log.brake_torque_nm
    ok = np.abs(total - demand.shaft_torque_nm) <= 1e-6 * np.maximum(1.0, np.abs(demand.shaft_torque_nm))
    assert np.all(ok[moving & (log.status == "OK")])
    assert score.feasible


# -- fallback and invalid inputs ----------------------------------------------------------------


BAD = [math.nan, math.inf, -math.inf]


@pytest.mark.parametrize("field", ["w", "t", "soe", "dt"])
@pytest.mark.parametrize("bad", BAD)
def test_invalid_inputs_give_a_finite_fallback(ems, field, bad):
    args = {"dt": 1.0, "w": 150.0, "t": 60.0, "soe": 0.5}
    args[field] = bad
    d = ems.decide(3, args["dt"], args["w"], args["t"], 3, args["soe"])
    assert isinstance(d, Decision) and d.status == FALLBACK
    assert all(math.isfinite(x) for x in (d.engine_torque_nm, d.motor_torque_nm, d.brake_torque_nm))


@pytest.mark.parametrize("gear", [-1, 99, 2.5, None, True])
def test_invalid_gear_falls_back(ems, gear):
    d = ems.decide(0, 1.0, 150.0, 60.0, gear, 0.5)
    assert d.status == FALLBACK and math.isfinite(d.engine_torque_nm + d.motor_torque_nm + d.brake_torque_nm)


def test_out_of_window_soe_falls_back(ems):
    assert ems.decide(0, 1.0, 150.0, 60.0, 3, 1.5).status == FALLBACK
    assert ems.decide(0, 1.0, -5.0, 60.0, 3, 0.5).status == FALLBACK


@pytest.mark.parametrize("w,t,soe", [(150.0, 60.0, 0.3), (150.0, 60.0, 0.8), (150.0, 60.0, math.nan),
                                     (150.0, -80.0, 0.5), (30.0, 40.0, 0.5), (0.0, -10.0, 0.5),
                                     (150.0, 500.0, 0.5), (2000.0, 20.0, 0.5), (math.nan, 30.0, 0.5),
                                     (300.0, 0.0, 0.5)])
def test_fallback_balances_and_is_finite(ems, vehicle, w, t, soe):
    d = ems.fallback_split(w, t, 3, soe)
    k = vehicle.machine.speed_ratio_to_engine
    vals = (d.engine_torque_nm, d.motor_torque_nm, d.brake_torque_nm)
    assert d.status == FALLBACK and all(math.isfinite(x) for x in vals)
    assert d.brake_torque_nm <= 0.0 and d.engine_torque_nm >= 0.0
    total = k * d.motor_torque_nm + (d.engine_torque_nm if d.engine_on else 0.0) + d.brake_torque_nm
    reachable = math.isfinite(w) and 0 < k * w <= vehicle.machine.max_speed_radps  # something can drive
    if reachable and t < 1.5 * vehicle.engine.max_torque_nm(w):
        assert total == pytest.approx(t, abs=1e-6 * max(1.0, abs(t)))
    if math.isfinite(w) and t > 0 and vehicle.engine.idle_speed_radps <= w <= vehicle.engine.max_speed_radps:
        assert d.engine_on


def test_fallback_charges_when_low_and_not_when_high(ems):
    ems.reset(0.5)
    low = ems.fallback_split(200.0, 50.0, 3, 0.40)
    high = ems.fallback_split(200.0, 50.0, 3, 0.60)
    assert low.motor_torque_nm < 0.0 < high.motor_torque_nm


def test_fallback_unknown_torque_is_all_zero(ems):
    d = ems.fallback_split(150.0, math.nan, 3, 0.5)
    assert (d.engine_torque_nm, d.motor_torque_nm, d.brake_torque_nm) == (0.0, 0.0, 0.0)


# -- parameters ---------------------------------------------------------------------------------


def test_parameter_table_is_well_formed():
    for name, (default, description, bounds) in PARAMETERS.items():
        assert isinstance(description, str) and description
        assert validate_params({name: default}) == [], name
        if bounds is not None:
            lo, hi = bounds
            assert lo <= default <= hi


@pytest.mark.parametrize("params,words", [
    ({"time_constant_s": 0.0}, ["time_constant_s", "outside"]),
    ({"time_constant_s": "fast"}, ["time_constant_s", "number"]),
    ({"s_max_rel": math.nan}, ["s_max_rel", "finite"]),
    ({"engine_onoff": 1}, ["engine_onoff", "true or false"]),
    ({"gain": 1.0}, ["gain", "unknown"]),
    ({"s_min_rel": 1.0, "s_max_rel": 1.0}, ["s_min_rel", "below"]),
    ({"guard_band_soe": -0.1}, ["guard_band_soe", "outside"]),
])
def test_validation_messages_name_the_parameter(params, words):
    problems = validate_params(params)
    assert problems
    assert all(w in problems[0] for w in words), problems


def test_set_params_validates_and_takes_effect(ems):
    with pytest.raises(UserError, match="time_constant_s"):
        ems.set_params({"time_constant_s": -1.0})
    with pytest.raises(UserError, match="soe_target"):
        ems.set_params({"soe_target": 0.95})  # outside this battery's window
    kp = ems.kp
    # this vehicle has a start model: the governed loop's time constant applies, else time_constant_s
    assert ems.time_constant_s == PARAMETERS["governed_time_constant_s"].default
    ems.set_params({"governed_time_constant_s": 2 * ems.time_constant_s})
    assert ems.kp == pytest.approx(kp / 2)
    ems.set_params({"governed_time_constant_s": 0.0, "time_constant_s": 50.0})
    assert ems.time_constant_s == 50.0
    ems.set_params({"governed_time_constant_s": 120.0, "start_governor": False})
    assert ems.time_constant_s == 50.0
    ems.set_params({"start_governor": True})
    assert ems.time_constant_s == 120.0
    ems.set_params({"s0": 3.1, "regen_anticipation": 0.0})
    assert ems.update_factor(ems.soe_target, 1.0, 30.0) == pytest.approx(3.1, rel=1e-12)
    ems.set_params({"regen_anticipation": 1.0})
    assert ems.target_at(30.0) < ems.target_at(10.0) < ems.target_at(0.0) == ems.soe_target
    assert ems.update_factor(ems.soe_target, 1.0, 30.0) < 3.1  # at speed the target is lower: s falls
    with pytest.raises(UserError, match="mode"):
        OnlineEms(ems.vehicle, mode="magic", model=ems.model, tuning=ems.tuning)


def test_fixed_mode_uses_the_given_s(vehicle, model, tuning):
    ems = OnlineEms(vehicle, "fixed", {"s_fixed": 2.5}, model=model, tuning=tuning)
    ems.reset(0.5)
    for soe in (0.3, 0.5, 0.8):
        assert ems.decide(0, 1.0, 200.0, 40.0, 3, soe).equivalence_factor == 2.5


# -- plan mode ----------------------------------------------------------------------------------


def test_plan_mode_reproduces_the_plan(vehicle, model, tuning, demand):
    plan = solve_pmp(vehicle, demand, model=model)
    ems = OnlineEms(vehicle, "plan", plan=plan, model=model, tuning=tuning)
    ems.reset(0.5)
    c = plan.controls
    for k in range(demand.steps):
        d = ems.decide(k, float(demand.dt_s[k]), float(demand.shaft_speed_radps[k]),
                       float(demand.shaft_torque_nm[k]), int(demand.gear[k]), 0.5)
        assert (d.engine_on, d.engine_torque_nm, d.motor_torque_nm, d.brake_torque_nm) == (
            bool(c.engine_on[k]), float(c.engine_torque_nm[k]), float(c.motor_torque_nm[k]),
            float(c.brake_torque_nm[k]))
    assert ems.decide(demand.steps, 1.0, 100.0, 10.0, 2, 0.5).status == FALLBACK  # beyond the plan
    bare = OnlineEms(vehicle, "plan", plan=Controls.from_arrays([True], [10.0], [2.0], [0.0]), model=model,
                     tuning=tuning)
    assert bare.decide(0, 1.0, 100.0, 12.0, 2, 0.5).motor_torque_nm == 2.0
    with pytest.raises(UserError, match="plan"):
        OnlineEms(vehicle, "plan", model=model, tuning=tuning)
    assert isinstance(plan, StrategyResult)


# -- closed loop ----------------------------------------------------------------------------------


def test_closed_loop_keeps_the_window_and_ends_near_the_start(vehicle, model, tuning):
    demand = compute_demand(load_cycle("nedc"), vehicle)
    ems = make(vehicle, model, tuning)
    score, res, log = simulate_online(vehicle, demand, ems, soe0=0.5)
    lo, hi = vehicle.battery.soe_limits
    assert lo < score.soe_min and score.soe_max < hi
    assert abs(score.soe_final - 0.5) <= 0.02
    assert score.feasible and log.count(FALLBACK) == 0
    assert np.all(np.isfinite(log.equivalence_factor))
    assert len(res) == demand.steps


# -- the online decision is the offline rule ---------------------------------------------------------


def _fields(d: Decision) -> tuple:
    return (d.engine_on, d.engine_torque_nm, d.motor_torque_nm, d.brake_torque_nm, d.equivalence_factor, d.status)


def _same(a: Decision, b: Decision) -> bool:
    """Bit for bit (NaN equal to NaN; the sign of zero counts)."""
    return all(x == y or (x != x and y != y) for x, y in zip(_fields(a), _fields(b))) and \
        all(math.copysign(1.0, x) == math.copysign(1.0, y) for x, y in zip(_fields(a)[1:5], _fields(b)[1:5]))


def _vehicles(vehicle, model, insight_yaml):
    other = load_vehicle(insight_yaml)
    return [(vehicle, model), (other, fit_convex_model(other))]


def test_online_decisions_are_the_offline_rule_in_the_plant_window(vehicle, model, insight_yaml):
    """In mode fixed every decision of a closed-loop run is the vectorised PMP rule (``pmp_decide``) at the
    same s in the battery window the EMS used (the plant's at the measured SoE less the margin): one rule."""
    from hev_ems_ros.core.strategies.plant_window import battery_power_window
    from hev_ems_ros.core.strategies.pmp import pmp_decide

    for veh, mdl in _vehicles(vehicle, model, insight_yaml):
        # the rule alone (the start governor, which overrides its engine state, has tests of its own)
        ems = OnlineEms(veh, "fixed", {"start_governor": False}, model=mdl)
        demand = compute_demand(load_cycle("artemis_urban"), veh)
        _, result, log = simulate_online(veh, demand, ems)
        win = [battery_power_window(ems._pack, float(soe), float(dt), ems.margin)
               for soe, dt in zip(result.soe_start, demand.dt_s)]
        window = (np.array([x.p_lo_w for x in win]), np.array([x.p_hi_w for x in win]))
        on, ti, te, tb = pmp_decide(mdl, demand.shaft_speed_radps, demand.shaft_torque_nm, demand.gear, ems.s_fixed,
                                    vehicle=veh, battery_window_w=window)
        # steps where the near-limit check tightened the window are decided in another window: left out
        same_window = np.isclose(log.motor_torque_nm, te, rtol=0.0, atol=1e-9)
        assert same_window.mean() > 0.95
        assert np.array_equal(log.engine_on[same_window], on[same_window])
        assert np.allclose(log.engine_torque_nm[same_window], ti[same_window], rtol=0.0, atol=1e-9)
        assert np.allclose(log.brake_torque_nm[same_window], tb[same_window], rtol=0.0, atol=1e-9)


def test_numpy_scalar_inputs_decide_as_floats(ems):
    """numpy scalars and ints are accepted and give the decision of the same Python floats."""
    a = ems.decide(0, np.float64(1.0), np.float64(150.0), np.float64(60.0), np.int64(3), np.float64(0.5), 10)
    ems.reset(0.5)
    b = ems.decide(0, 1.0, 150.0, 60.0, 3, 0.5, 10.0)
    assert _same(a, b)
