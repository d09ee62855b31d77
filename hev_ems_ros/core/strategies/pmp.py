"""Analytical PMP on the convex model (paper section 3.2 and 4, Eq. 27-34; docs/EQUATIONS.md).

Hamiltonian (lossless, the paper's Eq. 27 with battery losses neglected), per step, with the machine
torque T_e as the decision and T_i = T_dem - k_em T_e (k_em = ``speed_ratio_to_engine``):

    H_on(T_e)  = a0 + a1 T_i + a2 T_i^2 + s (b0 + b1 T_e + b2 T_e^2 + P_aux)
    H_off      = s (b0 + b1 T_off + b2 T_off^2 + P_aux),   T_off = T_dem / k_em

Eq. 28 generalised to k_em: dH_on/dT_e = 0 gives

    T_e* = (2 k a2 T_dem + k a1 - s b1) / (2 (k^2 a2 + s b2)),

clipped to the intersection of: machine limits [T_min, T_max] at k_em w; the frozen battery's power
window (P_batt = b-fit + P_aux within [OCV i_min - R i_min^2, OCV i_max - R i_max^2], converted to
torques on the increasing branch of the b-fit); and the engine's range 0 <= T_i <= T_max (T_max(w)
coupled, T_max(w_idle) slipping below idle). H_on is a convex quadratic on an interval, so the clipped
point is the constrained optimum. The engine is on iff H_on(T_e*) <= H_off; H_off is +inf where pure
electric is infeasible (beyond the machine or battery), so there the engine must be on.

Plant engine rules (docs/PLANT.md):
- 0 < w < w_idle with a gear: an on engine slips at idle speed (fuel coefficients of idle speed, which
  the convex model already holds there; T_i <= T_max(w_idle)).
- w = 0 or neutral (standstill): on means idle fuel a0(w_idle), T_i = 0, T_e = 0; T_brake = T_dem.
- above the engine max speed the engine cannot drive: on means idle fuel and no torque.
- braking (T_dem < 0, shaft turning): T_i = 0, regenerate down to the machine/battery limit, the rest is
  friction brake T_brake <= 0. The electric part does not depend on the engine state, so on costs a0:
  off in the on/off case.
Every commanded split balances T_dem = k_em T_e + c T_i + T_brake exactly, except where the demand is
beyond engine + machine + battery together (counted as ``unmet_steps``; the plant flags them).

Engine-on thresholds (paper Eq. 32-33, with the erratum of docs/EQUATIONS.md): minimising H_on over T_i
without active limits, H_on - H_off = a0 - (a1 - s b1' - 2 s b2' T_dem)^2 / (4 (a2 + s b2')) with
b1' = b1 / k, b2' = b2 / k^2, so on iff T_dem <= T1 or T_dem >= T2,
T1,2 = (a1 - s b1' -/+ 2 sqrt(a0 (a2 + s b2'))) / (2 s b2') (``eq32_engine_on_thresholds``).

Equivalence factor: SoE_N(s) on the convex model (frozen OCV, R: P_batt = OCV i - R i^2,
SoE' = SoE - OCV i dt / E_max) is nondecreasing in s. Bisection on a checked bracket in
[0, S_MAX]. With on/off, SoE_N(s) jumps (paper Fig. 5); when the bisection collapses onto a jump
(s2 - s1 <= 1e-12 s2, i.e. at machine precision) without meeting the target, the paper's switching
time (Eq. 34, ``eq34_switching``) is used: s1 before t_s, s2 after. SoE_N(t_s) is nonincreasing in
t_s; the step m in which it crosses the target is found from the cumulative sums, then WITHIN step m
the machine torque is set (engine on, inside the on-interval that contains both the s1 and s2
decisions) so that the step's SoE change is exactly the one needed. That is the same energy as
splitting step m in time at t_s = t_m + theta dt_m (theta reported), but with controls that stay
constant over the step, as the plant requires. The target is then met to rounding on the convex model.

Variant ``battery_losses=True``: H = P_fuel + s OCV i(P_batt), i from Eq. 7 with the frozen R;
minimised over T_e by projected Newton steps from the lossless optimum (H stays convex in T_e).

Piecewise model (``ConvexModel`` with two-branch fits, the default; convex_model.py): P_fuel and P_e
are each the max of convex quadratic pieces, so H_on(T_e) is a convex piecewise quadratic. [lo, hi]
is cut at the breakpoints (piece crossings, T_e = 0, both ends) into intervals with one active
(fuel, electric) pair; in each, Eq. 28 of that pair clipped to the interval is its minimiser, and the
interval with the smallest H wins: exact, closed form. The paper's single quadratics are the case of
one piece each. Battery-loss variant: projected Newton per interval.

The per-step rule is written once, in ``rule.py`` (numba): this module prepares the steps' limits and
pieces with numpy and loops ``rule.decide_step`` over them for each s (``decide_steps``, ``SoeModel``);
``ScalarPmpRule`` calls the same rule for one step (the online EMS).
"""
from __future__ import annotations

import math
import time
from bisect import bisect_right
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..convex_model import ConvexModel, electric_power_of_pieces, model_or_fit
from ..cycles import Demand
from ..errors import InfeasibleError, SolverError, UserError
from ..plant import Controls
from ..vehicle.model import Vehicle
from . import rule
from .base import StrategyResult
from .plant_window import PLANT_NEAR_LIMIT, PLANT_SOE_NEAR, PLANT_WINDOW_MARGIN, plant_limits_w, plant_power_window

S_MAX = 1000.0  # widest equivalence factor tried (dimensionless: W of fuel per W of battery power)
SOE_TOL = 1e-10  # bisection stops when |SoE_N - target| <= SOE_TOL
S_REL_TOL = 1e-12  # ... or when the bracket is this narrow (relative): a jump
# plant-window solves of ``solve_pmp`` (the first included); offset electric fits get more: their PMP's SoE dips
# lower mid-cycle (default vehicle, ARTEMIS motorway 130: the model SoE to 0.19, 14 steps on the plant's soe_min
# after 2 passes, none after 4; docs/CONVEX_MODEL_GAP.md "offset"). Through-origin fits keep 2 (their results).
PLANT_WINDOW_PASSES = 2
PLANT_WINDOW_PASSES_OFFSET = 4


