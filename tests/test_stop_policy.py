"""The learned stop rule (``stop_policy.py``, EMS parameter ``stop_policy: sdp``)."""
from __future__ import annotations

import numpy as np
import pytest

from hev_ems_ros.core.cycles import compute_demand
from hev_ems_ros.core.errors import UserError
from hev_ems_ros.core.online_eval import simulate_online
from hev_ems_ros.core.strategies import stop_policy as sp
from hev_ems_ros.core.strategies.adaptive import OnlineEms, validate_params
from hev_ems_ros.core.strategies.start_governor import StartGovernor

CRUISE = sp.demand_bin(20.0, 0.0)  # 72 km/h, steady
CLIMB = sp.demand_bin(20.0, 1.0)  # 72 km/h, accelerating: pure electric cannot give it (off not allowed)
N = sp.S_NODES_REL.size


def test_bins_by_hand_and_vectorised():
    assert sp.demand_bin(0.0, 0.0) == 0 * sp.N_ACCEL + 4  # standstill, zero acceleration
    assert sp.demand_bin(20.0, 0.0) == 15 * sp.N_ACCEL + 4  # 72 km/h: above the 14 edges 0.1 m/s, 5..70 km/h
    assert sp.demand_bin(200.0, -3.0) == (sp.N_SPEED - 1) * sp.N_ACCEL + 0
    v = np.array([0.0, 3.0, 20.0, 41.0])
    a = np.array([0.0, 0.5, -2.0, 1.3])
    assert sp.demand_bins(v, a).tolist() == [sp.demand_bin(x, y) for x, y in zip(v, a)]
    counts = sp.transition_counts([np.array([1, 1, 2])])
    assert counts[1, 1] == 1.0 and counts[1, 2] == 1.0 and counts.sum() == 2.0


def _rows(on_fuel_w: float, off_battery_w: float, n: int = 20) -> np.ndarray:
    """Cruise steps (engine on: ``on_fuel_w`` of fuel, no battery power; off: ``off_battery_w`` from the battery)
    and climb steps (off not allowed, engine on: 20 kW of fuel)."""
    rec = sp.CostRecorder()
    for _ in range(n):
        rec.traction(CRUISE, off_battery_w, True, [on_fuel_w] * N, [0.0] * N)
        rec.traction(CLIMB, 0.0, False, [20e3] * N, [0.0] * N)
    rows = rec.array()
    assert rows.shape == (2 * n, 3 + 2 * N) and np.isnan(rows[1, 1])
    return rows


def _counts(p_stay: float) -> np.ndarray:
    counts = np.zeros((sp.N_BINS, sp.N_BINS))
    counts[CRUISE, CRUISE], counts[CRUISE, CLIMB], counts[CLIMB, CRUISE] = p_stay, 1.0 - p_stay, 1.0
    return counts


def _policy(p_stay: float, cost_factor: float, s0: float = 2.5) -> sp.StopPolicy:
    # start cost: 1 g of fuel (43 kJ) + 20 kJ electric; min on 2 s, min off 3 s
    return sp.solve(_rows(10e3, 2e3), _counts(p_stay), s0, 43e3, 20e3, 2.0, 3.0, cost_factor, 50 / 3.6)


def test_solve_stops_where_the_cruise_lasts_and_keeps_on_before_a_climb():
    """Cruise: engine on 10 kW of fuel, off 2 kW x s = 5 kW: one step off saves 5 kJ. A stop pays when the cruise
    goes on (p_stay 0.99); before a certain climb (p_stay 0) the start that follows costs 1 x (43 + 2.5 x 20) kJ, so
    the engine stays on, unless the start costs nothing."""
    h_on, h_off = 10e3, 2.5 * 2e3
    lasting, climb, free = _policy(0.99, 1.0), _policy(0.0, 1.0), _policy(0.0, 0.0)
    assert lasting.expected_value.shape == (N, sp.N_BINS, 5) and np.isfinite(lasting.expected_value).all()
    assert lasting.min_on_steps == 2 and lasting.min_off_steps == 3
    assert not lasting.keep_on(CRUISE, 10.0, h_on, h_off, True, 2.5, 1.0)
    assert climb.keep_on(CRUISE, 10.0, h_on, h_off, True, 2.5, 1.0)
    assert not free.keep_on(CRUISE, 10.0, h_on, h_off, True, 2.5, 1.0)


def test_keep_on_inside_the_min_on_time_or_without_pure_electric():
    pol = _policy(0.99, 1.0)
    assert pol.keep_on(CRUISE, 1.0, 10e3, 5e3, True, 2.5, 1.0)  # 1 s of 2 s min on
    assert not pol.keep_on(CRUISE, 2.0, 10e3, 5e3, True, 2.5, 1.0)
    assert pol.keep_on(CRUISE, 10.0, 10e3, 5e3, False, 2.5, 1.0)  # pure electric cannot give the demand
    assert pol.applies(50 / 3.6 + 0.1) and not pol.applies(50 / 3.6)


def test_empty_bins_take_the_nearest_speed_with_data():
    """A cruise at 75 km/h was never recorded: it gets the 72 km/h bin's costs (the same acceleration bin)."""
    pol = _policy(0.99, 1.0)
    near = sp.demand_bin(21.0, 0.0)
    assert near != CRUISE
    assert not pol.keep_on(near, 10.0, 10e3, 5e3, True, 2.5, 1.0)


