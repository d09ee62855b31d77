"""The online EMS's ``rule: map``: the map-exact Hamiltonian of the ``ecms`` method, one step at a time, compiled.

Per message, ``map_step`` (one numba kernel, no numpy temporaries) minimises

    H = fuel + s OCV(SoE) i(P_batt) dt / H_f       (battery losses at the measured SoE, ``ecms``'s default)

over the step's controls on the ORIGINAL maps, within the plant's battery power bounds at the measured SoE
(``ScalarPack.power_bounds``). The candidates are those of the offline ``ecms`` method for that step
(``dp.candidate_controls`` of a one-step demand, in the same order, so that ties break alike):

* engine off (engine always on: idling / coupled at T_i = 0 with the map's fuel there): traction, the
  pure-electric point T_e = T_dem / k_em when the machine can give it; braking, ``n_brake`` regeneration levels
  from the most the machine can take to 0, the friction brake the rest;
* engine on and driving (traction, the engine coupled or slipping): a 1-D search over the machine torque
  T_e (T_i = T_dem - k_em T_e) on [max(T_min, (T_dem - T_i,max) / k_em), min(T_max, T_dem / k_em)]: ``n_torque``
  uniform points, the engine-only point T_e = 0, the maps' kinks (the fuel map's torque nodes, the machine map's
  torque nodes), then a golden-section refinement between the two neighbours of the best uniform point
  (``refine``; kept only where it lowers H: the answer is never worse than the candidate set's). The 101 uniform
  points are the offline method's own (``dp.candidate_controls``, ``ecms.DEFAULT_N_TORQUE``), so the answer is
  never worse than the offline table's and lower on most steps (tests/test_map_rule.py). With 41 points it was up
  to 5e-5 (relative) worse on 2 of 58 000 random steps (the Insight near idle, H not unimodal in the refined
  bracket), for 1 us less at the p99 (``DEFAULT_N_TORQUE``);
* the battery-limited extremes at the measured SoE: the most electric traction the battery gives (P_batt = P_hi),
  the most charge / regeneration it accepts (P_batt = P_lo), the machine torque found by regula falsi on
  the monotone P_e(T_e) (``plant._solve_torque``'s rule: P_batt stays on the feasible side).

Fuel and electric power come from the true maps with the plant's rules (``maps.Grid``: speed clipped, the fuel
map's torque extrapolated linearly and floored at 0, the machine's eta split by torque sign and floored, or its
loss map; ``ElectricMachine.electric_power_w``), through ``vehicle/map_kernels.py``, the compiled rules the
plant's own scalar path (``Grid.scalar`` / ``Curve.scalar``) calls: one implementation. A step beyond engine +
machine at their torque limits (a trace-miss step) gets the trace-miss rule (engine at full load, the machine
at its limit, or at the battery's); a step where no candidate fits the battery window gets the candidate nearest
to it (P_batt clipped), as ``ecms.ecms_step`` does.

The equivalence factor comes from the same adaptive loop as the analytical rule (``adaptive.OnlineEms``, its
``_map_tuning``). Where this rule decides the engine state itself, the loop's sensitivity G is this rule's own
(``map_rule_sensitivity_w``, around its own charge-sustaining s on the synthetic trips, ``map_rule_s0``) and s0 is
``map_rule_s0``. Where the start governor decides it, the governor switches a traction step on this rule's
Hamiltonians (H_on this rule with the engine on, H_off pure electric on the true maps: ``adaptive.OnlineEms.
_map_switch``), s0 is the analytical rule's and G that of the EMS as it runs (``adaptive.governed_sensitivity``;
docs/ONLINE_EMS.md, "The decision rule").

Cost: the kernel 5.0-5.4 us at the median, 7.3-7.6 us p99 on WLTC's steps (``MapRule.decide``, 101 points; 3.4-3.6
and 5.8-6.0 us with 41, 25 Dec 2026); a whole EMS decision with it (under the start governor, on a traction step, one
call of this rule: its engine-on split, for the switch and as the split; the torque limits from ``rule.limits_one``):
bench/RESULTS.md ("adaptive:map", 25 Dec 05:34, load 1.8: p50 18.4-19.7 us, p99 24.6-26.5 us as each step's fastest
of 5 runs, 33-53 us over all decisions; before the analytical decision was dropped from these steps and the battery
rules were compiled, 02:49, load 1.6: p50 25-26 us, p99 32.5-33.9 us, 70-91 us). The numpy one-step
table it replaces took milliseconds. Compiled on first use (``cache=True``): 30-70 s once per machine (measured
on the loaded 2-CPU machine), 1.7 s to load afterwards; switching a running EMS to ``rule: map`` also derives its
s0 and G (``map_rule_s0``, ``map_rule_sensitivity_w``, or with the governor ``governed_sensitivity``: 1-3 s, again
when a parameter of the split or the governor changes). The offline ``ecms`` method
keeps its own vectorised candidate table (``dp.candidate_controls`` + ``ecms.ecms_step``, the whole cycle at
once); tests/test_map_rule.py pins this kernel to it step by step.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..vehicle.map_kernels import grid_row_into, interp1, lerp_axis, njit
from ..vehicle.model import Vehicle
from . import battery_kernels as bk
from .ecms import DEFAULT_N_BRAKE, DEFAULT_N_TORQUE, _chem  # the offline table's points: never worse than it

GOLDEN_ITERATIONS = 24  # golden-section steps of the refinement (the bracket shrinks to 0.618^24 ~ 1e-5 of it)
INVERT_TOL_NM = 1e-12  # the extremes' machine torque: relative bracket width, or ...
INVERT_TOL_W = 1e-6  # ... P_batt this close to the battery's limit (on the feasible side), as bk._ext_invert
INVERT_MAX = 100
GOLDEN = 0.6180339887498949

# segments of the packed vehicle data (``_pack``): (offset, length) rows of ``idx``
(F_X, F_Y, F_Z, TI_X, TI_Y, EMX_X, EMX_Y, EMN_X, EMN_Y, PM_X, PM_Y, PM_Z, PG_X, PG_Y, PG_Z, FUEL_KNOTS, EM_KNOTS,
 B_SOC, B_OCV, B_RD, B_RC, F_TORQUE, F_BRAKE) = range(23)
N_SEG = 23
# scalars of the packed data (``sc``)
(S_IDLE, S_WMAX, S_KEM, S_EM_WMAX, S_PAUX, S_FUEL_FLOOR, S_FUEL_YLIN, S_PM_FLOOR, S_PM_YLIN, S_PG_FLOOR, S_PG_YLIN,
 S_LOSS, S_VMIN, S_VMAX, S_LO, S_HI, S_EMAX, S_LHV) = range(18)
N_SC = 18

# ``map_step`` status
FOUND, NEAREST, TRACE_MISS = 0, 1, 2


class MapSplit(NamedTuple):
    """One decision of the map rule (``MapRule.step``)."""

    engine_on: bool
    engine_torque_nm: float
    motor_torque_nm: float
    brake_torque_nm: float
    battery_power_w: float  # P_batt = P_e + P_aux of the split (clipped to the bounds where none fits)
    fuel_g: float  # map fuel over the step
    hamiltonian_g: float  # H of the split (inf where no candidate fits the battery window)
    status: int  # FOUND, NEAREST (no candidate inside the battery window) or TRACE_MISS


def _pack(vehicle: Vehicle, n_torque: int, n_brake: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The vehicle's maps, limits and battery tables as (data, idx, sc): one float64 array, the (offset,
    length) of each segment, the scalars (kernel arguments: three arrays, whatever the vehicle)."""
    eng, em, bat = vehicle.engine, vehicle.machine, vehicle.battery
    fm = eng.fuel_map
    if em.loss_map is not None:
        pm = pg = em.loss_map
        loss = 1.0
        em_knots = np.asarray(em.loss_map.y, dtype=float)
    else:
        assert em.eta_motoring is not None and em.eta_generating is not None  # (one of the two maps)
        pm, pg = em.eta_motoring, em.eta_generating
        loss = 0.0
        em_knots = np.concatenate([np.asarray(pm.y, float), -np.asarray(pg.y, float)])
    em_knots = em_knots[em_knots != 0.0]
    fuel_knots = np.asarray(fm.y, dtype=float)
    fuel_knots = fuel_knots[fuel_knots > 0.0]
    soc_l, ocv_l, rd_l, rc_l = bat.scalar_tables()
    segs = [fm.x, fm.y, fm.z, eng.max_torque.x, eng.max_torque.y, em.max_torque.x, em.max_torque.y,
            em.min_torque.x, em.min_torque.y, pm.x, pm.y, pm.z, pg.x, pg.y, pg.z, fuel_knots, em_knots,
            soc_l, ocv_l, rd_l, rc_l, np.linspace(0.0, 1.0, n_torque), np.linspace(0.0, 1.0, n_brake)]
    flat = [np.ravel(np.asarray(a, dtype=float)) for a in segs]
    idx = np.zeros((N_SEG, 2), dtype=np.int64)
    off = 0
    for k, a in enumerate(flat):
        idx[k] = off, a.size
        off += a.size
    data = np.ascontiguousarray(np.concatenate(flat))

    def floor(g) -> float:
        return -np.inf if g.floor is None else float(g.floor)

    lo, hi = (float(v) for v in bat.soe_limits)
    sc = np.array([eng.idle_speed_radps, eng.max_speed_radps, em.speed_ratio_to_engine, em.max_speed_radps,
                   vehicle.accessory_power_w, floor(fm), float(fm.y_rule == "linear"), floor(pm),
                   float(pm.y_rule == "linear"), floor(pg), float(pg.y_rule == "linear"), loss,
                   bat.voltage_min_v, bat.voltage_max_v, lo, hi, bat.energy_j, eng.fuel_lhv_j_per_g], dtype=float)
    return data, idx, sc


