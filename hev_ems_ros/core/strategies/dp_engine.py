"""DP with the engine state: start cost and min on/off times (PLANT.md, Engine starts).

The same problem, grids, battery rules and boundary-line method as ``dp.py`` (read its docstring
first), with the state extended by the engine's state (Nuesch et al., Energies 7(2) 2014: DP over
the discrete engine state):

* Engine state: off or on, and the steps r of the current run, capped at the min time: off_1 ..
  off_{n_off}, on_1 .. on_{n_on} with n_off = ceil(min_off_s / dt), n_on = ceil(min_on_s / dt) (at
  least 1). The engine is off before step 0 and that off-run is exempt: the initial state is
  off_{n_off}. The terminal cost does not depend on the engine state (the last run is exempt).
* Transitions of a step: off_r -> off_{min(r+1, n_off)} with an engine-off control; off_{n_off} ->
  on_1 with an engine-on control: a start, its ``fuel_g`` added to the cost and its cranking power
  ``electric_energy_j / dt`` to the battery power of the step (P_e + (P_aux + P_start), the plant's
  operation order); on_r -> on_{min(r+1, n_on)} with an engine-on control; on_{n_on} -> off_1.
* Controls: engine off: the electric block of ``dp.candidate_controls``. Engine on: its hybrid block
  and, new here, the electric block with the engine on and idling (T_i = 0, idle or m_f(w, 0) fuel):
  with min times an engine may have to keep running through a stop or a braking phase.
* Battery-limited extremes (dp.py's docstring) per transition and SoE node, as in ``dp.py``: engine off,
  the most regeneration the battery accepts (the rest on the friction brake); engine on, the same with
  the engine idling, and in traction the most electric traction / the most charge the battery takes with
  the engine giving the rest; starting, those of "engine on" with the start's cranking power added to the
  battery power (``dp.with_extra_power``). Trace-miss steps (``trace_miss.py``) have the rule's one
  candidate, as in ``dp.py``.
* Backward step per SoE node: the next SoE of each control is computed once and the cost-to-go of
  every next engine state interpolated at it; each state takes the best of its allowed transitions.
  Every engine state has its own boundary line (lowest SoE from which the final constraint can be
  met from that state) and cost on it; a state from which no SoE is feasible gets +inf everywhere.
* Forward pass from (SoE_0, off_{n_off}) at the actual SoE, then the plant re-simulation, as in dp.py.
"""
from __future__ import annotations

import math
import time
from dataclasses import replace

import numba
import numpy as np

from ..errors import InfeasibleError, UserError
from ..plant import Controls
from ..trace_miss import find_trace_miss
from ..vehicle.model import Vehicle
from .base import StrategyResult
from .battery_kernels import (
    compile_once,
    ext_power,
    interp,
    limited_candidates,
    next_soe,
    njit,
    no_extremes,
    power_bounds,
)
from .dp import (
    FINAL_SOE_RULE,
    SOE_EPS,
    _ctg,
    _first_node_at_or_above,
    _progress_bar,
    apply_extremes,
    candidate_controls,
    check_table_memory,
    grid_position,
    node_interp,
    plant_checked_info,
    soe_grid,
    with_extra_power,
)

MODE_OFF, MODE_ON, MODE_START = 0, 1, 2
UNIFORM_DT_TOLERANCE_S = 1e-6


def run_steps(min_time_s: float, dt_s: float) -> int:
    """Steps a run must last to reach ``min_time_s`` at step ``dt_s`` (at least 1)."""
    return max(1, math.ceil(min_time_s / dt_s - 1e-9))


def _compact(valid: np.ndarray, *arrays: np.ndarray, fill: tuple[float, ...]):
    """(order, count, arrays with the valid entries of each row moved to the front)."""
    order = np.argsort(~valid, axis=1, kind="stable")
    out = [np.ascontiguousarray(np.take_along_axis(np.where(valid, a, f), order, axis=1))
           for a, f in zip(arrays, fill, strict=True)]
    return order, valid.sum(axis=1).astype(np.int64), out


