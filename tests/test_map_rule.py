"""The EMS decision-rule option ``rule: analytical | map`` (adaptive.py, map_rule.py)."""
from __future__ import annotations

import numpy as np
import pytest

from hev_ems_ros.core.cycles import compute_demand, load_cycle
from hev_ems_ros.core.errors import UserError
from hev_ems_ros.core.plant import Plant
from hev_ems_ros.core.strategies.adaptive import PARAMETERS, OnlineEms, validate_params
from hev_ems_ros.core.strategies.map_rule import MapRule


def test_rule_parameter_is_declared_and_validated():
    default, description, bounds = PARAMETERS["rule"]
    assert default == "analytical" and bounds is None and "map" in description
    assert validate_params({"rule": "map"}) == [] and validate_params({"rule": "analytical"}) == []
    problems = validate_params({"rule": "exact"})
    assert problems and problems[0].startswith("rule: must be one of analytical, map")
    assert validate_params({"rule": 1.0})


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
