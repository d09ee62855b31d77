"""Dynamic programming on the ORIGINAL nonlinear plant: the reference optimum (docs/PAPER.md section 5).

Problem (docs/PLANT.md, Scoring): minimum raw fuel over the cycle, every demand met, the SoE inside the
battery's ``soe_limits`` at every step, and the final SoE >= the initial SoE.

* State: SoE on a uniform grid of ``n_soe`` points over ``soe_limits``.
* Controls of step k (:func:`candidate_controls`, SoE-independent): the engine state and the machine
  torque T_e on a grid, the engine torque from the shaft balance T_i = T_dem - k_em T_e.
  - "electric" block (T_i = 0): T_dem >= 0: the pure-electric point T_e = T_dem / k_em exactly;
    T_dem < 0: ``n_brake`` points from the largest regeneration max(T_min, T_dem / k_em) to 0, the
    rest on the friction brake. Engine off, or (engine always on) idling / coupled at T_i = 0 with
    its idle or m_f(w, 0) fuel, following docs/PLANT.md's engine rules.
  - "hybrid" block (engine on and driving, T_dem >= 0): ``n_torque`` points uniformly over
    [max(T_min, (T_dem - T_i,max) / k_em), min(T_max, T_dem / k_em)] plus the engine-only point
    T_e = 0 when it lies inside. Slipping clutch below idle speed as in the plant.
  Engine on without driving (standstill, neutral, gear error) costs fuel and gives nothing: with
  on/off allowed it is dominated by "off" and left out; engine always on, it is the only choice.
* Battery-limited extremes (SoE-dependent, :func:`battery_extremes`): at every SoE node the kernel also
  tries the controls at which the battery's own power limits bind, as the plant would saturate: in a
  braking step the most regeneration the battery accepts at that SoE (P_batt = P_lo(SoE), the rest on
  the friction brake); in a hybrid step the most electric traction it can give (P_batt = P_hi(SoE),
  the engine the rest) and the most charge it accepts (P_batt = P_lo(SoE)). The machine torque is the
  inverse of the machine map at that power (Illinois within the map's own nodes, where P_e(T_e) is
  smooth; the plant's torque rule ``plant._solve_torque``: P_batt stays on the feasible side), its fuel
  the fuel map at the resulting engine torque. Without them a fixed grid falls to the next level below
  the limit and brakes the rest away (issue 9: up to 1.7 % of the fuel on a small pack).
* Cost per step: fuel g = m_f dt. Battery: P_batt = P_e + P_aux, i from Eq. 7, the power bounds of
  ``plant.ScalarPack.power_bounds`` (terminal voltage and SoE window, the same rule as
  ``plant.battery_current_bounds_a``), SoE' = SoE - OCV i dt / E_max, all computed with the same
  formulas and operation order as the plant so that the forward pass and the plant agree bitwise.
* Final-SoE rule: terminal cost 0 for SoE_N >= SoE_0, infeasible (+inf) below.
* Infeasible region: the BOUNDARY-LINE method. For every step the lowest SoE b_k from which the
  final constraint can still be met is computed exactly (b_N = SoE_0; b_k solves
  max_u SoE'(b_k, u) = b_{k+1} by bisection, SoE' is increasing in SoE) together with the cost on the
  line J_k(b_k). The cost-to-go at an SoE between b_k and the first grid node above it is
  interpolated between (b_k, J_k(b_k)) and that node; below b_k it is +inf. No interpolation ever
  mixes a finite and an infinite / penalty cost-to-go.
* Forward pass: from SoE_0, at the ACTUAL SoE, the control minimising fuel + interpolated
  cost-to-go; then the controls are re-simulated on :class:`hev_ems_ros.core.plant.Plant`; that result is
  the reported one (a step with unmet demand makes it infeasible).

Speed: the controls' fuel and battery power are SoE-independent and computed once per step
(numpy); the backward pass over (SoE node, control) is a numba kernel, parallel over SoE nodes
(``cache=True``: ~5 s JIT compile on an empty cache, ~0.3 s to load it afterwards, reported as
``info['compile_s']`` of the first call in a process and kept out of the solve times). NEDC,
2000 SoE points, on/off: ~0.25 s backward, ~1 ms forward on 2 cores (bench/bench_dp.py).
The torque grid adds the kinks of the maps (``map_knots``): at a fixed speed the fuel map is
piecewise linear in T_i and the machine map piecewise smooth in T_e, so a step's optimum often
sits on a map node; with them 11 uniform points are as good as ~100 without.
"""
from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass, replace

import numba
import numpy as np

from ..cycles import Demand
from ..errors import InfeasibleError, UserError
from ..evaluate import evaluate
from ..plant import Controls, torque_tolerance_nm
from ..trace_miss import TraceMiss, find_trace_miss, unmet_beyond
from ..vehicle.maps import interp_scalar
from ..vehicle.model import Vehicle
from .base import StrategyResult
from .battery_kernels import (
    BatteryExtremes,
    battery_extremes,
    compile_once,
    ext_power,
    interp,
    limited_candidates,
    next_soe,
    njit,
    no_extremes,
    power_bounds,
)

DEFAULT_N_SOE = 2000
SOE_NODE_ENERGY_J = 700.0  # the default grid is at least this fine in battery energy (large packs)
MAX_DEFAULT_N_SOE = 12000
DEFAULT_N_TORQUE = 11
DEFAULT_N_BRAKE = 3
SOE_EPS = 1e-12  # the plant's rounding allowance at the SoE window's edge (plant.ScalarPack.step)
FINAL_SOE_RULE = ("terminal cost 0 for SoE_N >= SoE_0, infeasible below; infeasible region by the "
                  "boundary-line method (exact lowest feasible SoE per step, cost-to-go interpolated "
                  "between the boundary point and the first grid node above it)")