# ---------------------------------------------------------------------------------------------
# numba kernels


@njit(inline="always")
def _offer(v, slot, e, fuel, s2, j_next, m_next, b_next, jb_next, lo, ds):
    """v[slot] = min(v[slot], fuel + cost-to-go of engine state e at SoE s2)."""
    if s2 < b_next[e] - 1e-12:
        return
    c = fuel + _ctg(j_next[e], m_next[e], b_next[e], jb_next[e], lo, ds, s2)
    if c < v[slot]:
        v[slot] = c


@njit(inline="always")
def _offer_run(v, e_a, e_b, fuel, s2, j_next, m_next, b_next, jb_next, lo, ds):
    """``_offer`` into the engine states e_a .. e_b - 1 (slot e each) of one control: the grid position
    of s2 is computed once for all of them (``_ctg``'s own ``grid_position`` and ``node_interp``; a state
    whose boundary line is above s2, or node m above s2's node, takes ``_offer``'s own path)."""
    j, f = grid_position(s2, lo, ds, j_next.shape[1])
    for e in range(e_a, e_b):
        if s2 < b_next[e] or j < m_next[e]:  # at or below the boundary line, or between it and node m
            _offer(v, e, e, fuel, s2, j_next, m_next, b_next, jb_next, lo, ds)
            continue
        c = fuel + node_interp(j_next[e], j, f)
        if c < v[e]:
            v[e] = c


@njit(parallel=True)
def _backward_states(fo, po, co, fn, pn, pns, cn, start_fuel, dt, grid_ocv, grid_rd, grid_rc, v_min, v_max, lo, hi,
                     e_max, n_off, n_on, j_next, m_next, b_next, jb_next, ds, j_out, scratch, x_off, x_on, x_start,
                     k):
    """One backward step over (SoE node, engine state). ``x_off`` / ``x_on`` / ``x_start``: the battery-limited
    extremes (dp.BatteryExtremes) of the engine-off, engine-on and starting transitions."""
    n = j_out.shape[1]
    n_st = n_off + n_on
    t_on_lo = 1 if n_on > 1 else 0
    any_x = x_off[0][k] != 0 or x_on[0][k] != 0
    for j in numba.prange(n):
        soe = lo + j * ds
        ocv = grid_ocv[j]
        r_d = grid_rd[j]
        r_c = grid_rc[j]
        p_lo, p_hi = power_bounds(ocv, r_d, r_c, soe, dt, v_min, v_max, lo, hi, e_max)
        v = scratch[j]
        for t in range(n_st + 1):
            v[t] = np.inf
        ocv2 = ocv * ocv
        four_rd = 4.0 * r_d
        four_rc = 4.0 * r_c
        gain = 2.0 * ocv * dt / e_max
        for u in range(co):  # engine off -> off states
            p = po[u]
            if p > p_hi or p < p_lo:
                continue
            s2 = soe - p * gain / (ocv + math.sqrt(max(ocv2 - (four_rd if p > 0 else four_rc) * p, 0.0)))
            if lo - 1e-12 <= s2 <= hi + 1e-12:
                s2 = min(max(s2, lo), hi)
            _offer_run(v, 0, n_off, fo[u], s2, j_next, m_next, b_next, jb_next, lo, ds)
        for u in range(cn):  # engine on: staying on, and starting (with the cranking power)
            p = pn[u]
            if not (p > p_hi or p < p_lo):
                s2 = soe - p * gain / (ocv + math.sqrt(max(ocv2 - (four_rd if p > 0 else four_rc) * p, 0.0)))
                if lo - 1e-12 <= s2 <= hi + 1e-12:
                    s2 = min(max(s2, lo), hi)
                _offer_run(v, n_off + t_on_lo, n_st, fn[u], s2, j_next, m_next, b_next, jb_next, lo, ds)
            p = pns[u]
            if not (p > p_hi or p < p_lo):
                s2 = soe - p * gain / (ocv + math.sqrt(max(ocv2 - (four_rd if p > 0 else four_rc) * p, 0.0)))
                if lo - 1e-12 <= s2 <= hi + 1e-12:
                    s2 = min(max(s2, lo), hi)
                _offer(v, n_st, n_off, fn[u] + start_fuel, s2, j_next, m_next, b_next, jb_next, lo, ds)
        if any_x:  # the battery-limited extremes at this SoE (bk.extremes), per transition kind
            for kind in range(3):
                x = x_off if kind == 0 else (x_on if kind == 1 else x_start)
                if x[0][k] == 0:
                    continue
                p1, f1, _, p2, f2, _ = limited_candidates(x, k, p_lo, p_hi)
                for q in range(2):
                    p = p1 if q == 0 else p2
                    if not (p_lo <= p <= p_hi):  # (NaN: absent)
                        continue
                    s2 = next_soe(ocv, r_d, r_c, soe, p, dt, lo, hi, e_max)
                    f = f1 if q == 0 else f2
                    if kind == 0:
                        for t in range(n_off):
                            _offer(v, t, t, f, s2, j_next, m_next, b_next, jb_next, lo, ds)
                    elif kind == 1:
                        for t in range(t_on_lo, n_on):
                            _offer(v, n_off + t, n_off + t, f, s2, j_next, m_next, b_next, jb_next, lo, ds)
                    else:
                        _offer(v, n_st, n_off, f + start_fuel, s2, j_next, m_next, b_next, jb_next, lo, ds)
        for r in range(n_off):  # off_{r+1}: stay off, or start from off_{n_off}
            best = v[min(r + 1, n_off - 1)]
            if r == n_off - 1 and v[n_st] < best:
                best = v[n_st]
            j_out[r, j] = best
        for r in range(n_on):  # on_{r+1}: stay on, or stop from on_{n_on}
            best = v[n_off + min(r + 1, n_on - 1)]
            if r == n_on - 1 and v[0] < best:
                best = v[0]
            j_out[n_off + r, j] = best


