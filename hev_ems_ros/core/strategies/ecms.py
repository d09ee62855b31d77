"""Map-exact ECMS (method ``ecms``): the Hamiltonian minimised on the ORIGINAL maps, an independent bound.

Per step k, with the equivalence factor s, the control minimises

    H = P_fuel + s OCV(SoE) i(P_batt)     (default, ``battery_losses=True``)
    H = P_fuel + s P_batt                 (``battery_losses=False``: the paper's Eq. 27, lossless)

on the original maps (no convex fit). The default prices the chemical power OCV i (Eq. 7 at the step's
actual SoE, the plant's battery) rather than the terminal power: a constant s then means a constant
price of the SoE itself, which is what the DP's cost-to-go is. Measured gap to the DP (corrected, on/off):
lossless 0.15 .. 1.1 % (most on the Insight's 0.46 ohm pack, ARTEMIS motorway), with losses within
+-0.01 % on NEDC, US06 and ARTEMIS motorway for the default vehicle and the Insight, +0.13 % on the
small-pack vehicle's US06 (tests/data/vehicle_small_pack.yaml) - a bound worth the name.

numerically over a dense control set: the DP's candidate grid (``dp.candidate_controls``: engine off /
on, the pure-electric and engine-only points, the maps' kinks) made dense (``n_torque`` hybrid points,
``n_brake`` regeneration levels) plus the battery-limited extremes at the step's actual SoE (the most
regeneration / electric traction / charge the battery accepts there, ``bk.extremes``). Candidates the
battery cannot supply or absorb at that SoE are left out. The SoE is propagated with the plant's own
battery rules (SoE-dependent OCV and R, Eq. 7 and 9), so the final SoE of the rule is the plant's.

s is found by bisection so that SoE_N = SoE_0. With engine on/off SoE_N(s) jumps (paper Fig. 5): when
the bracket collapses onto a jump, the paper's two-value switch (Eq. 34) is used: s1 before a switching
step m, s2 from m on; SoE_N(m) is monotone in m (up to the SoE-dependence of the limits) and m is found
by bisection over the steps, a plant-exact simulation per trial; the result is the last m whose SoE_N is
still >= the target (like the DP's final-SoE rule: one step's decision can move SoE_N by more than the
tolerance through the SoE-dependent limits downstream). A step no candidate can serve (beyond
engine + machine + battery) takes the candidate that comes nearest (the plant then saturates it: the
trace-miss rule of ``trace_miss.py``).

The controls are scored on the plant like every other method. ECMS with a constant s is the optimum of
the problem relaxed by the costate being constant (no SoE-window activity, no SoE dependence of the
battery): the DP must never be above it by more than its grid error; it is also the best offline rule
a user without the DP can run (milliseconds per evaluation).
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InfeasibleError, UserError
from ..plant import Controls
from ..trace_miss import find_trace_miss
from ..vehicle.model import Vehicle
from . import battery_kernels as bk
from . import dp
from .base import StrategyResult

if TYPE_CHECKING:
    from .ecms_starts import StartRule

DEFAULT_N_TORQUE = 101
DEFAULT_N_BRAKE = 21
S_MAX = 1000.0
SOE_TOL = 1e-9
S_REL_TOL = 1e-12


@bk.njit(inline="always")
def _chem(ocv, r_d, r_c, p):
    """OCV i for battery power p (Eq. 7, the plant's root)."""
    r = r_d if p > 0 else r_c
    return ocv * 2.0 * p / (ocv + np.sqrt(max(ocv * ocv - 4.0 * r * p, 0.0)))


@bk.njit
def best_candidate(k, w, ocv, r_d, r_c, p_lo, p_hi, p_add, fuel, power, cnt_k, ext, losses):
    """argmin of H over step k's candidates (``fuel``, ``power``: the compact table, ``cnt_k`` of them, then the
    battery-limited extremes ``ext``) whose battery power plus ``p_add`` (a start's cranking power, 0 else)
    is within [p_lo, p_hi]; ``w`` g of fuel per W of battery power over the step. Returns (H in g, index or
    -1 where no candidate fits, the extreme's T_e, fuel and battery power (without ``p_add``), the index of
    the candidate nearest the battery window)."""
    lo_c = p_lo - p_add
    hi_c = p_hi - p_add
    best = np.inf
    arg = -1
    near = np.inf  # fallback: the candidate nearest the battery window
    arg_near = 0
    for u in range(cnt_k):
        p = power[k, u]
        if p > hi_c or p < lo_c:
            d = p - hi_c if p > hi_c else lo_c - p
            if d < near:
                near = d
                arg_near = u
            continue
        q = p + p_add
        h = fuel[k, u] + w * (_chem(ocv, r_d, r_c, q) if losses else q)
        if h < best:
            best = h
            arg = u
    p1, f1, t1, p2, f2, t2 = bk.limited_candidates(ext, k, lo_c, hi_c)
    te_x = np.nan
    f_x = 0.0
    p_x = 0.0
    for e in range(2):
        p = p1 if e == 0 else p2
        if not (lo_c <= p <= hi_c):
            continue
        f = f1 if e == 0 else f2
        q = p + p_add
        h = f + w * (_chem(ocv, r_d, r_c, q) if losses else q)
        if h < best:
            best = h
            arg = cnt_k + e
            te_x = t1 if e == 0 else t2
            f_x = f
            p_x = p
    return best, arg, te_x, f_x, p_x, arg_near


@bk.njit
def ecms_step(k, s, soe, fuel, power, cnt, dt_k, tab_soc, tab_ocv, tab_rd, tab_rc, v_min, v_max, lo, hi, e_max, lhv,
              losses, ext):
    """One step of the map-exact rule at SoE ``soe`` and equivalence factor ``s``: the candidate of step k
    (table row k, or a battery-limited extreme) that minimises H = fuel + s (OCV i or P_batt) dt / H_f within
    the battery's power bounds at that SoE (the nearest one when none is inside). Returns (candidate index:
    < cnt[k] a table column, cnt[k] + e the extreme e; its P_batt (clipped to the bounds), fuel g, the
    extreme's T_e or NaN, the next SoE). Shared by the offline ``ecms`` method and the online EMS's
    ``rule: map`` (``map_rule.py``)."""
    ocv = bk.interp(tab_soc, tab_ocv, soe)
    r_d = bk.interp(tab_soc, tab_rd, soe)
    r_c = bk.interp(tab_soc, tab_rc, soe)
    p_lo, p_hi = bk.power_bounds(ocv, r_d, r_c, soe, dt_k, v_min, v_max, lo, hi, e_max)
    w = s * dt_k / lhv  # g of fuel per W of battery power over the step
    _, arg, te_x, f_x, p_x, arg_near = best_candidate(k, w, ocv, r_d, r_c, p_lo, p_hi, 0.0, fuel, power, cnt[k], ext,
                                                  losses)
    if arg < 0:
        arg = arg_near
    if arg < cnt[k]:
        p = min(max(power[k, arg], p_lo), p_hi)
        f_out = fuel[k, arg]
    else:
        p = p_x
        f_out = f_x
    return arg, p, f_out, te_x, bk.next_soe(ocv, r_d, r_c, soe, p, dt_k, lo, hi, e_max)


@bk.njit
def _ecms_run(s1, s2, m_switch, soe0, fuel, power, cnt, dt, tab_soc, tab_ocv, tab_rd, tab_rc, v_min, v_max, lo, hi,
              e_max, lhv, losses, ext, u_out, te_out, fuel_out, soe_out):
    """One forward run: s1 before step m_switch, s2 from it on. Returns the final SoE. ``losses``: the
    battery term is s OCV i (chemical power, Eq. 7 at the actual SoE) instead of s P_batt."""
    soe = soe0
    n_steps = cnt.size
    for k in range(n_steps):
        s = s1 if k < m_switch else s2
        arg, _, f_out, te_x, soe = ecms_step(k, s, soe, fuel, power, cnt, dt[k], tab_soc, tab_ocv, tab_rd, tab_rc,
                                             v_min, v_max, lo, hi, e_max, lhv, losses, ext)
        u_out[k] = arg
        if arg >= cnt[k]:
            te_out[k] = te_x
        fuel_out[k] = f_out
        soe_out[k] = soe
    return soe


class _Rule:
    """The candidate table and battery data of one solve; ``run(s1, s2, m)`` simulates the rule."""

    def __init__(self, vehicle: Vehicle, demand, soe0: float, engine_onoff: bool, n_torque: int, n_brake: int,
                 battery_losses: bool) -> None:
        self.losses = bool(battery_losses)
        miss = find_trace_miss(vehicle, demand, soe0)
        self.table = dp.candidate_controls(vehicle, demand, engine_onoff, n_torque, n_brake, True, True, miss)
        self.fuel, self.power, self.cnt = self.table.compact()
        assert self.table.extremes is not None  # (candidate_controls always gives them)
        self.ext = self.table.extremes.args()
        bat = vehicle.battery
        soc_l, ocv_l, rd_l, rc_l = bat.scalar_tables()
        lo, hi = (float(v) for v in bat.soe_limits)
        self.battery = (*(np.asarray(v, dtype=float) for v in (soc_l, ocv_l, rd_l, rc_l)), float(bat.voltage_min_v),
                        float(bat.voltage_max_v), lo, hi, float(bat.energy_j))
        self.dt = np.ascontiguousarray(demand.dt_s, dtype=float)
        self.lhv = float(vehicle.engine.fuel_lhv_j_per_g)
        self.soe0 = float(soe0)
        self.engine_onoff = engine_onoff
        self.demand = demand
        self.calls = 0

    def run(self, s1: float, s2: float | None = None, m: int | None = None):
        n = self.cnt.size
        u, te, fuel, soe = np.zeros(n, np.int64), np.full(n, np.nan), np.zeros(n), np.zeros(n)
        s2 = s1 if s2 is None else s2
        m = n if m is None else m
        self.calls += 1
        final = _ecms_run(float(s1), float(s2), int(m), self.soe0, self.fuel, self.power, self.cnt, self.dt,
                          *self.battery, self.lhv, self.losses, self.ext, u, te, fuel, soe)
        return float(final), (u, te, fuel, soe)

    @property
    def n_steps(self) -> int:
        return int(self.cnt.size)

    @property
    def controls_per_step_max(self) -> int:
        return int(self.cnt.max()) + 2

    def controls(self, out) -> Controls:
        u, te, _, _ = out
        return dp.controls_from_indices(self.table, u, self.cnt, te, self.engine_onoff)[0]

    def battery_limited_steps(self, out) -> int:
        return int(np.count_nonzero(out[0] >= self.cnt))

    def info(self, out) -> dict:
        return {}


def _bracket(rule: _Rule, target: float):
    s_lo, s_hi = 1.0, 4.0
    f_lo, f_hi = rule.run(s_lo)[0], rule.run(s_hi)[0]
    while f_lo > target:
        if s_lo == 0.0:
            raise InfeasibleError(f"ECMS: the final SoE target {target:.6g} is below what even free battery energy "
                                  f"reaches (SoE_N {f_lo:.6g} at s = 0)")
        s_hi, f_hi = s_lo, f_lo
        s_lo = s_lo / 4.0 if s_lo > 1e-3 else 0.0
        f_lo = rule.run(s_lo)[0]
    while f_hi < target:
        if s_hi >= S_MAX:
            raise InfeasibleError(f"ECMS: the final SoE target {target:.6g} is out of reach: SoE_N {f_hi:.6g} at "
                                  f"s = {S_MAX:g} (the engine cannot charge the battery that much)")
        s_lo, f_lo = s_hi, f_hi
        s_hi = min(4.0 * s_hi, S_MAX)
        f_hi = rule.run(s_hi)[0]
    return s_lo, f_lo, s_hi, f_hi


def _bisect(rule, target: float, bracket: tuple[float, float, float, float] | None = None):
    """s by bisection on ``rule.run`` (module docstring): (s*, None, None), or (None, s_lo, s_hi) at a jump.
    ``bracket``: (s_lo, SoE_N(s_lo), s_hi, SoE_N(s_hi)) around the target to start from (default ``_bracket``)."""
    s_lo, f_lo, s_hi, f_hi = _bracket(rule, target) if bracket is None else bracket
    s_star = s_lo if abs(f_lo - target) <= SOE_TOL else (s_hi if abs(f_hi - target) <= SOE_TOL else None)
    while s_star is None:
        mid = 0.5 * (s_lo + s_hi)
        if not (s_lo < mid < s_hi) or s_hi - s_lo <= S_REL_TOL * s_hi:
            break
        f_mid = rule.run(mid)[0]
        if abs(f_mid - target) <= SOE_TOL:
            s_star = mid
        elif f_mid < target:
            s_lo, f_lo = mid, f_mid
        else:
            s_hi, f_hi = mid, f_mid
    return s_star, s_lo, s_hi


def _switch(rule, s1: float, s2: float, target: float):
    """The two-value switch (Eq. 34): s1 before step m, s2 from m on; SoE_N(m) falls from SoE_N(s2) to
    SoE_N(s1). Returns (switching step, final SoE, the run's output)."""
    a, b = 0, rule.n_steps  # F(a) = SoE_N(s2 everywhere) >= target >= F(b)
    while b - a > 1:
        m = (a + b) // 2
        if rule.run(s1, s2, m)[0] >= target:
            a = m
        else:
            b = m
    fb, out_b = rule.run(s1, s2, b)
    if abs(fb - target) <= SOE_TOL:
        return b, fb, out_b
    # the side that meets SoE_N >= target (one step's decision can move SoE_N a lot: SoE-dependent limits)
    final, out = rule.run(s1, s2, a)
    return a, final, out


def _search(rule, target: float):
    """``_bisect``, then the two-value switch at a jump: (s*, s1, s2, switching step, final SoE, the run's
    output); s1 = s2 = None without a jump."""
    s_star, s_lo, s_hi = _bisect(rule, target)
    if s_star is not None:
        final, out = rule.run(s_star)
        return s_star, None, None, None, final, out
    switching, final, out = _switch(rule, s_lo, s_hi, target)
    return 0.5 * (s_lo + s_hi), s_lo, s_hi, switching, final, out


def solve_ecms(vehicle: Vehicle, demand, soe0: float = 0.5, engine_onoff: bool = True,
               n_torque: int = DEFAULT_N_TORQUE, n_brake: int = DEFAULT_N_BRAKE,
               soe_target: float | None = None, battery_losses: bool = True) -> StrategyResult:
    """Map-exact ECMS over the whole demand (module docstring); SoE_N meets ``soe_target`` (default soe0).

    ``info``: ``equivalence_factor`` (s*, or the midpoint of s1, s2), ``s1``, ``s2``, ``switching_step``,
    ``soe_final_rule`` (the rule's own, plant-exact forward SoE), ``iterations`` (forward runs),
    ``n_torque`` / ``n_brake``, ``controls_per_step_max``, ``battery_limited_steps``.
    """
    lo, hi = vehicle.battery.soe_limits
    target = float(soe0 if soe_target is None else soe_target)
    for name, v in (("soe0", soe0), ("soe_target", target)):
        if not lo <= v <= hi:
            raise UserError(f"ECMS: {name} = {v} is outside the battery's soe_limits [{lo}, {hi}]")
    dp.warm_up()
    warm_up()
    if engine_onoff and vehicle.engine.start is not None:
        from .ecms_starts import warm_up as warm_up_starts

        warm_up_starts()
    t0 = time.perf_counter()
    rule: _Rule | StartRule
    if engine_onoff and vehicle.engine.start is not None:  # start cost and min times: ecms_starts.py
        from .ecms_starts import StartRule

        rule = StartRule(vehicle, demand, soe0, n_torque, n_brake, battery_losses)
    else:
        rule = _Rule(vehicle, demand, soe0, engine_onoff, n_torque, n_brake, battery_losses)
    extra: dict = {}
    if isinstance(rule, _Rule):
        s_star, s1, s2, switching, final, out = _search(rule, target)
    else:  # with starts: ecms_starts.solve_start_aware, from the start-free rule's s
        from .ecms_starts import solve_start_aware

        plain = _Rule(vehicle, demand, soe0, engine_onoff, n_torque, n_brake, battery_losses)
        s_plain = _search(plain, target)[0]
        s_star, s1, s2, switching, final, out, extra = solve_start_aware(rule, target, s_plain)
        extra["s_without_start_cost"] = s_plain
        extra["iterations_without_start_cost"] = plain.calls
    controls = rule.controls(out)
    cpu = time.perf_counter() - t0
    info = {
        "equivalence_factor": float(s_star), "s1": s1, "s2": s2, "switching_step": switching,
        "soe_final_rule": final, "soe_target": target, "iterations": rule.calls,
        "n_torque": int(n_torque), "n_brake": int(n_brake), "controls_per_step_max": rule.controls_per_step_max,
        "battery_limited_steps": rule.battery_limited_steps(out),
        "hamiltonian": ("H = P_fuel + s OCV i" if battery_losses else "H = P_fuel + s P_batt")
        + " on the original maps (dense candidate set + battery-limited extremes)",
        **rule.info(out), **extra,
    }
    return StrategyResult(method="ecms", controls=controls, cpu_s=cpu, engine_onoff=engine_onoff, info=info)


@bk.compile_once
def warm_up() -> None:
    """Compile (or load from numba's cache) the forward kernel on a toy problem (once per process)."""
    tab = np.array([0.0, 1.0])
    ext = bk.no_extremes(1).args()
    _ecms_run(1.0, 1.0, 1, 0.5, np.zeros((1, 2)), np.zeros((1, 2)), np.array([1], np.int64), np.ones(1), tab, tab + 1,
              tab + 1, tab + 1, 0.0, 10.0, 0.0, 1.0, 1.0, 42600.0, False, ext, np.zeros(1, np.int64), np.zeros(1),
              np.zeros(1), np.zeros(1))


__all__ = ["DEFAULT_N_BRAKE", "DEFAULT_N_TORQUE", "solve_ecms"]