@njit(inline="always")
def _seg(data, idx, k):
    o = idx[k, 0]
    return data[o:o + idx[k, 1]]


@njit(inline="always")
def _pe(te, w_e, loss, pm_y, pm_row, pm_ylin, pm_floor, pg_y, pg_row, pg_ylin, pg_floor):
    """ElectricMachine.electric_power_w at (w_e, te) from the maps' rows at w_e (``map_kernels.grid_row_into``)."""
    p_mech = te * w_e
    if loss:
        if te == 0.0:
            return 0.0
        return p_mech + max(lerp_axis(pm_y, pm_row, te, pm_ylin), pm_floor)
    if p_mech > 0.0:
        return p_mech / max(lerp_axis(pm_y, pm_row, abs(te), pm_ylin), pm_floor)
    if p_mech < 0.0:
        return p_mech * max(lerp_axis(pg_y, pg_row, abs(te), pg_ylin), pg_floor)
    return 0.0


@njit(inline="always")
def _invert(a, pa, b, pb, target, keep_below, w_e, loss, pm_y, pm_row, pm_ylin, pm_floor, pg_y, pg_row, pg_ylin,
            pg_floor, p_aux):
    """Machine torque in [a, b] with P_batt = target (P_batt increasing in T_e, pa <= target <= pb), on the feasible
    side (P_batt <= target with ``keep_below``, else >= it; ``plant._solve_torque``'s rule), within 1e-6 W or
    1e-9 N m: Illinois (regula falsi with halving), as the DP's ``_ext_invert`` does."""
    fa = pa - target
    fb = pb - target
    side = 0
    for _ in range(INVERT_MAX):
        if b - a <= INVERT_TOL_NM * max(1.0, abs(a)) or (keep_below and -fa < INVERT_TOL_W) or \
                (not keep_below and fb < INVERT_TOL_W):
            break
        x = a - fa * (b - a) / (fb - fa)
        if not (a < x < b):
            x = 0.5 * (a + b)
        px = _pe(x, w_e, loss, pm_y, pm_row, pm_ylin, pm_floor, pg_y, pg_row, pg_ylin, pg_floor) + p_aux
        if px <= target:
            a, fa = x, px - target
            if side == -1:
                fb *= 0.5
            side = -1
        else:
            b, fb = x, px - target
            if side == 1:
                fa *= 0.5
            side = 1
    return a if keep_below else b