# ---------------------------------------------------------------------------------------------
# candidate controls (SoE-independent), vectorised over steps


@dataclass
class ControlTable:
    """Per-step candidate controls, padded to a common width; ``valid`` marks the real ones."""

    valid: np.ndarray  # (N, U) bool
    engine_on: np.ndarray  # (N, U) bool
    engine_torque_nm: np.ndarray  # (N, U)
    motor_torque_nm: np.ndarray  # (N, U)
    brake_torque_nm: np.ndarray  # (N, U)
    fuel_g: np.ndarray  # (N, U) fuel over the step (m_f dt)
    battery_power_w: np.ndarray  # (N, U) P_e + P_aux
    extremes: BatteryExtremes | None = None  # the SoE-dependent battery-limited candidates

    @property
    def counts(self) -> np.ndarray:
        return self.valid.sum(axis=1)

    def compact(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(fuel, power, count) with the valid controls of each step moved to the front."""
        order = np.argsort(~self.valid, axis=1, kind="stable")
        fuel = np.take_along_axis(np.where(self.valid, self.fuel_g, np.inf), order, axis=1)
        power = np.take_along_axis(np.where(self.valid, self.battery_power_w, 0.0), order, axis=1)
        self._order = order
        return np.ascontiguousarray(fuel), np.ascontiguousarray(power), self.counts.astype(np.int64)

    def pick(self, k: np.ndarray, u_compact: np.ndarray) -> Controls:
        """Controls of steps ``k`` at compact indices ``u_compact``."""
        u = self._order[k, u_compact]
        return Controls.from_arrays(self.engine_on[k, u], self.engine_torque_nm[k, u],
                                    self.motor_torque_nm[k, u], self.brake_torque_nm[k, u])


def _linspace_rows(lo: np.ndarray, hi: np.ndarray, n: int) -> np.ndarray:
    f = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    out = lo[:, None] + (hi - lo)[:, None] * f[None, :]
    out[:, -1] = hi  # exact end point
    return out


def _map_knots(vehicle: Vehicle, shaft_torque_nm: np.ndarray) -> np.ndarray:
    """Machine torques (N, K) at which the fuel or machine map has a kink along the control line.

    At a fixed speed the fuel map is piecewise linear in T_i between its torque nodes and the machine
    map piecewise smooth between its own: the optimum of a step often sits on such a node, which a
    uniform grid only approaches to first order. These points are T_e = (T_dem - T_node) / k_em for
    the fuel map's torque nodes and T_e = +-(machine map torque nodes).
    """
    eng, em = vehicle.engine, vehicle.machine
    k_em = em.speed_ratio_to_engine
    fuel_nodes = np.asarray(eng.fuel_map.y, dtype=float)
    fuel_nodes = fuel_nodes[fuel_nodes > 0.0]
    em_nodes = []
    if em.loss_map is not None:
        em_nodes.append(np.asarray(em.loss_map.y, dtype=float))
    else:
        em_nodes += [np.asarray(em.eta_motoring.y, dtype=float), -np.asarray(em.eta_generating.y, dtype=float)]
    em_nodes = np.concatenate(em_nodes) if em_nodes else np.zeros(0)
    em_nodes = em_nodes[em_nodes != 0.0]
    from_fuel = (shaft_torque_nm[:, None] - fuel_nodes[None, :]) / k_em
    em_block = np.broadcast_to(em_nodes[None, :], (shaft_torque_nm.size, em_nodes.size))
    return np.concatenate([from_fuel, em_block], axis=1)



def candidate_controls(vehicle: Vehicle, demand: Demand, engine_onoff: bool = True, n_torque: int = DEFAULT_N_TORQUE,
                       n_brake: int = DEFAULT_N_BRAKE, map_knots: bool = True,
                       extremes: bool = True, miss: TraceMiss | None = None) -> ControlTable:
    """The DP's control grid of every step (see the module docstring); raises InfeasibleError for a
    step without any control that meets the demand within the torque limits. ``extremes``: with the data
    of the SoE-dependent battery-limited candidates (``ControlTable.extremes``). ``miss``: the trace-miss
    steps (``trace_miss.find_trace_miss``, computed here when not given): there the only candidate is the
    rule's (engine at full load, the machine at its limit or, with the extremes, at the battery's limit)."""
    if n_torque < 2 or n_brake < 1:
        raise UserError(f"DP torque grid: n_torque must be >= 2 and n_brake >= 1 (got {n_torque}, {n_brake})")
    eng, em = vehicle.engine, vehicle.machine
    k_em = em.speed_ratio_to_engine
    w = np.asarray(demand.shaft_speed_radps, dtype=float)
    t = np.asarray(demand.shaft_torque_nm, dtype=float)
    gear = np.asarray(demand.gear)
    dt = np.asarray(demand.dt_s, dtype=float)
    n = w.size
    tol = torque_tolerance_nm(t)
    w_idle, w_max = eng.idle_speed_radps, eng.max_speed_radps
    coupled = (w >= w_idle) & (w <= w_max)
    slipping = (w > 0.0) & (w < w_idle) & (gear > 0)
    drives = coupled | slipping
    w_eng = np.where(coupled, w, w_idle)
    ti_max = np.where(drives, eng.max_torque_nm(w_eng), 0.0)
    w_e = k_em * w
    over = w_e > em.max_speed_radps
    te_min = np.where(over, 0.0, em.min_torque_nm(w_e))
    te_max = np.where(over, 0.0, em.max_torque_nm(w_e))
    te_need = t / k_em  # pure electric (or full regeneration)

    # electric block: T_i = 0
    traction = t >= 0.0
    a_lo = np.where(traction, te_need, np.maximum(te_min, te_need))
    a_hi = np.where(traction, te_need, 0.0)
    a_te = _linspace_rows(a_lo, a_hi, n_brake)
    a_valid = np.ones_like(a_te, dtype=bool)
    a_valid[traction, 1:] = False
    a_valid[traction & (te_need > te_max + tol / k_em), :] = False
    a_te = np.where(traction[:, None], np.minimum(a_te, te_max[:, None]), a_te)
    a_on = np.full(a_te.shape, not engine_onoff)
    a_ti = np.zeros_like(a_te)
    a_brake = np.where(traction[:, None], 0.0, np.minimum(t[:, None] - k_em * a_te, 0.0))
    a_fuel = np.where(a_on, eng.fuel_rate_gps(np.broadcast_to(w_eng[:, None], a_te.shape), 0.0), 0.0)

    # hybrid block: engine on and driving, T_dem >= 0
    b_ok = drives & traction
    b_lo = np.maximum(te_min, (t - ti_max) / k_em)
    b_hi = np.minimum(te_max, te_need)
    b_ok &= b_lo <= b_hi + tol / k_em
    b_hi = np.maximum(b_hi, b_lo)
    if miss is None:
        miss = find_trace_miss(vehicle, demand)
    mm = miss.mask
    b_ok = np.where(mm, drives, b_ok)  # trace-miss: engine at full load, machine at its limit (one point)
    b_lo = np.where(mm, te_max, b_lo)
    b_hi = np.where(mm, te_max, b_hi)
    a_valid[mm & ~drives, 0] = True
    knots = _map_knots(vehicle, t) if map_knots else np.zeros((n, 0))
    b_te = np.concatenate([_linspace_rows(b_lo, b_hi, n_torque), np.zeros((n, 1)), knots], axis=1)
    b_valid = np.broadcast_to(b_ok[:, None], b_te.shape).copy()
    inside = (b_te > b_lo[:, None]) & (b_te < b_hi[:, None])  # extra points strictly inside the range
    b_valid[:, n_torque:] &= inside[:, n_torque:]  # (the engine-only point T_e = 0 among them)
    b_valid[mm, 1:] = False
    b_te = np.where(b_valid, b_te, 0.0)
    b_ti = np.clip(t[:, None] - k_em * b_te, 0.0, ti_max[:, None])
    b_on = np.ones_like(b_te, dtype=bool)
    b_brake = np.zeros_like(b_te)
    b_fuel = eng.fuel_rate_gps(np.broadcast_to(w_eng[:, None], b_te.shape), b_ti)

    te = np.concatenate([a_te, b_te], axis=1)
    valid = np.concatenate([a_valid, b_valid], axis=1)
    empty = ~valid.any(axis=1)
    if np.any(empty):
        k = int(np.argmax(empty))
        reach = (ti_max[k] if drives[k] else 0.0) + k_em * te_max[k]
        why = ("the engine cannot drive the shaft here (below idle in neutral, or above its max speed) and "
               if not drives[k] else "")
        raise InfeasibleError(
            f"DP: no control meets the demand at step {k} (t = {float(demand.time_s[k]):g} s): shaft torque "
            f"{t[k]:.2f} N m at {w[k]:.1f} rad/s, {why}engine + machine give at most {reach:.2f} N m "
            f"(engine {ti_max[k]:.2f}, machine {te_max[k]:.2f} x {k_em:g})")
    p_e = em.electric_power_w(np.broadcast_to(w_e[:, None], te.shape), te)
    brake_ok = ~traction & (a_lo < 0.0)
    fuel_brake = eng.fuel_rate_gps(w_eng, 0.0) if not engine_onoff else np.zeros(n)
    ext = battery_extremes(vehicle, t, dt, w_e, w_eng, ti_max, brake_ok, a_lo, np.asarray(fuel_brake, float),
                           b_ok, np.where(mm, 0.0, b_lo), b_hi)
    if not extremes:  # only the trace-miss rule's battery limit (the plant's saturation there)
        ext.kind[~mm] = 0
    return ControlTable(
        valid=valid,
        engine_on=np.concatenate([a_on, b_on], axis=1),
        engine_torque_nm=np.concatenate([a_ti, b_ti], axis=1),
        motor_torque_nm=te,
        brake_torque_nm=np.concatenate([a_brake, b_brake], axis=1),
        fuel_g=np.concatenate([a_fuel, b_fuel], axis=1) * dt[:, None],
        battery_power_w=p_e + vehicle.accessory_power_w,
        extremes=ext,
    )



# ---------------------------------------------------------------------------------------------
# numba kernels of the DP (the battery rules and the battery-limited candidates: battery_kernels.py)


@njit(inline="always")
def grid_position(s, lo, ds, n):
    """(node j, fraction f) of SoE s on the grid lo + i ds, i < n: s between nodes j and j + 1, j in [0, n - 2]."""
    x = (s - lo) / ds
    j = int(x)
    j = min(j, n - 2)
    j = max(j, 0)
    return j, x - j


@njit(inline="always")
def node_interp(values, j, f):
    """Linear interpolation of ``values`` (one per grid node) at ``grid_position``'s (j, f)."""
    return values[j] + (values[j + 1] - values[j]) * f


