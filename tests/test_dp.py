"""Dynamic programming on the original plant (hev_ems_ros.core.strategies.dp).

The brute-force reference enumerates every control sequence of a tiny problem on the plant itself
(``Plant.step``), so it shares with the DP only the candidate control grid, not the optimisation,
the battery model or the constraint handling.
"""
from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pytest
from dp_enumeration import plant_extremes

from hev_ems_ros.core.cycles import Cycle, compute_demand, load_cycle
from hev_ems_ros.core.errors import InfeasibleError
from hev_ems_ros.core.plant import UNMET_DEMAND, Plant
from hev_ems_ros.core.strategies import dp


def small_battery(vehicle, scale: float):
    """The vehicle with a battery ``scale`` times smaller: a few steps then move the SoE a lot."""
    bat = dataclasses.replace(vehicle.battery, capacity_ah=vehicle.battery.capacity_ah / scale)
    return dataclasses.replace(vehicle, battery=bat)


def demand_of(vehicle, speeds_kmh):
    kmh = np.asarray(speeds_kmh, dtype=float)
    cycle = Cycle("tiny", np.arange(kmh.size, dtype=float), kmh / 3.6, None, "test")
    return compute_demand(cycle, vehicle)


def brute_force(vehicle, demand, table, soe0, extremes=True):
    """Minimum raw fuel over all sequences of the table's controls (and, ``extremes``, the battery-limited
    controls at the SoE reached, ``plant_extremes``), each step clean on the plant (no saturation, demand
    met), final SoE >= SoE_0."""
    plant = Plant(vehicle)
    best = [np.inf, None]

    def rec(k, soe, fuel, seq, was_on):
        if k == demand.steps:
            if soe >= soe0 and fuel < best[0]:
                best[:] = [fuel, seq]
            return
        cands = [(bool(table.engine_on[k, u]), float(table.engine_torque_nm[k, u]), float(table.motor_torque_nm[k, u]),
                  float(table.brake_torque_nm[k, u])) for u in np.flatnonzero(table.valid[k])]
        if extremes:
            cands += plant_extremes(vehicle, demand, table, k, soe, plant)
        for u, c in enumerate(cands):
            r = plant.step(demand, k, soe, *c, engine_was_on=was_on)
            if r.flags == 0:
                rec(k + 1, r.soe, fuel + r.fuel_rate_gps * float(demand.dt_s[k]) + r.start_fuel_g, seq + [u],
                    r.engine_on)

    rec(0, soe0, 0.0, [], False)
    return best[0]


@pytest.mark.parametrize("scale, speeds, soe0, onoff", [
    (100, [30, 35, 40, 42, 44, 45, 45], 0.5, True),  # battery power limits bind, SoE must come back
    (200, [50, 52, 54, 55, 55, 56, 57], 0.3, True),  # SoE window's lower edge binds (min SoE 0.30 = 0.25 + ...)
    (50, [0, 0, 5, 15, 25, 30, 30], 0.5, True),  # standstill, slipping clutch, launch
    (50, [0, 0, 5, 15, 25, 30, 30], 0.5, False),  # engine always on: idling at standstill
    (300, [60, 55, 50, 52, 54, 56, 58], 0.4, True),  # braking (regeneration grid) then traction
])
def test_dp_matches_brute_force(vehicle, scale, speeds, soe0, onoff):
    # Grids chosen so that the DP and the enumeration see the same control set; the SoE grid is fine
    # enough that the interpolation of the cost-to-go does not change the chosen sequence. The DP can
    # never beat the enumeration (same controls, same constraints): that side is tight. With on/off the
    # paper's setting (no start model; tests/test_engine_start.py has the start-aware enumeration);
    # engine always on keeps the start model: its one start at step 0.
    veh = small_battery(vehicle if not onoff else vehicle.without_start_cost(), scale)
    demand = demand_of(veh, speeds)
    kw = {"n_torque": 4, "n_brake": 2, "map_knots": False}
    table = dp.candidate_controls(veh, demand, onoff, **kw)
    best = brute_force(veh, demand, table, soe0)
    assert np.isfinite(best)
    res = dp.solve_dp(veh, demand, soe0=soe0, engine_onoff=onoff, n_soe=2000, progress=False, **kw)
    fuel = res.info["fuel_g"]
    assert fuel >= best - 1e-9
    assert fuel <= best * (1 + 1e-6) + 1e-9
    assert res.info["soe_final"] >= soe0 - 1e-9
    assert res.info["dp_cost_g"] == pytest.approx(fuel, rel=1e-12)
    assert res.info["dp_plant_soe_mismatch"] < 1e-12
    if not onoff:
        assert res.controls.engine_on.all()


