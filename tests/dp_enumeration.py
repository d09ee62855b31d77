"""The battery-limited extremes of a DP step found with the plant's own torque rule, for the enumerations
the DP tests compare against (tests/test_dp.py, tests/test_engine_start.py)."""
from __future__ import annotations


def plant_extremes(vehicle, demand, table, k, soe, plant, extra_w=0.0):
    """The battery-limited controls of step k at this SoE, found with the PLANT's own torque rule
    (``plant._solve_torque`` on the table's regeneration / hybrid torque range): most regeneration the
    battery accepts (rest on the brake), most electric traction and most charge with the engine on.
    ``extra_w``: more battery power at this step (a start's cranking power)."""
    from hev_ems_ros.core.plant import _solve_torque

    k_em = vehicle.machine.speed_ratio_to_engine
    w_e = k_em * float(demand.shaft_speed_radps[k])
    t = float(demand.shaft_torque_nm[k])
    p_lo, p_hi = plant._pack.power_bounds(soe, float(demand.dt_s[k]))[:2]
    pe, aux = vehicle.machine.electric_power_w_scalar, vehicle.accessory_power_w + extra_w
    valid = table.valid[k]
    out = []
    if w_e <= 0.0:
        return out
    if t < 0:
        off = valid & (table.engine_torque_nm[k] == 0)
        # from full regeneration (the machine's limit, or all of the demand) to none, whatever the grid's levels
        lo = max(float(vehicle.machine.min_torque_nm(w_e)), t / k_em)
        on = bool(table.engine_on[k][off][0])
        te = _solve_torque(pe, w_e, p_lo - aux, lo, 0.0, keep_below=False)
        out.append((on, 0.0, te, min(t - k_em * te, 0.0)))
        return out
    hyb = valid & table.engine_on[k] & (table.engine_torque_nm[k] > 0)
    if hyb.any():
        lo, hi = float(table.motor_torque_nm[k][hyb].min()), float(table.motor_torque_nm[k][hyb].max())
        for target, below in ((p_hi, True), (p_lo, False)):
            te = _solve_torque(pe, w_e, target - aux, lo, hi, keep_below=below)
            out.append((True, t - k_em * te, te, 0.0))
    return out
