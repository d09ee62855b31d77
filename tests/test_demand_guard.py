"""The online EMS never leaves demand unmet where the plant's battery could meet it (issue 11):
``plant_window.demand_guard`` (start cranking power, true machine map) and the governor's true-map
engine-off test, checked on the plant itself."""
from __future__ import annotations

import numpy as np
import pytest

from hev_ems_ros.core import ems_family as ef
from hev_ems_ros.core.plant import BATTERY_LIMIT, Plant, ScalarPack
from hev_ems_ros.core.strategies.plant_window import demand_guard, off_split_window, start_power_w
from hev_ems_ros.core.vehicle.family import family_vehicle


def _start_step_case(vehicle):
    """A traction step where the engine starts and the machine, asked for most of the demand, would take the
    battery beyond its discharge limit once the cranking power is added (the plant would cut T_e)."""
    em, eng = vehicle.machine, vehicle.engine
    k = em.speed_ratio_to_engine
    soe, dt = 0.5, 1.0
    p_lo, p_hi, _, _ = ScalarPack(vehicle.battery).power_bounds(soe, dt)
    p_start = start_power_w(vehicle, dt)
    # the lowest shaft speed where the machine at full torque could draw more than the battery gives
    for w in np.linspace(eng.idle_speed_radps, eng.max_speed_radps, 200):
        w_e = k * float(w)
        if em.electric_power_w_scalar(w_e, float(em.max_torque_nm(w_e))) + vehicle.accessory_power_w > p_hi:
            break
    else:
        pytest.skip("the battery never limits this machine")
    w = float(w)
    # the machine torque at which P_e + P_aux sits just below the limit without the start
    te_grid = np.linspace(0.0, float(em.max_torque_nm(w_e)), 2001)
    p = em.electric_power_w(np.full(te_grid.shape, w_e), te_grid) + vehicle.accessory_power_w
    te = float(te_grid[np.flatnonzero(p <= p_hi)[-1]])
    ti_max = float(eng.max_torque_nm(w))
    ti = 0.3 * ti_max
    t_dem = ti + k * te
    return w, t_dem, ti, te, ti_max, soe, dt, p_hi, p_start


@pytest.mark.parametrize("index", [2, 12])
def test_guard_moves_a_start_step_onto_the_battery_window_and_the_demand_is_met(index):
    vehicle = family_vehicle(ef.FAMILY_SEED, index)  # small packs: the battery limits the machine
    plant = Plant(vehicle)
    w, t_dem, ti, te, ti_max, soe, dt, p_hi, p_start = _start_step_case(vehicle)
    assert p_start > 0.0
    before = plant.step_values(w, t_dem, 2, dt, soe, True, ti, te, 0.0, engine_was_on=False)
    assert not before.demand_met and before.flags & BATTERY_LIMIT  # the case the guard is for
    em = vehicle.machine
    moved = demand_guard(vehicle, w, t_dem, ti, te, ti_max, float(em.min_torque_nm(em.speed_ratio_to_engine * w)),
                         float(em.max_torque_nm(em.speed_ratio_to_engine * w)), p_hi, p_start)
    assert moved is not None
    ti2, te2 = moved
    assert te2 < te and ti2 > ti and ti2 <= ti_max
    assert ti2 + em.speed_ratio_to_engine * te2 == pytest.approx(t_dem, rel=1e-9)
    after = plant.step_values(w, t_dem, 2, dt, soe, True, ti2, te2, 0.0, engine_was_on=False)
    assert after.demand_met and not after.flags & BATTERY_LIMIT
    assert after.battery_power_w <= p_hi * (1.0 + 1e-9)
    # without a start in this step the same split needs no change
    assert demand_guard(vehicle, w, t_dem, ti, te, ti_max, -1e9, 1e9, p_hi, 0.0) is None


def test_guard_raises_the_machine_where_the_split_is_short_of_the_demand(vehicle):
    em = vehicle.machine
    w = 2.0 * vehicle.engine.idle_speed_radps
    ti_max = float(vehicle.engine.max_torque_nm(w))
    w_e = em.speed_ratio_to_engine * w
    te_max = float(em.max_torque_nm(w_e))
    t_dem = ti_max + 0.5 * em.speed_ratio_to_engine * te_max
    p_hi = 1e9  # the battery is no limit: the machine gives the rest
    moved = demand_guard(vehicle, w, t_dem, ti_max, 0.1 * te_max, ti_max, -te_max, te_max, p_hi, 0.0)
    assert moved is not None and moved[1] == pytest.approx(0.5 * te_max)
    assert demand_guard(vehicle, w, -5.0, 0.0, -5.0, ti_max, -te_max, te_max, p_hi, 0.0) is None  # braking


def test_off_split_window_makes_the_fit_test_the_true_maps(vehicle):
    from hev_ems_ros.core.convex_model import fit_convex_model
    from hev_ems_ros.core.strategies.pmp import ScalarPmpRule

    rule = ScalarPmpRule(fit_convex_model(vehicle), vehicle)
    em = vehicle.machine
    k = em.speed_ratio_to_engine
    for w, t in ((150.0, 40.0), (300.0, 20.0), (400.0, 60.0)):
        p_fit = rule.electric_power_fit(w, t / k) + rule.p_aux
        p_true = em.electric_power_w_scalar(k * w, t / k) + vehicle.accessory_power_w
        for p_hi in (0.5 * p_true, p_true * (1 + 1e-6), 2.0 * p_true):
            hi = off_split_window(vehicle, w, t, p_fit, p_hi)
            fit_ok, true_ok = p_fit <= hi + 1e-9, p_true <= p_hi + 1e-9 * max(1.0, p_hi)
            assert true_ok or not fit_ok  # the fit test never passes a split the true map fails
            if p_true > p_fit:  # where the fit is optimistic, the two tests agree
                assert fit_ok == true_ok


@pytest.mark.parametrize("index, cycle", [(2, "artemis_urban"), (1, "hwfet"), (13, "us06")])
def test_no_unmet_step_beyond_the_trace_miss_steps(index, cycle):
    """Family vehicles x cycles where the EMS used to leave steps unmet that the plant could meet (start steps:
    cranking power not in the window; HWFET: pure electric beyond the limit on the true map; US06 both);
    ``safety_row`` checks the closed loop on the plant against the trace-miss steps (the DP's only unmet ones)."""
    v = family_vehicle(ef.FAMILY_SEED, index)
    r = ef.safety_row(v, cycle)
    assert r["unmet_beyond_trace_miss"] == []
    assert r["soe_limit_steps"] == [] and r["soe_window"][0] < r["soe_min"] and r["soe_max"] < r["soe_window"][1]
    assert r["ok"]
