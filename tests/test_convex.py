"""The convex program (docs/PAPER.md Eq. 29): status, tight relaxations, SoE target, balanced controls,
plant vs convex objective, the dual as equivalence factor, infeasibility and solver errors."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hev_ems_ros.core.convex_model import fit_convex_model
from hev_ems_ros.core.cycles import compute_demand, load_cycle
from hev_ems_ros.core.errors import InfeasibleError, SolverError, UserError
from hev_ems_ros.core.evaluate import evaluate
from hev_ems_ros.core.plant import torque_tolerance_nm
from hev_ems_ros.core.strategies.convex import (
    PLANT_WINDOW_MARGIN,
    SLACK_TOLERANCE_W,
    compare_equivalence_factor,
    plant_battery_window,
    solve_convex,
    step_data,
)
from hev_ems_ros.core.vehicle import load_vehicle
from hev_ems_ros.core.vehicle.loader import builtin_vehicle_path

INSIGHT = builtin_vehicle_path("insight")  # the bundled copy
needs_insight = pytest.mark.skipif(not INSIGHT.is_file(), reason="bundled Insight data not present")


@pytest.fixture(scope="module")
def insight():
    # the paper's convex program and PMP: starts free, no min times (start: none); the start-aware
    # variants are tested in tests/test_engine_start.py
    vehicle = load_vehicle(INSIGHT).without_start_cost()
    demand = compute_demand(load_cycle("nedc"), vehicle)
    return vehicle, demand, fit_convex_model(vehicle, fuel_fit="two_branch", electric_fit="two_branch")


def simple_onoff(demand, threshold_w: float = 3000.0) -> np.ndarray:
    """A fixed on/off sequence (engine on above a shaft power), feasible on NEDC for the Insight."""
    return demand.shaft_torque_nm * demand.shaft_speed_radps > threshold_w


@pytest.fixture(scope="module")
def solutions(insight):
    vehicle, demand, model = insight
    return {case: solve_convex(vehicle, demand, 0.5, None if case == "always" else simple_onoff(demand), model)
            for case in ("always", "onoff")}


CASES = ("always", "onoff")


@pytest.mark.parametrize("case", CASES)
def test_nedc_optimal_tight_and_on_target(solutions, case):
    res = solutions[case]
    info = res.info
    assert res.method == "cvx" and res.engine_onoff == (case == "onoff")
    assert info["status"] == "optimal"
    assert info["passes"] == 1 and info["battery_window"] == "frozen"  # no plant-window pass on NEDC (speed)
    assert info["plant_window_violations_first_pass"] == 0 and info["plant_battery_limit_steps"] == 0
    assert info["soe_final_model"] == pytest.approx(0.5, abs=1e-7)
    assert info["slack_machine_w_max"] < SLACK_TOLERANCE_W and info["slack_battery_w_max"] < SLACK_TOLERANCE_W
    assert info["slack_machine_w_loose_steps"] == [] and info["slack_battery_w_loose_steps"] == []
    assert min(info["per_step"]["slack_machine_w"]) > -1e-3  # feasible up to solver tolerance
    assert info["s_out_min"] > 0.5
    # the SoE window is not active on NEDC from 0.5: one equivalence factor for the whole cycle
    assert info["s_out_max"] - info["s_out_min"] < 1e-6 * info["s_out_median"]


@pytest.mark.parametrize("case", CASES)
def test_controls_balance_and_respect_limits(insight, solutions, case):
    vehicle, demand, model = insight
    c = solutions[case].controls
    on = np.ones(demand.steps, bool) if case == "always" else simple_onoff(demand)
    data = step_data(vehicle, demand, on, model)
    assert np.array_equal(c.engine_on, on)
    resid = demand.shaft_torque_nm - (data.k_em * c.motor_torque_nm + np.where(data.drives, c.engine_torque_nm, 0.0)
                                      + c.brake_torque_nm)
    assert np.all(np.abs(resid) <= torque_tolerance_nm(demand.shaft_torque_nm))
    assert np.all(c.brake_torque_nm <= 0.0)
    assert np.all((c.engine_torque_nm >= 0.0) & (c.engine_torque_nm <= data.engine_torque_max_nm))
    assert np.all(c.motor_torque_nm >= data.machine_torque_min_nm)
    assert np.all(c.motor_torque_nm <= data.machine_torque_max_nm)
    # docs/PLANT.md: no engine torque while braking
    assert np.all(c.engine_torque_nm[demand.shaft_torque_nm < 0] == 0.0)


@pytest.mark.parametrize("case", CASES)
def test_plant_fuel_close_to_convex_objective(insight, solutions, case):
    vehicle, demand, _ = insight
    res = solutions[case]
    score, plant = evaluate(vehicle, demand, res.controls, 0.5)
    assert score.feasible and score.saturated_time_s == 0.0
    assert not np.any(plant.flags)  # no saturation, no brake added: the split is applied as commanded
    assert score.fuel_g == pytest.approx(res.info["objective_fuel_g"], rel=0.03)
    assert score.soe_final == pytest.approx(0.5, abs=0.01)  # frozen battery vs the plant's


def test_other_target_and_fixed_initial_soe(insight):
    vehicle, demand, model = insight
    res = solve_convex(vehicle, demand, 0.45, None, model, soe_target=0.55)
    assert res.info["soe_final_model"] == pytest.approx(0.55, abs=1e-7)
    soe = np.array(res.info["per_step"]["soe_model"])
    i = np.array(res.info["per_step"]["battery_current_a"])
    # the model SoE follows Eq. 9 with the frozen OCV from 0.45
    expect = 0.45 - np.cumsum(model.ocv_v * i * demand.dt_s / model.energy_j)
    assert np.allclose(soe, expect, atol=1e-7)


def test_s_out_is_the_price_of_charge(insight, solutions):
    """dJ*/dSoE_N = s E_max: a finite difference of the optimum in the target gives s_out."""
    vehicle, demand, model = insight
    h = 0.004
    up = solve_convex(vehicle, demand, 0.5, None, model, soe_target=0.5 + h).info["objective_fuel_g"]
    down = solve_convex(vehicle, demand, 0.5, None, model, soe_target=0.5 - h).info["objective_fuel_g"]
    s_fd = (up - down) * model.fuel_lhv_j_per_g / (2 * h * model.energy_j)
    assert solutions["always"].info["s_out_median"] == pytest.approx(s_fd, rel=2e-3)


def test_soe_window_makes_s_out_jump(insight):
    vehicle, demand, model = insight
    hi = vehicle.battery.soe_limits[1]
    res = solve_convex(vehicle, demand, hi - 0.01, None, model)
    assert res.info["status"] == "optimal"
    assert res.info["soe_max_model"] <= hi + 1e-7
    assert res.info["soe_max_model"] > hi - 1e-4  # the window binds ...
    # ... and the costate jumps there (measured 0.032 two-branch model, > 0.05 the paper's; flat to 1e-9 elsewhere)
    assert res.info["s_out_max"] - res.info["s_out_min"] > 0.01
    assert res.info["slack_machine_w_loose_steps"] == [] and res.info["slack_battery_w_loose_steps"] == []


def test_energy_surplus_brake_reward_keeps_relaxation_tight(insight):
    """Only braking and coasting: energy must be thrown away. Without the brake reward the solver
    wastes it in the relaxations (reported as loose steps); with it the friction brake takes it."""
    vehicle, demand, model = insight
    braking_only = replace(demand, shaft_torque_nm=np.minimum(demand.shaft_torque_nm, 0.0))
    tight = solve_convex(vehicle, braking_only, 0.5, None, model)
    assert tight.info["slack_machine_w_loose_steps"] == [] and tight.info["slack_battery_w_loose_steps"] == []
    assert tight.info["s_out_median"] < 0.01  # surplus: charge is worth (about) the reward only
    loose = solve_convex(vehicle, braking_only, 0.5, None, model, brake_reward=0.0)
    assert loose.info["slack_machine_w_max"] + loose.info["slack_battery_w_max"] > SLACK_TOLERANCE_W
    assert tight.info["friction_brake_energy_j"] > loose.info["friction_brake_energy_j"]


# -- infeasible and failing problems --------------------------------------------------------------


def test_torque_beyond_both_machines_is_clipped_not_infeasible(insight):
    # issue 9: a step beyond the machines (the engine off there) is cut to what they give
    vehicle, demand, model = insight
    data = step_data(vehicle, demand, np.zeros(demand.steps, bool), model)
    beyond = demand.shaft_torque_nm > data.k_em * data.machine_torque_max_nm + 1e-6
    assert beyond.any()
    k = int(np.argmax(beyond))
    on = np.ones(demand.steps, bool)
    on[k] = False
    res = solve_convex(vehicle, demand, 0.5, on, model)
    assert res.info["status"] == "optimal" and res.info["demand_cut_steps"] >= 1
    assert res.controls.motor_torque_nm[k] == pytest.approx(float(data.machine_torque_max_nm[k]), rel=1e-6)


def test_frozen_battery_limit_is_clipped_not_infeasible(insight):
    # a frozen battery too weak for some steps: the program gives what it can there (issue 9)
    vehicle, demand, model = insight
    on = demand.shaft_torque_nm * demand.shaft_speed_radps > 3000.0
    weak = replace(model, i_max_a=10.0)
    res = solve_convex(vehicle, demand, 0.5, on, weak)
    assert res.info["status"] == "optimal" and res.info["demand_cut_steps"] > 0


def test_soe_target_reachability_is_exact(insight):
    vehicle, demand, model = insight
    on = simple_onoff(demand)
    reach_hi = solve_convex(vehicle, demand, 0.5, on, model).info["soe_final_reachable"][1]
    assert reach_hi < vehicle.battery.soe_limits[1]
    with pytest.raises(InfeasibleError, match="unreachable"):
        solve_convex(vehicle, demand, 0.5, on, model, soe_target=reach_hi + 1e-3)
    ok = solve_convex(vehicle, demand, 0.5, on, model, soe_target=reach_hi - 2e-3)
    assert ok.info["status"] == "optimal"
    assert ok.info["soe_final_model"] == pytest.approx(reach_hi - 2e-3, abs=1e-7)


def test_battery_empty_from_the_start(insight):
    vehicle, demand, model = insight
    lo = vehicle.battery.soe_limits[0]
    with pytest.raises(InfeasibleError, match="falls below its minimum"):
        solve_convex(vehicle, demand, lo, simple_onoff(demand), model)


def test_solver_status_other_than_optimal_raises(insight):
    vehicle, demand, model = insight
    with pytest.raises(SolverError, match="status"):
        solve_convex(vehicle, demand, 0.5, None, model, solver_options={"max_iter": 3})


def test_bad_arguments(insight):
    vehicle, demand, model = insight
    with pytest.raises(UserError, match="one entry per step"):
        solve_convex(vehicle, demand, 0.5, np.ones(3, bool), model)
    with pytest.raises(UserError, match="soe0"):
        solve_convex(vehicle, demand, 0.95, None, model)


def test_default_vehicle_wltc():
    """The built-in vehicle on WLTC (speed is shown by bench/bench_convex.py, not tested)."""
    vehicle = load_vehicle()
    demand = compute_demand(load_cycle("wltc_class3b"), vehicle)
    res = solve_convex(vehicle, demand)
    assert res.info["status"] == "optimal"
    assert res.info["soe_final_model"] == pytest.approx(0.5, abs=1e-7)


# -- s_in = s_out against the analytical PMP -------------------------------------------------------


@pytest.mark.parametrize("fit", ["two_branch", "quadratic"])
@pytest.mark.parametrize("onoff", [False, True])
def test_s_out_equals_pmp_equivalence_factor(insight, onoff, fit):
    """The paper's optimality check: the convex dual equals PMP's s for PMP's own on/off. PMP with
    battery losses uses the same Hamiltonian price (J fuel per J of OCV i) as s_out. For the piecewise
    (two-branch) model as for the paper's single quadratics."""
    from hev_ems_ros.core.strategies.pmp import solve_pmp

    vehicle, demand, _ = insight
    model = fit_convex_model(vehicle, fuel_fit=fit, electric_fit=fit)
    pmp = solve_pmp(vehicle, demand, 0.5, onoff, model, battery_losses=True)
    res = solve_convex(vehicle, demand, 0.5, pmp.controls.engine_on if onoff else None, model)
    check = compare_equivalence_factor(res.info["per_step"]["s_out"], pmp.info["equivalence_factor"], rel_tol=0.01)
    assert check["match"], check
    # and the convex optimum is no worse than PMP's controls on the plant (same on/off)
    fuel_cvx = evaluate(vehicle, demand, res.controls, 0.5)[0].fuel_g
    fuel_pmp = evaluate(vehicle, demand, pmp.controls, 0.5)[0].fuel_g
    assert fuel_cvx == pytest.approx(fuel_pmp, rel=0.01)
    # both optimal on the model: PMP's controls cost (fitted fuel) what the convex optimum costs
    data = step_data(vehicle, demand, pmp.controls.engine_on if onoff else np.ones(demand.steps, bool), model)
    ti = np.where(data.drives, pmp.controls.engine_torque_nm, 0.0)
    model_fuel_pmp = float(np.sum(data.fuel_power_w(ti) * demand.dt_s)) / model.fuel_lhv_j_per_g
    assert res.info["objective_fuel_g"] <= model_fuel_pmp * (1 + 1e-6)
    assert model_fuel_pmp == pytest.approx(res.info["objective_fuel_g"], rel=2e-4)