def test_dp_without_extremes_matches_the_fixed_grid(vehicle):
    # the DP before issue 9 (fixed regeneration levels only) is the optimum of that grid, and worse (the
    # paper's setting; tests/test_engine_start.py has the same with the start model and the engine states)
    veh = small_battery(vehicle.without_start_cost(), 300)
    demand = demand_of(veh, [60, 55, 50, 52, 54, 56, 58])
    kw = {"n_torque": 4, "n_brake": 2, "map_knots": False}
    table = dp.candidate_controls(veh, demand, True, **kw)
    fixed = brute_force(veh, demand, table, 0.4, extremes=False)
    res = dp.solve_dp(veh, demand, soe0=0.4, n_soe=2000, progress=False, battery_extremes=False, **kw)
    assert fixed - 1e-9 <= res.info["fuel_g"] <= fixed * (1 + 1e-6) + 1e-9
    best = brute_force(veh, demand, table, 0.4)
    assert best < fixed * 0.95  # regeneration at the battery's limit saves fuel here


def test_small_pack_regeneration_at_the_battery_limit(small_pack):
    # issue 9: the machine regenerates more than the pack accepts; the DP's extremes take what it accepts
    veh = small_pack
    demand = compute_demand(load_cycle("us06"), veh)
    demand = dataclasses.replace(demand, **{f: getattr(demand, f)[:120] for f in (
        "time_s", "dt_s", "speed_mps", "accel_mps2", "gear", "wheel_speed_radps", "wheel_torque_nm", "gear_ratio",
        "gearbox_efficiency", "shaft_speed_radps", "shaft_torque_nm")})
    old = dp.solve_dp(veh, demand, n_soe=1000, progress=False, battery_extremes=False)
    new = dp.solve_dp(veh, demand, n_soe=1000, progress=False)
    assert new.info["battery_limited_steps"] > 0
    assert new.info["fuel_g"] < old.info["fuel_g"]
    assert new.info["dp_plant_soe_mismatch"] < 1e-12 and new.info["plant_flags_any"] & UNMET_DEMAND == 0
    assert new.info["dp_cost_g"] == pytest.approx(new.info["fuel_g"], rel=1e-12)


@pytest.mark.parametrize("onoff", [True, False])
def test_coarse_soe_grid_stays_feasible(vehicle, onoff):
    # The boundary line keeps the cells cut by the infeasible region usable: with 7 SoE points a DP
    # that interpolates towards an infinite cost-to-go finds no path here; ours finds one (not the
    # optimum at this grid, but feasible and never better than the enumeration).
    veh = small_battery(vehicle, 50)
    demand = demand_of(veh, [0, 0, 5, 15, 25, 30, 30])
    kw = {"n_torque": 4, "n_brake": 2, "map_knots": False}
    best = brute_force(veh, demand, dp.candidate_controls(veh, demand, onoff, **kw), 0.5)
    for n in (7, 13, 25):
        res = dp.solve_dp(veh, demand, engine_onoff=onoff, n_soe=n, progress=False, **kw)
        assert res.info["soe_final"] >= 0.5 - 1e-9
        assert best - 1e-9 <= res.info["fuel_g"] <= best * 1.1