@njit(inline="always")
def _best_extreme(x, k, soe, ocv, r_d, r_c, p_lo, p_hi, dt, lo, hi, e_max, j_next, m_next, b_next, jb_next, ds, e,
                  add_fuel):
    """(cost, which (0 discharge side, 1 charge side), T_e, fuel) of the better battery-limited extreme of
    ``x`` at step k into engine state e (``add_fuel``: a start's fuel, on top of the extreme's own); cost
    +inf when there is none."""
    best, which, te_x, fuel_x = np.inf, -1, np.nan, np.nan
    if x[0][k] == 0:
        return best, which, te_x, fuel_x
    p1, f1, t1, p2, f2, t2 = limited_candidates(x, k, p_lo, p_hi)
    for q in range(2):
        p = p1 if q == 0 else p2
        if not (p_lo <= p <= p_hi):  # (NaN: absent)
            continue
        s2 = next_soe(ocv, r_d, r_c, soe, p, dt, lo, hi, e_max)
        if s2 < b_next[e] - 1e-12:
            continue
        f = f1 if q == 0 else f2
        c = f + add_fuel + _ctg(j_next[e], m_next[e], b_next[e], jb_next[e], lo, ds, s2)
        if c < best:
            best, which, te_x, fuel_x = c, q, t1 if q == 0 else t2, f
    return best, which, te_x, fuel_x


