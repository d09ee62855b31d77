"""The online EMS core (ROS-free): the analytical PMP rule with an equivalence factor adapted from the
measured SoE (A-ECMS style). Design, defaults and their justification: ``docs/ONLINE_EMS.md``.

Modes
- ``adaptive`` (default): s_k = guard(clamp(s0 + Kp e_k + I_k, s_min, s_max), SoE_k), e_k = SoE_target - SoE_k,
  I_k+1 = I_k + Kp / T_i e_k dt_k (kept in units of s, so a gain change does not make s jump), with
  conditional integration (no integration while s is clamped and e pushes it further) and |I| <=
  s_max - s_min. The decision is then ``ScalarPmpRule.decide`` at s_k with the plant's battery power
  window at the measured SoE (less a margin).
- ``fixed``: the same rule at a constant s (``s_fixed``, default s0), no SoE guard.
- ``plan``: the controls of an offline plan (a StrategyResult or Controls), by step index.

Only the current step's message and the core's own memory are used: no future demand, no cycle name.

Vehicle-derived tuning (``derive_tuning``), no constants that belong to one vehicle and no drive cycle:
- s0: the charge-sustaining s of the lossless PMP rule on a synthetic sweep of steady speeds (10 to
  130 km/h in 5 km/h steps, road load of the vehicle's own body, gears by the default shift rule).
- G = -dP_batt/ds: secant of the sweep's mean battery power over s0 (1 +/- 10 %), in W per unit s.
- Kp = E_max / (G tau) (tau = ``time_constant_s``): the linearised SoE loop dSoE/dt = -P_batt / E_max
  then has the time constant tau whatever the vehicle.

Status: ``SATURATED`` when the decision sits on a component or battery limit (machine torque limit,
battery power window, engine full load, regeneration cut by a limit so the friction brake takes part,
or demand beyond all of them); ``FALLBACK`` when the inputs were invalid (NaN, inf, out of range) and
``fallback_split`` answered.
"""
from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..convex_model import ConvexModel, fit_convex_model
from ..cycles import _shaft_torque, default_shift_rule
from ..errors import SolverError, UserError
from ..plant import Controls, _ScalarPack
from ..vehicle.maps import interp_scalar
from ..vehicle.model import Vehicle
from .base import StrategyResult
from .pmp import ScalarPmpRule, _SoeModel, decide_steps, prepare_steps, solve_equivalence_factor

MODES = ("adaptive", "fixed", "plan")
OK, SATURATED, FALLBACK = "OK", "SATURATED", "FALLBACK"
KMH = 1.0 / 3.6
SWEEP_SPEEDS_KMH = tuple(range(10, 131, 5))  # synthetic steady-speed sweep for s0 and G
SENSITIVITY_STEP = 0.10  # relative half-width of the secant for G
REGEN_SPEEDS_KMH = tuple(range(0, 161, 10))  # synthetic stops for the speed-dependent SoE target
REGEN_DECEL_MPS2 = 1.0
NEAR_LIMIT = 0.8  # the true machine map is checked when the fitted battery power is beyond this share of a limit
S_ABS_MAX = 100.0  # no s beyond this, whatever the guard asks


@dataclass
class Decision:
    """One step's answer (the TorqueSplit message's fields)."""

    engine_on: bool
    engine_torque_nm: float
    motor_torque_nm: float
    brake_torque_nm: float
    equivalence_factor: float
    status: str  # "OK" | "SATURATED" | "FALLBACK"


@dataclass(frozen=True)
class Tuning:
    """What the defaults derive from the vehicle: s0, the sensitivity G and E_max."""

    s0: float  # charge-sustaining s of the synthetic sweep
    s0_marginal: float  # cross-check: median marginal fuel power per marginal electric power on the sweep
    sensitivity_w: float  # G = -dP_batt/ds on the sweep, W per unit s (> 0)
    energy_j: float
    sweep_steps: int
    source: str  # "sweep" or "marginal" (when the sweep has no charge-sustaining s)
    regen_speeds_mps: tuple[float, ...] = (0.0,)  # recoverable braking energy vs vehicle speed (synthetic stops)
    regen_soe: tuple[float, ...] = (0.0,)  # SoE that a stop from that speed gives back (lossless battery)