def test_control_grid_has_exact_electric_and_engine_only_points(vehicle):
    demand = compute_demand(load_cycle("nedc"), vehicle)
    table = dp.candidate_controls(vehicle, demand, True)
    k_em = vehicle.machine.speed_ratio_to_engine
    t = demand.shaft_torque_nm
    w_e = k_em * demand.shaft_speed_radps
    te_max = vehicle.machine.max_torque_nm(w_e)
    off = table.valid & ~table.engine_on
    electric_ok = (t >= 0) & (t / k_em <= te_max)
    has_electric = np.any(off & (table.motor_torque_nm == (t / k_em)[:, None]) & (table.engine_torque_nm == 0), axis=1)
    assert np.array_equal(has_electric[electric_ok], np.ones(electric_ok.sum(), bool))
    w = demand.shaft_speed_radps
    eng = vehicle.engine
    engine_alone = (t > 0) & (w >= eng.idle_speed_radps) & (t <= eng.max_torque_nm(w))
    on = table.valid & table.engine_on
    has_engine_only = np.any(on & (table.motor_torque_nm == 0) & (table.engine_torque_nm == t[:, None]), axis=1)
    assert engine_alone.sum() > 100
    assert has_engine_only[engine_alone].all()
    # braking: the full-regeneration point (or the machine's limit) is there, friction takes the rest
    braking = t < 0
    regen = np.maximum(vehicle.machine.min_torque_nm(w_e), t / k_em)
    has_regen = np.any(off & np.isclose(table.motor_torque_nm, regen[:, None], rtol=0, atol=1e-12), axis=1)
    assert has_regen[braking].all()
    balance = k_em * table.motor_torque_nm + table.engine_torque_nm + table.brake_torque_nm - t[:, None]
    assert np.all(np.abs(balance[table.valid]) < 1e-9 * np.maximum(1, np.abs(t))[np.nonzero(table.valid)[0]])


@pytest.fixture(scope="module")
def nedc_default(vehicle):
    demand = compute_demand(load_cycle("nedc"), vehicle)
    return demand, dp.solve_dp(vehicle, demand, n_soe=500, progress=False)


def test_nedc_final_soe_window_and_plant(vehicle, nedc_default):
    demand, res = nedc_default
    lo, hi = vehicle.battery.soe_limits
    info = res.info
    assert res.method == "dp" and len(res.controls) == demand.steps
    assert info["soe_final"] >= 0.5 - 1e-9
    assert info["soe_min"] >= lo - 1e-12 and info["soe_max"] <= hi + 1e-12
    assert info["dp_plant_soe_mismatch"] < 1e-12
    assert info["dp_cost_g"] == pytest.approx(info["fuel_g"], rel=1e-12)
    assert info["plant_flags_any"] & UNMET_DEMAND == 0
    assert 0.0 < info["fuel_g"] and info["lowest_feasible_soe0"] < 0.5
    assert "SoE_N >= SoE_0" in info["final_soe_rule"]


def test_pure_electric_at_low_demand(vehicle, nedc_default):
    demand, res = nedc_default
    c = res.controls
    t, w = demand.shaft_torque_nm, demand.shaft_speed_radps
    low = (t > 0) & (t < 15) & (w > 0)
    assert low.sum() > 50
    electric = ~c.engine_on & (c.motor_torque_nm == t / vehicle.machine.speed_ratio_to_engine)
    assert electric[low].mean() > 0.6
    # every engine-off traction step is exactly pure electric (no torque grid error braked away)
    off_traction = ~c.engine_on & (t > 0)
    assert np.all(c.motor_torque_nm[off_traction] == t[off_traction] / vehicle.machine.speed_ratio_to_engine)
    assert np.all(c.brake_torque_nm[off_traction] == 0)


def test_window_binds_and_holds(vehicle):
    # a battery so small that the DP wants more than the window: both the power and window limits act
    veh = small_battery(vehicle, 100)
    demand = compute_demand(load_cycle("nedc"), veh)
    demand = dataclasses.replace(demand, **{f: getattr(demand, f)[:200] for f in (
        "time_s", "dt_s", "speed_mps", "accel_mps2", "gear", "wheel_speed_radps", "wheel_torque_nm", "gear_ratio",
        "gearbox_efficiency", "shaft_speed_radps", "shaft_torque_nm")})
    res = dp.solve_dp(veh, demand, n_soe=300, progress=False)
    lo, hi = veh.battery.soe_limits
    assert res.info["soe_min"] >= lo - 1e-12 and res.info["soe_max"] <= hi + 1e-12
    assert res.info["soe_min"] < lo + 0.02 or res.info["soe_max"] > hi - 0.02  # the window was reached
    assert res.info["soe_final"] >= 0.5 - 1e-9