# ---------------------------------------------------------------------------------------------
# per-step data that does not depend on s


@dataclass
class PmpSteps:
    """Everything about the steps that does not depend on s (computed once per solve by ``prepare_steps``;
    the engine-on intervals are ``rule.prepare_step``'s)."""

    k_em: float
    w: np.ndarray  # shaft speed
    t_dem: np.ndarray
    a0: np.ndarray  # engine-on fuel power at T_i = 0 (idle's where the engine cannot drive)
    standstill: np.ndarray  # w <= 0 or neutral
    braking: np.ndarray  # T_dem < 0, shaft turning
    traction: np.ndarray  # the rest
    te_lo: np.ndarray  # engine-on interval for T_e (traction)
    te_hi: np.ndarray
    on_ok: np.ndarray  # the demand can be met with the engine on
    te_off: np.ndarray  # T_e with the engine off (clipped where infeasible)
    off_ok: np.ndarray
    te_brake: np.ndarray  # T_e when braking / at standstill
    ti_max: np.ndarray  # engine torque limit (0 where it cannot drive)
    p_off: np.ndarray  # P_batt (P_e fit + P_aux) with the engine off
    p_brake: np.ndarray  # P_batt when braking / at standstill
    p_aux_w: float
    ocv_v: float
    r_ohm: float
    fuel_pieces: np.ndarray  # (N, P_f, 3) per step, c0 at idle where the engine cannot drive
    electric_pieces: np.ndarray  # (N, P_e, 3) per step
    prepared: np.ndarray  # (N, rule.PREP_COLUMNS): ``rule.prepare_step``'s record of each step
    intervals: np.ndarray  # (N, max intervals, rule.IV_COLUMNS): engine-on intervals (traction steps)
    n_intervals: np.ndarray  # (N,) intervals used per step
    zero_at_idle: bool = False  # the model's P_e(0) = 0 below its pieces (``ConvexModel.electric_zero_at_idle``)

    def elec_power(self, te: np.ndarray) -> np.ndarray:
        """Modelled P_e(T_e) of every step (the max of the electric pieces; 0 at T_e = 0 with an offset fit),
        W, without P_aux."""
        return electric_power_of_pieces(np.moveaxis(self.electric_pieces, 0, -1), te, self.zero_at_idle)

    def decide(self, s: float, engine_onoff: bool, battery_losses: bool, sel: np.ndarray | None = None):
        """``rule.decide_step`` on every step (or the steps ``sel``): (engine_on, T_i, T_e, T_brake, P_batt)."""
        args: tuple[np.ndarray, ...]
        if sel is None:
            args = (self.t_dem, self.ti_max, self.fuel_pieces, self.electric_pieces, self.prepared, self.intervals,
                    self.n_intervals)
        else:
            args = tuple(np.ascontiguousarray(a[sel]) for a in (self.t_dem, self.ti_max, self.fuel_pieces,
                                                                  self.electric_pieces, self.prepared,
                                                                  self.intervals, self.n_intervals))
        t_dem, ti_max, fp, ep, prep, iv, n_iv = args
        return rule.decide_steps_loop(self.k_em, t_dem, ti_max, fp, ep, self.p_aux_w, self.ocv_v, self.r_ohm, prep,
                                      iv, n_iv, float(s), bool(engine_onoff), bool(battery_losses))


def battery_power_limits_w(model: ConvexModel) -> tuple[float, float]:
    """(P_lo <= 0, P_hi >= 0) of the frozen battery at its current limits (Eq. 24: P = OCV i - R i^2)."""
    ocv, r = model.ocv_v, model.r_ohm
    i_max = min(model.i_max_a, ocv / (2.0 * r))
    i_min = model.i_min_a
    return ocv * i_min - r * i_min * i_min, ocv * i_max - r * i_max * i_max


def _invert_pieces(ep, p):
    """Smallest T on the increasing side with max_j piece_j(T) = p (min of the pieces' larger roots)."""
    best, any_ok = None, False
    for j in range(ep.shape[0]):
        r, ok = rule.larger_root(float(ep[j, 0]), float(ep[j, 1]), float(ep[j, 2]), float(p))
        if ok:
            best = float(r) if best is None else min(best, float(r))
            any_ok = True
    return best, any_ok


def step_limits(model: ConvexModel, shaft_speed_radps, gear, vehicle: Vehicle | None = None):
    """(engine T_max or 0 where it cannot drive, machine T_min, machine T_max) per step.

    With ``vehicle`` the true curves (what the plant clips to); else the model's node values
    interpolated in speed (close, but may exceed the true limit between nodes).
    """
    w = np.asarray(shaft_speed_radps, dtype=float)
    gear = np.asarray(gear)
    k = model.speed_ratio_to_engine
    w_idle, w_max = model.engine_idle_speed_radps, model.engine_max_speed_radps
    can_drive = (gear > 0) & (w > 0.0) & (w <= w_max)
    w_e = k * w
    over = w_e > model.machine_max_speed_radps
    if vehicle is not None:
        t_eng = vehicle.engine.max_torque_nm(np.clip(w, w_idle, w_max))
        m_lo = vehicle.machine.min_torque_nm(w_e)
        m_hi = vehicle.machine.max_torque_nm(w_e)
    else:
        sp = model.speeds_radps
        t_eng = np.interp(w, sp, model.engine_torque_max_nm)
        m_lo = np.interp(w, sp, model.machine_torque_min_nm)
        m_hi = np.interp(w, sp, model.machine_torque_max_nm)
    t_eng = np.where(can_drive, np.maximum(t_eng, 0.0), 0.0)
    m_lo = np.where(over, 0.0, np.minimum(m_lo, 0.0))
    m_hi = np.where(over, 0.0, np.maximum(m_hi, 0.0))
    return t_eng, m_lo, m_hi, can_drive