# name -> (default, description, (min, max)); defaults justified in docs/ONLINE_EMS.md
PARAMETERS: dict[str, tuple[Any, str, tuple | None]] = {
    "soe_target": (0.0, "SoE the adaptation holds; 0: the SoE at reset (the run's start)", (0.0, 1.0)),
    "s0": (0.0, ("nominal equivalence factor; 0: derived from the vehicle (charge-sustaining s of a "
                 "synthetic steady-speed sweep)"), (0.0, S_ABS_MAX)),
    "s_fixed": (0.0, "equivalence factor of strategy fixed; 0: s0", (0.0, S_ABS_MAX)),
    "time_constant_s": (60.0, ("closed-loop time constant of the proportional SoE feedback, s "
                               "(Kp = E_max / (G tau), G = -dP_batt/ds of the sweep)"), (1.0, 1e6)),
    "integral_time_s": (10000.0, "integral time T_i of the SoE feedback, s (Ki = Kp / T_i); 0: no integral",
                        (0.0, 1e7)),
    "s_min_rel": (0.7, "lower bound of the adapted s, relative to s0", (0.0, 1.0)),
    "s_max_rel": (1.5, "upper bound of the adapted s, relative to s0", (1.0, 10.0)),
    "guard_band_soe": (0.05, "width of the SoE guard band inside each SoE limit", (0.0, 0.5)),
    "guard_gain": (1.0, ("s is multiplied by (1 + gain x^2) at depth x in [0, 1] of the lower band "
                         "(divided near the upper limit)"), (0.0, 100.0)),
    "regen_anticipation": (0.65, ("lower the SoE target by this times the SoE a stop from the current "
                                  "vehicle speed would regain (0: constant target)"), (0.0, 3.0)),
    "battery_margin": (0.03, "fraction of the plant's battery power limits kept free", (0.0, 0.5)),
    "fallback_charge_rel": (0.1, ("fallback: charging power at a full-band SoE deficit, as a fraction of "
                                  "the battery's charge power limit"), (0.0, 1.0)),
    "engine_onoff": (True, "allow the engine to stop (false: always on, the paper's case 1)", None),
}


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def validate_params(params: dict) -> list[str]:
    """Error strings (parameter name and reason) for the entries of ``params``; [] when all are valid."""
    problems = []
    for name, value in params.items():
        if name not in PARAMETERS:
            problems.append(f"{name}: unknown parameter (known: {', '.join(PARAMETERS)})")
            continue
        default, _, bounds = PARAMETERS[name]
        if isinstance(default, bool):
            if not isinstance(value, (bool, np.bool_)):
                problems.append(f"{name}: must be true or false, got {value!r}")
            continue
        if not _is_number(value):
            problems.append(f"{name}: must be a number, got {value!r}")
            continue
        v = float(value)
        if not math.isfinite(v):
            problems.append(f"{name}: must be finite, got {v}")
            continue
        lo, hi = bounds
        if not lo <= v <= hi:
            problems.append(f"{name}: {v:g} is outside [{lo:g}, {hi:g}]")
    merged = {k: d for k, (d, _, _) in PARAMETERS.items()} | {k: v for k, v in params.items() if k in PARAMETERS}
    lo_r, hi_r = merged["s_min_rel"], merged["s_max_rel"]
    if _is_number(lo_r) and _is_number(hi_r) and float(lo_r) >= float(hi_r):
        problems.append(f"s_min_rel: {float(lo_r):g} must be below s_max_rel ({float(hi_r):g})")
    return problems


# ---------------------------------------------------------------------------------------------
# tuning from the vehicle definition


def synthetic_sweep(vehicle: Vehicle, speeds_kmh=SWEEP_SPEEDS_KMH):
    """(shaft speed, shaft torque, gear) of steady-speed road load at ``speeds_kmh`` (no drive cycle)."""
    b = vehicle.body
    v = np.asarray(speeds_kmh, dtype=float) * KMH
    force = b.mass_kg * b.gravity_mps2 * b.rolling_resistance_coeff + 0.5 * b.air_density_kg_m3 * \
        b.frontal_area_m2 * b.drag_coefficient * v**2
    w0, t0 = v / b.wheel_radius_m, force * b.wheel_radius_m
    gear = default_shift_rule(vehicle, w0, t0)
    tr = vehicle.transmission
    ratio = tr.ratio(gear).astype(float)
    eta = np.asarray(tr.efficiency(gear, w0, t0), dtype=float)
    return w0 * ratio, _shaft_torque(t0, eta, ratio), gear