# -- the plant-window pass ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def motorway(insight):
    """Insight, ARTEMIS motorway 130, engine always on: the frozen battery (mean R, OCV at 0.5) lets the
    program ask ~7.86 kW where the plant's R_dis(SoE) allows ~7.2-7.6 kW (measured: 16 unmet steps)."""
    vehicle, _, model = insight
    demand = compute_demand(load_cycle("artemis_motorway_130"), vehicle)
    return (vehicle, demand, model, solve_convex(vehicle, demand, 0.5, None, model, respect_plant_battery=False),
            solve_convex(vehicle, demand, 0.5, None, model))


def test_plant_window_pass_makes_the_plant_feasible(motorway):
    vehicle, demand, model, frozen, res = motorway
    bad, _ = evaluate(vehicle, demand, frozen.controls, 0.5)
    assert not bad.feasible and bad.unmet_steps >= 5  # the problem the pass solves (measured 16)
    assert frozen.info["passes"] == 1 and frozen.info["battery_window"] == "frozen"
    info = res.info
    assert info["passes"] == 2 and info["battery_window"] == "frozen + plant (2 passes)"
    assert info["plant_window_violations_first_pass"] >= bad.unmet_steps
    assert 0 < info["plant_window_tightened_steps"] <= demand.steps
    assert info["plant_battery_limit_steps"] == 0
    score, plant = evaluate(vehicle, demand, res.controls, 0.5)
    assert score.feasible and score.unmet_steps == 0 and score.saturated_time_s == 0.0
    # still the optimum of a convex program: on target, relaxations tight, one costate (no SoE bound active)
    assert info["status"] == "optimal" and info["soe_final_model"] == pytest.approx(0.5, abs=1e-7)
    assert info["slack_machine_w_loose_steps"] == [] and info["slack_battery_w_loose_steps"] == []
    assert info["s_out_max"] - info["s_out_min"] < 1e-5 * info["s_out_median"]
    assert info["s_out_median"] == pytest.approx(frozen.info["s_out_median"], rel=0.02)
    # and the price is small: a few steps lose ~1-2 % of their battery power (measured +0.05 % fuel)
    assert score.fuel_g == pytest.approx(bad.fuel_g, rel=0.005)
    assert info["objective_fuel_g"] >= frozen.info["objective_fuel_g"] * (1 - 1e-6)