def prepare_steps(model: ConvexModel, shaft_speed_radps, shaft_torque_nm, gear,
                  vehicle: Vehicle | None = None, battery_window_w=None) -> PmpSteps:
    """The s-independent part of the rule for arrays of steps (limits and pieces vectorised, then
    ``rule.prepare_step`` per step).

    ``battery_window_w``: (P_lo, P_hi) of P_batt, scalars or per step; default the frozen battery's.
    """
    w, t, gear = np.broadcast_arrays(np.asarray(shaft_speed_radps, dtype=float),
                                     np.asarray(shaft_torque_nm, dtype=float), np.asarray(gear))
    w, t, gear = np.ascontiguousarray(w), np.ascontiguousarray(t), np.ascontiguousarray(gear, dtype=np.int64)
    k = float(model.speed_ratio_to_engine)
    ti_max, m_lo, m_hi, can_drive = step_limits(model, w, gear, vehicle)
    fp = model.fuel_pieces_at(w)
    fp[:, 0] = np.where(can_drive, fp[:, 0], model.fuel_pieces_at(model.engine_idle_speed_radps)[:, 0, None])
    ep = model.electric_pieces_at(w)
    fuel_pieces = np.ascontiguousarray(np.moveaxis(fp, -1, 0))  # (N, P, 3)
    electric_pieces = np.ascontiguousarray(np.moveaxis(ep, -1, 0))
    p_lo, p_hi = battery_power_limits_w(model) if battery_window_w is None else battery_window_w
    p_lo = np.ascontiguousarray(np.broadcast_to(np.asarray(p_lo, dtype=float), w.shape))
    p_hi = np.ascontiguousarray(np.broadcast_to(np.asarray(p_hi, dtype=float), w.shape))
    pa = float(model.accessory_power_w)
    max_iv = rule.max_intervals(fp.shape[0], ep.shape[0])
    prep, iv, n_iv = rule.prepare_steps_loop(k, w, gear, t, fuel_pieces, electric_pieces,
                                             np.ascontiguousarray(ti_max, dtype=float), np.ascontiguousarray(m_lo),
                                             np.ascontiguousarray(m_hi), p_lo, p_hi, pa, max_iv,
                                             bool(model.electric_zero_at_idle))
    traction = prep[:, rule.PREP_TRACTION] != 0.0
    standstill = prep[:, rule.PREP_STANDSTILL] != 0.0
    return PmpSteps(k_em=k, w=w, t_dem=t, a0=prep[:, rule.PREP_A0].copy(), standstill=standstill,
                    braking=~standstill & ~traction, traction=traction, te_lo=prep[:, rule.PREP_TE_LO].copy(),
                    te_hi=prep[:, rule.PREP_TE_HI].copy(), on_ok=prep[:, rule.PREP_ON_OK] != 0.0,
                    te_off=prep[:, rule.PREP_TE_OFF].copy(), off_ok=prep[:, rule.PREP_OFF_OK] != 0.0,
                    te_brake=prep[:, rule.PREP_TE_BRAKE].copy(), ti_max=np.ascontiguousarray(ti_max, dtype=float),
                    p_off=prep[:, rule.PREP_P_OFF].copy(), p_brake=prep[:, rule.PREP_P_BRAKE].copy(), p_aux_w=pa,
                    ocv_v=float(model.ocv_v), r_ohm=float(model.r_ohm), fuel_pieces=fuel_pieces,
                    electric_pieces=electric_pieces, prepared=prep, intervals=iv, n_intervals=n_iv,
                    zero_at_idle=bool(model.electric_zero_at_idle))


# ---------------------------------------------------------------------------------------------
# the rule (rule.py) over arrays of steps


def eq32_engine_on_thresholds(a0, a1, a2, b1, b2, s, k_em: float = 1.0, printed: bool = False):
    """(T_lim1, T_lim2) of Eq. 32-33: engine on iff T_dem <= T_lim1 or T_dem >= T_lim2.

    Valid where no torque limit is active and b2 > 0. ``printed=True`` gives the paper's printed
    formula (no factor 2 on the root), which the erratum in docs/EQUATIONS.md corrects.
    """
    b1p, b2p = b1 / k_em, b2 / (k_em * k_em)
    root = np.sqrt(a0 * (a2 + s * b2p))
    root = root if printed else 2.0 * root
    return (a1 - s * b1p - root) / (2.0 * s * b2p), (a1 - s * b1p + root) / (2.0 * s * b2p)


def decide_steps(st: PmpSteps, s: float, engine_onoff: bool = True, battery_losses: bool = False):
    """(engine_on, T_i, T_e, T_brake, P_batt) for all steps at equivalence factor ``s`` (``rule.decide_step``)."""
    return st.decide(s, engine_onoff, battery_losses)


def pmp_decide(model: ConvexModel, shaft_speed_radps, shaft_torque_nm, gear, s: float, engine_onoff: bool = True,
               vehicle: Vehicle | None = None, battery_losses: bool = False, battery_window_w=None):
    """The PMP decision for arrays of steps: (engine_on, engine_torque_nm, motor_torque_nm, brake_torque_nm).

    ``vehicle`` (optional) gives the true torque limits; without it the model's interpolated ones.
    ``battery_window_w`` (optional): (P_lo, P_hi) of P_batt in W instead of the frozen battery's, e.g.
    the plant's ``battery.power_limits_w(measured SoE)`` online.
    """
    st = prepare_steps(model, shaft_speed_radps, shaft_torque_nm, gear, vehicle, battery_window_w)
    on, ti, te, tb, _ = decide_steps(st, float(s), engine_onoff, battery_losses)
    return on, ti, te, tb