def test_governor_override_moves_the_pending_state(vehicle):
    from hev_ems_ros.core.convex_model import fit_convex_model
    from hev_ems_ros.core.strategies.pmp import ScalarPmpRule

    g = StartGovernor(vehicle, ScalarPmpRule(fit_convex_model(vehicle), vehicle))
    g.override(True, 1.0)
    assert not g.engine_on  # pending until accept
    g.accept()
    assert g.engine_on and g.starts == 1 and g.run_s == pytest.approx(1.0)
    g.override(True, 1.0)
    g.accept()
    assert g.starts == 1 and g.run_s == pytest.approx(2.0)
    g.override(False, 1.0)
    g.accept()
    assert not g.engine_on and g.starts == 1 and g.run_s == pytest.approx(1.0) and g.acc_j == 0.0


def test_stop_policy_parameter_is_validated():
    assert validate_params({"stop_policy": "sdp"}) == [] and validate_params({"stop_policy": "governor"}) == []
    problems = validate_params({"stop_policy": "dp"})
    assert problems and "stop_policy" in problems[0] and "governor, sdp" in problems[0]
    assert validate_params({"sdp_min_speed_kmh": -1.0})


@pytest.fixture(scope="module")
def sdp_ems(vehicle):
    return OnlineEms(vehicle, "adaptive", {"rule": "map", "stop_policy": "sdp"})


def test_the_ems_learns_one_policy_per_parameter_set(sdp_ems, vehicle):
    ems = sdp_ems
    pol = ems._stop_policy
    assert pol is not None and np.allclose(pol.s_nodes, ems.s0 * sp.S_NODES_REL)
    assert pol.min_speed_mps == pytest.approx(50 / 3.6)
    with pytest.raises(UserError, match="stop_policy: sdp needs rule map"):
        OnlineEms(vehicle, "adaptive", {"stop_policy": "sdp"})
    assert OnlineEms(vehicle, "adaptive", {"rule": "map", "stop_policy": "sdp", "start_governor": False}
                     )._stop_policy is None


def test_learning_mid_run_keeps_the_run_state(sdp_ems, vehicle, nedc):
    ems = sdp_ems
    d = compute_demand(nedc, vehicle)
    ems.reset(0.5)
    soe = 0.5
    for k in range(300):
        ems.decide(k, float(d.dt_s[k]), float(d.shaft_speed_radps[k]), float(d.shaft_torque_nm[k]), int(d.gear[k]),
                   soe, float(d.speed_mps[k]), float(d.accel_mps2[k]))
        soe -= 1e-5
    before = (ems.integral, ems.s, ems.steps, ems.governor.engine_on, ems.governor.run_s, ems.governor.starts)
    first = ems._stop_policy
    ems.set_params({"sdp_min_speed_kmh": 60.0})
    assert ems._stop_policy is not first and ems._stop_policy.min_speed_mps == pytest.approx(60 / 3.6)
    # exact on purpose: the run state is copied out and back, not recomputed
    assert (ems.integral, ems.s, ems.steps, ems.governor.engine_on, ems.governor.run_s,
            ems.governor.starts) == before
    ems.set_params({"sdp_min_speed_kmh": 50.0})
    assert ems._stop_policy is first  # learned once per parameter set


def test_closed_loop_the_policy_decides_stops_above_its_speed(sdp_ems, vehicle, nedc):
    """On NEDC the SDP changes the engine state above 50 km/h (against the governor); every engine run it ends
    lasts the min on time; below 50 km/h, until the first difference above it, both EMSs decide alike."""
    d = compute_demand(nedc, vehicle)
    _, res_sdp, log_sdp = simulate_online(vehicle, d, sdp_ems, 0.5)
    gov = OnlineEms(vehicle, "adaptive", {"rule": "map"})
    _, _, log_gov = simulate_online(vehicle, d, gov, 0.5)
    on_s, on_g = log_sdp.engine_on, log_gov.engine_on
    diff = np.flatnonzero(on_s != on_g)
    assert diff.size > 0
    assert d.speed_mps[diff[0]] > 50 / 3.6 - 1e-9  # the first step where they differ is the policy's
    min_on = vehicle.engine.start.min_on_s
    run = 0.0
    for k in range(d.steps):
        if on_s[k]:
            run += float(d.dt_s[k])
        elif run > 0.0:
            assert run >= min_on - 1e-9 or not res_sdp.demand_met[k]
            run = 0.0


def test_feasibility_probability_prices_forced_starts():
    """Pure electric gives the cruise on 90 % of its steps. ``binary`` takes that as always (a stop saves 5 kJ per
    step); ``probability`` makes each off step a forced start (1 x 93 kJ) with 10 % chance, 9.3 kJ a step: worth
    more than the 5 kJ saved, so the engine stays on. With every bin all or nothing, the two models agree."""
    rec = sp.CostRecorder()
    for k in range(20):
        rec.traction(CRUISE, 2e3, k % 10 != 0, [10e3] * N, [0.0] * N)
        rec.traction(CLIMB, 0.0, False, [20e3] * N, [0.0] * N)
    rows = rec.array()
    args = (_counts(0.99), 2.5, 43e3, 20e3, 2.0, 3.0, 1.0, 50 / 3.6)
    binary = sp.solve(rows, *args)
    prob = sp.solve(rows, *args, feasibility="probability")
    assert not binary.keep_on(CRUISE, 10.0, 10e3, 5e3, True, 2.5, 1.0)
    assert prob.keep_on(CRUISE, 10.0, 10e3, 5e3, True, 2.5, 1.0)
    pure = _rows(10e3, 2e3)
    np.testing.assert_allclose(sp.solve(pure, *args).expected_value,
                               sp.solve(pure, *args, feasibility="probability").expected_value)
    with pytest.raises(ValueError, match="feasibility"):
        sp.solve(pure, *args, feasibility="maybe")