@njit(inline="always")
def _ctg(j_next, m_next, b_next, jb_next, lo, ds, s):
    """Cost-to-go at SoE s: linear on the grid, between (b, J(b)) and node m below node m, inf below b."""
    if s < b_next - 1e-12:
        return np.inf
    s = max(s, b_next)
    j, f = grid_position(s, lo, ds, j_next.size)
    if j >= m_next:
        return node_interp(j_next, j, f)
    # j = m - 1: between the boundary point and the first feasible node
    s_m = lo + m_next * ds
    if s_m <= b_next:
        return j_next[m_next]
    f = (s - b_next) / (s_m - b_next)
    return jb_next + (j_next[m_next] - jb_next) * f


@njit(inline="always")
def _best_at(soe, fuel, power, cnt, dt, tab_soc, tab_ocv, tab_rd, tab_rc, v_min, v_max, lo, hi, e_max,
             j_next, m_next, b_next, jb_next, ds, ext, k):
    """(best cost, best control index, max next SoE over the feasible controls, T_e and fuel of the best
    when it is a battery-limited extreme) at one SoE. Extremes have the indices cnt and cnt + 1."""
    ocv = interp(tab_soc, tab_ocv, soe)
    r_d = interp(tab_soc, tab_rd, soe)
    r_c = interp(tab_soc, tab_rc, soe)
    p_lo, p_hi = power_bounds(ocv, r_d, r_c, soe, dt, v_min, v_max, lo, hi, e_max)
    best = np.inf
    arg = -1
    smax = -np.inf
    for u in range(cnt):
        p = power[u]
        if p > p_hi or p < p_lo:
            continue
        s2 = next_soe(ocv, r_d, r_c, soe, p, dt, lo, hi, e_max)
        smax = max(smax, s2)
        c = fuel[u] + _ctg(j_next, m_next, b_next, jb_next, lo, ds, s2)
        if c < best:
            best = c
            arg = u
    p1, f1, t1, p2, f2, t2 = limited_candidates(ext, k, p_lo, p_hi)
    te_x = np.nan
    fuel_x = np.nan
    for e in range(2):
        p = p1 if e == 0 else p2
        if not (p_lo <= p <= p_hi):  # (NaN: absent)
            continue
        s2 = next_soe(ocv, r_d, r_c, soe, p, dt, lo, hi, e_max)
        smax = max(smax, s2)
        f = f1 if e == 0 else f2
        c = f + _ctg(j_next, m_next, b_next, jb_next, lo, ds, s2)
        if c < best:
            best = c
            arg = cnt + e
            te_x = t1 if e == 0 else t2
            fuel_x = f
    return best, arg, smax, te_x, fuel_x