# ---------------------------------------------------------------------------------------------
# the same rule for one step (the online EMS): Python floats in, ``rule.decide_one``


class OneStepDecision(NamedTuple):
    """``ScalarPmpRule.decide_step``: the split, the modelled battery power of it and the limits it used."""

    engine_on: bool
    engine_torque_nm: float
    motor_torque_nm: float
    brake_torque_nm: float
    battery_power_fit_w: float  # P_e fit (max of the electric pieces) at the machine torque + P_aux
    machine_min_torque_nm: float  # the limit curve at the machine speed (0 beyond the machine's max speed)
    machine_max_torque_nm: float
    engine_max_torque_nm: float  # the limit curve at the (clipped) shaft speed; NaN where the engine cannot drive


class ScalarPmpRule:
    """``pmp_decide`` for one step at a time (Python floats; the rule is ``rule.decide_one``)."""

    def __init__(self, model: ConvexModel, vehicle: Vehicle | None = None) -> None:
        self.k = float(model.speed_ratio_to_engine)
        self.speeds_radps = np.ascontiguousarray(model.speeds_radps, dtype=float)
        self._sp = [float(v) for v in model.speeds_radps]
        self._b_fit = [[float(v) for v in getattr(model, n)] for n in ("b0", "b1", "b2")]
        self.w_idle = float(model.engine_idle_speed_radps)
        self.w_max = float(model.engine_max_speed_radps)
        self.wm_max = float(model.machine_max_speed_radps)
        self.p_aux = float(model.accessory_power_w)
        self.ocv_v, self.r_ohm = float(model.ocv_v), float(model.r_ohm)
        self.p_lo, self.p_hi = battery_power_limits_w(model)
        self.fuel_pieces = np.ascontiguousarray(model.fuel_pieces, dtype=float)  # (P, nodes, 3)
        self.electric_pieces = np.ascontiguousarray(model.electric_pieces, dtype=float)
        self.zero_at_idle = bool(model.electric_zero_at_idle)  # P_e(0) = 0 below the pieces (offset fits)
        self.fuel_c0_idle = np.array([self._interp([float(v) for v in model.fuel_pieces[i, :, 0]], self.w_idle)
                                      for i in range(model.fuel_pieces.shape[0])])
        self.max_intervals = int(rule.max_intervals(model.fuel_pieces.shape[0], model.electric_pieces.shape[0]))
        self.engine_max_torque_nm: Callable[[float], float]  # at shaft speed
        self.machine_min_torque_nm: Callable[[float], float]  # at machine speed
        self.machine_max_torque_nm: Callable[[float], float]
        if vehicle is not None:
            self.engine_max_torque_nm = vehicle.engine.max_torque.scalar
            self.machine_min_torque_nm = vehicle.machine.min_torque.scalar
            self.machine_max_torque_nm = vehicle.machine.max_torque.scalar
        else:
            t_eng = [float(v) for v in model.engine_torque_max_nm]
            m_lo = [float(v) for v in model.machine_torque_min_nm]
            m_hi = [float(v) for v in model.machine_torque_max_nm]
            # node values are indexed by SHAFT speed: map the machine speed back
            self.engine_max_torque_nm = lambda w: self._interp(t_eng, w)
            self.machine_min_torque_nm = lambda w_e: self._interp(m_lo, w_e / self.k)
            self.machine_max_torque_nm = lambda w_e: self._interp(m_hi, w_e / self.k)
        self._vehicle = vehicle is not None
        if vehicle is not None:
            curves = (vehicle.engine.max_torque, vehicle.machine.min_torque, vehicle.machine.max_torque)
            xy = [np.ascontiguousarray(a, dtype=float) for c in curves for a in (c.x, c.y)]
        else:
            xy = [self.speeds_radps, np.ascontiguousarray(model.engine_torque_max_nm, dtype=float)]
            for ys in (model.machine_torque_min_nm, model.machine_torque_max_nm):
                xy += [self.speeds_radps, np.ascontiguousarray(ys, dtype=float)]
        # the torque limits for rule.torque_limits and the model's P_e(0) flag, packed (one array: one argument)
        self._limit_tables = rule.pack_limits(self.w_idle, self.w_max, self.wm_max, xy, self._vehicle,
                                              self.zero_at_idle)

    def _interp(self, ys: list[float], x: float) -> float:
        xs = self._sp
        if x <= xs[0]:
            return ys[0]
        if x >= xs[-1]:
            return ys[-1]
        i = bisect_right(xs, x) - 1
        return (ys[i + 1] - ys[i]) / (xs[i + 1] - xs[i]) * (x - xs[i]) + ys[i]  # np.interp's formula

    def electric_fit_coefficients(self, w: float) -> tuple[float, float, float]:
        """(b0, b1, b2) of the model's single-quadratic electric fit (Eq. 26) at shaft speed w."""
        return tuple(self._interp(c, w) for c in self._b_fit)  # type: ignore[return-value]

    def electric_power_fit(self, w: float, te: float) -> float:
        """The model's P_e at machine torque te, shaft speed w (max of the electric pieces; 0 at te = 0 with an
        offset fit), W."""
        return float(rule.electric_power_fit(self.speeds_radps, self.electric_pieces, w, te, self.zero_at_idle))

    def decide(self, w: float, t_dem: float, gear: int, s: float, engine_onoff: bool = True,
               battery_window_w: tuple[float, float] | None = None) -> tuple[bool, float, float, float]:
        """(engine_on, engine_torque_nm, motor_torque_nm, brake_torque_nm) for one step.

        ``battery_window_w``: (P_lo, P_hi) of P_batt instead of the frozen battery's (as ``pmp_decide``).
        """
        d = self.decide_step(w, t_dem, gear, s, engine_onoff, battery_window_w)
        return d.engine_on, d.engine_torque_nm, d.motor_torque_nm, d.brake_torque_nm

    def decide_step(self, w: float, t_dem: float, gear: int, s: float, engine_onoff: bool = True,
                    battery_window_w: tuple[float, float] | None = None) -> OneStepDecision:
        """``decide`` with the modelled battery power of the split and the torque limits of the step.

        Limits as ``step_limits`` for one step (``rule.torque_limits``): machine limits at machine speed
        ``k w`` (0 beyond its max speed), the engine's at ``w`` clipped to [w_idle, w_max] (vehicle curves)
        or at ``w`` (model nodes), NaN where it cannot drive."""
        p_lo, p_hi = (self.p_lo, self.p_hi) if battery_window_w is None else battery_window_w
        on, ti, te, tb, p, m_lo_raw, m_hi_raw, t_eng_raw = rule.decide_one(
            self.speeds_radps, self.fuel_pieces, self.electric_pieces, self.fuel_c0_idle, self.k, float(w), int(gear),
            float(t_dem), float(s), bool(engine_onoff), float(p_lo), float(p_hi), self.p_aux, self.ocv_v, self.r_ohm,
            False, self.max_intervals, self._limit_tables)
        return OneStepDecision(bool(on), float(ti), float(te), float(tb), float(p), m_lo_raw, m_hi_raw, t_eng_raw)