def test_plant_battery_window_bounds(motorway):
    """The tightened torque bounds keep the fitted P_e + P_aux inside the plant's window less the margin,
    never forbid T_e = 0 or the least torque that meets the demand, and flag exactly the violating steps."""
    vehicle, demand, model, frozen, _ = motorway
    data = step_data(vehicle, demand, np.ones(demand.steps, bool), model)
    soe = np.concatenate([[0.5], frozen.info["per_step"]["soe_model"]])[:-1]
    te = frozen.controls.motor_torque_nm
    violated, tight, tightened = plant_battery_window(vehicle, data, te, soe)
    p_lo, p_hi = vehicle.battery.power_limits_w(soe)
    pa = vehicle.accessory_power_w
    pb = vehicle.machine.electric_power_w(data.k_em * demand.shaft_speed_radps, te) + pa
    moving = data.machine_torque_max_nm > data.machine_torque_min_nm
    np.testing.assert_array_equal(violated, moving & ((pb > p_hi + 1e-3) | (pb < p_lo - 1e-3)))
    assert violated.sum() >= 5 and np.all(tightened[violated])
    assert np.all(tight.machine_torque_max_nm <= data.machine_torque_max_nm)
    assert np.all(tight.machine_torque_min_nm >= data.machine_torque_min_nm)
    assert np.all(tight.machine_torque_min_nm <= 0.0) and np.all(tight.machine_torque_max_nm >= 0.0)
    te_need = (demand.shaft_torque_nm - data.drives * data.engine_torque_max_nm) / data.k_em
    assert np.all(tight.machine_torque_max_nm >= np.minimum(te_need, data.machine_torque_max_nm) - 1e-9)
    # where the bound was cut, the fit at the bound sits on the plant's limit less the margin (or inside)
    cut = tight.machine_torque_max_nm < data.machine_torque_max_nm - 1e-9
    cut &= tight.machine_torque_max_nm > np.maximum(te_need, 0.0) + 1e-9
    assert cut.sum() > 100
    p_fit = data.elec_power_w(tight.machine_torque_max_nm) + pa
    assert np.all(p_fit[cut] <= p_hi[cut] * (1 - PLANT_WINDOW_MARGIN) + 1e-6)
    assert np.all(p_fit[cut] >= p_hi[cut] * (1 - PLANT_WINDOW_MARGIN) - 200.0)  # the fit error term only
    cut_lo = tight.machine_torque_min_nm > data.machine_torque_min_nm + 1e-9
    p_fit_lo = data.elec_power_w(tight.machine_torque_min_nm) + pa
    # (the Insight's machine cannot reach the plant's charge limit here: no lower bound is cut on this cycle)
    assert np.all(p_fit_lo[cut_lo] >= p_lo[cut_lo] * (1 - PLANT_WINDOW_MARGIN) - 1e-6)