@njit(parallel=True)
def _backward_step(fuel, power, cnt, dt, grid_ocv, grid_rd, grid_rc, tab_soc, tab_ocv, tab_rd, tab_rc,
                   v_min, v_max, lo, hi, e_max, j_next, m_next, b_next, jb_next, ds, j_out, smax_out, ext, k):
    n = j_out.size
    for j in numba.prange(n):
        soe = lo + j * ds
        ocv = grid_ocv[j]
        r_d = grid_rd[j]
        r_c = grid_rc[j]
        p_lo, p_hi = power_bounds(ocv, r_d, r_c, soe, dt, v_min, v_max, lo, hi, e_max)
        best = np.inf
        smax = -np.inf
        ocv2 = ocv * ocv
        four_rd = 4.0 * r_d
        four_rc = 4.0 * r_c
        gain = 2.0 * ocv * dt / e_max
        for u in range(cnt):
            p = power[u]
            if p > p_hi or p < p_lo:
                continue
            # next_soe rearranged (one division; equal to it within rounding, the forward pass uses it exactly)
            s2 = soe - p * gain / (ocv + math.sqrt(max(ocv2 - (four_rd if p > 0 else four_rc) * p, 0.0)))
            if lo - 1e-12 <= s2 <= hi + 1e-12:
                s2 = min(max(s2, lo), hi)
            smax = max(smax, s2)
            if s2 < b_next - 1e-12:
                continue
            c = fuel[u] + _ctg(j_next, m_next, b_next, jb_next, lo, ds, s2)
            best = min(best, c)
        if ext[0][k] != 0:
            p1, f1, _, p2, f2, _ = limited_candidates(ext, k, p_lo, p_hi)
            for e in range(2):
                p = p1 if e == 0 else p2
                if not (p_lo <= p <= p_hi):
                    continue
                s2 = next_soe(ocv, r_d, r_c, soe, p, dt, lo, hi, e_max)
                smax = max(smax, s2)
                if s2 < b_next - 1e-12:
                    continue
                best = min(best, (f1 if e == 0 else f2) + _ctg(j_next, m_next, b_next, jb_next, lo, ds, s2))
        j_out[j] = best
        smax_out[j] = smax


@njit
def _boundary(s_a, s_b, target, fuel, power, cnt, dt, tab_soc, tab_ocv, tab_rd, tab_rc, v_min, v_max, lo, hi,
              e_max, j_next, m_next, b_next, jb_next, ds, ext, k):
    """Lowest SoE in [s_a, s_b] whose best reachable next SoE is >= target (bisection), and its cost."""
    for _ in range(200):
        mid = 0.5 * (s_a + s_b)
        if mid <= s_a or mid >= s_b:
            break
        smax = _best_at(mid, fuel, power, cnt, dt, tab_soc, tab_ocv, tab_rd, tab_rc, v_min, v_max, lo, hi,
                        e_max, j_next, m_next, b_next, jb_next, ds, ext, k)[2]
        if smax >= target:
            s_b = mid
        else:
            s_a = mid
    cost = _best_at(s_b, fuel, power, cnt, dt, tab_soc, tab_ocv, tab_rd, tab_rc, v_min, v_max, lo, hi,
                    e_max, j_next, m_next, b_next, jb_next, ds, ext, k)[0]
    return s_b, cost