@njit
def _state_best(soe, e, fo, po, co, fn, pn, pns, cn, start_fuel, dt, tab_soc, tab_ocv, tab_rd, tab_rc, v_min, v_max,
                lo, hi, e_max, n_off, n_on, j_next, m_next, b_next, jb_next, ds, x_off, x_on, x_start, k):
    """(best cost, control index, mode, T_e, fuel) from engine state ``e`` at SoE ``soe``; mode MODE_OFF / ON /
    START. A battery-limited extreme has the index cnt or cnt + 1 of its transition; its machine torque and
    fuel (start fuel excluded) are returned, NaN otherwise."""
    ocv = interp(tab_soc, tab_ocv, soe)
    r_d = interp(tab_soc, tab_rd, soe)
    r_c = interp(tab_soc, tab_rc, soe)
    p_lo, p_hi = power_bounds(ocv, r_d, r_c, soe, dt, v_min, v_max, lo, hi, e_max)
    best = np.inf
    arg = -1
    mode = -1
    te_x = np.nan
    fuel_x = np.nan
    if e < n_off:
        off_ok = True
        t_off = min(e + 1, n_off - 1)
        on_ok = e == n_off - 1
        t_on = n_off
        on_mode = 2
    else:
        r = e - n_off
        off_ok = r == n_on - 1
        t_off = 0
        on_ok = True
        t_on = n_off + min(r + 1, n_on - 1)
        on_mode = 1
    if off_ok:
        for u in range(co):
            p = po[u]
            if p > p_hi or p < p_lo:
                continue
            s2 = next_soe(ocv, r_d, r_c, soe, p, dt, lo, hi, e_max)
            if s2 < b_next[t_off] - 1e-12:
                continue
            c = fo[u] + _ctg(j_next[t_off], m_next[t_off], b_next[t_off], jb_next[t_off], lo, ds, s2)
            if c < best:
                best = c
                arg = u
                mode = 0
        c, q, t_q, f_q = _best_extreme(x_off, k, soe, ocv, r_d, r_c, p_lo, p_hi, dt, lo, hi, e_max, j_next, m_next,
                                       b_next, jb_next, ds, t_off, 0.0)
        if c < best:
            best, arg, mode, te_x, fuel_x = c, co + q, 0, t_q, f_q
    if on_ok:
        sf = start_fuel if on_mode == 2 else 0.0
        for u in range(cn):
            p = pns[u] if on_mode == 2 else pn[u]
            if p > p_hi or p < p_lo:
                continue
            s2 = next_soe(ocv, r_d, r_c, soe, p, dt, lo, hi, e_max)
            if s2 < b_next[t_on] - 1e-12:
                continue
            c = fn[u] + sf + _ctg(j_next[t_on], m_next[t_on], b_next[t_on], jb_next[t_on], lo, ds, s2)
            if c < best:
                best = c
                arg = u
                mode = on_mode
                te_x = np.nan
                fuel_x = np.nan
        c, q, t_q, f_q = _best_extreme(x_start if on_mode == 2 else x_on, k, soe, ocv, r_d, r_c, p_lo, p_hi, dt, lo,
                                       hi, e_max, j_next, m_next, b_next, jb_next, ds, t_on, sf)
        if c < best:
            best, arg, mode, te_x, fuel_x = c, cn + q, on_mode, t_q, f_q
    return best, arg, mode, te_x, fuel_x


@njit
def _boundary_state(s_a, s_b, e, fo, po, co, fn, pn, pns, cn, start_fuel, dt, tab_soc, tab_ocv, tab_rd, tab_rc,
                    v_min, v_max, lo, hi, e_max, n_off, n_on, j_next, m_next, b_next, jb_next, ds, x_off, x_on,
                    x_start, k):
    """Lowest SoE in [s_a, s_b] from which state ``e`` has a finite cost (bisection), and that cost."""
    for _ in range(200):
        mid = 0.5 * (s_a + s_b)
        if mid <= s_a or mid >= s_b:
            break
        c = _state_best(mid, e, fo, po, co, fn, pn, pns, cn, start_fuel, dt, tab_soc, tab_ocv, tab_rd, tab_rc,
                        v_min, v_max, lo, hi, e_max, n_off, n_on, j_next, m_next, b_next, jb_next, ds, x_off, x_on,
                        x_start, k)[0]
        if c < np.inf:
            s_b = mid
        else:
            s_a = mid
    c = _state_best(s_b, e, fo, po, co, fn, pn, pns, cn, start_fuel, dt, tab_soc, tab_ocv, tab_rd, tab_rc,
                    v_min, v_max, lo, hi, e_max, n_off, n_on, j_next, m_next, b_next, jb_next, ds, x_off, x_on,
                    x_start, k)[0]
    return s_b, c


