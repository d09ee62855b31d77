"""Map-exact ECMS with engine starts: start cost and min on/off times (docs/PLANT.md, Engine starts).

The rule of ``ecms.py`` (read its docstring first) with the engine state of ``pmp_starts.py``: for the
equivalence factor(s) of a run, the per-step map-exact Hamiltonians with the engine off, H_off, on,
H_on, and on and starting in that step, H_start (the cranking power ``electric_energy_j / dt`` added to
the battery power, as the plant does), each the minimum over its own candidate set on the original maps
(g of fuel + s dt / H_f times the battery term). The candidate sets are the start-aware DP's
(``dp_engine``): engine off, the electric block of ``dp.candidate_controls`` with the braking extremes;
engine on, its hybrid block, the electric block with the engine idling (with min times an engine may
have to keep running through a stop or a braking phase) and the hybrid and braking extremes. A start
costs its ``fuel_g`` on top. The on/off sequence of least total H under the min times is the Viterbi
of ``pmp_starts.viterbi_onoff`` (one implementation), then the rule runs with that sequence fixed,
every step's control picked at the ACTUAL SoE (plant battery rules), start cranking power included.

H depends on the SoE (OCV, R and the battery limits); the Viterbi needs every step's H before the run.
They are taken along a reference SoE trajectory: first the initial SoE throughout, then the trajectory
of the run just made, until the sequence no longer changes (at most ``REFERENCE_PASSES`` runs;
deterministic in s). A step where no candidate of a set fits the battery at the reference SoE costs
``INFEASIBLE_G`` in that state (finite, so the Viterbi still has a path); the run then takes the
nearest candidate there, as ``ecms`` does.

s by bisection with the two-value switch (Eq. 34) exactly as ``ecms.solve_ecms`` (this rule has the same
``run(s1, s2, m)`` interface): s1 before the switching step m, s2 from m on, inside the Viterbi too.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..plant import Controls, engine_starts
from ..trace_miss import find_trace_miss
from ..vehicle.model import Vehicle
from . import battery_kernels as bk
from . import dp
from .dp_engine import run_steps
from .ecms import best_candidate
from .pmp_starts import viterbi_onoff

REFERENCE_PASSES = 4  # runs per evaluation at most: reference SoE = SoE_0, then the last run's trajectory
INFEASIBLE_G = 1e6  # H (g) of a state whose candidates all miss the battery window at the reference SoE


@bk.njit
def _hamiltonians(s1, s2, m_switch, soe_ref, fo, po, co, xo, fn, pn, cn, xn, p_start, dt, tab_soc, tab_ocv, tab_rd,
                  tab_rc, v_min, v_max, lo, hi, e_max, lhv, losses, h_off, h_on, h_start):
    """Per step at the reference SoE ``soe_ref[k]``: min H (g) engine off, on, and on starting (+inf where the
    set has no candidate at all, INFEASIBLE_G where none fits the battery window at the reference SoE)."""
    for k in range(co.size):
        s = s1 if k < m_switch else s2
        soe = soe_ref[k]
        ocv = bk.interp(tab_soc, tab_ocv, soe)
        r_d = bk.interp(tab_soc, tab_rd, soe)
        r_c = bk.interp(tab_soc, tab_rc, soe)
        p_lo, p_hi = bk.power_bounds(ocv, r_d, r_c, soe, dt[k], v_min, v_max, lo, hi, e_max)
        w = s * dt[k] / lhv
        for q in range(3):
            if q == 0:
                h, arg, _, _, _, _ = best_candidate(k, w, ocv, r_d, r_c, p_lo, p_hi, 0.0, fo, po, co[k], xo, losses)
                has = co[k] > 0 or xo[0][k] != 0
            else:
                add = 0.0 if q == 1 else p_start[k]
                h, arg, _, _, _, _ = best_candidate(k, w, ocv, r_d, r_c, p_lo, p_hi, add, fn, pn, cn[k], xn, losses)
                has = cn[k] > 0 or xn[0][k] != 0
            if arg < 0:
                h = INFEASIBLE_G if has else np.inf
            if q == 0:
                h_off[k] = h
            elif q == 1:
                h_on[k] = h
            else:
                h_start[k] = h


@bk.njit
def _forced_run(s1, s2, m_switch, soe0, on_seq, fo, po, co, xo, fn, pn, cn, xn, p_start, dt, tab_soc, tab_ocv,
                tab_rd, tab_rc, v_min, v_max, lo, hi, e_max, lhv, losses, u_out, te_out, fuel_out, soe_out, miss_out):
    """The rule with the engine state of every step fixed (``on_seq``; off before step 0): the best candidate
    of that state's set at the actual SoE, a start's cranking power added; ``miss_out``: no candidate of the
    set fits the battery there (the nearest taken). Returns the final SoE."""
    soe = soe0
    prev = False
    for k in range(co.size):
        s = s1 if k < m_switch else s2
        ocv = bk.interp(tab_soc, tab_ocv, soe)
        r_d = bk.interp(tab_soc, tab_rd, soe)
        r_c = bk.interp(tab_soc, tab_rc, soe)
        p_lo, p_hi = bk.power_bounds(ocv, r_d, r_c, soe, dt[k], v_min, v_max, lo, hi, e_max)
        w = s * dt[k] / lhv
        on = on_seq[k]
        add = p_start[k] if (on and not prev) else 0.0
        if on:
            _, arg, te_x, f_x, p_x, arg_near = best_candidate(k, w, ocv, r_d, r_c, p_lo, p_hi, add, fn, pn, cn[k], xn,
                                                          losses)
            cnt_k = cn[k]
        else:
            _, arg, te_x, f_x, p_x, arg_near = best_candidate(k, w, ocv, r_d, r_c, p_lo, p_hi, add, fo, po, co[k], xo,
                                                          losses)
            cnt_k = co[k]
        miss_out[k] = arg < 0
        if arg < 0:
            arg = arg_near
        u_out[k] = arg
        if arg < cnt_k:
            fuel_out[k] = fn[k, arg] if on else fo[k, arg]
            p = min(max((pn[k, arg] if on else po[k, arg]) + add, p_lo), p_hi)
        else:
            p = p_x + add
            te_out[k] = te_x
            fuel_out[k] = f_x
        soe = bk.next_soe(ocv, r_d, r_c, soe, p, dt[k], lo, hi, e_max)
        soe_out[k] = soe
        prev = on
    return soe


class StartRule:
    """The start-aware ECMS rule of one solve: ``run(s1, s2, m)`` as ``ecms._Rule.run`` (module docstring)."""

    def __init__(self, vehicle: Vehicle, demand, soe0: float, n_torque: int, n_brake: int,
                 battery_losses: bool) -> None:
        start = vehicle.engine.start
        if start is None:  # pragma: no cover - solve_ecms dispatches here only with a start model
            raise ValueError("start-aware ECMS needs a start model")
        self.start = start
        self.losses = bool(battery_losses)
        miss = find_trace_miss(vehicle, demand, soe0)
        off_table = dp.candidate_controls(vehicle, demand, True, n_torque, n_brake, True, True, miss)
        on_table = dp.candidate_controls(vehicle, demand, False, n_torque, n_brake, True, True, miss)
        assert off_table.extremes is not None and on_table.extremes is not None
        # engine off: the electric block and the braking extremes (the hybrid ones run the engine)
        x_off = replace(off_table.extremes, kind=np.where(off_table.extremes.kind == 1, 1, 0).astype(np.int64))
        self.table_off = replace(off_table, valid=off_table.valid & ~off_table.engine_on, extremes=x_off)
        self.table_on = replace(on_table, valid=on_table.valid & on_table.engine_on)
        self.fo, self.po, self.co = self.table_off.compact()
        self.fn, self.pn, self.cn = self.table_on.compact()
        self.xo, self.xn = x_off.args(), on_table.extremes.args()
        bat = vehicle.battery
        soc_l, ocv_l, rd_l, rc_l = bat.scalar_tables()
        lo, hi = (float(v) for v in bat.soe_limits)
        self.battery = (*(np.asarray(v, dtype=float) for v in (soc_l, ocv_l, rd_l, rc_l)), float(bat.voltage_min_v),
                        float(bat.voltage_max_v), lo, hi, float(bat.energy_j))
        self.energy_j = float(bat.energy_j)
        self.dt = np.ascontiguousarray(demand.dt_s, dtype=float)
        if self.dt.size and float(np.max(np.abs(self.dt - self.dt[0]))) > 1e-6:
            from ..errors import UserError

            raise UserError("ECMS with a start model needs a uniform time step (the min on/off times are counted in "
                            "steps)")
        step_dt = float(self.dt[0]) if self.dt.size else 1.0
        self.n_off, self.n_on = run_steps(start.min_off_s, step_dt), run_steps(start.min_on_s, step_dt)
        self.p_start = np.ascontiguousarray(start.electric_energy_j / self.dt) if self.dt.size else np.zeros(0)
        self.lhv = float(vehicle.engine.fuel_lhv_j_per_g)
        self.soe0 = float(soe0)
        self.demand = demand
        self.calls = 0  # forced runs
        self.evaluations = 0
        self.reference_passes_max = 0

    @property
    def n_steps(self) -> int:
        return int(self.co.size)

    @property
    def controls_per_step_max(self) -> int:
        return int((self.co + self.cn).max()) + 4

    def _args(self):
        return (self.fo, self.po, self.co, self.xo, self.fn, self.pn, self.cn, self.xn, self.p_start, self.dt,
                *self.battery, self.lhv, self.losses)

    def sequence(self, s1: float, s2: float, m: int, soe_ref: np.ndarray, no_off: np.ndarray | None = None,
                 no_on: np.ndarray | None = None) -> np.ndarray:
        """The Viterbi on/off sequence for the Hamiltonians along ``soe_ref`` (SoE at the start of each step);
        ``no_off`` / ``no_on``: steps where that state cannot meet the battery at the actual SoE (INFEASIBLE_G)."""
        n = self.n_steps
        h_off, h_on, h_start = np.empty(n), np.empty(n), np.empty(n)
        _hamiltonians(float(s1), float(s2), int(m), np.ascontiguousarray(soe_ref, dtype=float), *self._args(),
                      h_off, h_on, h_start)
        if no_off is not None:
            h_off = np.where(no_off, np.maximum(h_off, INFEASIBLE_G), h_off)
        if no_on is not None:
            h_on = np.where(no_on, np.maximum(h_on, INFEASIBLE_G), h_on)
            h_start = np.where(no_on, np.maximum(h_start, INFEASIBLE_G), h_start)
        with np.errstate(invalid="ignore"):
            extra = np.where(np.isfinite(h_start), h_start - h_on, np.inf) + self.start.fuel_g
        return viterbi_onoff(h_off, h_on, np.ascontiguousarray(extra), self.n_off, self.n_on)[0]

    def forced(self, s1: float, s2: float, m: int, on_seq: np.ndarray):
        n = self.n_steps
        u, te, fuel, soe = np.zeros(n, np.int64), np.full(n, np.nan), np.zeros(n), np.zeros(n)
        miss = np.zeros(n, np.bool_)
        on_seq = np.ascontiguousarray(on_seq, dtype=np.bool_)
        self.calls += 1
        final = _forced_run(float(s1), float(s2), int(m), self.soe0, on_seq, *self._args(), u, te, fuel, soe, miss)
        return float(final), (u, te, fuel, soe, on_seq, miss)

    def run(self, s1: float, s2: float | None = None, m: int | None = None):
        """(final SoE, (u, T_e of extremes, fuel per step, SoE after each step, engine on per step))."""
        s2 = s1 if s2 is None else s2
        m = self.n_steps if m is None else m
        self.evaluations += 1
        n = self.n_steps
        soe_ref = np.full(n, self.soe0)
        no_off, no_on = np.zeros(n, bool), np.zeros(n, bool)
        seq_prev = None
        for i in range(REFERENCE_PASSES):
            seq = self.sequence(s1, s2, m, soe_ref, no_off, no_on)
            if seq_prev is not None and np.array_equal(seq, seq_prev):
                break
            final, out = self.forced(s1, s2, m, seq)
            self.reference_passes_max = max(self.reference_passes_max, i + 1)
            soe_ref = np.concatenate([[self.soe0], out[3][:-1]])
            no_off |= out[5] & ~seq  # the battery (SoE window) could not serve that state there
            no_on |= out[5] & seq
            seq_prev = seq
        return final, out

    def controls(self, out) -> Controls:
        u, te, on = out[0], out[1], out[4]
        c_off = dp.controls_from_indices(self.table_off, u, self.co, te, True)[0]
        c_on = dp.controls_from_indices(self.table_on, u, self.cn, te, False)[0]
        return Controls.from_arrays(on, np.where(on, c_on.engine_torque_nm, c_off.engine_torque_nm),
                                    np.where(on, c_on.motor_torque_nm, c_off.motor_torque_nm),
                                    np.where(on, c_on.brake_torque_nm, c_off.brake_torque_nm))

    def battery_limited_steps(self, out) -> int:
        u, on = out[0], out[4]
        return int(np.count_nonzero(u >= np.where(on, self.cn, self.co)))

    def info(self, out) -> dict:
        on = out[4]
        starts = int(np.count_nonzero(engine_starts(on)))
        return {"start_aware": True, "start_model": self.start.as_dict(), "starts": starts,
                "start_fuel_g": starts * self.start.fuel_g, "min_on_steps": self.n_on, "min_off_steps": self.n_off,
                "reference_passes_max": self.reference_passes_max,
                "engine_sequence": "Viterbi over the engine states (pmp_starts.viterbi_onoff) on the map-exact "
                                   "H_off / H_on / H_start along a reference SoE trajectory"}


class FixedSequence:
    """``StartRule`` with the on/off sequence fixed: ``run(s1, s2, m)`` is the forced run (no Viterbi)."""

    def __init__(self, rule: StartRule, on_seq: np.ndarray) -> None:
        self.rule, self.on_seq = rule, np.ascontiguousarray(on_seq, dtype=np.bool_)
        self.n_steps = rule.n_steps

    def run(self, s1: float, s2: float | None = None, m: int | None = None):
        return self.rule.forced(s1, s1 if s2 is None else s2, self.n_steps if m is None else m, self.on_seq)


SWITCH_WIDENING = (0.0, 1e-6, 1e-5, 1e-4, 1e-3)  # relative widening of (s1, s2) tried by ``solve_fixed``
SWITCH_MISS_OK = 1e-4  # |SoE_N - target| at which the widening stops


def solve_fixed(rule: StartRule, on_seq: np.ndarray, target: float):
    """s for a fixed on/off sequence: bisection, and at a jump the two-value switch. With the engine on for a
    long cruise the steps are alike and their decisions flip together, fed back by the SoE (a step that
    charges raises OCV and makes the next one charge too): switching from s1 to s2 = s1 (1 + 1e-12) at a
    step then moves nothing downstream, or everything. So the switch is retried with the pair widened
    (``SWITCH_WIDENING``) until SoE_N is within ``SWITCH_MISS_OK`` of the target, the best miss kept.
    Returns (s*, s1, s2, switching step, final SoE, run output)."""
    from .ecms import _bisect, _switch

    fixed = FixedSequence(rule, on_seq)
    s_star, s_lo, s_hi = _bisect(fixed, target)
    if s_star is not None:
        final, out = fixed.run(s_star)
        return s_star, None, None, None, final, out
    best = None
    for widen in SWITCH_WIDENING:
        s1, s2 = s_lo * (1.0 - widen), s_hi * (1.0 + widen)
        m, final, out = _switch(fixed, s1, s2, target)
        if best is None or abs(final - target) < abs(best[4] - target):
            best = (0.5 * (s1 + s2), s1, s2, m, final, out)
        if abs(final - target) <= SWITCH_MISS_OK:
            break
    assert best is not None
    return best


def resolve_jump(rule: StartRule, s1: float, s2: float, target: float, fallback: tuple):
    """At a jump of SoE_N(s) (the sequence changes between s1 and s2): the sequences of both sides fixed in
    turn, s solved for each (``solve_fixed``: SoE_N then moves with the split only); the one with less fuel
    (start fuel included, corrected to the target at its s) is kept, so no sequence is spliced and the min
    times hold. ``fallback`` (the Viterbi's own two-value switch) where neither side reaches the target.
    Returns (s*, s1, s2, switching step, final SoE, run output, info)."""
    from ..errors import InfeasibleError, SolverError

    e_per_g = rule.energy_j / rule.lhv
    best, errors = None, []
    for side in (s1, s2):
        seq = rule.run(side)[1][4]
        try:
            res = solve_fixed(rule, seq, target)
        except (InfeasibleError, SolverError) as exc:
            errors.append(str(exc))
            continue
        s_star, _, _, _, final, out = res
        fuel = float(np.sum(out[2])) + self_start_fuel(rule, out[4])
        corrected = fuel + s_star * (target - final) * e_per_g
        if best is None or corrected < best[0]:
            best = (corrected, res, side)
    info: dict = {"jump_in_soe_final": True, "viterbi_switch_s1": s1, "viterbi_switch_s2": s2}
    if errors:
        info["jump_side_errors"] = errors
    if best is None:
        info["jump_resolution"] = "neither fixed sequence reaches the target: the Viterbi's own two-value switch"
        return (*fallback, info)
    info["jump_resolution"] = ("the on/off sequences either side of the jump fixed in turn, s solved for each, "
                               "the one with less fuel (corrected) kept")
    info["jump_sequence_side"] = "s1" if best[2] == s1 else "s2"
    return (*best[1], info)


HINT_WIDTHS = (0.0025, 0.005, 0.01, 0.02, 0.04, 0.08, 0.16)  # relative half-widths of the bracket around s_hint


def _bracket_near(rule: StartRule, target: float, s_hint: float):
    """(s_lo, SoE_N(s_lo), s_hi, SoE_N(s_hi)) around the target from s_hint (s_hint (1 -+ w), w growing), or
    None."""
    for w in HINT_WIDTHS:
        s_lo, s_hi = s_hint * (1.0 - w), s_hint * (1.0 + w)
        f_lo, f_hi = rule.run(s_lo)[0], rule.run(s_hi)[0]
        if f_lo < target < f_hi:
            return s_lo, f_lo, s_hi, f_hi
    return None


def solve_start_aware(rule: StartRule, target: float, s_hint: float):
    """s for the start-aware rule. SoE_N(s) is not monotone here: where a trajectory at a too low s reaches
    the SoE floor the engine is forced on there and then charges, so it can cross the target more than once.
    Two searches: the bisection of ``ecms._search`` from its usual bracket, and one from a bracket around
    ``s_hint`` (the start-free rule's s*, where the physically sensible crossing lies); a jump of either is
    resolved by ``resolve_jump``; the result with less fuel (start fuel included, corrected to the target)
    is kept. Returns (s*, s1, s2, switching step, final SoE, run output, info)."""
    from ..errors import InfeasibleError
    from .ecms import _bisect, _switch

    e_per_g = rule.energy_j / rule.lhv
    found = []
    errors = []
    for name, bracket in (("hint", "near"), ("global", None)):
        try:
            if bracket == "near":
                br = _bracket_near(rule, target, s_hint)
                if br is None:
                    errors.append(f"no bracket within {HINT_WIDTHS[-1]:.0%} of s = {s_hint:.6g}")
                    continue
                s_star, s_lo, s_hi = _bisect(rule, target, br)
            else:
                s_star, s_lo, s_hi = _bisect(rule, target)
        except InfeasibleError as exc:
            errors.append(str(exc))
            continue
        if s_star is not None:
            final, out = rule.run(s_star)
            res = (s_star, None, None, None, final, out, {"jump_in_soe_final": False})
        else:
            m, final, out = _switch(rule, s_lo, s_hi, target)
            res = resolve_jump(rule, s_lo, s_hi, target, (0.5 * (s_lo + s_hi), s_lo, s_hi, m, final, out))
        fuel = float(np.sum(res[5][2])) + self_start_fuel(rule, res[5][4])
        found.append((fuel + res[0] * (target - res[4]) * e_per_g, name, res))
    if not found:
        raise InfeasibleError("start-aware ECMS: no equivalence factor meets the final SoE target ("
                              + "; ".join(errors) + ")")
    corrected, name, res = min(found, key=lambda f: f[0])
    info: dict = dict(res[6])
    info["search"] = name
    info["searches"] = {f[1]: {"equivalence_factor": f[2][0], "fuel_corrected_g": f[0]} for f in found}
    if errors:
        info["search_errors"] = errors
    return (*res[:6], info)


def self_start_fuel(rule: StartRule, on: np.ndarray) -> float:
    return float(np.count_nonzero(engine_starts(on))) * rule.start.fuel_g


@bk.compile_once
def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels on a toy problem (once per process)."""
    tab = np.array([0.0, 1.0])
    x = bk.no_extremes(1).args()
    one, cnt, z = np.zeros((1, 2)), np.array([1], np.int64), np.zeros(1)
    common = (one, one, cnt, x, one, one, cnt, x, z, np.ones(1), tab, tab + 1, tab + 1, tab + 1, 0.0, 10.0, 0.0, 1.0,
              1.0, 42600.0, False)
    _hamiltonians(1.0, 1.0, 1, np.full(1, 0.5), *common, np.zeros(1), np.zeros(1), np.zeros(1))
    _forced_run(1.0, 1.0, 1, 0.5, np.zeros(1, np.bool_), *common, np.zeros(1, np.int64), np.zeros(1), np.zeros(1),
                np.zeros(1), np.zeros(1, np.bool_))
    viterbi_onoff(np.zeros(2), np.zeros(2), np.ones(2), 1, 1)


__all__ = ["INFEASIBLE_G", "REFERENCE_PASSES", "StartRule", "warm_up"]