@njit
def _forward(soe0, fuel, power, cnt, dt, tab_soc, tab_ocv, tab_rd, tab_rc, v_min, v_max, lo, hi, e_max,
             j_all, m_all, b_all, jb_all, ds, u_out, soe_out, ext, te_out, fuel_out):
    """From soe0, the control minimising fuel + cost-to-go at the actual SoE, step by step.
    Extremes (u_out >= cnt): their machine torque and fuel in te_out / fuel_out."""
    soe = soe0
    n_steps = cnt.size
    for k in range(n_steps):
        _, arg, _, te_x, fuel_x = _best_at(soe, fuel[k], power[k], cnt[k], dt[k], tab_soc, tab_ocv, tab_rd, tab_rc,
                                           v_min, v_max, lo, hi, e_max, j_all[k + 1], m_all[k + 1], b_all[k + 1],
                                           jb_all[k + 1], ds, ext, k)
        if arg < 0:
            return k
        u_out[k] = arg
        ocv = interp(tab_soc, tab_ocv, soe)
        r_d = interp(tab_soc, tab_rd, soe)
        r_c = interp(tab_soc, tab_rc, soe)
        if arg < cnt[k]:
            p = power[k, arg]
            fuel_out[k] = fuel[k, arg]
        else:
            p = ext_power(ext, k, te_x)
            te_out[k] = te_x
            fuel_out[k] = fuel_x
        soe = next_soe(ocv, r_d, r_c, soe, p, dt[k], lo, hi, e_max)
        soe_out[k] = soe
    return -1


# ---------------------------------------------------------------------------------------------


def soe_grid(bat, n_soe: int) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple]:
    """The DP's SoE grid over the battery's window (step, nodes, OCV / R_dis / R_chg at the nodes) and the
    battery arguments of the kernels (scalar tables, voltage limits, window, energy), for every DP variant."""
    lo, hi = (float(v) for v in bat.soe_limits)
    soc_l, ocv_l, rd_l, rc_l = bat.scalar_tables()
    tab_soc, tab_ocv, tab_rd, tab_rc = (np.asarray(v, dtype=float) for v in (soc_l, ocv_l, rd_l, rc_l))
    v_min, v_max, e_max = float(bat.voltage_min_v), float(bat.voltage_max_v), float(bat.energy_j)
    ds = (hi - lo) / (n_soe - 1)
    grid = lo + np.arange(n_soe) * ds
    grid_ocv = np.array([interp_scalar(soc_l, ocv_l, s) for s in grid])
    grid_rd = np.array([interp_scalar(soc_l, rd_l, s) for s in grid])
    grid_rc = np.array([interp_scalar(soc_l, rc_l, s) for s in grid])
    return ds, grid, grid_ocv, grid_rd, grid_rc, (tab_soc, tab_ocv, tab_rd, tab_rc, v_min, v_max, lo, hi, e_max)


def _progress_bar(progress, total: int):
    if progress is False:
        return None
    if progress is None and not (hasattr(sys.stderr, "isatty") and sys.stderr.isatty()):
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return None
    return tqdm(total=total, desc="DP backward", unit="step", file=sys.stderr, delay=1.0, leave=False)


@compile_once
def warm_up() -> None:
    """Compile (or load from the cache) the kernels on a 2-step toy problem (once per process: returns the
    seconds spent, 0 afterwards)."""
    f64 = np.float64
    tab = np.array([0.0, 1.0])
    fuel = np.zeros((1, 2))
    power = np.zeros((1, 2))
    cnt = np.array([1], dtype=np.int64)
    dt = np.ones(1)
    jn = np.zeros(3)
    out, smax = np.zeros(3), np.zeros(3)
    ext = no_extremes(1).args()
    _backward_step(fuel[0], power[0], 1, f64(1.0), np.ones(3), np.ones(3), np.ones(3), tab, tab + 1, tab + 1,
                   tab + 1, f64(0.0), f64(10.0), f64(0.0), f64(1.0), f64(1.0), jn, 0, f64(0.0), f64(0.0), f64(0.5),
                   out, smax, ext, 0)
    _boundary(f64(0.0), f64(1.0), f64(0.5), fuel[0], power[0], 1, f64(1.0), tab, tab + 1, tab + 1, tab + 1,
              f64(0.0), f64(10.0), f64(0.0), f64(1.0), f64(1.0), jn, 0, f64(0.0), f64(0.0), f64(0.5), ext, 0)
    _forward(f64(0.5), fuel, power, cnt, dt, tab, tab + 1, tab + 1, tab + 1, f64(0.0), f64(10.0), f64(0.0), f64(1.0),
             f64(1.0), np.zeros((2, 3)), np.zeros(2, dtype=np.int64), np.zeros(2), np.zeros(2), f64(0.5),
             np.zeros(1, dtype=np.int64), np.zeros(1), ext, np.zeros(1), np.zeros(1))


DP_MEMORY_SHARE = 0.8  # the cost-to-go table may take this share of the memory available when the DP starts