@njit
def _boundary_lines(j_k, grid, m_k, b_k, jb_k, fo, po, co, fn, pn, pns, cn, start_fuel, dt, tab_soc, tab_ocv, tab_rd,
                    tab_rc, v_min, v_max, lo, hi, e_max, n_off, n_on, j_next, m_next, b_next, jb_next, ds, x_off, x_on,
                    x_start, k):
    """Every engine state's boundary line at step k, in one call (serial: a second parallel region per step
    is slower on a loaded machine, docs/DESIGN_NOTES.md): its first finite node m_k[e],
    the lowest feasible SoE b_k[e] (``_boundary_state`` between the nodes m - 1 and m) and the cost on it
    jb_k[e]; the nodes below m set to +inf. A state with no finite node gets m = n - 1, b = jb = +inf."""
    n = j_k.shape[1]
    for e in range(j_k.shape[0]):
        first = -1
        for j in range(n):
            if j_k[e, j] < np.inf:
                first = j
                break
        if first < 0:
            m_k[e], b_k[e], jb_k[e] = n - 1, np.inf, np.inf
            continue
        if first == 0:
            b, jb = lo, j_k[e, 0]
        else:
            b, jb = _boundary_state(grid[first - 1], grid[first], e, fo, po, co, fn, pn, pns, cn, start_fuel, dt,
                                    tab_soc, tab_ocv, tab_rd, tab_rc, v_min, v_max, lo, hi, e_max, n_off, n_on,
                                    j_next, m_next, b_next, jb_next, ds, x_off, x_on, x_start, k)
        m_k[e], b_k[e], jb_k[e] = first, b, jb
        for j in range(first):
            j_k[e, j] = np.inf


@njit
def _forward_states(soe0, e0, fo, po, co, fn, pn, pns, cn, start_fuel, dt, tab_soc, tab_ocv, tab_rd, tab_rc, v_min,
                    v_max, lo, hi, e_max, n_off, n_on, j_all, m_all, b_all, jb_all, ds, u_out, mode_out, soe_out,
                    x_off, x_on, x_start, te_out, fuel_out):
    """From (soe0, e0) the best transition at the actual SoE, step by step; extremes (u_out >= the count of
    their transition's table) with their machine torque in te_out, every step's fuel (start fuel excluded)
    in fuel_out."""
    soe = soe0
    e = e0
    for k in range(co.size):
        _, arg, mode, te_x, fuel_x = _state_best(soe, e, fo[k], po[k], co[k], fn[k], pn[k], pns[k], cn[k],
                                                 start_fuel, dt[k], tab_soc, tab_ocv, tab_rd, tab_rc, v_min, v_max,
                                                 lo, hi, e_max, n_off, n_on, j_all[k + 1], m_all[k + 1],
                                                 b_all[k + 1], jb_all[k + 1], ds, x_off, x_on, x_start, k)
        if arg < 0:
            return k
        u_out[k] = arg
        mode_out[k] = mode
        ocv = interp(tab_soc, tab_ocv, soe)
        r_d = interp(tab_soc, tab_rd, soe)
        r_c = interp(tab_soc, tab_rc, soe)
        x = x_off if mode == 0 else (x_on if mode == 1 else x_start)
        cnt = co[k] if mode == 0 else cn[k]
        if arg >= cnt:
            p = ext_power(x, k, te_x)
            te_out[k] = te_x
            fuel_out[k] = fuel_x
        elif mode == 0:
            p = po[k, arg]
            fuel_out[k] = fo[k, arg]
        elif mode == 1:
            p = pn[k, arg]
            fuel_out[k] = fn[k, arg]
        else:
            p = pns[k, arg]
            fuel_out[k] = fn[k, arg]
        if mode == 0:
            e = 0 if e >= n_off else min(e + 1, n_off - 1)
        elif mode == 1:
            e = n_off + min(e - n_off + 1, n_on - 1)
        else:
            e = n_off
        soe = next_soe(ocv, r_d, r_c, soe, p, dt[k], lo, hi, e_max)
        soe_out[k] = soe
    return -1