# ---------------------------------------------------------------------------------------------
# equivalence factor


def eq9_soe_decrease(p_batt_w: np.ndarray, ocv_v: float, r_ohm: float, dt_s: np.ndarray, energy_j: float):
    """Eq. 9 with the frozen battery: the SoE decrease of each step, OCV i dt / E_max (i from Eq. 7)."""
    return ocv_v * rule.eq7_battery_current(p_batt_w, ocv_v, r_ohm) * dt_s / energy_j


class SoeModel:
    """Final SoE on the convex model for a constant s (no plant).

    ``final(s)`` is the bisection's path: only the traction steps depend on s, so it decides those
    (compacted once) and adds the constant SoE change of the others; the decisions are
    ``rule.decide_step``'s, so ``final`` and ``evaluate`` agree bit for bit.
    """

    def __init__(self, steps: PmpSteps, dt_s: np.ndarray, energy_j: float, soe0: float, engine_onoff: bool,
                 battery_losses: bool) -> None:
        self.st, self.dt, self.e = steps, np.asarray(dt_s, dtype=float), energy_j
        self.soe0, self.onoff, self.losses = soe0, engine_onoff, battery_losses
        self.calls = 0
        tr = steps.traction
        self._traction = np.nonzero(tr)[0]
        self._fixed = float(np.sum(self.dsoe(np.where(tr, 0.0, steps.p_brake)) * ~tr))
        self._weight = steps.ocv_v * self.dt[tr] / energy_j
        self._compact = tuple(np.ascontiguousarray(a[tr]) for a in (steps.t_dem, steps.ti_max, steps.fuel_pieces,
                                                                     steps.electric_pieces, steps.prepared,
                                                                     steps.intervals, steps.n_intervals))

    def dsoe(self, p_batt: np.ndarray) -> np.ndarray:
        """SoE decrease per step: OCV i dt / E_max (Eq. 9)."""
        st = self.st
        return eq9_soe_decrease(p_batt, st.ocv_v, st.r_ohm, self.dt, self.e)

    def evaluate(self, s: float):
        """(SoE_N, per-step SoE decrease, decisions) via ``decide_steps``."""
        self.calls += 1
        dec = decide_steps(self.st, s, self.onoff, self.losses)
        d = self.dsoe(dec[4])
        return self.soe0 - float(np.sum(d)), d, dec

    def final(self, s: float) -> float:
        """SoE_N at constant s (lossless: traction steps only; the battery-loss variant through ``evaluate``)."""
        if self.losses:
            return self.evaluate(s)[0]
        self.calls += 1
        st = self.st
        t_dem, ti_max, fp, ep, prep, iv, n_iv = self._compact
        p = rule.decide_steps_loop(st.k_em, t_dem, ti_max, fp, ep, st.p_aux_w, st.ocv_v, st.r_ohm, prep, iv, n_iv,
                                   float(s), self.onoff, False)[4]
        i = rule.eq7_battery_current(p, st.ocv_v, st.r_ohm)
        return self.soe0 - self._fixed - float(np.dot(i, self._weight))


def final_soe_vs_s(model: ConvexModel, demand: Demand, s_values, soe0: float = 0.5, engine_onoff: bool = True,
                   vehicle: Vehicle | None = None, battery_losses: bool = False) -> np.ndarray:
    """Final SoE on the convex model for each constant s (the paper's Fig. 5)."""
    st = prepare_steps(model, demand.shaft_speed_radps, demand.shaft_torque_nm, demand.gear, vehicle)
    sm = SoeModel(st, demand.dt_s, model.energy_j, soe0, engine_onoff, battery_losses)
    return np.array([sm.final(float(s)) for s in np.atleast_1d(s_values)])


def _bracket(sm: SoeModel, target: float, start: tuple[float, float] = (1.0, 4.0)):
    """(s_lo, SoE_N(s_lo), s_hi, SoE_N(s_hi)) with SoE_N(s_lo) < target < SoE_N(s_hi), s in [0, S_MAX].

    Starts from [1, 4] and widens geometrically; raises InfeasibleError naming the reachable range
    when even [0, S_MAX] does not bracket the target.
    """
    s_lo, s_hi = min(start[0], 0.25 * S_MAX), min(start[1], S_MAX)
    f_lo, f_hi = sm.final(s_lo), sm.final(s_hi)
    while f_lo > target:
        if s_lo == 0.0:
            raise InfeasibleError(
                f"final SoE target {target:.6g} unreachable: the convex model reaches SoE_N in "
                f"[{f_lo:.6g}, {sm.final(S_MAX):.6g}] for s in [0, {S_MAX:g}] (the target is below it: "
                f"even free electric energy cannot discharge the battery that far)")
        s_hi, f_hi = s_lo, f_lo
        s_lo = s_lo / 4.0 if s_lo > 1e-3 else 0.0
        f_lo = sm.final(s_lo)
    while f_hi < target:
        if s_hi >= S_MAX:
            raise InfeasibleError(
                f"final SoE target {target:.6g} unreachable: the convex model reaches SoE_N in "
                f"[{sm.final(0.0):.6g}, {f_hi:.6g}] for s in [0, {S_MAX:g}] (the target is above it: "
                f"the engine cannot charge the battery that much)")
        s_lo, f_lo = s_hi, f_hi
        s_hi = min(4.0 * s_hi, S_MAX)
        f_hi = sm.final(s_hi)
    return s_lo, f_lo, s_hi, f_hi