def derive_tuning(vehicle: Vehicle, model: ConvexModel | None = None) -> Tuning:
    """s0 and G from the vehicle's maps, body and gearing (module docstring)."""
    model = model or fit_convex_model(vehicle)
    w, t, gear = synthetic_sweep(vehicle)
    st = prepare_steps(model, w, t, gear, vehicle)
    keep = st.on_ok & st.traction
    if np.count_nonzero(keep) < 2:
        raise UserError(f"vehicle {vehicle.name!r}: cannot derive the EMS tuning, the powertrain cannot hold "
                        "steady speed at 10-130 km/h (give s0 explicitly)")
    w, t, gear = w[keep], t[keep], gear[keep]
    st = prepare_steps(model, w, t, gear, vehicle)
    n = int(w.size)
    # cross-check (and fallback): marginal fuel power per marginal electric power at the engine-only point
    _, a1, a2, _, b1, _ = model.coefficients(w)
    k = model.speed_ratio_to_engine
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = k * (a1 + 2.0 * a2 * t) / b1
    ratio = ratio[np.isfinite(ratio) & (ratio > 0.0)]
    s_marg = float(np.median(ratio)) if ratio.size else 2.5
    dt = np.ones(n)
    source = "sweep"
    try:
        sm = _SoeModel(st, dt, model.energy_j, 0.5, True, False)
        ef, _ = solve_equivalence_factor(st, sm, 0.5, np.arange(n, dtype=float), dt)
        s0 = float(ef.s)
    except (UserError, SolverError):
        s0, source = s_marg, "marginal"
    if not (math.isfinite(s0) and s0 > 0.0):
        s0, source = s_marg, "marginal"

    def mean_p(s: float) -> float:
        return float(np.mean(decide_steps(st, s, True)[4]))

    h = SENSITIVITY_STEP
    g = (mean_p(s0 * (1.0 - h)) - mean_p(s0 * (1.0 + h))) / (2.0 * h * s0)
    p_floor = 0.01 * abs(model.ocv_v * model.i_min_a)  # 1 % of the charge power per unit s
    speeds, regen = regen_table(vehicle, model)
    return Tuning(s0=s0, s0_marginal=s_marg, sensitivity_w=max(g, p_floor, 1.0), energy_j=float(model.energy_j),
                  sweep_steps=n, source=source, regen_speeds_mps=speeds, regen_soe=regen)


def regen_table(vehicle: Vehicle, model: ConvexModel, speeds_kmh=REGEN_SPEEDS_KMH,
                decel_mps2: float = REGEN_DECEL_MPS2) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """SoE regained by a synthetic stop at ``decel_mps2`` from each speed (the PMP rule's braking branch:
    regeneration within the machine and battery limits, the vehicle's own body and gears; no drive cycle)."""
    b = vehicle.body
    out = [0.0]
    v_list = [float(v) * KMH for v in speeds_kmh if v > 0]
    for v_start in v_list:
        n = max(math.ceil(v_start / decel_mps2), 1)
        v_k = np.maximum(v_start - decel_mps2 * np.arange(n + 1), 0.0)
        vbar = 0.5 * (v_k[:-1] + v_k[1:])
        acc = np.diff(v_k)
        force = b.mass_kg * acc + np.where(vbar > 0.0, b.mass_kg * b.gravity_mps2 * b.rolling_resistance_coeff, 0.0) \
            + 0.5 * b.air_density_kg_m3 * b.frontal_area_m2 * b.drag_coefficient * vbar**2
        w0, t0 = vbar / b.wheel_radius_m, force * b.wheel_radius_m
        gear = default_shift_rule(vehicle, w0, t0)
        tr = vehicle.transmission
        ratio = tr.ratio(gear).astype(float)
        eta = np.asarray(tr.efficiency(gear, w0, t0), dtype=float)
        st = prepare_steps(model, w0 * ratio, _shaft_torque(t0, eta, ratio), gear, vehicle)
        p = np.where(st.braking, st.p_brake - st.p_aux_w, 0.0)  # the accessories are not the stop's doing
        out.append(max(-float(np.sum(p)) / model.energy_j, 0.0))
    return (0.0, *v_list), tuple(out)