@njit(inline="always")
def _hybrid_h(te, t, k, ti_max, dt, f_y, f_row, f_ylin, f_floor, w_e, loss, pm_y, pm_row, pm_ylin, pm_floor, pg_y,
              pg_row, pg_ylin, pg_floor, p_aux, p_lo, p_hi, wgt, ocv, r_d, r_c, losses):
    """(H, T_i, fuel g, P_batt) of the engine-on split at machine torque te (H inf outside the battery window)."""
    ti = min(max(t - k * te, 0.0), ti_max)
    f = max(lerp_axis(f_y, f_row, ti, f_ylin), f_floor) * dt
    p = _pe(te, w_e, loss, pm_y, pm_row, pm_ylin, pm_floor, pg_y, pg_row, pg_ylin, pg_floor) + p_aux
    if not (p_lo <= p <= p_hi):
        return np.inf, ti, f, p
    return f + wgt * (_chem(ocv, r_d, r_c, p) if losses else p), ti, f, p


@njit
def map_step(w, t, gear, dt, soe, s, engine_onoff, losses, refine, data, idx, sc, rows):
    """The least-H split of one step (module docstring). ``rows``: a work array (3, max map nodes).
    Returns (status, engine_on, T_i, T_e, T_brake, P_batt, fuel g, H)."""
    idle, w_max, k = sc[S_IDLE], sc[S_WMAX], sc[S_KEM]
    p_aux = sc[S_PAUX]
    loss = sc[S_LOSS] > 0.5
    f_y = _seg(data, idx, F_Y)
    pm_y = _seg(data, idx, PM_Y)
    pg_y = _seg(data, idx, PG_Y)
    f_floor, f_ylin = sc[S_FUEL_FLOOR], sc[S_FUEL_YLIN] > 0.5
    pm_floor, pm_ylin = sc[S_PM_FLOOR], sc[S_PM_YLIN] > 0.5
    pg_floor, pg_ylin = sc[S_PG_FLOOR], sc[S_PG_YLIN] > 0.5
    # engine (plant rule 1) and machine (rule 2) at this speed
    coupled = idle <= w <= w_max
    drives = coupled or (0.0 < w < idle and gear > 0)
    w_eng = w if coupled else idle
    ti_max = interp1(_seg(data, idx, TI_X), _seg(data, idx, TI_Y), w_eng) if drives else 0.0
    w_e = k * w
    if w_e > sc[S_EM_WMAX]:
        te_min = 0.0
        te_max = 0.0
    else:
        te_min = interp1(_seg(data, idx, EMN_X), _seg(data, idx, EMN_Y), w_e)
        te_max = interp1(_seg(data, idx, EMX_X), _seg(data, idx, EMX_Y), w_e)
    f_row = rows[0, :f_y.size]
    pm_row = rows[1, :pm_y.size]
    pg_row = rows[2, :pg_y.size]
    f_x = _seg(data, idx, F_X)
    grid_row_into(f_x, _seg(data, idx, F_Z).reshape((f_x.size, f_y.size)), w_eng, f_row)
    pm_x = _seg(data, idx, PM_X)
    grid_row_into(pm_x, _seg(data, idx, PM_Z).reshape((pm_x.size, pm_y.size)), w_e, pm_row)
    pg_x = _seg(data, idx, PG_X)
    grid_row_into(pg_x, _seg(data, idx, PG_Z).reshape((pg_x.size, pg_y.size)), w_e, pg_row)
    # battery at the measured SoE (ScalarPack.power_bounds)
    soc_t = _seg(data, idx, B_SOC)
    ocv = interp1(soc_t, _seg(data, idx, B_OCV), soe)
    r_d = interp1(soc_t, _seg(data, idx, B_RD), soe)
    r_c = interp1(soc_t, _seg(data, idx, B_RC), soe)
    p_lo, p_hi = bk.power_bounds(ocv, r_d, r_c, soe, dt, sc[S_VMIN], sc[S_VMAX], sc[S_LO], sc[S_HI], sc[S_EMAX])
    wgt = s * dt / sc[S_LHV]  # g of fuel per W of battery power over the step
    tol = 1e-6 * max(1.0, abs(t))
    traction = t >= 0.0

    best = np.inf
    b_on = False
    b_ti = 0.0
    b_te = 0.0
    b_tb = 0.0
    b_p = 0.0
    b_f = 0.0
    near = np.inf  # the candidate nearest the battery window (where none is inside)
    n_on = False
    n_ti = 0.0
    n_te = 0.0
    n_tb = 0.0
    n_p = 0.0
    n_f = 0.0
    status = FOUND
    off_on = not engine_onoff  # the engine state of the "electric" block
    idle_fuel = max(lerp_axis(f_y, f_row, 0.0, f_ylin), f_floor) * dt if off_on else 0.0

    # --- electric block (T_i = 0)
    te_need = t / k
    if traction:
        miss = te_need > te_max + tol / k  # beyond the machine alone
        te = min(te_need, te_max)
        if not miss or not drives:
            if miss:
                status = TRACE_MISS  # beyond engine + machine: the machine at its limit (the rule)
            p = _pe(te, w_e, loss, pm_y, pm_row, pm_ylin, pm_floor, pg_y, pg_row, pg_ylin, pg_floor) + p_aux
            if p_lo <= p <= p_hi:
                h = idle_fuel + wgt * (_chem(ocv, r_d, r_c, p) if losses else p)
                if h < best:
                    best, b_on, b_ti, b_te, b_tb, b_p, b_f = h, off_on, 0.0, te, 0.0, p, idle_fuel
            else:
                d = p - p_hi if p > p_hi else p_lo - p
                if d < near:
                    near, n_on, n_ti, n_te, n_tb, n_p, n_f = d, off_on, 0.0, te, 0.0, p, idle_fuel
    else:
        a_lo = max(te_min, te_need)
        fb = _seg(data, idx, F_BRAKE)
        nb = fb.size
        for j in range(nb):
            te = a_lo + (0.0 - a_lo) * fb[j] if j < nb - 1 else 0.0
            tb = min(t - k * te, 0.0)
            p = _pe(te, w_e, loss, pm_y, pm_row, pm_ylin, pm_floor, pg_y, pg_row, pg_ylin, pg_floor) + p_aux
            if p_lo <= p <= p_hi:
                h = idle_fuel + wgt * (_chem(ocv, r_d, r_c, p) if losses else p)
                if h < best:
                    best, b_on, b_ti, b_te, b_tb, b_p, b_f = h, off_on, 0.0, te, tb, p, idle_fuel
            else:
                d = p - p_hi if p > p_hi else p_lo - p
                if d < near:
                    near, n_on, n_ti, n_te, n_tb, n_p, n_f = d, off_on, 0.0, te, tb, p, idle_fuel

    # --- hybrid block: engine on and driving, traction
    seg_lo = 0.0
    seg_hi = 0.0
    seg_kind = 0  # battery-limited extremes: 1 braking segment, 2 hybrid segment
    if traction and drives:
        b_lo = max(te_min, (t - ti_max) / k)
        b_hi = min(te_max, te_need)
        if b_lo > b_hi + tol / k:  # trace-miss: engine at full load, the machine at its limit
            status = TRACE_MISS
            lo_u = te_max
            hi_u = te_max
            n_u = 1
            seg_lo, seg_hi = 0.0, te_max
        else:
            b_hi = max(b_hi, b_lo)
            lo_u = b_lo
            hi_u = b_hi
            ft = _seg(data, idx, F_TORQUE)
            n_u = ft.size
            seg_lo, seg_hi = b_lo, b_hi
        seg_kind = 2
        ft = _seg(data, idx, F_TORQUE)
        fk = _seg(data, idx, FUEL_KNOTS)
        ek = _seg(data, idx, EM_KNOTS)
        n_all = n_u if status == TRACE_MISS else n_u + 1 + fk.size + ek.size
        i_best = -1
        for j in range(n_all):
            if j < n_u:
                if n_u == 1:
                    te = lo_u
                else:
                    te = lo_u + (hi_u - lo_u) * ft[j] if j < n_u - 1 else hi_u
            else:
                m = j - n_u
                if m == 0:
                    te = 0.0
                elif m <= fk.size:
                    te = (t - fk[m - 1]) / k
                else:
                    te = ek[m - 1 - fk.size]
                if not (lo_u < te < hi_u):
                    continue
            ti = min(max(t - k * te, 0.0), ti_max)
            f = max(lerp_axis(f_y, f_row, ti, f_ylin), f_floor) * dt
            p = _pe(te, w_e, loss, pm_y, pm_row, pm_ylin, pm_floor, pg_y, pg_row, pg_ylin, pg_floor) + p_aux
            if p_lo <= p <= p_hi:
                h = f + wgt * (_chem(ocv, r_d, r_c, p) if losses else p)
                if h < best:
                    best, b_on, b_ti, b_te, b_tb, b_p, b_f = h, True, ti, te, 0.0, p, f
                    if j < n_u:
                        i_best = j
            else:
                d = p - p_hi if p > p_hi else p_lo - p
                if d < near:
                    near, n_on, n_ti, n_te, n_tb, n_p, n_f = d, True, ti, te, 0.0, p, f
        # golden-section refinement around the best uniform point (only improvements are kept)
        if refine and i_best >= 0 and n_u > 2 and hi_u > lo_u:
            step_u = (hi_u - lo_u) / (n_u - 1)
            ft_best = lo_u + (hi_u - lo_u) * ft[i_best] if i_best < n_u - 1 else hi_u
            a = max(ft_best - step_u, lo_u)
            b = min(ft_best + step_u, hi_u)
            x1 = b - GOLDEN * (b - a)
            x2 = a + GOLDEN * (b - a)
            h1, ti, f, p = _hybrid_h(x1, t, k, ti_max, dt, f_y, f_row, f_ylin, f_floor, w_e, loss, pm_y, pm_row,
                                     pm_ylin, pm_floor, pg_y, pg_row, pg_ylin, pg_floor, p_aux, p_lo, p_hi, wgt, ocv,
                                     r_d, r_c, losses)
            if h1 < best:
                best, b_on, b_ti, b_te, b_tb, b_p, b_f = h1, True, ti, x1, 0.0, p, f
            h2, ti, f, p = _hybrid_h(x2, t, k, ti_max, dt, f_y, f_row, f_ylin, f_floor, w_e, loss, pm_y, pm_row,
                                     pm_ylin, pm_floor, pg_y, pg_row, pg_ylin, pg_floor, p_aux, p_lo, p_hi, wgt, ocv,
                                     r_d, r_c, losses)
            if h2 < best:
                best, b_on, b_ti, b_te, b_tb, b_p, b_f = h2, True, ti, x2, 0.0, p, f
            for _ in range(GOLDEN_ITERATIONS):
                left = h1 <= h2
                if left:  # a minimum in [a, x2]: the new inner point left of x1's old place
                    b, x2, h2 = x2, x1, h1
                    x = b - GOLDEN * (b - a)
                else:  # in [x1, b]
                    a, x1, h1 = x1, x2, h2
                    x = a + GOLDEN * (b - a)
                h, ti, f, p = _hybrid_h(x, t, k, ti_max, dt, f_y, f_row, f_ylin, f_floor, w_e, loss, pm_y, pm_row,
                                        pm_ylin, pm_floor, pg_y, pg_row, pg_ylin, pg_floor, p_aux, p_lo, p_hi, wgt,
                                        ocv, r_d, r_c, losses)
                if h < best:
                    best, b_on, b_ti, b_te, b_tb, b_p, b_f = h, True, ti, x, 0.0, p, f
                if left:
                    x1, h1 = x, h
                else:
                    x2, h2 = x, h
    elif not traction and max(te_min, te_need) < 0.0:
        seg_kind = 1
        seg_lo, seg_hi = max(te_min, te_need), 0.0

    # --- battery-limited extremes at this SoE
    if seg_kind != 0 and seg_hi > seg_lo:
        pmin = _pe(seg_lo, w_e, loss, pm_y, pm_row, pm_ylin, pm_floor, pg_y, pg_row, pg_ylin, pg_floor) + p_aux
        pmax = _pe(seg_hi, w_e, loss, pm_y, pm_row, pm_ylin, pm_floor, pg_y, pg_row, pg_ylin, pg_floor) + p_aux
        for e in range(2):
            if e == 0:  # discharge side: the most electric traction the battery gives (hybrid only)
                if not (seg_kind == 2 and pmin <= p_hi < pmax):
                    continue
                target = p_hi
            else:  # charge side: the most charge / regeneration the battery accepts
                if not (pmin < p_lo <= pmax):
                    continue
                target = p_lo
            te = _invert(seg_lo, pmin, seg_hi, pmax, target, e == 0, w_e, loss, pm_y, pm_row, pm_ylin, pm_floor, pg_y,
                         pg_row, pg_ylin, pg_floor, p_aux)
            p = _pe(te, w_e, loss, pm_y, pm_row, pm_ylin, pm_floor, pg_y, pg_row, pg_ylin, pg_floor) + p_aux
            if not (p_lo <= p <= p_hi):
                continue
            if seg_kind == 2:
                ti = min(max(t - k * te, 0.0), ti_max)
                f = max(lerp_axis(f_y, f_row, ti, f_ylin), f_floor) * dt
                on = True
                tb = 0.0
            else:
                ti = 0.0
                f = idle_fuel
                on = off_on
                tb = min(t - k * te, 0.0)
            h = f + wgt * (_chem(ocv, r_d, r_c, p) if losses else p)
            if h < best:
                best, b_on, b_ti, b_te, b_tb, b_p, b_f = h, on, ti, te, tb, p, f
    if best < np.inf:
        return status, b_on, b_ti, b_te, b_tb, b_p, b_f, best
    if status != TRACE_MISS:
        status = NEAREST
    return status, n_on, n_ti, n_te, n_tb, min(max(n_p, p_lo), p_hi), n_f, best


