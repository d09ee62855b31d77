"""Compiled battery rules shared by the DP, the start-aware DP, ECMS and the map rule (numba).

* ``interp``, ``power_bounds``, ``next_soe``: the battery rules of ``plant.ScalarPack`` (OCV / R tables,
  the power bounds from the terminal voltage and the SoE window, the next SoE), one implementation:
  ``ScalarPack`` itself calls them (``pack_power_bounds``, ``pack_step``), so that a kernel's trajectory and the
  plant's agree bitwise.
* The battery-limited candidates (``BatteryExtremes``, ``battery_extremes``, ``limited_candidates``): per step the
  controls at which the battery's own power limits bind at a given SoE, as the plant would saturate
  (docs: ``dp.py``'s module docstring, "Battery-limited extremes").
* ``njit``: numba's ``njit`` with the on-disk cache, ``compile_once``: a module's warm-up run once per process
  (both ``vehicle.map_kernels``').
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import UserError
from ..vehicle.map_kernels import (
    compile_once,  # noqa: F401 (bk.compile_once) the strategies' warm-ups
    lerp_axis,  # a Grid's y stage (Grid.scalar's rule)
    njit,  # numba.njit with the on-disk cache
)
from ..vehicle.map_kernels import interp1 as interp  # noqa: F401 (bk.interp) maps.interp_scalar compiled (Curve.scalar)
from ..vehicle.maps import _locate
from ..vehicle.model import Vehicle


@njit(inline="always")
def _bounds(ocv, r_d, r_c, soe, dt, v_min, v_max, lo, hi, e_max):
    """(P_lo, P_hi, the SoE window binds the charge side, ... the discharge side): the current limits of the
    terminal voltage window (and the maximum-power current) and of the SoE window over ``dt``, as powers."""
    k = e_max / (ocv * dt)
    i_hi_v = min(max((ocv - v_min) / r_d, 0.0), ocv / (2.0 * r_d))
    i_lo_v = min((ocv - v_max) / r_c, 0.0)
    i_hi_s = max((soe - lo) * k, 0.0)
    i_lo_s = min((soe - hi) * k, 0.0)
    i_hi = min(i_hi_v, i_hi_s)
    i_lo = max(i_lo_v, i_lo_s)
    return ocv * i_lo - r_c * i_lo * i_lo, ocv * i_hi - r_d * i_hi * i_hi, i_lo_s > i_lo_v, i_hi_s < i_hi_v


@njit(inline="always")
def power_bounds(ocv, r_d, r_c, soe, dt, v_min, v_max, lo, hi, e_max):
    """ScalarPack.power_bounds: (P_lo, P_hi)."""
    p_lo, p_hi, _, _ = _bounds(ocv, r_d, r_c, soe, dt, v_min, v_max, lo, hi, e_max)
    return p_lo, p_hi


@njit(inline="always")
def _current_next(ocv, r_d, r_c, soe, p, dt, lo, hi, e_max):
    """(current, next SoE) for battery power p (Eq. 7, the root with the smaller |i|, and Eq. 9; rounding at the
    SoE window's edge kept inside it)."""
    r = r_d if p > 0 else r_c
    i = 2.0 * p / (ocv + math.sqrt(max(ocv * ocv - 4.0 * r * p, 0.0)))
    nxt = soe - ocv * i * dt / e_max
    if lo - 1e-12 <= nxt <= hi + 1e-12:
        nxt = min(max(nxt, lo), hi)
    return i, nxt


@njit(inline="always")
def next_soe(ocv, r_d, r_c, soe, p, dt, lo, hi, e_max):
    """ScalarPack.step: the next SoE for battery power p."""
    return _current_next(ocv, r_d, r_c, soe, p, dt, lo, hi, e_max)[1]


# ``pack_*``: ScalarPack's rules for one float, its tables packed as (tab, sc): tab rows SoC, OCV, R_dis, R_chg;
# sc = (v_min, v_max, soe_min, soe_max, E_max)
PACK_VMIN, PACK_VMAX, PACK_LO, PACK_HI, PACK_EMAX = range(5)


@njit
def pack_power_bounds(tab, sc, soe, dt):
    """``ScalarPack.power_bounds``: (P_lo, P_hi, the SoE window binds the charge side, ... the discharge side)."""
    ocv = interp(tab[0], tab[1], soe)
    r_d = interp(tab[0], tab[2], soe)
    r_c = interp(tab[0], tab[3], soe)
    return _bounds(ocv, r_d, r_c, soe, dt, sc[PACK_VMIN], sc[PACK_VMAX], sc[PACK_LO], sc[PACK_HI], sc[PACK_EMAX])


@njit
def pack_step(tab, sc, soe, p, dt):
    """``ScalarPack.step``: (current, next SoE) for battery power ``p`` over ``dt``."""
    ocv = interp(tab[0], tab[1], soe)
    r = interp(tab[0], tab[2] if p > 0 else tab[3], soe)  # R_dis or R_chg by the sign of p, as _current_next picks
    return _current_next(ocv, r, r, soe, p, dt, sc[PACK_LO], sc[PACK_HI], sc[PACK_EMAX])


@njit(inline="always")
def ext_power(ext, k, te):
    """P_batt = P_e(T_e) + P_aux of step k (ElectricMachine.electric_power_w, operation for operation)."""
    w_e = ext[8][k]
    pm = te * w_e
    if ext[15] == 1:
        pe = 0.0 if te == 0.0 else pm + lerp_axis(ext[9], ext[10][k], te, False)
    elif pm > 0.0:
        pe = pm / max(lerp_axis(ext[9], ext[10][k], abs(te), False), ext[18])
    elif pm < 0.0:
        pe = pm * max(lerp_axis(ext[11], ext[12][k], abs(te), False), ext[18])
    else:
        pe = 0.0
    return pe + ext[17]


@njit(inline="always")
def ext_fuel(ext, k, te):
    """Fuel over step k of the extreme at machine torque te (the fuel map at the engine's speed)."""
    if ext[0][k] == 1:
        return ext[4][k]
    ti = min(max(ext[5][k] - ext[16] * te, 0.0), ext[6][k])
    return max(lerp_axis(ext[13], ext[14][k], ti, True), 0.0) * ext[7][k]


@njit(inline="always")
def _ext_closed_form(ext, k, a, b, target):
    """T_e in [a, b] with P_batt = target in closed form, where P_e is one smooth piece between a and b
    (no map node inside: eta, or the loss, is linear in T there); NaN where it is not (0 or the eta
    floor inside the bracket): the caller then iterates."""
    w = ext[8][k]
    pe = target - ext[17]
    if w <= 0.0 or a < 0.0 < b:
        return np.nan
    if ext[15] == 1:  # loss map: P_e = T w + l0 + l1 T
        la = lerp_axis(ext[9], ext[10][k], a, False)
        lb = lerp_axis(ext[9], ext[10][k], b, False)
        l1 = (lb - la) / (b - a)
        l0 = la - l1 * a
        return (pe - l0) / (w + l1)
    floor = ext[18]
    if a >= 0.0:  # motoring: P_e = T w / (c0 + c1 T)
        ea = lerp_axis(ext[9], ext[10][k], a, False)
        eb = lerp_axis(ext[9], ext[10][k], b, False)
        if ea < floor or eb < floor or a == 0.0:
            return np.nan
        c1 = (eb - ea) / (b - a)
        c0 = ea - c1 * a
        den = w - pe * c1
        return pe * c0 / den if den > 0.0 else np.nan
    # generating, u = |T| in [-b, -a]: P_e = -u w (c0 + c1 u)
    ua, ub = -b, -a
    ea = lerp_axis(ext[11], ext[12][k], ua, False)
    eb = lerp_axis(ext[11], ext[12][k], ub, False)
    if ea < floor or eb < floor or ua == 0.0:
        return np.nan
    c1 = (eb - ea) / (ub - ua)
    c0 = ea - c1 * ua
    if c1 == 0.0:
        return pe / (w * c0)
    disc = (w * c0) * (w * c0) - 4.0 * w * c1 * pe
    if disc < 0.0:
        return np.nan
    u = (-w * c0 + math.sqrt(disc)) / (2.0 * w * c1)
    return -u


@njit(inline="always")
def _ext_invert(ext, k, target, keep_below):
    """(T_e, P_batt) on step k's segment with P_batt = target: P_batt <= target (``keep_below``) or >= it,
    as ``plant._solve_torque``. Between the two map nodes around it P_e is one smooth piece: closed form
    there, nudged by a few ulps onto the feasible side; Illinois where the closed form does not apply."""
    n = ext[3][k]
    ts = ext[1][k]
    ps = ext[2][k]
    j = np.searchsorted(ps[:n], target, side="right") - 1
    j = min(max(j, 0), n - 2)
    a, b = ts[j], ts[j + 1]
    pa, pb = ps[j], ps[j + 1]
    if pa >= target:
        return a, pa
    if pb <= target:
        return b, pb
    x = _ext_closed_form(ext, k, a, b, target)
    if a <= x <= b:
        px = ext_power(ext, k, x)
        step = 1e-13 * max(1.0, abs(x))
        for _ in range(12):
            if (px <= target) if keep_below else (px >= target):
                if target - 1e-6 <= px <= target + 1e-6:
                    return x, px
                break
            x = min(max(x - step if keep_below else x + step, a), b)
            px = ext_power(ext, k, x)
            step *= 4.0
        if keep_below and px <= target:
            a, pa = x, px
        elif not keep_below and px >= target:
            b, pb = x, px
    fa, fb = pa - target, pb - target
    side = 0
    for _ in range(100):
        if b - a <= 1e-12 * max(1.0, abs(a)) or (keep_below and target - pa < 1e-6) or \
                (not keep_below and pb - target < 1e-6):
            break
        x = a - fa * (b - a) / (fb - fa)
        if not (a < x < b):
            x = 0.5 * (a + b)
        px = ext_power(ext, k, x)
        if px <= target:
            a, pa, fa = x, px, px - target
            if side == -1:
                fb *= 0.5
            side = -1
        else:
            b, pb, fb = x, px, px - target
            if side == 1:
                fa *= 0.5
            side = 1
    if keep_below:
        return a, pa
    return b, pb


@njit(inline="always")
def limited_candidates(ext, k, p_lo, p_hi):
    """The battery-limited candidates of step k at an SoE with power bounds (p_lo, p_hi):
    (P_batt, fuel, T_e) of the discharge-side one (hybrid: most electric traction) and of the charge-side
    one (most regeneration / charge the battery accepts); P_batt NaN where absent (the limit does not cut
    the segment)."""
    nan = np.nan
    p1 = f1 = t1 = p2 = f2 = t2 = nan
    kind = ext[0][k]
    n = ext[3][k]
    if kind == 0 or n < 2:
        return p1, f1, t1, p2, f2, t2
    ps = ext[2][k]
    pmin, pmax = ps[0], ps[n - 1]
    if kind == 2 and pmin <= p_hi < pmax:
        t1, p1 = _ext_invert(ext, k, p_hi, True)
        f1 = ext_fuel(ext, k, t1)
    if pmin < p_lo <= pmax:
        t2, p2 = _ext_invert(ext, k, p_lo, False)
        f2 = ext_fuel(ext, k, t2)
    return p1, f1, t1, p2, f2, t2



@dataclass
class BatteryExtremes:
    """Per-step data for the battery-limited candidates (module docstring), as numba kernel arguments.

    One monotone segment of machine torques per step: ``kind`` 1 = braking (T_e from full regeneration to
    0, constant fuel ``fuel_const_g``, the rest on the friction brake), 2 = hybrid (engine on and driving,
    T_e over the hybrid range, T_i = T_dem - k_em T_e), 0 = none. ``seg_t`` / ``seg_p``: the segment's ends
    and the machine map's torque nodes inside it (sorted) with their P_batt; between two of them P_e(T_e) is
    smooth. ``pos_*`` / ``neg_*``: the machine map at the step's speed (first stage of the bilinear
    interpolation, rows over the torque nodes), ``fuel_*`` the fuel map at the engine's speed.
    """

    kind: np.ndarray  # (N,) int64
    seg_t: np.ndarray  # (N, M)
    seg_p: np.ndarray  # (N, M)
    seg_n: np.ndarray  # (N,) int64
    fuel_const_g: np.ndarray  # (N,)
    t_dem: np.ndarray
    ti_max: np.ndarray
    dt: np.ndarray
    w_e: np.ndarray
    pos_nodes: np.ndarray  # motoring |T| nodes, or the loss map's signed torque nodes (loss_mode)
    pos_rows: np.ndarray  # (N, P)
    neg_nodes: np.ndarray
    neg_rows: np.ndarray  # (N, Q)
    fuel_nodes: np.ndarray
    fuel_rows: np.ndarray  # (N, F)
    loss_mode: int
    k_em: float
    p_aux_w: float
    eta_floor: float

    def args(self) -> tuple:
        return (self.kind, self.seg_t, self.seg_p, self.seg_n, self.fuel_const_g, self.t_dem, self.ti_max, self.dt,
                self.w_e, self.pos_nodes, self.pos_rows, self.neg_nodes, self.neg_rows, self.fuel_nodes,
                self.fuel_rows, np.int64(self.loss_mode), float(self.k_em), float(self.p_aux_w), float(self.eta_floor))


def grid_rows(grid, x: np.ndarray) -> np.ndarray:
    """The grid's first interpolation stage at each x (speed clipped): rows z(x, y_j) over its y nodes,
    operation for operation as ``Grid.__call__``, so that interpolating a row in y gives its values."""
    i, fx = _locate(grid.x, np.asarray(x, dtype=float), extrapolate=False)
    z = grid.z
    return np.ascontiguousarray(z[i, :] + (z[i + 1, :] - z[i, :]) * fx[:, None])


def battery_extremes(vehicle: Vehicle, t: np.ndarray, dt: np.ndarray, w_e: np.ndarray, w_eng: np.ndarray,
                     ti_max: np.ndarray, brake_ok: np.ndarray, brake_lo: np.ndarray, brake_fuel_gps: np.ndarray,
                     hyb_ok: np.ndarray, hyb_lo: np.ndarray, hyb_hi: np.ndarray) -> BatteryExtremes:
    """The segments of :class:`BatteryExtremes` from the DP's own blocks (``candidate_controls``)."""
    em, eng = vehicle.machine, vehicle.engine
    n = t.size
    if em.loss_map is not None:
        pos_grid = neg_grid = em.loss_map
        nodes = np.asarray(em.loss_map.y, dtype=float)
        loss_mode, floor = 1, -np.inf
    else:
        assert em.eta_motoring is not None and em.eta_generating is not None  # (the loader gives both or a loss map)
        pos_grid, neg_grid = em.eta_motoring, em.eta_generating
        nodes = np.concatenate([np.asarray(pos_grid.y, float), -np.asarray(neg_grid.y, float)])
        loss_mode = 0
        floor = -np.inf if pos_grid.floor is None else float(pos_grid.floor)
        if (neg_grid.floor if neg_grid.floor is not None else -np.inf) != floor:  # pragma: no cover
            raise UserError("DP: the machine's motoring and generating maps have different efficiency floors")
    kind = np.where(brake_ok, 1, np.where(hyb_ok, 2, 0)).astype(np.int64)
    lo = np.where(kind == 1, brake_lo, hyb_lo)
    hi = np.where(kind == 1, 0.0, hyb_hi)
    inner = np.broadcast_to(nodes[None, :], (n, nodes.size))
    cand = np.concatenate([lo[:, None], hi[:, None], np.where((inner > lo[:, None]) & (inner < hi[:, None]), inner,
                                                               np.inf)], axis=1)
    cand[kind == 0] = np.inf
    cand = np.sort(cand, axis=1)
    seg_n = np.isfinite(cand).sum(axis=1).astype(np.int64)
    seg_t = np.where(np.isfinite(cand), cand, 0.0)
    seg_p = np.where(np.isfinite(cand), em.electric_power_w(np.broadcast_to(w_e[:, None], cand.shape), seg_t)
                     + vehicle.accessory_power_w, np.inf)
    return BatteryExtremes(
        kind=kind, seg_t=np.ascontiguousarray(seg_t), seg_p=np.ascontiguousarray(seg_p), seg_n=seg_n,
        fuel_const_g=np.where(kind == 1, brake_fuel_gps * dt, 0.0), t_dem=t.astype(float), ti_max=ti_max.astype(float),
        dt=dt.astype(float), w_e=w_e.astype(float), pos_nodes=np.asarray(pos_grid.y, float),
        pos_rows=grid_rows(pos_grid, w_e), neg_nodes=np.asarray(neg_grid.y, float), neg_rows=grid_rows(neg_grid, w_e),
        fuel_nodes=np.asarray(eng.fuel_map.y, float), fuel_rows=grid_rows(eng.fuel_map, w_eng), loss_mode=loss_mode,
        k_em=float(em.speed_ratio_to_engine), p_aux_w=float(vehicle.accessory_power_w), eta_floor=floor)



def no_extremes(n: int) -> BatteryExtremes:
    """Extremes data with none (``kind`` 0 everywhere), of the kernels' argument types."""
    z1, z2 = np.zeros(n), np.zeros((n, 2))
    nodes = np.array([0.0, 1.0])
    return BatteryExtremes(kind=np.zeros(n, np.int64), seg_t=z2, seg_p=z2, seg_n=np.zeros(n, np.int64),
                           fuel_const_g=z1, t_dem=z1, ti_max=z1, dt=z1, w_e=z1, pos_nodes=nodes, pos_rows=z2,
                           neg_nodes=nodes, neg_rows=z2, fuel_nodes=nodes, fuel_rows=z2, loss_mode=0, k_em=1.0,
                           p_aux_w=0.0, eta_floor=0.5)
