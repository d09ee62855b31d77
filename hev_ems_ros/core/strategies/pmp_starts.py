"""PMP with engine starts: start cost and min on/off times (docs/PLANT.md, Engine starts).

For a given equivalence factor s, the per-step Hamiltonians of ``pmp.step_hamiltonians`` (Eq. 28's
closed form, clipped, or the piecewise rule inside) give the cost of each step with the engine on,
H_on dt, and off, H_off dt (+inf where pure electric cannot meet the demand). A start costs, in the
same units (J), C = H_f fuel_g + s electric_energy_j: its fuel, and its cranking energy drawn from the
battery at the price s. The optimal on/off sequence for that s under C and the min times is a small
DP (Viterbi) over the engine states of ``dp_engine`` (off_1..off_{n_off}, on_1..on_{n_on}: the run
length in steps, capped at the min time; off_{n_off} before step 0). Off traction (braking,
standstill) the electric part is the same on and off and on costs a0 dt: with min times the engine
may have to keep idling there.

SoE_N(s) of that sequence (the cranking power of every start included) is found by bisection on s
as in ``pmp.solve_equivalence_factor``. Where SoE_N jumps (the sequence changes, paper Fig. 5), the
sequences on both sides of the jump are kept fixed in turn and s is solved for each (SoE_N is then
continuous in s up to the piecewise rule's candidate changes, which ``pmp._switch`` handles within
one step without touching the on/off sequence); the one with less fitted fuel (start fuel included)
is the result. So no sequence is ever spliced across the jump and the min times always hold.
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..convex_model import ConvexModel, max_of_pieces
from ..errors import SolverError, UserError
from ..plant import Controls, engine_starts
from ..vehicle.model import EngineStart, Vehicle
from . import rule
from .base import StrategyResult
from .battery_kernels import compile_once, njit
from .dp_engine import run_steps
from .pmp import (
    PmpSteps,
    SoeModel,
    _plant_window_check,
    prepare_steps,
    solve_equivalence_factor,
    target_tolerance,
)


@njit
def viterbi_onoff(c_off, c_on, c_start, n_off, n_on):
    """Minimum-cost on/off sequence: step costs ``c_off``/``c_on`` (+inf = not allowed), ``c_start[k]`` the
    extra cost of step k when the engine starts in it (added to ``c_on[k]``), runs at least ``n_on`` /
    ``n_off`` steps (the first off-run and the last run exempt). Any cost unit (J here, g in ``ecms``).
    Returns (engine_on per step, total cost). The one Viterbi of the start-aware PMP and ECMS."""
    n = c_off.size
    n_st = n_off + n_on
    v = np.full(n_st, np.inf)
    v[n_off - 1] = 0.0  # off_{n_off} before step 0
    back = np.zeros((n, n_st), dtype=np.int64)
    for k in range(n):
        w = np.full(n_st, np.inf)
        for e in range(n_st):
            if v[e] == np.inf:
                continue
            if e < n_off:
                t = min(e + 1, n_off - 1)  # stay off
                c = v[e] + c_off[k]
                if c < w[t]:
                    w[t] = c
                    back[k, t] = e
                if e == n_off - 1:  # start
                    c = v[e] + c_on[k] + c_start[k]
                    if c < w[n_off]:
                        w[n_off] = c
                        back[k, n_off] = e
            else:
                r = e - n_off
                t = n_off + min(r + 1, n_on - 1)  # stay on
                c = v[e] + c_on[k]
                if c < w[t]:
                    w[t] = c
                    back[k, t] = e
                if r == n_on - 1:  # stop
                    c = v[e] + c_off[k]
                    if c < w[0]:
                        w[0] = c
                        back[k, 0] = e
        v = w
    best = np.inf
    e = 0
    for i in range(n_st):
        if v[i] < best:
            best = v[i]
            e = i
    on = np.zeros(n, dtype=np.bool_)
    for k in range(n - 1, -1, -1):
        on[k] = e >= n_off
        e = back[k, e]
    return on, best


def fuel_power_w(st: PmpSteps, ti: np.ndarray) -> np.ndarray:
    """Modelled fuel power (max of the fuel pieces; idle's c0 where the engine cannot drive), W."""
    return max_of_pieces(np.moveaxis(st.fuel_pieces, 0, -1), ti)


def step_hamiltonians(st: PmpSteps, s: float, battery_losses: bool = False):
    """Per step at ``s``: the engine-on decision of the rule (``PmpSteps.decide`` with the engine always
    on: Eq. 28's closed form or the piecewise rule, clipped) and the Hamiltonians H_on there and H_off
    (pure electric; +inf where infeasible), W (Eq. 27). Off traction (braking, standstill) the electric
    part is the same on and off and on costs a0 (``_StartSoeModel.sequence``)."""
    on_d = st.decide(s, False, battery_losses)
    _, ti_on, _, _, p_on = on_d
    if battery_losses:
        h_el_on = s * st.ocv_v * rule.eq7_battery_current(p_on, st.ocv_v, st.r_ohm)
        h_el_off = s * st.ocv_v * rule.eq7_battery_current(st.p_off, st.ocv_v, st.r_ohm)
    else:
        h_el_on, h_el_off = s * p_on, s * st.p_off
    h_on = fuel_power_w(st, ti_on) + h_el_on
    h_off = np.where(st.off_ok, h_el_off, np.inf)
    return on_d, h_on, h_off


def decisions_for(st: PmpSteps, on: np.ndarray, on_d):
    """(engine_on, T_i, T_e, T_brake, P_batt) for a given engine state per step: the rule's engine-on split
    (``on_d``) where on, the pure-electric split where off; off traction both are the rule's braking /
    standstill split (T_i = 0), the engine idling where on."""
    _, ti_on, te_on, tb_on, p_on = on_d
    tr = st.traction
    on = np.asarray(on, dtype=bool)
    ti = np.where(tr & on, ti_on, 0.0)
    te = np.where(tr, np.where(on, te_on, st.te_off), te_on)
    tb = np.where(tr, 0.0, tb_on)
    p = np.where(tr, np.where(on, p_on, st.p_off), p_on)
    return on, ti, te, tb, p


class _StartSoeModel(SoeModel):
    """SoE_N(s) on the convex model with the start-aware on/off sequence (``fixed_on`` None) or with a
    fixed sequence, the cranking power of each start in its step."""

    def __init__(self, steps: PmpSteps, dt_s, energy_j: float, soe0: float, vehicle: Vehicle,
                 fixed_on: np.ndarray | None = None, battery_losses: bool = False) -> None:
        super().__init__(steps, dt_s, energy_j, soe0, True, battery_losses)
        st = vehicle.engine.start
        if st is None:  # pragma: no cover - solve_pmp dispatches here only with a start model
            raise UserError("start-aware PMP needs a start model")
        self.start: EngineStart = st
        self.lhv = vehicle.engine.fuel_lhv_j_per_g
        step_dt = float(self.dt[0]) if self.dt.size else 1.0
        self.n_off, self.n_on = run_steps(st.min_off_s, step_dt), run_steps(st.min_on_s, step_dt)
        self.fixed_on = fixed_on
        self.p_start = st.electric_energy_j / self.dt

    def sequence(self, s: float, h_on: np.ndarray, h_off: np.ndarray) -> np.ndarray:
        st = self.st
        tr = st.traction
        c_on = np.where(tr, h_on, st.a0) * self.dt
        c_off = np.where(tr, h_off, 0.0) * self.dt
        c_on = np.where(np.isfinite(c_on), c_on, np.inf)
        c_off = np.where(np.isfinite(c_off), c_off, np.inf)
        cost = self.lhv * self.start.fuel_g + s * self.start.electric_energy_j
        on, _ = viterbi_onoff(c_off, c_on, np.full(c_on.size, float(cost)), self.n_off, self.n_on)
        return on

    def evaluate(self, s: float):
        self.calls += 1
        on_d, h_on, h_off = step_hamiltonians(self.st, s, self.losses)
        on = self.fixed_on if self.fixed_on is not None else self.sequence(s, h_on, h_off)
        on, ti, te, tb, p = decisions_for(self.st, on, on_d)
        p = p + np.where(engine_starts(on), self.p_start, 0.0)
        d = self.dsoe(p)
        return self.soe0 - float(np.sum(d)), d, (on, ti, te, tb, p)

    def final(self, s: float) -> float:
        return self.evaluate(s)[0]

    def model_fuel_g(self, decisions) -> float:
        """Fitted fuel of a decision set, start fuel included (g)."""
        on, ti = decisions[0], decisions[1]
        fuel_w = np.where(on, fuel_power_w(self.st, ti), 0.0)
        return float(np.sum(fuel_w * self.dt) / self.lhv + self.start.fuel_g * np.count_nonzero(engine_starts(on)))


def _solve(st: PmpSteps, vehicle: Vehicle, model: ConvexModel, demand, soe0: float, target: float,
           battery_losses: bool, s_hint: float | None = None):
    """(s, decisions (on, T_i, T_e, T_brake), SoE trajectory, details) for one battery window."""
    sm = _StartSoeModel(st, demand.dt_s, model.energy_j, soe0, vehicle, None, battery_losses)
    ef, controls = solve_equivalence_factor(st, sm, target, demand.time_s, demand.dt_s, s_hint=s_hint)
    details = {"jump": ef.s1 is not None, "s1": ef.s1, "s2": ef.s2, "iterations": ef.iterations,
               "soe_tolerance": target_tolerance(ef)}
    if ef.s1 is None:
        s, dec = ef.s, sm.evaluate(ef.s)[2]
    else:  # a jump: each side's sequence fixed, s solved for it; the cheaper one
        best = None
        for side_s in (ef.s1, ef.s2):
            seq = sm.evaluate(side_s)[2][0]
            fm = _StartSoeModel(st, demand.dt_s, model.energy_j, soe0, vehicle, seq, battery_losses)
            try:
                ef2, ctl = solve_equivalence_factor(st, fm, target, demand.time_s, demand.dt_s, s_hint=side_s)
            except Exception as exc:  # noqa: BLE001 - this side cannot meet the target: the other may
                details.setdefault("side_errors", []).append(str(exc))
                continue
            details["iterations"] += ef2.iterations
            dec = fm.evaluate(ef2.s)[2] if ef2.s1 is None else (*ctl, None)
            fuel = fm.model_fuel_g(dec)
            if best is None or fuel < best[0]:
                best = (fuel, ef2.s, dec, ef2)
        if best is None:
            raise SolverError("start-aware PMP: neither on/off sequence at the jump of SoE_N(s) meets the final "
                              f"SoE target ({'; '.join(details.get('side_errors', []))})")
        _, s, dec, ef2 = best
        details.update({"fixed_sequence_s1": ef2.s1, "fixed_sequence_s2": ef2.s2,
                        "soe_tolerance": target_tolerance(ef2)})
    on, ti, te, tb = (np.asarray(a) for a in dec[:4])
    p = st.elec_power(te) + st.p_aux_w + np.where(engine_starts(on), sm.p_start, 0.0)
    soe = np.concatenate([[soe0], soe0 - np.cumsum(sm.dsoe(p))])
    details["model_fuel_g"] = sm.model_fuel_g((on, ti))
    return s, (on, ti, te, tb), soe, details


FLOOR_REPAIR_PASSES = 3


def _clip_engine_on(st: PmpSteps, vehicle: Vehicle, demand, s: float, on: np.ndarray, forced: np.ndarray,
                    soe0: float, model: ConvexModel, battery_losses: bool):
    """The plant's battery cannot serve steps ``forced`` with the engine off (its SoE on soe_min, which the
    frozen model, ~0.03 above the plant's SoE there, does not see): the engine on there, at the same s (no
    new bisection: a new s would only move the SoE dip and the contact elsewhere), the window of ``st``
    already the plant's (P_batt <= its limit: the engine also feeds the accessories). The sequence nearest
    ``on`` that has them on and keeps the min times (``viterbi_onoff`` on mismatch costs). Returns the
    controls (on, T_i, T_e, T_brake) and the model SoE trajectory (the final SoE is then above the target:
    charge-corrected like any miss)."""
    start = vehicle.engine.start
    assert start is not None
    dt = np.asarray(demand.dt_s, dtype=float)
    step_dt = float(dt[0]) if dt.size else 1.0
    c_on = np.where(on | forced, 0.0, 1.0)
    c_off = np.where(forced | ~st.off_ok & st.traction, np.inf, np.where(on, 1.0, 0.0))
    seq, _ = viterbi_onoff(c_off, c_on, np.zeros(on.size), run_steps(start.min_off_s, step_dt),
                           run_steps(start.min_on_s, step_dt))
    on_d = st.decide(s, False, battery_losses)
    seq, ti, te, tb, _ = decisions_for(st, seq, on_d)
    sm = _StartSoeModel(st, demand.dt_s, model.energy_j, soe0, vehicle, seq, battery_losses)
    p = st.elec_power(te) + st.p_aux_w + np.where(engine_starts(seq), sm.p_start, 0.0)
    soe = np.concatenate([[soe0], soe0 - np.cumsum(sm.dsoe(p))])
    return (seq, ti, te, tb), soe


@compile_once
def _warm_up() -> None:
    """Compile (or load from numba's cache) the Viterbi once per process (``info['compile_s']``, kept out of
    ``cpu_s`` as for the DP)."""
    viterbi_onoff(np.zeros(2), np.zeros(2), np.ones(2), 1, 1)


def solve_pmp_starts(vehicle: Vehicle, demand, soe0: float, model: ConvexModel, fit_s: float, target: float,
                     battery_losses: bool = False, respect_plant_battery: bool = True) -> StrategyResult:
    """``solve_pmp`` (engine on/off) with the vehicle's start model: module docstring."""
    compile_s = _warm_up()
    t0 = time.perf_counter()
    start = vehicle.engine.start
    if start is None:  # pragma: no cover - solve_pmp dispatches here only with a start model
        raise UserError("start-aware PMP needs a start model")
    dt = np.asarray(demand.dt_s, dtype=float)
    if dt.size and float(np.max(np.abs(dt - dt[0]))) > 1e-6:
        raise UserError("PMP with a start model needs a uniform time step (the min on/off times are counted in steps)")
    st = prepare_steps(model, demand.shaft_speed_radps, demand.shaft_torque_nm, demand.gear, vehicle)
    s, ctl, soe, det = _solve(st, vehicle, model, demand, soe0, target, battery_losses)
    window = "frozen"
    violated = np.zeros(ctl[2].shape, bool)
    repaired = 0
    if respect_plant_battery:
        violated, bw = _plant_window_check(vehicle, model, st, demand, ctl, soe[:-1], soe0)
        if violated.any():
            window = "frozen + plant (2 passes)"
            st = prepare_steps(model, demand.shaft_speed_radps, demand.shaft_torque_nm, demand.gear, vehicle, bw)
            s, ctl, soe, det2 = _solve(st, vehicle, model, demand, soe0, target, battery_losses, s_hint=s)
            det2["iterations"] += det["iterations"]
            det = det2
            violated, bw = _plant_window_check(vehicle, model, st, demand, ctl, soe[:-1], soe0, bw)
        for _ in range(FLOOR_REPAIR_PASSES):  # the plant's SoE on soe_min with the engine off: clip there
            forced = violated & st.traction & ~np.asarray(ctl[0], bool)
            if not forced.any():
                break
            st = prepare_steps(model, demand.shaft_speed_radps, demand.shaft_torque_nm, demand.gear, vehicle, bw)
            ctl, soe = _clip_engine_on(st, vehicle, demand, s, np.asarray(ctl[0], bool), forced, soe0, model,
                                       battery_losses)
            repaired += int(np.count_nonzero(forced))
            window = "frozen + plant, engine started where the plant's battery is empty"
            violated, bw = _plant_window_check(vehicle, model, st, demand, ctl, soe[:-1], soe0, bw)
    cpu = time.perf_counter() - t0
    soe_n = float(soe[-1])
    if abs(soe_n - target) > det["soe_tolerance"] and not repaired:
        raise SolverError(f"start-aware PMP final SoE on the convex model {soe_n:.6g} misses the target {target:.6g}")
    on = ctl[0]
    step_dt = float(dt[0]) if dt.size else 1.0
    info = {
        "equivalence_factor": s, "s1": det["s1"], "s2": det["s2"], "switching_step": None, "switching_time_s": None,
        "iterations": det["iterations"], "variant": "battery_losses" if battery_losses else "lossless",
        "soe_final_model": soe_n, "soe_target": target, "soe_target_tolerance": det["soe_tolerance"],
        "soe_min_model": float(soe.min()),
        "soe_max_model": float(soe.max()),
        "unmet_steps_model": int(np.count_nonzero(st.traction & ~st.on_ok)),
        "battery_window": window, "plant_battery_limit_steps": int(np.count_nonzero(violated)), "fit_s": fit_s,
        "start_aware": True, "start_model": start.as_dict(),
        "start_cost_j": vehicle.engine.fuel_lhv_j_per_g * start.fuel_g + s * start.electric_energy_j,
        "min_on_steps": run_steps(start.min_on_s, step_dt), "min_off_steps": run_steps(start.min_off_s, step_dt),
        "starts": int(np.count_nonzero(engine_starts(on))), "jump_in_soe_final": det["jump"],
        "model_fuel_g": det["model_fuel_g"], "compile_s": compile_s, "battery_empty_repair_steps": repaired,
    }
    if det["jump"]:
        info["jump_resolution"] = ("the on/off sequences either side of the jump fixed in turn, s solved for each, "
                                   "the one with less fitted fuel kept")
    controls = Controls.from_arrays(*ctl)
    if not math.isfinite(s):  # pragma: no cover - solve_equivalence_factor raises first
        raise SolverError("start-aware PMP: no equivalence factor")
    return StrategyResult(method="pmp", controls=controls, cpu_s=cpu, engine_onoff=True, info=info)