class MapRule:
    """One-step map-exact decisions for ``vehicle`` (module docstring)."""

    def __init__(self, vehicle: Vehicle, n_torque: int = DEFAULT_N_TORQUE, n_brake: int = DEFAULT_N_BRAKE,
                 battery_losses: bool = True, refine: bool = True) -> None:
        if n_torque < 2 or n_brake < 1:
            from ..errors import UserError

            raise UserError(f"map rule: n_torque must be >= 2 and n_brake >= 1 (got {n_torque}, {n_brake})")
        self.vehicle = vehicle
        self.n_torque, self.n_brake, self.losses, self.refine = int(n_torque), int(n_brake), bool(battery_losses), \
            bool(refine)
        self._data, self._idx, self._sc = _pack(vehicle, self.n_torque, self.n_brake)
        width = int(max(self._idx[F_Y, 1], self._idx[PM_Y, 1], self._idx[PG_Y, 1]))
        self._rows = np.zeros((3, width))
        warm_up(self)

    def step(self, w: float, t_dem: float, gear: int, dt_s: float, soe: float, s: float,
             engine_onoff: bool = True) -> MapSplit:
        """The least-H split of one step (``map_step``)."""
        st, on, ti, te, tb, p, f, h = map_step(float(w), float(t_dem), int(gear), float(dt_s), float(soe), float(s),
                                               bool(engine_onoff), self.losses, self.refine, self._data, self._idx,
                                               self._sc, self._rows)
        return MapSplit(bool(on), ti, te, tb, p, f, h, int(st))

    def decide(self, w: float, t_dem: float, gear: int, dt_s: float, soe: float, s: float,
               engine_onoff: bool = True) -> tuple[bool, float, float, float, float] | None:
        """(engine_on, T_i, T_e, T_brake, P_batt) of the least-H split (``step``); never None (the interface of the
        caller's fallback: ``adaptive.OnlineEms._map_split``)."""
        st, on, ti, te, tb, p, _, _ = map_step(float(w), float(t_dem), int(gear), float(dt_s), float(soe), float(s),
                                               bool(engine_onoff), self.losses, self.refine, self._data, self._idx,
                                               self._sc, self._rows)
        return bool(on), ti, te, tb, p