def test_plant_window_pass_on_the_charge_side(insight):
    """A pack whose charge limit falls with SoE (module V_max 8.2 V: -4.6 kW at SoE 0.4, -3.9 kW at 0.6):
    the frozen battery lets regeneration and load-point shifting exceed it (the plant saturates, flagged);
    the pass tightens the lower machine torque bounds, and the relaxations stay tight."""
    from hev_ems_ros.core.plant import BATTERY_LIMIT

    vehicle, demand, _ = insight
    bat = vehicle.battery
    weak = replace(vehicle, battery=replace(bat, module_voltage_limits_v=(bat.module_voltage_limits_v[0], 8.2)))
    model = fit_convex_model(weak)
    frozen = solve_convex(weak, demand, 0.5, None, model, respect_plant_battery=False)
    res = solve_convex(weak, demand, 0.5, None, model)
    flags0 = evaluate(weak, demand, frozen.controls, 0.5)[1].flags
    score, plant = evaluate(weak, demand, res.controls, 0.5)
    assert np.count_nonzero(flags0 & BATTERY_LIMIT) >= 5  # measured 26
    assert res.info["passes"] == 2 and res.info["plant_window_violations_first_pass"] >= 5
    assert res.info["plant_battery_limit_steps"] == 0
    assert np.count_nonzero(plant.flags & BATTERY_LIMIT) == 0 and score.feasible
    assert res.info["slack_machine_w_loose_steps"] == [] and res.info["slack_battery_w_loose_steps"] == []
    assert res.info["soe_final_model"] == pytest.approx(0.5, abs=1e-7)