# ---------------------------------------------------------------------------------------------


@compile_once
def _warm_up_states() -> None:
    """Compile (or load from numba's cache) the kernels on a toy problem (once per process)."""
    f64 = np.float64
    tab = np.array([0.0, 1.0])
    one = np.zeros((1, 1))
    cnt = np.array([1], dtype=np.int64)
    j = np.zeros((3, 2, 3))
    m = np.zeros((2, 2), dtype=np.int64)
    b = np.zeros((2, 2))
    x = no_extremes(1).args()
    _backward_states(one[0], one[0], 1, one[0], one[0], one[0], 1, f64(0.0), f64(1.0), np.ones(3), np.ones(3),
                     np.ones(3), f64(0.0), f64(10.0), f64(0.0), f64(1.0), f64(1.0), 1, 1, j[1], m[1], b[1], b[1],
                     f64(0.5), np.zeros((2, 3)), np.zeros((3, 3)), x, x, x, 0)
    _boundary_lines(np.zeros((2, 3)), np.array([0.0, 0.5, 1.0]), m[0].copy(), b[0].copy(), b[0].copy(), one[0],
                    one[0], 1, one[0], one[0], one[0], 1, f64(0.0), f64(1.0), tab, tab + 1, tab + 1, tab + 1,
                    f64(0.0), f64(10.0), f64(0.0), f64(1.0), f64(1.0), 1, 1, j[1], m[1], b[1], b[1], f64(0.5), x, x,
                    x, 0)
    _forward_states(f64(0.5), 0, one, one, cnt, one, one, one, cnt, f64(0.0), np.ones(1), tab, tab + 1, tab + 1,
                    tab + 1, f64(0.0), f64(10.0), f64(0.0), f64(1.0), f64(1.0), 1, 1, np.zeros((2, 2, 3)), m, b, b,
                    f64(0.5), np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64), np.zeros(1), x, x, x,
                    np.zeros(1), np.zeros(1))