@dataclass
class EquivalenceFactor:
    s: float  # s* (continuous) or the midpoint of s1, s2
    s1: float | None
    s2: float | None
    switching_step: int | None
    switching_time_s: float | None
    iterations: int
    # |SoE change of the switching step at s1 - at s2|: the most the final SoE can miss the target by when no
    # control of that step gives the exact change (an offset model's P_e jumps from 0 at idle to b0; eq34_switching)
    switch_soe_span: float = 0.0


#: |SoE_N - target| accepted on the convex model (beyond it a solve is an error), unless the switching step's own
#: resolution (``EquivalenceFactor.switch_soe_span``) is coarser
SOE_TARGET_TOL = 1e-4


def target_tolerance(ef: EquivalenceFactor) -> float:
    """The final-SoE tolerance of a solve that ended with ``ef``: ``SOE_TARGET_TOL``, or the switching step's span."""
    return max(SOE_TARGET_TOL, ef.switch_soe_span * (1.0 + 1e-9))


def eq34_switching(st: PmpSteps, sm: SoeModel, r1, r2, target: float, time_s: np.ndarray, dt_s: np.ndarray):
    """Eq. 34, the switching time t_s: controls of s1 before the switching step, s2 after, the switching step
    itself refined (module docstring). Returns ((engine_on, T_i, T_e, T_brake), step, t_s)."""
    d1, d2 = r1[1], r2[1]
    n = d1.size
    # F(m): steps < m at s1, >= m at s2; F(0) = SoE_N(s2) >= target >= F(N) = SoE_N(s1), nonincreasing
    c1 = np.concatenate([[0.0], np.cumsum(d1)])
    c2 = np.concatenate([[0.0], np.cumsum(d2)])
    f = sm.soe0 - (c1 + (c2[-1] - c2))
    below = np.nonzero(f[1:] < target)[0]
    m = int(below[0]) if below.size else n - 1
    need = sm.soe0 - target - c1[m] - (c2[-1] - c2[m + 1])  # SoE decrease that step m must make
    span = d1[m] - d2[m]
    theta = float(np.clip((f[m] - target) / span, 0.0, 1.0)) if span > 0 else 0.0
    on1, ti1, te1, tb1, _ = r1[2]
    on2, ti2, te2, tb2, _ = r2[2]
    on = np.concatenate([on1[:m], on2[m:]])
    ti = np.concatenate([ti1[:m], ti2[m:]])
    te = np.concatenate([te1[:m], te2[m:]])
    tb = np.concatenate([tb1[:m], tb2[m:]])
    # within step m: the machine torque whose SoE change is `need` (engine on; the on-interval holds both
    # decisions, see module docstring), by inverting i -> P_batt -> P_e -> T_e on the b-fit
    ocv, r = st.ocv_v, st.r_ohm
    i_need = need * sm.e / (ocv * dt_s[m])
    p_e = ocv * i_need - r * i_need * i_need - st.p_aux_w
    t_m, ok = _invert_pieces(st.electric_pieces[m], p_e)
    lo_m, hi_m = min(te1[m], te2[m]), max(te1[m], te2[m])
    te_m = float(np.clip(t_m, lo_m, hi_m)) if ok else (te1[m] if theta >= 0.5 else te2[m])
    if st.traction[m]:
        on[m] = on1[m] or on2[m] or bool(on[m])
        te[m] = te_m
        ti[m] = st.t_dem[m] - st.k_em * te_m if on[m] else 0.0
        tb[m] = 0.0
    t_s = float(time_s[m] + theta * dt_s[m])
    return (on, ti, te, tb), m, t_s