def test_engine_always_on(vehicle, nedc_default):
    demand, res_onoff = nedc_default
    res = dp.solve_dp(vehicle, demand, n_soe=500, engine_onoff=False, progress=False)
    assert res.controls.engine_on.all() and not res.engine_onoff
    plant = Plant(vehicle).simulate(demand, res.controls, 0.5)
    assert plant.engine_on.all() and plant.demand_met.all()
    stand = demand.shaft_speed_radps == 0
    idle = float(vehicle.engine.fuel_rate_gps(vehicle.engine.idle_speed_radps, 0.0))
    assert stand.sum() > 100
    assert np.allclose(plant.fuel_rate_gps[stand], idle, rtol=0, atol=1e-12)
    assert res.info["fuel_g"] > res_onoff.info["fuel_g"] * 1.1
    assert res.info["soe_final"] >= 0.5 - 1e-9


def test_demand_beyond_both_machines_is_a_trace_miss(vehicle):
    # step 2: +66 km/h in one second. Beyond engine + machine from any SoE: a trace-miss step, where the
    # DP (like every method) gives the most it can; the rest is optimised as usual
    demand = demand_of(vehicle, [10, 12, 14, 80, 80])
    res = dp.solve_dp(vehicle, demand, n_soe=100, progress=False)
    assert res.info["trace_miss_steps"] == [[2, 2]] and res.info["trace_miss_energy_j"] > 0
    plant = Plant(vehicle).simulate(demand, res.controls, 0.5)
    assert not plant.demand_met[2] and plant.demand_met[[0, 1, 3]].all()
    w = demand.shaft_speed_radps[2]
    assert res.controls.engine_on[2] and res.controls.engine_torque_nm[2] == pytest.approx(
        float(vehicle.engine.max_torque_nm(w)))
    assert plant.motor_torque_nm[2] == pytest.approx(float(vehicle.machine.max_torque_nm(w)))


def test_final_soe_unreachable(vehicle):
    # standing still with the engine always on: nothing can charge, the accessories drain the battery
    demand = demand_of(vehicle, [0] * 6)
    with pytest.raises(InfeasibleError, match="lowest initial SoE"):
        dp.solve_dp(vehicle, demand, n_soe=100, engine_onoff=False, progress=False)


def test_grid_study_rows(vehicle):
    veh = small_battery(vehicle, 20)
    demand = demand_of(veh, [0, 10, 20, 30, 35, 35, 30, 20, 10, 0])
    rows = dp.grid_study(veh, demand, grids=(100, 200))
    assert [r["n_soe"] for r in rows] == [100, 200]
    assert rows[0]["change_pct"] is None and isinstance(rows[1]["change_pct"], float)
    assert all(r["soe_final"] >= 0.5 - 1e-9 and r["fuel_g"] > 0 for r in rows)


def test_a_table_beyond_the_available_memory_is_refused_before_the_solve(vehicle, monkeypatch):
    """The cost-to-go table's size is checked against the memory available before anything is allocated:
    a clear UserError naming the size and what to change, instead of a MemoryError halfway through."""
    from hev_ems_ros.core.errors import UserError

    if sys.platform.startswith("linux"):
        assert (dp.available_memory_bytes() or 0) > 0  # /proc/meminfo
    d = demand_of(vehicle, [0, 10, 25, 40, 40, 30, 15, 0, 0, 0])  # the size check reads only the step count
    n_soe = 2000
    n_states = 6  # the default start model: min on 3 s, min off 3 s at 1 s steps
    need = 8 * (d.steps + 1) * n_states * n_soe
    monkeypatch.setattr(dp, "available_memory_bytes", lambda: int(need / dp.DP_MEMORY_SHARE) - 1)
    with pytest.raises(UserError, match=r"6 engine state\(s\) x 2000 SoE points.*min on/off times \(3 / 3 s\) at a "
                                        r"1 s step make 6 engine states.*--no-start-cost"):
        dp.solve_dp(vehicle, d, 0.5, True, n_soe=n_soe)
    paper = dataclasses.replace(vehicle, engine=dataclasses.replace(vehicle.engine, start=None))
    with pytest.raises(UserError, match=r"1 engine state\(s\) x 12000 SoE points.*--dp-soe-points"):
        dp.solve_dp(paper, d, 0.5, True, n_soe=n_soe * 6)
    # just enough memory: the check lets the solve run
    monkeypatch.setattr(dp, "available_memory_bytes", lambda: int(need / dp.DP_MEMORY_SHARE) + 1)
    assert dp.solve_dp(vehicle, d, 0.5, True, n_soe=n_soe).info["engine_states"] == n_states