def solve_dp_engine_states(vehicle: Vehicle, demand, soe0: float, n_soe: int, n_torque: int, n_brake: int,
                           map_knots: bool, progress=None, compile_s: float = 0.0,
                           battery_extremes: bool = True) -> StrategyResult:
    """``solve_dp`` with engine on/off and the vehicle's start model (module docstring)."""
    start = vehicle.engine.start
    if start is None:  # pragma: no cover - solve_dp dispatches only with a start model
        raise UserError("DP with engine states needs a start model")
    compile_s += _warm_up_states()
    bat = vehicle.battery
    lo, hi = (float(v) for v in bat.soe_limits)
    dt = np.ascontiguousarray(demand.dt_s, dtype=float)
    if dt.size and float(np.max(np.abs(dt - dt[0]))) > UNIFORM_DT_TOLERANCE_S:
        raise UserError("DP with a start model needs a uniform time step (the min on/off times are counted in steps)")
    step_dt = float(dt[0]) if dt.size else 1.0
    n_off, n_on = run_steps(start.min_off_s, step_dt), run_steps(start.min_on_s, step_dt)
    check_table_memory(dt.size, n_off + n_on, n_soe,
                       f"the min on/off times ({start.min_on_s:g} / {start.min_off_s:g} s) at a {step_dt:g} s step "
                       f"make {n_off + n_on} engine states: resample the cycle to a coarser step, give fewer SoE "
                       "points (`--dp-soe-points`), split the trip, or solve without the start model "
                       "(`--no-start-cost`)")
    t_start = time.process_time()
    w_start = time.perf_counter()
    miss = find_trace_miss(vehicle, demand, soe0)
    off_table = candidate_controls(vehicle, demand, True, n_torque, n_brake, map_knots, battery_extremes, miss)
    on_table = candidate_controls(vehicle, demand, False, n_torque, n_brake, map_knots, battery_extremes, miss)
    assert off_table.extremes is not None and on_table.extremes is not None
    # the battery-limited extremes of each transition: engine off (braking only: the hybrid ones run the
    # engine), engine on (braking with the engine idling, hybrid), and starting (the cranking power added)
    x_off = replace(off_table.extremes, kind=np.where(off_table.extremes.kind == 1, 1, 0).astype(np.int64))
    x_on = on_table.extremes
    p_start_step = start.electric_energy_j / float(dt[0]) if dt.size else 0.0
    x_start = with_extra_power(x_on, vehicle.machine, p_start_step)
    em = vehicle.machine
    w_e = em.speed_ratio_to_engine * np.asarray(demand.shaft_speed_radps, dtype=float)
    p_e_on = em.electric_power_w(np.broadcast_to(w_e[:, None], on_table.motor_torque_nm.shape),
                                 on_table.motor_torque_nm)
    p_start = start.electric_energy_j / dt
    power_start = p_e_on + (vehicle.accessory_power_w + p_start)[:, None]  # the plant's P_e + (P_aux + P_start)
    off_valid = off_table.valid & ~off_table.engine_on
    on_valid = on_table.valid & on_table.engine_on
    order_off, cnt_off, (fuel_off, power_off) = _compact(off_valid, off_table.fuel_g, off_table.battery_power_w,
                                                         fill=(np.inf, 0.0))
    order_on, cnt_on, (fuel_on, power_on, power_on_start) = _compact(on_valid, on_table.fuel_g,
                                                                     on_table.battery_power_w, power_start,
                                                                     fill=(np.inf, 0.0, 0.0))
    n_steps = dt.size
    n_st = n_off + n_on
    e0 = n_off - 1  # off_{n_off}: the off-run before the first start is exempt
    ds, grid, grid_ocv, grid_rd, grid_rc, battery_args = soe_grid(bat, n_soe)
    v_min, v_max, e_max = battery_args[4], battery_args[5], battery_args[8]
    sf = float(start.fuel_g)

    j_all = np.empty((n_steps + 1, n_st, n_soe))
    m_all = np.empty((n_steps + 1, n_st), dtype=np.int64)
    b_all = np.empty((n_steps + 1, n_st))
    jb_all = np.empty((n_steps + 1, n_st))
    m_n = _first_node_at_or_above(soe0, lo, ds, n_soe)
    b_all[n_steps] = soe0
    m_all[n_steps] = m_n
    j_all[n_steps] = np.where(np.arange(n_soe) >= m_n, 0.0, np.inf)[None, :]
    jb_all[n_steps] = 0.0
    scratch = np.empty((n_soe, n_st + 1))
    xargs = (x_off.args(), x_on.args(), x_start.args())
    bar = _progress_bar(progress, n_steps)
    for k in range(n_steps - 1, -1, -1):
        args_k = (fuel_off[k], power_off[k], int(cnt_off[k]), fuel_on[k], power_on[k], power_on_start[k],
                  int(cnt_on[k]), sf, float(dt[k]))
        nxt = (j_all[k + 1], m_all[k + 1], b_all[k + 1], jb_all[k + 1], ds)
        _backward_states(*args_k, grid_ocv, grid_rd, grid_rc, v_min, v_max, lo, hi, e_max, n_off, n_on, *nxt,
                         j_all[k], scratch, *xargs, k)
        _boundary_lines(j_all[k], grid, m_all[k], b_all[k], jb_all[k], *args_k, *battery_args, n_off, n_on, *nxt,
                        *xargs, k)
        if not np.isfinite(b_all[k]).any():
            raise InfeasibleError(f"DP: no feasible path at step {k} (t = {float(demand.time_s[k]):g} s) from any "
                                  f"SoE and engine state (start model: min on {start.min_on_s:g} s, min off "
                                  f"{start.min_off_s:g} s)")
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    backward_s = time.perf_counter() - w_start

    w_fwd = time.perf_counter()
    if soe0 < b_all[0, e0] - SOE_EPS:
        raise InfeasibleError(
            f"DP: the final SoE >= initial SoE {soe0:.4f} cannot be reached with the engine's min on/off times: "
            f"the lowest initial SoE from which it can is {b_all[0, e0]:.4f}")
    u_idx = np.zeros(n_steps, dtype=np.int64)
    modes = np.zeros(n_steps, dtype=np.int64)
    soe_dp = np.zeros(n_steps)
    te_x, fuel_x = np.full(n_steps, np.nan), np.zeros(n_steps)
    bad = _forward_states(float(soe0), e0, fuel_off, power_off, cnt_off, fuel_on, power_on, power_on_start, cnt_on,
                          sf, dt, *battery_args, n_off, n_on, j_all, m_all, b_all, jb_all, ds, u_idx, modes, soe_dp,
                          *xargs, te_x, fuel_x)
    if bad >= 0:  # pragma: no cover - the boundary lines guarantee a feasible control
        raise InfeasibleError(f"DP forward pass: no feasible control at step {bad} "
                              f"(t = {float(demand.time_s[bad]):g} s)")
    steps = np.arange(n_steps)
    is_on = modes != MODE_OFF
    cnt_mode = np.where(is_on, cnt_on, cnt_off)
    extreme = u_idx >= cnt_mode
    u_tab = np.minimum(u_idx, np.maximum(cnt_mode - 1, 0))
    col = np.where(is_on, order_on[steps, u_tab], order_off[steps, u_tab])

    def pick(name: str) -> np.ndarray:
        return np.where(is_on, getattr(on_table, name)[steps, col], getattr(off_table, name)[steps, col])

    controls = Controls.from_arrays(is_on, pick("engine_torque_nm"), pick("motor_torque_nm"), pick("brake_torque_nm"))
    n_extreme = apply_extremes(controls, on_table.extremes, extreme, te_x, is_on)
    dp_cost_g = float(np.sum(fuel_x) + sf * np.count_nonzero(modes == MODE_START))
    forward_s = time.perf_counter() - w_fwd
    cpu_s = time.perf_counter() - w_start
    cpu_process_s = time.process_time() - t_start

    info = plant_checked_info(vehicle, demand, controls, soe0, soe_dp, miss)
    cnt_all = cnt_off + cnt_on
    info.update({
        "n_soe": int(n_soe), "n_torque": int(n_torque), "n_brake": int(n_brake), "map_knots": bool(map_knots),
        "battery_extremes": bool(battery_extremes), "battery_limited_steps": n_extreme,
        "controls_per_step_max": int(cnt_all.max()), "controls_per_step_mean": float(cnt_all.mean()),
        "engine_states": int(n_st), "min_on_steps": int(n_on), "min_off_steps": int(n_off),
        "start_model": start.as_dict(), "dp_starts": int(np.count_nonzero(modes == MODE_START)),
        "dp_cost_g": dp_cost_g, "lowest_feasible_soe0": float(b_all[0, e0]),
        "backward_s": backward_s, "forward_s": forward_s, "compile_s": compile_s, "cpu_process_s": cpu_process_s,
        "final_soe_rule": FINAL_SOE_RULE + "; the engine state does not enter the terminal cost",
    })
    return StrategyResult(method="dp", controls=controls, cpu_s=cpu_s, engine_onoff=True, info=info)