def warm_up(rule: MapRule) -> None:
    """Compile (or load from numba's cache) ``map_step`` for the argument types ``MapRule`` passes (every
    branch: traction and braking, engine on/off allowed or not), so that no decision pays for it."""
    for t in (50.0, -50.0):
        for flag in (True, False):
            map_step(150.0, t, 1, 1.0, 0.5, 2.5, flag, rule.losses, rule.refine, rule._data, rule._idx, rule._sc,
                     rule._rows)


def map_rule_s0(vehicle: Vehicle) -> float:
    """The charge-sustaining s of the map rule on the synthetic stop-and-go trips (``adaptive.synthetic_trips``,
    no drive cycle): the offline ``ecms`` bisection on them (the same Hamiltonian over the same candidates), as
    the analytical rule's s0 is its PMP's there. Start-free (``vehicle.without_start_cost()``), as the analytical
    rule's s0: the engine state's start cost is the governor's business, not the price of the SoE. Steps the
    powertrain cannot drive are left out, as there."""
    from ..cycles import compute_demand
    from .adaptive import synthetic_trips
    from .ecms import solve_ecms

    plain = vehicle.without_start_cost()
    d = compute_demand(synthetic_trips(plain), plain)
    return float(solve_ecms(plain, d).info["equivalence_factor"])