@pytest.mark.parametrize("case", CASES)
def test_plant_soe_target_meets_the_target_on_the_plant(insight, solutions, case):
    """Option ``plant_soe_target``: soe_target of the program shifted by the plant's miss (<= 2 re-solves)
    until the PLANT's final SoE is within 1e-3 of the target; the default path is unchanged."""
    vehicle, demand, model = insight
    on = None if case == "always" else simple_onoff(demand)
    plain = solutions[case]
    plain_plant = evaluate(vehicle, demand, plain.controls, 0.5)[0].soe_final
    res = solve_convex(vehicle, demand, 0.5, on, model, plant_soe_target=True)
    score = evaluate(vehicle, demand, res.controls, 0.5)[0]
    assert abs(plain_plant - 0.5) > 2e-3  # the plain solution misses on the plant
    assert abs(score.soe_final - 0.5) <= 1e-3 and score.feasible
    assert res.info["soe_final_plant"] == pytest.approx(score.soe_final, abs=1e-12)
    assert res.info["plant_soe_matched"] is True and 1 <= res.info["plant_soe_iterations"] <= 2
    assert res.info["soe_target"] == 0.5
    assert res.info["soe_final_model"] == pytest.approx(res.info["soe_target_model"], abs=1e-6)
    assert "plant_soe_target" not in plain.info
    again = solve_convex(vehicle, demand, 0.5, on, model, plant_soe_target=False)
    np.testing.assert_allclose(again.controls.motor_torque_nm, plain.controls.motor_torque_nm, rtol=0, atol=1e-9)
    np.testing.assert_allclose(again.controls.engine_torque_nm, plain.controls.engine_torque_nm, rtol=0, atol=1e-9)


def test_offline_match_plant_soe_keeps_s_ref(insight):
    """solve_offline(match_plant_soe=True): PMP and PMP/CVX end within 1e-3 of SoE_0 on the plant; s_ref
    (the plain PMP on/off factor) is the same as without the option."""
    from hev_ems_ros.core.offline import solve_offline

    vehicle, demand, model = insight
    plain = solve_offline(vehicle, demand, ("pmp",), model=model)
    run = solve_offline(vehicle, demand, ("pmp", "cvx"), model=model, match_plant_soe=True)
    assert run.s_ref == plain.s_ref
    assert "plant_soe_target" not in plain.runs["pmp"].strategy.info
    for name in ("pmp", "cvx"):
        assert abs(run.runs[name].score.soe_final - 0.5) <= 1e-3
        assert run.runs[name].strategy.info["plant_soe_target"] is True
    np.testing.assert_array_equal(run.runs["cvx"].plant.engine_on, run.runs["pmp"].plant.engine_on)