def available_memory_bytes() -> int | None:
    """Memory available to a new allocation now: MemAvailable of /proc/meminfo (Linux), else the free
    physical pages (sysconf); None where neither is known."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_table_memory(n_steps: int, n_states: int, n_soe: int, remedy: str) -> None:
    """UserError, before anything is allocated, when the DP's cost-to-go table ((n_steps + 1) x n_states x
    n_soe float64) would take more than DP_MEMORY_SHARE of the memory available now (a long or finely
    sampled trip would otherwise end in a MemoryError or the OOM killer halfway through)."""
    need = 8 * (n_steps + 1) * n_states * n_soe
    avail = available_memory_bytes()
    if avail is None or need <= DP_MEMORY_SHARE * avail:
        return
    raise UserError(f"DP: its cost-to-go table needs {need / 2**30:.1f} GiB ({n_steps} steps x {n_states} engine "
                    f"state(s) x {n_soe} SoE points x 8 bytes), more than {DP_MEMORY_SHARE:.0%} of the "
                    f"{avail / 2**30:.1f} GiB available now; {remedy}")


def default_n_soe(vehicle: Vehicle) -> int:
    """The default SoE grid: DEFAULT_N_SOE points, more for a large pack so that one node is at most
    SOE_NODE_ENERGY_J of battery energy (capped at MAX_DEFAULT_N_SOE). With a fixed 2000 points a 4.8 kWh
    pack's DP was 0.1 % above the map-exact ECMS on ARTEMIS urban (grid error), 0.06 % at 1 kJ per node,
    0.014 % at 0.7 kJ."""
    lo, hi = vehicle.battery.soe_limits
    by_energy = math.ceil((hi - lo) * vehicle.battery.energy_j / SOE_NODE_ENERGY_J)
    return int(min(max(DEFAULT_N_SOE, by_energy), MAX_DEFAULT_N_SOE))


def solve_dp(vehicle: Vehicle, demand: Demand, soe0: float = 0.5, engine_onoff: bool = True, n_soe: int | None = None,
             n_torque: int = DEFAULT_N_TORQUE, n_brake: int = DEFAULT_N_BRAKE, map_knots: bool = True,
             progress=None, battery_extremes: bool = True) -> StrategyResult:
    """Minimum-fuel controls for ``demand`` with SoE_N >= SoE_0 (module docstring), re-simulated on the plant.

    ``battery_extremes=False`` leaves out the SoE-dependent battery-limited candidates (the DP before
    issue 9; for comparisons only: it is not the plant's optimum where the battery limits bind).

    ``info``: grid sizes, ``dp_cost_g`` (the DP's own fuel estimate), ``fuel_g`` and ``soe_final`` (plant),
    ``backward_s`` / ``forward_s`` / ``compile_s``, ``final_soe_rule``, ``lowest_feasible_soe0``.
    Raises InfeasibleError (step, time and the binding limit) when no feasible path exists.
    """
    n_soe = default_n_soe(vehicle) if n_soe is None else n_soe
    if n_soe < 3:
        raise UserError(f"DP: n_soe must be >= 3 (got {n_soe})")
    bat = vehicle.battery
    lo, hi = (float(v) for v in bat.soe_limits)
    if not lo <= soe0 <= hi:
        raise UserError(f"DP: initial SoE {soe0} outside the battery's soe_limits [{lo}, {hi}]")
    compile_s = warm_up()
    start = vehicle.engine.start
    if start is not None and engine_onoff:  # start cost and min times: the engine state joins the state
        from .dp_engine import solve_dp_engine_states

        return solve_dp_engine_states(vehicle, demand, soe0, n_soe, n_torque, n_brake, map_knots, progress,
                                      compile_s, battery_extremes)
    check_table_memory(demand.steps, 1, n_soe, "give fewer SoE points (`--dp-soe-points`) or split the trip")
    t_start = time.process_time()
    w_start = time.perf_counter()  # cpu_s is wall time of the solve (the paper's "CPU s"); cpu_process_s in info
    miss = find_trace_miss(vehicle, demand, soe0)
    table = candidate_controls(vehicle, demand, engine_onoff, n_torque, n_brake, map_knots, battery_extremes, miss)
    fuel, power, cnt = table.compact()
    ext = (table.extremes or no_extremes(cnt.size)).args()
    dt = np.ascontiguousarray(demand.dt_s, dtype=float)
    if start is not None and dt.size:  # engine always on: one start, at step 0 (PLANT.md, Engine starts)
        _add_first_start(vehicle, demand, table, fuel, power, start, float(dt[0]))
        if table.extremes is not None:  # (their battery power has no cranking power: none at the start step)
            table.extremes.kind[0] = 0
    n_steps = cnt.size
    ds, grid, grid_ocv, grid_rd, grid_rc, battery_args = soe_grid(bat, n_soe)

    j_all = np.empty((n_steps + 1, n_soe))
    m_all = np.empty(n_steps + 1, dtype=np.int64)
    b_all = np.empty(n_steps + 1)
    jb_all = np.empty(n_steps + 1)
    # terminal: 0 for SoE >= SoE_0, infeasible below
    b_all[n_steps] = soe0
    m_all[n_steps] = _first_node_at_or_above(soe0, lo, ds, n_soe)
    j_all[n_steps] = np.where(np.arange(n_soe) >= m_all[n_steps], 0.0, np.inf)
    jb_all[n_steps] = 0.0
    smax = np.empty(n_soe)
    bar = _progress_bar(progress, n_steps)
    for k in range(n_steps - 1, -1, -1):
        jn, mn, bn, jbn = j_all[k + 1], int(m_all[k + 1]), float(b_all[k + 1]), float(jb_all[k + 1])
        _backward_step(fuel[k], power[k], int(cnt[k]), float(dt[k]), grid_ocv, grid_rd, grid_rc, *battery_args,
                       jn, mn, bn, jbn, ds, j_all[k], smax, ext, k)
        ok = smax >= bn - SOE_EPS
        if not ok.any():
            raise _no_path_error(vehicle, demand, table, k, bn, soe0, lo, hi)
        first = int(np.argmax(ok))
        if first == 0:
            b_k, jb_k = lo, float(j_all[k, 0])
        else:
            b_k, jb_k = _boundary(float(grid[first - 1]), float(grid[first]), bn - SOE_EPS, fuel[k], power[k],
                                  int(cnt[k]), float(dt[k]), *battery_args, jn, mn, bn, jbn, ds, ext, k)
        m_all[k] = first
        b_all[k] = b_k
        jb_all[k] = jb_k
        j_all[k, :first] = np.inf
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    backward_s = time.perf_counter() - w_start

    w_fwd = time.perf_counter()
    if soe0 < b_all[0] - SOE_EPS:
        raise InfeasibleError(
            f"DP: the final SoE >= initial SoE {soe0:.4f} cannot be reached: the lowest initial SoE from which "
            f"it can is {b_all[0]:.4f} (the cycle needs more charge than the engine and regeneration can put in "
            f"within the battery's limits)")
    u_idx = np.zeros(n_steps, dtype=np.int64)
    soe_dp = np.zeros(n_steps)
    te_x, fuel_x = np.full(n_steps, np.nan), np.zeros(n_steps)
    bad = _forward(float(soe0), fuel, power, cnt, dt, *battery_args, j_all, m_all, b_all, jb_all, ds, u_idx, soe_dp,
                   ext, te_x, fuel_x)
    if bad >= 0:  # pragma: no cover - the boundary line guarantees a feasible control
        raise InfeasibleError(f"DP forward pass: no feasible control at step {bad} "
                              f"(t = {float(demand.time_s[bad]):g} s)")
    controls, n_extreme = controls_from_indices(table, u_idx, cnt, te_x, engine_onoff)
    dp_cost_g = float(np.sum(fuel_x))
    forward_s = time.perf_counter() - w_fwd
    cpu_s = time.perf_counter() - w_start
    cpu_process_s = time.process_time() - t_start

    info = plant_checked_info(vehicle, demand, controls, soe0, soe_dp, miss)
    info.update({
        "n_soe": int(n_soe), "n_torque": int(n_torque), "n_brake": int(n_brake), "map_knots": bool(map_knots),
        "controls_per_step_max": int(cnt.max()), "controls_per_step_mean": float(cnt.mean()),
        "battery_extremes": bool(battery_extremes), "battery_limited_steps": n_extreme,
        "dp_cost_g": dp_cost_g, "lowest_feasible_soe0": float(b_all[0]),
        "backward_s": backward_s, "forward_s": forward_s, "compile_s": compile_s, "cpu_process_s": cpu_process_s,
        "final_soe_rule": FINAL_SOE_RULE,
    })
    return StrategyResult(method="dp", controls=controls, cpu_s=cpu_s, engine_onoff=engine_onoff, info=info)


def plant_checked_info(vehicle: Vehicle, demand, controls: Controls, soe0: float, soe_dp: np.ndarray,
                       miss: TraceMiss) -> dict:
    """The DP's controls on the plant (every DP variant): InfeasibleError where the plant cannot meet the
    demand beyond the trace-miss steps ``miss``, else the plant's figures for ``info`` and how far the DP's
    own SoE is from the plant's."""
    score, result = evaluate(vehicle, demand, controls, soe0)
    if unmet_beyond(result.demand_met, miss):
        k = int(np.argmax(~result.demand_met & ~miss.mask))
        raise InfeasibleError(f"DP: the plant could not meet the demand at step {k} "
                              f"(t = {float(demand.time_s[k]):g} s), unmet {result.unmet_torque_nm[k]:.3g} N m")
    n_steps = result.soe.size
    return {"fuel_g": score.fuel_g, "fuel_l_per_100km": score.fuel_l_per_100km, "soe_final": score.soe_final,
            "soe_min": score.soe_min, "soe_max": score.soe_max,
            "dp_plant_soe_mismatch": float(np.max(np.abs(result.soe - soe_dp))) if n_steps else 0.0,
            "plant_flags_any": int(np.bitwise_or.reduce(result.flags)) if n_steps else 0,
            **miss.summary()}


def _add_first_start(vehicle: Vehicle, demand, table: ControlTable, fuel: np.ndarray, power: np.ndarray, start,
                     dt0: float) -> None:
    """Engine always on with a start model: step 0 is a start; its fuel and cranking power (P_e + (P_aux +
    P_start), the plant's operation order) go into the compacted step-0 controls, in place."""
    em = vehicle.machine
    w_e = em.speed_ratio_to_engine * float(demand.shaft_speed_radps[0])
    te = np.take_along_axis(table.motor_torque_nm[:1], table._order[:1], axis=1)[0]
    valid = np.take_along_axis(table.valid[:1], table._order[:1], axis=1)[0]
    p_e = em.electric_power_w(np.full(te.shape, w_e), te)
    power[0] = np.where(valid, p_e + (vehicle.accessory_power_w + start.electric_energy_j / dt0), 0.0)
    fuel[0] = np.where(valid, fuel[0] + start.fuel_g, np.inf)


def apply_extremes(controls: Controls, ext: BatteryExtremes, extreme: np.ndarray, te_x: np.ndarray,
                   engine_on: np.ndarray | bool) -> int:
    """Put the forward pass's battery-limited extremes (steps ``extreme``) into ``controls`` from their machine
    torque ``te_x``, in place: braking, the rest on the friction brake, the engine state ``engine_on`` (off,
    or idling); hybrid, the engine on giving the rest. Returns the number of such steps."""
    k = np.flatnonzero(extreme)
    if not k.size:
        return 0
    te = te_x[k]
    t = ext.t_dem[k]
    hybrid = ext.kind[k] == 2
    controls.motor_torque_nm[k] = te
    controls.engine_on[k] = np.where(hybrid, True, np.broadcast_to(engine_on, extreme.shape)[k])
    controls.engine_torque_nm[k] = np.where(hybrid, np.clip(t - ext.k_em * te, 0.0, ext.ti_max[k]), 0.0)
    controls.brake_torque_nm[k] = np.where(hybrid, 0.0, np.minimum(t - ext.k_em * te, 0.0))
    return int(k.size)


def controls_from_indices(table: ControlTable, u_idx: np.ndarray, cnt: np.ndarray, te_x: np.ndarray,
                          engine_onoff: bool) -> tuple[Controls, int]:
    """The controls of compact indices ``u_idx`` of a compacted ``table`` (the forward pass's, or the ecms
    method's): table candidates, and the battery-limited extremes (index >= cnt) from their machine torque
    ``te_x``. Also returns the number of extreme steps."""
    controls = table.pick(np.arange(u_idx.size), np.minimum(u_idx, cnt - 1))
    if table.extremes is None:
        return controls, 0
    return controls, apply_extremes(controls, table.extremes, u_idx >= cnt, te_x, not engine_onoff)


def with_extra_power(ext: BatteryExtremes, machine, extra_w: float) -> BatteryExtremes:
    """The extremes of the same segments with ``extra_w`` more battery power at every point (an engine start's
    cranking power: P_e + (P_aux + P_start), the plant's operation order)."""
    aux = ext.p_aux_w + extra_w
    inside = np.arange(ext.seg_t.shape[1])[None, :] < ext.seg_n[:, None]
    p_e = machine.electric_power_w(np.broadcast_to(ext.w_e[:, None], ext.seg_t.shape), ext.seg_t)
    return replace(ext, seg_p=np.ascontiguousarray(np.where(inside, p_e + aux, np.inf)), p_aux_w=aux)


def _first_node_at_or_above(s: float, lo: float, ds: float, n: int) -> int:
    m = max(math.ceil((s - lo) / ds - 1e-9), 0)
    while m > 0 and lo + (m - 1) * ds >= s:
        m -= 1
    while m < n and lo + m * ds < s:
        m += 1
    return min(m, n - 1)


def _no_path_error(vehicle: Vehicle, demand: Demand, table: ControlTable, k: int, b_next: float, soe0: float, lo: float,
                   hi: float) -> InfeasibleError:
    bat = vehicle.battery
    p = table.battery_power_w[k][table.valid[k]]
    p_max = bat.power_limits_w(hi)[1]
    t = float(demand.time_s[k])
    if p.min() > p_max and not np.any(table.engine_on[k][table.valid[k]]):
        why = (f"every control needs at least {p.min():.0f} W from the battery, beyond its discharge "
               f"limit {p_max:.0f} W (the engine cannot help here)")
    else:
        why = (f"from no SoE in [{lo}, {hi}] can the SoE reach {b_next:.4f} at the next step, needed for a "
               f"final SoE >= {soe0:.4f} (battery power range of the controls {p.min():.0f} .. {p.max():.0f} W)")
    return InfeasibleError(f"DP: no feasible path at step {k} (t = {t:g} s): {why}")


def grid_study(vehicle: Vehicle, demand: Demand, grids=(500, 1000, 2000, 4000), soe0: float = 0.5,
               engine_onoff: bool = True,
               n_torque: int = DEFAULT_N_TORQUE, n_brake: int = DEFAULT_N_BRAKE, progress=False) -> list[dict]:
    """DP at several SoE grid sizes: fuel (plant), DP cost, final SoE, CPU time and the change in fuel
    relative to the previous grid (``change_pct``), for the ``--grid`` option of ``hev-ems solve``.
    ``progress`` true: a tqdm bar over the grid sizes on stderr."""
    rows: list[dict] = []
    prev = None
    bar = None
    if progress:  # one bar over the grid sizes (the per-solve DP bar stays off under it)
        from tqdm import tqdm

        bar = tqdm(total=len(grids), desc="DP grid study", unit="grid", file=sys.stderr, leave=False)
        progress = False
    for n in grids:
        if bar is not None:
            bar.set_postfix_str(f"n_soe={int(n)}")
        r = solve_dp(vehicle, demand, soe0=soe0, engine_onoff=engine_onoff, n_soe=int(n), n_torque=n_torque,
                     n_brake=n_brake, progress=progress)
        fuel = r.info["fuel_g"]
        rows.append({
            "n_soe": int(n), "n_torque": int(n_torque), "fuel_g": fuel, "fuel_l_per_100km": r.info["fuel_l_per_100km"],
            "dp_cost_g": r.info["dp_cost_g"], "soe_final": r.info["soe_final"], "cpu_s": r.cpu_s,
            "backward_s": r.info["backward_s"],
            "change_pct": None if prev is None else 100.0 * (fuel - prev) / prev,
        })
        prev = fuel
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return rows