def solve_equivalence_factor(st: PmpSteps, sm: SoeModel, target: float, time_s, dt_s, s_hint: float | None = None):
    """s* on the final SoE (checked bracket), with the switching time at a jump.

    Plain bisection (the paper's dichotomy). With ``s_hint`` (the s* of a previous pass, e.g. the
    plant-window pass of ``solve_pmp``): the first bracket is +-5 % around it (still checked and
    widened) and the search is a safeguarded regula falsi (Illinois) while SoE_N(s) behaves
    continuously (the bracket halves at least every two steps), bisection from the first step that
    does not, so a jump (on/off) is still bracketed to S_REL_TOL. Returns (EquivalenceFactor, (engine_on,
    T_i, T_e, T_brake)).
    """
    start = (1.0, 4.0) if s_hint is None or not (0.0 < s_hint < S_MAX) else (0.95 * s_hint, 1.05 * s_hint)
    s_lo, f_lo, s_hi, f_hi = _bracket(sm, target, start)
    outer_lo, outer_hi = s_lo == 0.0, s_hi >= S_MAX  # the bracket reached the edge of [0, S_MAX]
    s_star = None
    if abs(f_lo - target) <= SOE_TOL:
        s_star = s_lo
    elif abs(f_hi - target) <= SOE_TOL:
        s_star = s_hi
    regula, g_lo, g_hi, side, width_2 = s_hint is not None, f_lo - target, f_hi - target, 0, [math.inf, math.inf]
    while s_star is None:
        mid = 0.5 * (s_lo + s_hi)
        if not (s_lo < mid < s_hi) or s_hi - s_lo <= S_REL_TOL * s_hi:
            break
        if regula:
            if s_hi - s_lo > 0.5 * width_2[0]:  # two steps without halving: a jump or worse, bisect from now on
                regula = False
            else:
                x = s_lo - g_lo * (s_hi - s_lo) / (g_hi - g_lo)
                if s_lo < x < s_hi:
                    mid = x
            width_2 = [width_2[1], s_hi - s_lo]
        f_mid = sm.final(mid)
        if abs(f_mid - target) <= SOE_TOL:
            s_star = mid
        elif f_mid < target:
            s_lo, f_lo = mid, f_mid
            g_lo = f_mid - target
            g_hi = 0.5 * g_hi if side == -1 else g_hi  # Illinois: the kept end twice in a row
            side = -1
        else:
            s_hi, f_hi = mid, f_mid
            g_hi = f_mid - target
            g_lo = 0.5 * g_lo if side == 1 else g_lo
            side = 1
    if s_star is not None:
        if (outer_lo and s_star <= 1e-9) or (outer_hi and s_star >= S_MAX * (1.0 - 1e-9)):
            raise SolverError(f"equivalence factor converged to the edge of its bracket (s = {s_star:.6g}, "
                              f"bracket [0, {S_MAX:g}]): no interior optimum")
        on, ti, te, tb, _ = sm.evaluate(s_star)[2]
        return EquivalenceFactor(s_star, None, None, None, None, sm.calls), (on, ti, te, tb)
    if (outer_lo and s_hi <= 1e-9) or (outer_hi and s_lo >= S_MAX * (1.0 - 1e-9)):
        raise SolverError(f"equivalence factor ended on the edge of its bracket (s in [{s_lo:.6g}, {s_hi:.6g}], "
                          f"bracket [0, {S_MAX:g}]): SoE_N jumps there from {f_lo:.6g} to {f_hi:.6g}")
    r_lo, r_hi = sm.evaluate(s_lo), sm.evaluate(s_hi)
    controls, m, t_s = eq34_switching(st, sm, r_lo, r_hi, target, np.asarray(time_s, float), np.asarray(dt_s, float))
    span = float(abs(r_lo[1][m] - r_hi[1][m]))
    return EquivalenceFactor(0.5 * (s_lo + s_hi), s_lo, s_hi, m, t_s, sm.calls, span), controls


# ---------------------------------------------------------------------------------------------


def _plant_window_check(vehicle: Vehicle, model: ConvexModel, st: PmpSteps, demand: Demand, controls: tuple,
                        soe_model: np.ndarray, soe0: float, window: tuple | None = None):
    """``plant_power_window`` for the commanded machine torques along the model SoE and, where the battery
    comes near a plant limit or the model SoE near the SoE window (``PLANT_SOE_NEAR``), along the PLANT's
    own SoE under the same controls too, the SoE window included there (the plant's SoE drifts from the
    model's by up to ~0.03, on NEDC too: enough to move a limit, or to put the plant on soe_min where the
    model still has charge): (violated steps, (P_lo, P_hi) per step), the window intersected with the frozen
    one (and with ``window``, a previous pass's) and never excluding T_e = 0 unless the plant itself cannot
    supply the accessories there (its SoE on soe_min: then the engine must also charge, P_batt <= the
    plant's limit). The plant run (~5 ms per 1000 steps) is skipped when no step is near a limit."""
    te = controls[2]
    p_true = vehicle.machine.electric_power_w(st.k_em * st.w, te)
    moving = st.w > 0.0
    p_lo_pl, p_hi_pl = vehicle.battery.power_limits_w(soe_model)
    p_batt = p_true + st.p_aux_w
    near = moving & ((p_batt > (1.0 - PLANT_NEAR_LIMIT) * p_hi_pl) | (p_batt < (1.0 - PLANT_NEAR_LIMIT) * p_lo_pl))
    lo_soe, hi_soe = vehicle.battery.soe_limits
    near_soe = bool(np.any((soe_model < lo_soe + PLANT_SOE_NEAR) | (soe_model > hi_soe - PLANT_SOE_NEAR)))
    soe_plant = None
    dt = np.asarray(demand.dt_s, dtype=float)
    if near.any() or near_soe:
        from ..plant import Plant

        soe_plant = Plant(vehicle).simulate(demand, Controls.from_arrays(*controls), soe0).soe_start
    violated, lo, hi = plant_power_window(vehicle, p_true, st.elec_power(te), moving, soe_model, soe_plant,
                                          dt_s=dt)
    f_lo, f_hi = battery_power_limits_w(model)
    floor: np.ndarray | float = st.p_aux_w
    if soe_plant is not None:  # where the plant cannot even supply the accessories (on soe_min)
        plant_hi = plant_limits_w(vehicle, soe_model, soe_plant, dt)[1]
        floor = np.minimum(st.p_aux_w, plant_hi * (1.0 - PLANT_WINDOW_MARGIN))
    hi = np.maximum(np.minimum(f_hi, hi), floor)  # never below what the accessories need at T_e = 0 (as above)
    lo = np.minimum(np.maximum(f_lo, lo), 0.0)
    if window is not None:
        lo, hi = np.maximum(lo, window[0]), np.minimum(hi, window[1])
        hi = np.maximum(hi, lo)
    return violated, (lo, hi)


def _soe_trajectory(st: PmpSteps, sm: SoeModel, te: np.ndarray, soe0: float) -> np.ndarray:
    """SoE at the START of each step and at the end of the last on the convex model (N + 1 values)."""
    p = st.elec_power(te) + st.p_aux_w
    return np.concatenate([[soe0], soe0 - np.cumsum(sm.dsoe(p))])