# ---------------------------------------------------------------------------------------------


def _finite(*values: float) -> bool:
    try:
        return all(math.isfinite(float(v)) for v in values)
    except (TypeError, ValueError):
        return False


class OnlineEms:
    """The online EMS (ROS-free). See the module docstring and docs/ONLINE_EMS.md."""

    PARAMETERS = PARAMETERS
    MODES = MODES

    @staticmethod
    def validate_params(params: dict) -> list[str]:
        return validate_params(params)

    def __init__(self, vehicle: Vehicle, mode: str = "adaptive", params: dict | None = None, plan=None,
                 model: ConvexModel | None = None, tuning: Tuning | None = None) -> None:
        if mode not in MODES:
            raise UserError(f"mode {mode!r} unknown (choose from {', '.join(MODES)})")
        self.vehicle = vehicle
        self.mode = mode
        self.model = model or fit_convex_model(vehicle)
        self.tuning = tuning or derive_tuning(vehicle, self.model)
        self.rule = ScalarPmpRule(self.model, vehicle)
        self._pack = _ScalarPack(vehicle.battery)
        self._k = float(vehicle.machine.speed_ratio_to_engine)
        self._n_gears = vehicle.transmission.n_gears
        self._w_idle = float(vehicle.engine.idle_speed_radps)
        self._w_max = float(vehicle.engine.max_speed_radps)
        self._wm_max = float(vehicle.machine.max_speed_radps)
        self._soe_lo, self._soe_hi = (float(v) for v in vehicle.battery.soe_limits)
        self._regen_v = [float(v) for v in self.tuning.regen_speeds_mps]
        self._regen_soe = [float(v) for v in self.tuning.regen_soe]
        self._plan = None
        self._plan_s = float("nan")
        if mode == "plan":
            if plan is None:
                raise UserError("mode plan needs a plan (a StrategyResult or Controls)")
            controls = plan.controls if isinstance(plan, StrategyResult) else plan
            if not isinstance(controls, Controls):
                raise UserError(f"plan must be a StrategyResult or Controls, got {type(plan).__name__}")
            self._plan = ([bool(v) for v in controls.engine_on], [float(v) for v in controls.engine_torque_nm],
                          [float(v) for v in controls.motor_torque_nm], [float(v) for v in controls.brake_torque_nm])
            if isinstance(plan, StrategyResult):
                s = plan.info.get("equivalence_factor")
                self._plan_s = float(s) if _is_number(s) else float("nan")
        self.params = {k: d for k, (d, _, _) in PARAMETERS.items()}
        self.set_params(params or {})
        self.reset(0.5)

    # -- parameters -------------------------------------------------------------------------------

    def set_params(self, params: dict) -> None:
        """Change parameters (validated; raises UserError naming each problem); effective at the next step."""
        problems = validate_params(dict(params))
        merged = {**self.params, **params}
        tgt = float(merged["soe_target"])
        if tgt != 0.0 and not self._soe_lo <= tgt <= self._soe_hi:
            problems.append(f"soe_target: {tgt:g} is outside the battery's soe_limits "
                            f"[{self._soe_lo:g}, {self._soe_hi:g}]")
        if problems:
            raise UserError("EMS parameters: " + "; ".join(problems))
        self.params = merged
        p = merged
        self.s0 = float(p["s0"]) or self.tuning.s0
        self.s_min = float(p["s_min_rel"]) * self.s0
        self.s_max = float(p["s_max_rel"]) * self.s0
        self.s_fixed = float(p["s_fixed"]) or self.s0
        self.kp = self.tuning.energy_j / (self.tuning.sensitivity_w * float(p["time_constant_s"]))
        ti = float(p["integral_time_s"])
        self.ki = self.kp / ti if ti > 0.0 else 0.0
        self.band = float(p["guard_band_soe"])
        self.guard_gain = float(p["guard_gain"])
        self.margin = float(p["battery_margin"])
        self.onoff = bool(p["engine_onoff"])
        self.fallback_rel = float(p["fallback_charge_rel"])
        self.regen_gain = float(p["regen_anticipation"])
        if hasattr(self, "integral"):  # keep the integral inside the (possibly new) bounds
            span = self.s_max - self.s_min
            self.integral = min(max(self.integral, -span), span)
            if p["soe_target"] != 0.0:
                self.soe_target = float(p["soe_target"])

    def reset(self, soe0: float) -> None:
        """Start a run: clear the integral, take the target from ``soe_target`` or ``soe0``."""
        soe0 = float(soe0)
        tgt = float(self.params["soe_target"])
        if tgt != 0.0:
            self.soe_target = tgt
        elif math.isfinite(soe0) and self._soe_lo <= soe0 <= self._soe_hi:
            self.soe_target = soe0
        else:
            self.soe_target = 0.5 * (self._soe_lo + self._soe_hi)
        self.integral = 0.0
        self.s = self.s0 if self.mode == "adaptive" else self.s_fixed
        self.steps = 0

    # -- the equivalence factor -----------------------------------------------------------------

    def guard(self, s: float, soe: float) -> float:
        """The SoE guard: s raised steeply near the lower SoE limit, lowered near the upper one."""
        band = self.band
        if band <= 0.0 or self.guard_gain <= 0.0:
            return s
        x = (self._soe_lo + band - soe) / band
        if x > 0.0:
            return min(s * (1.0 + self.guard_gain * min(x, 1.0) ** 2), S_ABS_MAX)
        x = (soe - (self._soe_hi - band)) / band
        if x > 0.0:
            return s / (1.0 + self.guard_gain * min(x, 1.0) ** 2)
        return s

    def target_at(self, vehicle_speed_mps: float) -> float:
        """The SoE target at this speed: lowered by the SoE that braking to a stop would give back."""
        if self.regen_gain <= 0.0 or not vehicle_speed_mps > 0.0:
            return self.soe_target
        return self.soe_target - self.regen_gain * interp_scalar(self._regen_v, self._regen_soe, vehicle_speed_mps)

    def update_factor(self, soe: float, dt_s: float, vehicle_speed_mps: float = 0.0) -> float:
        """s of this step from the measured SoE (mode adaptive), then the integral for the next step."""
        e = self.target_at(vehicle_speed_mps) - soe
        s_raw = self.s0 + self.kp * e + self.integral
        s = min(max(s_raw, self.s_min), self.s_max)
        # conditional integration: not while clamped and the error pushes further out
        if self.ki > 0.0 and not ((s_raw >= self.s_max and e > 0.0) or (s_raw <= self.s_min and e < 0.0)):
            span = self.s_max - self.s_min
            self.integral = min(max(self.integral + self.ki * e * dt_s, -span), span)
        return self.guard(s, soe)

    # -- decisions ------------------------------------------------------------------------------

    def _valid(self, dt_s, w, t, gear, soe) -> bool:
        if not _finite(dt_s, w, t, soe) or dt_s <= 0.0 or w < 0.0:
            return False
        if isinstance(gear, bool) or not isinstance(gear, (int, np.integer)) or not 0 <= gear <= self._n_gears:
            return False
        return self._soe_lo - 1e-6 <= soe <= self._soe_hi + 1e-6

    def decide(self, step: int, dt_s: float, shaft_speed_radps: float, shaft_torque_nm: float, gear: int,
               soe: float, vehicle_speed_mps: float = 0.0, vehicle_accel_mps2: float = 0.0) -> Decision:
        """The split for this step from this step's message only (vehicle speed/accel are not used)."""
        w, t, soe_f = shaft_speed_radps, shaft_torque_nm, soe
        if not self._valid(dt_s, w, t, gear, soe_f):
            return self.fallback_split(w, t, gear, soe_f)
        w, t, dt_s, soe_f = float(w), float(t), float(dt_s), float(soe_f)
        gear = int(gear)
        self.steps += 1
        if self.mode == "plan":
            return self._plan_decision(int(step), w, t, gear, soe_f)
        v = float(vehicle_speed_mps) if _finite(vehicle_speed_mps) else 0.0
        s = self.update_factor(soe_f, dt_s, v) if self.mode == "adaptive" else self.s_fixed
        self.s = s
        pl, ph, _, _ = self._pack.power_bounds(soe_f, dt_s)
        m = 1.0 - self.margin
        p_lo, p_hi = pl * m, ph * m
        on, ti, te, tb = self.rule.decide(w, t, gear, s, self.onoff, (p_lo, p_hi))
        # the rule's b-fit may underestimate P_e: near a limit check the true machine map, tighten once if needed
        p_fit = self._p_fit(w, te)
        if p_fit > NEAR_LIMIT * ph or p_fit < NEAR_LIMIT * pl:
            p_true = self.vehicle.machine.electric_power_w_scalar(self._k * w, te) + self.rule.p_aux
            if not pl <= p_true <= ph:
                err = p_true - p_fit
                p_lo, p_hi = min(p_lo - min(err, 0.0), 0.0), max(p_hi - max(err, 0.0), 0.0)
                on, ti, te, tb = self.rule.decide(w, t, gear, s, self.onoff, (p_lo, p_hi))
                p_fit = self._p_fit(w, te)
        status = self._status(w, t, gear, on, ti, te, tb, p_fit, p_lo, p_hi)
        return Decision(bool(on), float(ti), float(te), float(tb), float(s), status)

    def _window(self, soe: float, dt_s: float) -> tuple[float, float]:
        """The plant's battery power window at the measured SoE (voltage and SoE limits), less the margin."""
        p_lo, p_hi, _, _ = self._pack.power_bounds(soe, dt_s)
        m = 1.0 - self.margin
        return p_lo * m, p_hi * m

    def _p_fit(self, w: float, te: float) -> float:
        """Fitted P_batt = b0 + b1 T_e + b2 T_e^2 + P_aux at shaft speed w (one bisection for the three)."""
        xs = self.rule.sp
        _, _, _, b0, b1, b2 = self.rule.coef
        if w <= xs[0]:
            i, f = 0, 0.0
        elif w >= xs[-1]:
            i, f = len(xs) - 2, 1.0
        else:
            i = bisect_right(xs, w) - 1
            f = (w - xs[i]) / (xs[i + 1] - xs[i])
        c0 = b0[i] + (b0[i + 1] - b0[i]) * f
        c1 = b1[i] + (b1[i + 1] - b1[i]) * f
        c2 = b2[i] + (b2[i + 1] - b2[i]) * f
        return c0 + te * (c1 + c2 * te) + self.rule.p_aux

    def _status(self, w, t, gear, on, ti, te, tb, p_batt, p_lo, p_hi) -> str:
        k = self._k
        tol = 1e-6 * max(1.0, abs(t))
        if w <= 0.0 or gear <= 0:
            return OK
        w_e = k * w
        if w_e > self._wm_max:
            m_lo = m_hi = 0.0
        else:
            m_lo, m_hi = self.rule._m_lo(w_e), self.rule._m_hi(w_e)
        ttol = 1e-6 * max(1.0, abs(te))
        if te != 0.0 and (abs(te - m_lo) <= ttol or abs(te - m_hi) <= ttol):
            return SATURATED
        if te != 0.0 and (abs(p_batt - p_hi) <= 1e-6 * max(1.0, abs(p_hi)) or
                          abs(p_batt - p_lo) <= 1e-6 * max(1.0, abs(p_lo))):
            return SATURATED
        if t < 0.0:
            return SATURATED if tb < -tol else OK
        if on and ti > 0.0:
            ti_max = self.rule._t_eng(min(max(w, self._w_idle), self._w_max))
            if ti >= ti_max - 1e-6 * max(1.0, ti_max):
                return SATURATED
        if k * te + (ti if on else 0.0) + tb < t - tol:
            return SATURATED
        return OK

    def _plan_decision(self, step: int, w: float, t: float, gear: int, soe: float) -> Decision:
        on, ti, te, tb = self._plan
        if not 0 <= step < len(on):
            return self.fallback_split(w, t, gear, soe)
        return Decision(on[step], ti[step], te[step], tb[step], self._plan_s, OK)

    # -- fallback --------------------------------------------------------------------------------

    def fallback_split(self, shaft_speed_radps, shaft_torque_nm, gear, soe) -> Decision:
        """A safe charge-sustaining split without s (status FALLBACK); never NaN, balanced when the demand is known.

        Engine on whenever it can drive the shaft, the machine charging mildly in proportion to the SoE
        deficit (assisting only beyond the engine's full load), regenerative braking within the machine
        and battery limits, the rest friction brake. Unknown demand torque: all zero, engine off. Unknown
        speed: engine asked for the whole demand (the plant clips), friction brake for braking.
        """
        nan_s = float("nan")
        t = float(shaft_torque_nm) if _finite(shaft_torque_nm) else None
        w = float(shaft_speed_radps) if _finite(shaft_speed_radps) else None
        if t is None:
            return Decision(False, 0.0, 0.0, 0.0, nan_s, FALLBACK)
        if w is None or w < 0.0:
            return Decision(t > 0.0, max(t, 0.0), 0.0, min(t, 0.0), nan_s, FALLBACK)
        try:
            g = int(gear)
        except (TypeError, ValueError, OverflowError):
            g = 1 if w > 0.0 else 0
        if w <= 0.0 or g <= 0:  # standstill or neutral: nothing reaches the wheels
            return Decision(False, 0.0, 0.0, min(t, 0.0), nan_s, FALLBACK)
        soe_f = float(soe) if _finite(soe) else self.soe_target
        soe_f = min(max(soe_f, self._soe_lo), self._soe_hi)
        k = self._k
        w_e = k * w
        if w_e > self._wm_max:
            m_lo = m_hi = 0.0
        else:
            m_lo, m_hi = min(self.rule._m_lo(w_e), 0.0), max(self.rule._m_hi(w_e), 0.0)
        p_lo, p_hi = self._window(soe_f, 1.0)
        c, it = self.rule.coef, self.rule._interp
        b0, b1, b2 = it(c[3], w), it(c[4], w), it(c[5], w)
        pa = self.rule.p_aux
        r_hi = ScalarPmpRule._root(b0, b1, b2, p_hi - pa)
        r_lo = ScalarPmpRule._root(b0, b1, b2, p_lo - pa)
        e_hi = min(m_hi, r_hi) if r_hi is not None else m_hi
        e_lo = max(m_lo, r_lo) if r_lo is not None else 0.0
        e_lo, e_hi = min(e_lo, 0.0), max(e_hi, 0.0)
        if t < 0.0:  # regenerate what the limits allow, friction brake the rest
            te = max(t / k, e_lo)
            return Decision(False, 0.0, te, min(t - k * te, 0.0), nan_s, FALLBACK)
        can_drive = w <= self._w_max
        if not can_drive:  # engine cannot couple: electric within limits (plant flags any shortfall)
            te = min(t / k, e_hi)
            return Decision(False, 0.0, te, 0.0, nan_s, FALLBACK)
        ti_max = max(self.rule._t_eng(min(max(w, self._w_idle), self._w_max)), 0.0)
        # mild charging: P_batt target proportional to the deficit, full at one guard band (or 0.05)
        band = self.band if self.band > 0.0 else 0.05
        deficit = min(max((self.soe_target - soe_f) / band, -1.0), 1.0)
        p_target = deficit * self.fallback_rel * p_lo  # p_lo < 0: charging when SoE is low
        r = ScalarPmpRule._root(b0, b1, b2, p_target - pa)
        te = r if r is not None else 0.0
        te = min(max(te, e_lo), e_hi)
        ti = t - k * te
        if ti < 0.0:  # cannot charge more than the demand leaves for the engine: T_i >= 0
            ti, te = 0.0, t / k
        if ti > ti_max:  # engine at full load: machine assists within its limits
            ti = ti_max
            te = min((t - ti) / k, e_hi)
        return Decision(True, ti, te, 0.0, nan_s, FALLBACK)


__all__ = [
    "MODES",
    "PARAMETERS",
    "Decision",
    "OnlineEms",
    "Tuning",
    "derive_tuning",
    "synthetic_sweep",
    "validate_params",
]