def map_rule_sensitivity_w(vehicle: Vehicle, rule: MapRule, s0: float) -> float:
    """G = -dP_batt/ds of THIS rule (W per unit s) on the synthetic trips, as ``adaptive.derive_tuning`` derives the
    analytical rule's: the least-squares slope of the trips' mean battery power over s in s0 (1 +/- 20 %), every
    step decided at the middle of the SoE window (no SoE propagation), trace-miss steps left out; floored at 1 %
    of the charge power there per unit s. The adaptive loop's gain is E_max / (G tau): with the analytical rule's
    G the map rule's loop would be slower than designed (its P_batt reacts less to s: 0.84 x on the default
    vehicle, 0.73 x on the Insight, 0.34-0.85 x on the family's training draws)."""
    from ..cycles import compute_demand
    from .adaptive import SENSITIVITY_POINTS, SENSITIVITY_SPAN, floored_sensitivity_w, synthetic_trips

    plain = vehicle.without_start_cost()
    d = compute_demand(synthetic_trips(plain), plain)
    lo, hi = plain.battery.soe_limits
    soe = 0.5 * (lo + hi)
    s_grid = float(s0) * np.linspace(1.0 - SENSITIVITY_SPAN, 1.0 + SENSITIVITY_SPAN, SENSITIVITY_POINTS)
    w, t, gear, dt = (d.shaft_speed_radps.tolist(), d.shaft_torque_nm.tolist(), d.gear.tolist(), d.dt_s.tolist())
    mean_p = []
    for s in s_grid:
        ps = [rule.step(w[k], t[k], int(gear[k]), dt[k], soe, float(s)) for k in range(len(w))]
        mean_p.append(float(np.mean([r.battery_power_w for r in ps if r.status != TRACE_MISS])))
    return floored_sensitivity_w(s_grid, np.asarray(mean_p), plain, soe)


__all__ = ["MapRule", "MapSplit", "map_rule_s0", "map_rule_sensitivity_w", "map_step"]