def solve_pmp(vehicle: Vehicle, demand: Demand, soe0: float = 0.5, engine_onoff: bool = True,
              model: ConvexModel | None = None,
              soe_target: float | None = None, battery_losses: bool = False,
              respect_plant_battery: bool = True, plant_soe_target: bool = False,
              plant_soe_max_solves: int = 4) -> StrategyResult:
    """Offline analytical PMP over the whole demand (method "pmp").

    The final SoE on the convex model meets ``soe_target`` (default: ``soe0``). ``cpu_s`` excludes the
    model fit (``info["fit_s"]`` when it was done here).

    ``respect_plant_battery``: the frozen battery's power window is wider than the plant's where the
    plant's R(SoE) or OCV(SoE) is less favourable (or the b-fit underestimates P_e): a split at the
    frozen limit is then saturated by the plant (unmet demand). When the solution does that anywhere
    along its convex-model SoE trajectory, it is solved once more with the window tightened there
    (``_plant_window_check``, ``plant_window.plant_power_window``); ``info["battery_window"]`` says which
    window was used.

    ``plant_soe_target`` (option, default off): meet the target on the ORIGINAL plant instead: after the
    usual solve the controls are simulated on the plant and the model target is shifted by the plant's
    miss (secant, at most ``plant_soe_max_solves`` more PMP solves + plant simulations) until the plant's
    final SoE is within 1e-3 (``plant_target.match_plant_final_soe``; ``info["soe_final_plant"]``,
    ``info["plant_soe_iterations"]``, ``info["soe_target_model"]``). ``cpu_s`` includes all of it.
    """
    model, fit_s = model_or_fit(vehicle, model)
    if plant_soe_target:
        from .plant_target import match_plant_final_soe

        target = float(soe0 if soe_target is None else soe_target)

        def solve(model_target: float) -> StrategyResult:
            return solve_pmp(vehicle, demand, soe0, engine_onoff, model, model_target, battery_losses,
                             respect_plant_battery)

        res = match_plant_final_soe(solve, solve(target), vehicle, demand, float(soe0), target, plant_soe_max_solves)
        res.info["fit_s"] = fit_s
        return res
    t0 = time.perf_counter()
    target = float(soe0 if soe_target is None else soe_target)
    lo, hi = vehicle.battery.soe_limits
    for name, v in (("soe0", soe0), ("soe_target", target)):
        if not (lo <= v <= hi):
            raise UserError(f"{name} = {v} is outside the battery's soe_limits [{lo}, {hi}]")
    soe0 = float(soe0)
    if engine_onoff and vehicle.engine.start is not None:  # start cost and min times: pmp_starts.py
        from .pmp_starts import solve_pmp_starts

        return solve_pmp_starts(vehicle, demand, soe0, model, fit_s, target, battery_losses, respect_plant_battery)
    window = "frozen"
    st = prepare_steps(model, demand.shaft_speed_radps, demand.shaft_torque_nm, demand.gear, vehicle)
    sm = SoeModel(st, demand.dt_s, model.energy_j, soe0, engine_onoff, battery_losses)
    ef, (on, ti, te, tb) = solve_equivalence_factor(st, sm, target, demand.time_s, demand.dt_s)
    soe = _soe_trajectory(st, sm, te, soe0)
    iterations = ef.iterations
    violated = np.zeros(te.shape, bool)
    if respect_plant_battery:
        violated, bw = _plant_window_check(vehicle, model, st, demand, (on, ti, te, tb), soe[:-1], soe0)
        passes = 1
        max_passes = PLANT_WINDOW_PASSES_OFFSET if model.electric_zero_at_idle else PLANT_WINDOW_PASSES
        while violated.any() and passes < max_passes:
            passes += 1
            window = f"frozen + plant ({passes} passes)"
            st = prepare_steps(model, demand.shaft_speed_radps, demand.shaft_torque_nm, demand.gear, vehicle, bw)
            sm = SoeModel(st, demand.dt_s, model.energy_j, soe0, engine_onoff, battery_losses)
            ef, (on, ti, te, tb) = solve_equivalence_factor(st, sm, target, demand.time_s, demand.dt_s, s_hint=ef.s)
            soe = _soe_trajectory(st, sm, te, soe0)
            iterations += ef.iterations
            violated, bw = _plant_window_check(vehicle, model, st, demand, (on, ti, te, tb), soe[:-1], soe0, bw)
    cpu = time.perf_counter() - t0
    soe_n = float(soe[-1])
    if abs(soe_n - target) > target_tolerance(ef):
        raise SolverError(f"PMP final SoE on the convex model {soe_n:.6g} misses the target {target:.6g}")
    info = {
        "equivalence_factor": ef.s, "s1": ef.s1, "s2": ef.s2, "switching_step": ef.switching_step,
        "switching_time_s": ef.switching_time_s, "iterations": iterations,
        "variant": "battery_losses" if battery_losses else "lossless",
        "soe_final_model": soe_n, "soe_target": target, "soe_target_tolerance": target_tolerance(ef),
        "soe_min_model": float(soe.min()), "soe_max_model": float(soe.max()),
        "unmet_steps_model": int(np.count_nonzero(st.traction & ~st.on_ok)),
        "battery_window": window, "plant_battery_limit_steps": int(np.count_nonzero(violated)),
        "fit_s": fit_s,
    }
    controls = Controls.from_arrays(on, ti, te, tb)
    return StrategyResult(method="pmp", controls=controls, cpu_s=cpu, engine_onoff=engine_onoff, info=info)


__all__ = ["SOE_TARGET_TOL", "target_tolerance", "EquivalenceFactor", "OneStepDecision", "PmpSteps", "ScalarPmpRule",
           "SoeModel", "battery_power_limits_w",
           "decide_steps", "eq32_engine_on_thresholds", "eq34_switching", "eq9_soe_decrease", "final_soe_vs_s",
           "pmp_decide", "prepare_steps", "solve_equivalence_factor", "solve_pmp", "step_limits"]
