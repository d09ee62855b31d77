"""The online EMS core (ROS-free): the analytical PMP rule with an equivalence factor adapted from the
measured SoE (A-ECMS style). Design, defaults and their justification: ``docs/ONLINE_EMS.md``.

Modes
- ``adaptive`` (default): s_k = guard(clamp(s0 + Kp(v_k) e_k + I_k, s_min, s_max), SoE_k),
  e_k = target(v_k) - SoE_k, I_k+1 = I_k + Kp(v_k) / T_i e_k dt_k (kept in units of s, so a gain
  change does not make s jump), with conditional integration (no integration while s is clamped and
  e pushes it further) and |I| <= s_max - s_min. target(v) = SoE_target - c R(v): lowered at speed by
  the SoE a stop would regain. The decision is then the PMP rule at s_k (``ScalarPmpRule``, i.e. the
  numba-compiled ``rule.decide_one``, the same rule the offline PMP loops over a cycle) with the
  plant's battery power window at the measured SoE less a margin (``plant_window.battery_power_window``).
- ``fixed``: the same rule at a constant s (``s_fixed``, default s0), no SoE guard.
- ``plan``: the controls of an offline plan (a StrategyResult or Controls), by step index.

Only the current step's message and the core's own memory are used: no future demand, no cycle name.

Vehicle-derived tuning (``derive_tuning``), no constants that belong to one vehicle and no drive cycle:
- synthetic stop-and-go trips (``synthetic_trips``): for each cruise speed 10..130 km/h (5 km/h
  steps) accelerate from rest, cruise 30 s, brake to rest at 1 m/s^2, stand 10 s; road load of the
  vehicle's own body, gears by its shift rule (``compute_demand``).
- s0: the charge-sustaining s of the lossless PMP rule on those trips (regeneration included, so
  s0 is lower than the steady-speed sweep's ``s0_steady``, kept as a cross-check).
- G(v) = -dP_batt/ds: least-squares slope of the battery power over s in s0 (1 +/- 20 %), averaged
  over the trips' steps near each speed node (0..130 km/h, 10 km/h, hat weights); the nominal G is
  the same slope over all the steps.
- Kp(v) = E_max / (max(G(v), floor) tau) (tau = ``time_constant_s``, floor = ``gain_floor_rel`` x
  nominal G): the linearised SoE loop dSoE/dt = -P_batt / E_max then has the time constant tau at
  every speed, whatever the vehicle (``gain_schedule`` false, the default: one gain, the nominal G's;
  while the start governor decides the engine state the schedule, ``governed_gain_schedule``).
- R(v) (``regen_table``): the SoE a synthetic 1 m/s^2 stop from speed v regains.

Decision rule (``rule``): ``analytical`` (default) the PMP rule above on the convex model; ``map`` the same
Hamiltonian minimised on the true maps (``map_rule.py``: one step of the ``ecms`` method, compiled), with its
own sensitivity G (the loop gain E_max / (G tau)) and the same loop. Where the start governor decides the engine
state it switches on the map rule's Hamiltonians on traction steps (``OnlineEms._map_switch``: H_on the map rule
with the engine on, H_off pure electric on the true maps), s0 is the analytical rule's and G that of the EMS as it
runs (``governed_sensitivity``: map split and governor on the synthetic trips); else s0 and G are the map rule's
own (``map_rule_s0``, ``map_rule_sensitivity_w``; ``OnlineEms._map_tuning``). With ``rule: map`` and the start
governor, ``stop_policy: sdp`` hands the stop decision above a speed to a learned stochastic DP (``stop_policy.py``;
an option, not the default).

Demand guard (``plant_window.demand_guard``, both rules): an engine-on traction split whose TRUE battery
power (machine map, accessories, and the cranking power when this step is a start) is beyond the plant's
discharge limit, or that is short of the demand, is moved onto the plant's window, the engine taking
the rest; the governor's engine-off test gets the window less the pure-electric split's fit error
(``off_split_window``), so that it passes only where the plant can drive electrically. The plant would
otherwise cut the machine torque and leave the step unmet (docs/ONLINE_EMS.md, "Demand and the SoE window").

Status: ``SATURATED`` when the decision sits on a component or battery limit (machine torque limit,
battery power window, engine full load, regeneration cut by a limit so the friction brake takes part,
or demand beyond all of them); ``FALLBACK`` when the inputs were invalid (NaN, inf, out of range) and
``fallback_split`` answered.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..convex_model import ConvexModel, fit_convex_model
from ..cycles import Cycle, compute_demand, default_shift_rule, eq5_shaft_torque
from ..errors import SolverError, UserError
from ..plant import Controls, Plant, ScalarPack, _solve_torque
from ..vehicle.maps import interp_scalar
from ..vehicle.model import Vehicle
from .base import ParamSpec, StrategyResult
from .plant_window import battery_power_window, demand_guard, off_split_window, start_power_w
from .pmp import OneStepDecision, ScalarPmpRule, SoeModel, decide_steps, prepare_steps, solve_equivalence_factor
from .rule import larger_root, limits_one
from .start_governor import StartGovernor
from .stop_policy import S_NODES_REL, CostRecorder, StopPolicy, demand_bin, learn

if TYPE_CHECKING:
    from .map_rule import MapSplit

MODES = ("adaptive", "fixed", "plan")
OK, SATURATED, FALLBACK = "OK", "SATURATED", "FALLBACK"
KMH = 1.0 / 3.6
SWEEP_SPEEDS_KMH = tuple(range(10, 131, 5))  # cruise speeds of the synthetic trips (and the steady cross-check)
TRIP_ACCEL_MPS2 = 1.0  # synthetic trips: acceleration from rest ...
TRIP_ACCEL_KNEE_KMH = 50.0  # ... falling as 1/v above this speed (constant power)
TRIP_CRUISE_S = 30  # cruise at each speed
TRIP_STOP_S = 10  # standstill after each stop
SENSITIVITY_SPAN = 0.20  # G = least-squares slope of P_batt(s) over s0 (1 +/- this) ...
SENSITIVITY_POINTS = 17  # ... on this many values of s
GAIN_SPEEDS_KMH = tuple(range(0, 131, 10))  # nodes of the speed-scheduled sensitivity G(v)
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

    s0: float  # charge-sustaining s of the synthetic stop-and-go trips
    s0_marginal: float  # cross-check: median marginal fuel power per marginal electric power on the sweep
    sensitivity_w: float  # G = -dP_batt/ds over all the trips' steps, W per unit s (> 0): the nominal gain
    energy_j: float
    sweep_steps: int  # steps of the synthetic trips used
    source: str  # "trips" or "marginal" (when the trips have no charge-sustaining s)
    regen_speeds_mps: tuple[float, ...] = (0.0,)  # recoverable braking energy vs vehicle speed (synthetic stops)
    regen_soe: tuple[float, ...] = (0.0,)  # SoE that a stop from that speed gives back (lossless battery)
    s0_steady: float = float("nan")  # cross-check: charge-sustaining s of the steady-speed sweep (no stops)
    gain_speeds_mps: tuple[float, ...] = ()  # nodes of G(v); empty: no schedule (G = sensitivity_w)
    gain_sensitivity_w: tuple[float, ...] = ()  # G(v) = -dP_batt/ds of the trips' steps near each node, W


# name -> ParamSpec(default, description, (min, max)); defaults justified in docs/ONLINE_EMS.md
PARAMETERS: dict[str, ParamSpec] = {
    "soe_target": ParamSpec(0.0, "SoE the adaptation holds; 0: the SoE at reset (the run's start)", (0.0, 1.0)),
    "s0": ParamSpec(0.0, ("nominal equivalence factor; 0: derived from the vehicle (charge-sustaining s of "
                          "synthetic stop-and-go trips)"), (0.0, S_ABS_MAX)),
    "s_fixed": ParamSpec(0.0, "equivalence factor of strategy fixed; 0: s0", (0.0, S_ABS_MAX)),
    "time_constant_s": ParamSpec(40.0, ("closed-loop time constant of the proportional SoE feedback, s "
                                        "(Kp(v) = E_max / (G(v) tau), G = -dP_batt/ds of synthetic trips)"),
                                 (1.0, 1e6)),
    "integral_time_s": ParamSpec(10000.0, "integral time T_i of the SoE feedback, s (Ki = Kp(v) / T_i); 0: no integral",
                                 (0.0, 1e7)),
    "gain_schedule": ParamSpec(False, ("schedule the gain on the vehicle speed, Kp(v) = E_max / (G(v) tau) "
                                       "(false: one gain from the trips' mean G; the default since issue 11's "
                                       "family tuning, docs/ONLINE_EMS.md)"), None),
    "governed_gain_schedule": ParamSpec(True, ("schedule the gain on the vehicle speed while the start governor "
                                               "decides the engine state (a start model, engine_onoff and "
                                               "start_governor), whatever gain_schedule says (false: gain_schedule "
                                               "applies; docs/ONLINE_EMS.md, Engine starts)"), None),
    "gain_floor_rel": ParamSpec(0.25, ("lowest G(v) used for the gain, relative to the trips' mean G (caps Kp(v) "
                                       "at 1 / this times the nominal gain)"), (0.01, 1.0)),
    "s_min_rel": ParamSpec(0.7, "lower bound of the adapted s, relative to s0", (0.0, 1.0)),
    "s_max_rel": ParamSpec(1.5, "upper bound of the adapted s, relative to s0", (1.0, 10.0)),
    "guard_band_soe": ParamSpec(0.05, "width of the SoE guard band inside each SoE limit", (0.0, 0.5)),
    "guard_gain": ParamSpec(1.0, ("s is multiplied by (1 + gain x^2) at depth x in [0, 1] of the lower band "
                                  "(divided near the upper limit)"), (0.0, 100.0)),
    "regen_anticipation": ParamSpec(0.65, ("lower the SoE target by this times the SoE a stop from the current "
                                           "vehicle speed would regain (0: constant target)"), (0.0, 3.0)),
    "battery_margin": ParamSpec(0.03, "fraction of the plant's battery power limits kept free", (0.0, 0.5)),
    "fallback_charge_rel": ParamSpec(0.1, ("fallback: charging power at a full-band SoE deficit, as a fraction of "
                                           "the battery's charge power limit"), (0.0, 1.0)),
    "engine_onoff": ParamSpec(True, "allow the engine to stop (false: always on, the paper's case 1)", None),
    "start_governor": ParamSpec(True, ("with the vehicle's start model: switch the engine by the start cost and keep "
                                       "the min on/off times (start_governor.py; false: the plain PMP rule)"), None),
    "governed_time_constant_s": ParamSpec(120.0, ("time_constant_s while the start governor decides the engine "
                                                  "state (a start model, engine_onoff and start_governor); 0: "
                                                  "time_constant_s"), (0.0, 1e6)),
    "start_cost_factor": ParamSpec(0.5, ("start when the Hamiltonian lost by staying off, accumulated, reaches this "
                                         "times the start cost H_f fuel_g + s electric_energy_j"), (0.0, 100.0)),
    "stop_cost_factor": ParamSpec(0.75, ("stop when the Hamiltonian lost by staying on, accumulated, reaches this "
                                        "times the start cost"), (0.0, 100.0)),
    "braking_stop_cost_factor": ParamSpec(0.25, ("stop_cost_factor while the vehicle brakes (a braking phase usually "
                                                "leads to low demand or a stop)"), (0.0, 100.0)),
    "braking_stop_needs_cruise": ParamSpec(True, ("no stop while braking at a speed whose road load (at "
                                                   "stop_reserve_accel_mps2) pure electric cannot give at this step "
                                                   "(machine and battery limits): the engine would be forced on when "
                                                   "the braking ends"), None),
    "stop_headroom": ParamSpec(0.0, ("no stop while pure electric (machine and battery limits) gives less than "
                                     "(1 + this) times the shaft torque that holds the current speed (accelerating "
                                     "at stop_reserve_accel_mps2; both 0: no such check)"), (0.0, 100.0)),
    "stop_reserve_accel_mps2": ParamSpec(0.0, ("no stop while pure electric gives less than (1 + stop_headroom) "
                                               "times the shaft torque that holds the current speed while "
                                               "accelerating at this, m/s^2 (0 with stop_headroom 0: no such "
                                               "check)"), (0.0, 5.0)),
    "amortised_start_factor": ParamSpec(2.0, ("also start when the present Hamiltonian advantage of the engine on "
                                              "times the expected on-run length (the moving average of the on-runs "
                                              "so far) reaches this times the start cost (0: off)"), (0.0, 100.0)),
    "expected_run_prior_s": ParamSpec(10.0, "expected on and off run length before the first runs, s", (0.0, 1e4)),
    "expected_run_weight": ParamSpec(0.25, "weight of each new run in the moving average of the run lengths",
                                     (0.0, 1.0)),
    "stop_at_standstill": ParamSpec(True, ("stop the engine as soon as the vehicle stands (min on time kept), not "
                                           "after the accumulated idle fuel reaches the start cost"), None),
    "rule": ParamSpec("analytical", ("decision rule at the adapted s: analytical (Eq. 28 with the T_lim thresholds "
                                     "on the convex model, the paper's) or map (the same Hamiltonian minimised on "
                                     "the true maps, the ecms method one step at a time; slower)"), None),
    "stop_policy": ParamSpec("governor", ("who decides engine stops above sdp_min_speed_kmh with rule map and the "
                                          "start governor: governor (its stop_cost_factor rule) or sdp (a "
                                          "stochastic DP learned from the EMS's own runs on fixed learning trips, "
                                          "stop_policy.py; about 2 s more to build the EMS or change a "
                                          "parameter; not the default, docs/ONLINE_EMS.md)"), None),
    "sdp_start_cost_factor": ParamSpec(3.0, ("stop_policy sdp: the start cost in its value iteration, times the "
                                             "start cost H_f fuel_g + s electric_energy_j"), (0.0, 100.0)),
    "sdp_min_speed_kmh": ParamSpec(50.0, "stop_policy sdp: it decides stops above this vehicle speed only, km/h",
                                   (0.0, 300.0)),
}
RULES = ("analytical", "map")  # choices of the string parameter "rule"
STOP_POLICIES = ("governor", "sdp")  # choices of the string parameter "stop_policy"
MapOnSplit = tuple[bool, float, float, float, float]  # rule map's split: engine_on, T_i, T_e, T_brake, P_batt
CHOICES: dict[str, tuple[str, ...]] = {"rule": RULES, "stop_policy": STOP_POLICIES}
# the SoE loop's own parameters: the split at a given s (rule, governor, battery margin) does not depend on them
LOOP_PARAMETERS = frozenset({
    "soe_target", "s0", "s_fixed", "time_constant_s", "integral_time_s", "gain_schedule", "governed_gain_schedule",
    "gain_floor_rel", "s_min_rel", "s_max_rel", "guard_band_soe", "guard_gain", "regen_anticipation",
    "fallback_charge_rel", "governed_time_constant_s"})


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def validate_params(params: dict) -> list[str]:
    """Error strings (parameter name and reason) for the entries of ``params``; [] when all are valid."""
    problems = []
    for name, value in params.items():
        if name not in PARAMETERS:
            problems.append(f"{name}: unknown parameter (known: {', '.join(PARAMETERS)})")
            continue
        spec = PARAMETERS[name]
        if isinstance(spec.default, str):
            if value not in CHOICES[name]:
                problems.append(f"{name}: must be one of {', '.join(CHOICES[name])}, got {value!r}")
            continue
        if isinstance(spec.default, bool):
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
        assert spec.bounds is not None  # numeric parameters have bounds
        lo, hi = spec.bounds
        if not lo <= v <= hi:
            problems.append(f"{name}: {v:g} is outside [{lo:g}, {hi:g}]")
    merged = {k: spec.default for k, spec in PARAMETERS.items()} | {k: v for k, v in params.items() if k in PARAMETERS}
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
    return w0 * ratio, eq5_shaft_torque(t0, eta, ratio), gear


def synthetic_trips(vehicle: Vehicle | None = None, speeds_kmh=SWEEP_SPEEDS_KMH) -> Cycle:
    """Synthetic stop-and-go (no drive cycle): for each cruise speed V of ``speeds_kmh``, accelerate from
    rest at ``TRIP_ACCEL_MPS2`` (falling as 1/v above ``TRIP_ACCEL_KNEE_KMH``: constant power), cruise
    ``TRIP_CRUISE_S`` at V, brake to rest at ``REGEN_DECEL_MPS2``, stand ``TRIP_STOP_S``; 1 s steps.
    The same pattern for every vehicle (``vehicle`` is not used; the demand comes from ``compute_demand``)."""
    v = [0.0]
    knee = TRIP_ACCEL_KNEE_KMH * KMH
    for v_top in (float(x) * KMH for x in speeds_kmh):
        while v[-1] < v_top - 1e-9:
            v.append(min(v[-1] + TRIP_ACCEL_MPS2 * min(1.0, knee / max(v[-1], 1e-9)), v_top))
        v += [v_top] * TRIP_CRUISE_S
        while v[-1] > 0.0:
            v.append(max(v[-1] - REGEN_DECEL_MPS2, 0.0))
        v += [0.0] * TRIP_STOP_S
    speed = np.asarray(v, dtype=float)
    return Cycle("synthetic stop-and-go", np.arange(speed.size, dtype=float), speed, None, "synthetic (adaptive.py)")


def _charge_sustaining_s(model: ConvexModel, st, n: int) -> float:
    dt = np.ones(n)
    sm = SoeModel(st, dt, model.energy_j, 0.5, True, False)
    ef, _ = solve_equivalence_factor(st, sm, 0.5, np.arange(n, dtype=float), dt)
    return float(ef.s)


def derive_tuning(vehicle: Vehicle, model: ConvexModel | None = None) -> Tuning:
    """s0, the speed-scheduled sensitivity G(v) and the stop table from the vehicle (module docstring)."""
    model = model or fit_convex_model(vehicle)
    # cross-checks: the steady-speed sweep's s and the marginal ratio at the engine-only point
    w, t, gear = synthetic_sweep(vehicle)
    st = prepare_steps(model, w, t, gear, vehicle)
    keep = st.on_ok & st.traction
    if np.count_nonzero(keep) < 2:
        raise UserError(f"vehicle {vehicle.name!r}: cannot derive the EMS tuning, the powertrain cannot hold "
                        "steady speed at 10-130 km/h (give s0 explicitly)")
    w, t, gear = w[keep], t[keep], gear[keep]
    st = prepare_steps(model, w, t, gear, vehicle)
    _, a1, a2, _, b1, _ = model.coefficients(w)
    k = model.speed_ratio_to_engine
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = k * (a1 + 2.0 * a2 * t) / b1
    ratio = ratio[np.isfinite(ratio) & (ratio > 0.0)]
    s_marg = float(np.median(ratio)) if ratio.size else 2.5
    try:
        s_steady = _charge_sustaining_s(model, st, int(w.size))
    except (UserError, SolverError):
        s_steady = float("nan")
    # s0 and G(v): the synthetic stop-and-go trips (steps the powertrain cannot drive are left out)
    d = compute_demand(synthetic_trips(vehicle), vehicle)
    st = prepare_steps(model, d.shaft_speed_radps, d.shaft_torque_nm, d.gear, vehicle)
    ok = ~(st.traction & ~st.on_ok)
    speed = d.speed_mps[ok]
    st = prepare_steps(model, d.shaft_speed_radps[ok], d.shaft_torque_nm[ok], d.gear[ok], vehicle)
    n = int(speed.size)
    source = "trips"
    try:
        s0 = _charge_sustaining_s(model, st, n)
    except (UserError, SolverError):
        s0, source = s_marg, "marginal"
    if not (math.isfinite(s0) and s0 > 0.0):
        s0, source = s_marg, "marginal"
    # G = -dP_batt/ds: least-squares slope over s0 (1 +/- SENSITIVITY_SPAN), per speed node (hat weights)
    s_grid = s0 * np.linspace(1.0 - SENSITIVITY_SPAN, 1.0 + SENSITIVITY_SPAN, SENSITIVITY_POINTS)
    p = np.array([decide_steps(st, float(s), True)[4] for s in s_grid])  # (s, steps)
    x = s_grid - s_grid.mean()
    nodes = np.asarray(GAIN_SPEEDS_KMH, dtype=float) * KMH
    width = float(nodes[1] - nodes[0])
    hat = np.maximum(0.0, 1.0 - np.abs(speed[None, :] - nodes[:, None]) / width)  # (nodes, steps)
    p_node = (p @ hat.T) / np.maximum(hat.sum(axis=1), 1e-12)
    g_node = -(x @ (p_node - p_node.mean(axis=0))) / (x @ x)
    g_mean = float(-(x @ (p.mean(axis=1) - p.mean())) / (x @ x))
    p_floor = 0.01 * abs(model.ocv_v * model.i_min_a)  # 1 % of the charge power per unit s
    g_mean = max(g_mean, p_floor, 1.0)
    speeds, regen = regen_table(vehicle, model)
    return Tuning(s0=s0, s0_marginal=s_marg, sensitivity_w=g_mean, energy_j=float(model.energy_j),
                  sweep_steps=n, source=source, regen_speeds_mps=speeds, regen_soe=regen, s0_steady=s_steady,
                  gain_speeds_mps=tuple(float(v) for v in nodes),
                  gain_sensitivity_w=tuple(max(float(g), 0.0) for g in g_node))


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
        st = prepare_steps(model, w0 * ratio, eq5_shaft_torque(t0, eta, ratio), gear, vehicle)
        p = np.where(st.braking, st.p_brake - st.p_aux_w, 0.0)  # the accessories are not the stop's doing
        out.append(max(-float(np.sum(p)) / model.energy_j, 0.0))
    return (0.0, *v_list), tuple(out)


GOVERNED_BISECTIONS = 12  # governed_sensitivity: bisection steps for the charge-sustaining s (0.5 .. 1.5 x s0)
GOVERNED_POINTS = 9  # ... then the slope on this many values of s over it (1 +/- SENSITIVITY_SPAN)


def governed_sensitivity(ems: OnlineEms, params: dict | None = None) -> tuple[float, float]:
    """(s*, G) of the EMS as it runs, with its rule and start governor: the charge-sustaining s* and
    G = -d mean(P_batt)/ds of a twin of ``ems`` in mode fixed (same vehicle, model, tuning and ``params``) over
    the synthetic trips on the plant, every step at the middle of the SoE window (no SoE propagation, so that
    the loop's own SoE does not enter). s* by bisection on 0.5 .. 1.5 x s0 (s0 where the mean power does not
    change sign there), G the least-squares slope over s* (1 +/- ``SENSITIVITY_SPAN``), floored at 1 % of the
    charge power there per unit s, as ``map_rule_sensitivity_w``. 21-23 closed runs of the trips: 1-3 s."""
    vehicle = ems.vehicle
    twin = OnlineEms(vehicle, "fixed", dict(params or ems.params), model=ems.model, tuning=ems.tuning)
    plant = Plant(vehicle)
    d = compute_demand(synthetic_trips(vehicle), vehicle)
    w, t, gear, dt, v = (d.shaft_speed_radps.tolist(), d.shaft_torque_nm.tolist(), d.gear.tolist(), d.dt_s.tolist(),
                         d.speed_mps.tolist())
    soe = 0.5 * (twin._soe_lo + twin._soe_hi)
    total_s = float(np.sum(d.dt_s))

    def mean_power_w(s: float) -> float:
        twin.set_params({"s_fixed": float(s)})
        twin.reset(soe)
        was_on, energy = False, 0.0
        for k in range(len(w)):
            dec = twin.decide(k, dt[k], w[k], t[k], int(gear[k]), soe, v[k])
            out = plant.step_values(w[k], t[k], int(gear[k]), dt[k], soe, dec.engine_on, dec.engine_torque_nm,
                                    dec.motor_torque_nm, dec.brake_torque_nm, engine_was_on=was_on)
            was_on = bool(out.engine_on)
            energy += out.battery_power_w * dt[k]
        return energy / total_s

    s0 = twin.s0
    lo, hi = 0.5 * s0, 1.5 * s0
    s_star = s0
    if mean_power_w(lo) > 0.0 > mean_power_w(hi):
        for _ in range(GOVERNED_BISECTIONS):
            mid = 0.5 * (lo + hi)
            if mean_power_w(mid) > 0.0:
                lo = mid
            else:
                hi = mid
        s_star = 0.5 * (lo + hi)
    s_grid = s_star * np.linspace(1.0 - SENSITIVITY_SPAN, 1.0 + SENSITIVITY_SPAN, GOVERNED_POINTS)
    p = np.array([mean_power_w(float(x)) for x in s_grid])
    return float(s_star), floored_sensitivity_w(s_grid, p, vehicle, soe)


def floored_sensitivity_w(s_grid: np.ndarray, mean_power_w: np.ndarray, vehicle: Vehicle, soe: float) -> float:
    """G = -dP/ds, the least-squares slope of the mean battery power over ``s_grid``, floored at 1 % of the
    battery's charge power at ``soe`` per unit s (and 1 W): the sensitivity of ``governed_sensitivity`` and
    ``map_rule.map_rule_sensitivity_w``."""
    x = s_grid - s_grid.mean()
    p = np.asarray(mean_power_w, dtype=float)
    g = float(-(x @ (p - p.mean())) / (x @ x))
    p_floor = 0.01 * abs(float(vehicle.battery.power_limits_w(soe)[0]))
    return max(g, p_floor, 1.0)


# ---------------------------------------------------------------------------------------------


def _fit_torque(b0: float, b1: float, b2: float, p_w: float) -> float | None:
    """Machine torque at which the quadratic P_e fit b0 + b1 T + b2 T^2 equals ``p_w`` (its larger root),
    None where there is none."""
    root, ok = larger_root(b0, b1, b2, p_w)
    return float(root) if ok else None


FIT_ERROR_POINTS = 41  # per axis: the grid of machine speeds x torques where the fit error is taken


def _fit_error_max_w(vehicle: Vehicle, pmp_rule: ScalarPmpRule) -> float:
    """The largest amount by which the convex model's P_e fit underestimates the machine map (W, >= 0) on a
    grid over the shaft speeds and the machine's torque range: a fitted battery power below the plant's
    limit by more than this cannot be beyond it on the true map."""
    em = vehicle.machine
    k = float(em.speed_ratio_to_engine)
    w_top = min(float(vehicle.engine.max_speed_radps), float(em.max_speed_radps) / k)
    worst = 0.0
    for w in np.linspace(0.0, w_top, FIT_ERROR_POINTS)[1:]:
        w_e = k * float(w)
        lo, hi = float(em.min_torque_nm(w_e)), float(em.max_torque_nm(w_e))
        te = np.linspace(lo, hi, FIT_ERROR_POINTS)
        true = em.electric_power_w(np.full(te.shape, w_e), te)
        fit = np.array([pmp_rule.electric_power_fit(float(w), float(x)) for x in te])
        worst = max(worst, float(np.max(true - fit)))
    return worst


def _with_split(d: OneStepDecision, on: bool, ti: float, te: float, tb: float, p_w: float) -> OneStepDecision:
    """``d`` with another split (engine state, T_i, T_e, T_brake, its battery power) and the same limits:
    ``d._replace`` without its cost (~1.5 us; the rule map's traction steps make two)."""
    return OneStepDecision(on, ti, te, tb, p_w, d.machine_min_torque_nm, d.machine_max_torque_nm,
                           d.engine_max_torque_nm)


def _finite(*values: float) -> bool:
    """All values are finite numbers (int, float, numpy scalars; not strings or None)."""
    try:
        for v in values:
            if not math.isfinite(v):
                return False
        return True
    except TypeError:
        return False


class OnlineEms:
    """The online EMS (ROS-free). See the module docstring and docs/ONLINE_EMS.md."""

    PARAMETERS = PARAMETERS
    MODES = MODES
    integral: float  # the SoE feedback's integral, in units of s (set by ``reset``)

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
        self.governor = StartGovernor(vehicle, self.rule) if vehicle.engine.start is not None else None
        self._pack = ScalarPack(vehicle.battery)
        self._fit_err_w = _fit_error_max_w(vehicle, self.rule)
        self._k = float(vehicle.machine.speed_ratio_to_engine)
        self._n_gears = vehicle.transmission.n_gears
        self._w_idle = float(vehicle.engine.idle_speed_radps)
        self._w_max = float(vehicle.engine.max_speed_radps)
        self._wm_max = float(vehicle.machine.max_speed_radps)
        self._lhv = float(vehicle.engine.fuel_lhv_j_per_g)
        self._soe_lo, self._soe_hi = (float(v) for v in vehicle.battery.soe_limits)
        self._regen_v = [float(v) for v in self.tuning.regen_speeds_mps]
        self._regen_soe = [float(v) for v in self.tuning.regen_soe]
        self._plan: tuple[list[bool], list[float], list[float], list[float]] | None = None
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
                s: Any = plan.info.get("equivalence_factor")
                self._plan_s = float(s) if _is_number(s) else float("nan")
        self.stop_recorder: CostRecorder | None = None  # stop_policy.learn: the per-step costs
        self._stop_policy: StopPolicy | None = None
        self._stop_policies: dict[Any, StopPolicy] = {}
        self._bin = 0  # the (speed, acceleration) bin of this step (stop_policy.demand_bin)
        self._speed_mps = 0.0
        self.params = {k: spec.default for k, spec in PARAMETERS.items()}
        self.set_params(params or {})
        self.reset(0.5)
        self._warm_up()

    def _warm_up(self) -> None:
        """Compile (or load from numba's cache) the rule for the argument types ``decide`` passes, so that
        the first message is not answered seconds late."""
        w = 0.5 * (self._w_idle + self._w_max)
        window = battery_power_window(self._pack, 0.5 * (self._soe_lo + self._soe_hi), 1.0, self.margin)
        self.rule.decide_step(w, 10.0, 1, self.s0, self.onoff, (window.p_lo_w, window.p_hi_w))
        if self.governor is not None:  # its pending state is never accepted
            self.governor.decide(w, 10.0, 1, self.s0, (window.p_lo_w, window.p_hi_w), 1.0)

    # -- parameters -------------------------------------------------------------------------------

    def set_params(self, params: dict) -> None:
        """Change parameters (validated; raises UserError naming each problem); effective at the next step."""
        problems = validate_params(dict(params))
        merged = {**self.params, **params}
        tgt = float(merged["soe_target"])
        if tgt != 0.0 and not self._soe_lo <= tgt <= self._soe_hi:
            problems.append(f"soe_target: {tgt:g} is outside the battery's soe_limits "
                            f"[{self._soe_lo:g}, {self._soe_hi:g}]")
        if merged["stop_policy"] == "sdp" and merged["rule"] != "map":
            problems.append(f"stop_policy: sdp needs rule map (rule is {merged['rule']})")
        if problems:
            raise UserError("EMS parameters: " + "; ".join(problems))
        self.params = merged
        p = merged
        self.rule_name = str(p["rule"])
        if self.rule_name == "map":
            self._map_tuning(self.governor is not None and bool(p["engine_onoff"]) and bool(p["start_governor"]))
        derived_s0 = self.map_s0 if self.rule_name == "map" else self.tuning.s0
        self.s0 = float(p["s0"]) or derived_s0
        self.s_min = float(p["s_min_rel"]) * self.s0
        self.s_max = float(p["s_max_rel"]) * self.s0
        self.s_fixed = float(p["s_fixed"]) or self.s0
        self.onoff = bool(p["engine_onoff"])
        self.use_governor = bool(p["start_governor"])
        governed = self.governor is not None and self.onoff and self.use_governor
        # with the start governor the loop is slower: every swing of s that flips H_on / H_off costs a start
        tau = float(p["governed_time_constant_s"] if governed and p["governed_time_constant_s"] > 0.0
                    else p["time_constant_s"])
        self.time_constant_s = tau
        e_j, g_nom = self.tuning.energy_j, self.tuning.sensitivity_w
        g_rule = 1.0  # rule map: its own G (map_rule_sensitivity_w), the schedule's nodes scaled alike
        if self.rule_name == "map":
            g_rule = self.map_sensitivity_w / g_nom
            g_nom = self.map_sensitivity_w
        self.kp = e_j / (g_nom * tau)  # nominal gain (the trips' mean G)
        ti = float(p["integral_time_s"])
        self.ki = self.kp / ti if ti > 0.0 else 0.0
        self._inv_ti = 1.0 / ti if ti > 0.0 else 0.0
        g_floor = float(p["gain_floor_rel"]) * g_nom
        # under the governor the speed schedule (tuned on NEDC/WLTC with the start model, docs/ONLINE_EMS.md)
        scheduled = bool(p["gain_schedule"]) or (governed and bool(p["governed_gain_schedule"]))
        self.gain_scheduled = scheduled
        if scheduled and len(self.tuning.gain_speeds_mps) >= 2:
            self._kp_v = [float(v) for v in self.tuning.gain_speeds_mps]
            self._kp_y = [e_j / (max(float(g) * g_rule, g_floor) * tau) for g in self.tuning.gain_sensitivity_w]
        else:
            self._kp_v, self._kp_y = [0.0, 1.0], [self.kp, self.kp]
        self.band = float(p["guard_band_soe"])
        self.guard_gain = float(p["guard_gain"])
        self.margin = float(p["battery_margin"])
        self.fallback_rel = float(p["fallback_charge_rel"])
        self.regen_gain = float(p["regen_anticipation"])
        self._stop_reserve = (float(p["stop_headroom"]), float(p["stop_reserve_accel_mps2"]))
        if self.governor is not None:
            self.governor.configure(float(p["start_cost_factor"]), float(p["stop_cost_factor"]),
                                    float(p["braking_stop_cost_factor"]), bool(p["stop_at_standstill"]),
                                    float(p["stop_headroom"]), float(p["stop_reserve_accel_mps2"]),
                                    float(p["amortised_start_factor"]), float(p["expected_run_prior_s"]),
                                    float(p["expected_run_weight"]), bool(p["braking_stop_needs_cruise"]))
        if hasattr(self, "integral"):  # keep the integral inside the (possibly new) bounds
            span = self.s_max - self.s_min
            self.integral = min(max(self.integral, -span), span)
            if p["soe_target"] != 0.0:
                self.soe_target = float(p["soe_target"])
        self._set_stop_policy(governed and self.rule_name == "map" and self.mode == "adaptive"
                              and p["stop_policy"] == "sdp")

    def _set_stop_policy(self, wanted: bool) -> None:
        """``stop_policy: sdp``: learn the stop policy (``stop_policy.learn``) for these parameters, once per EMS
        and parameter set; the learning runs drive this EMS, so its run state is kept and put back."""
        self._stop_policy = None
        if not wanted:
            return
        key = tuple(sorted(self.params.items()))
        if key not in self._stop_policies:
            saved = self._run_state()
            self._stop_policies[key] = learn(self, float(self.params["sdp_start_cost_factor"]),
                                             float(self.params["sdp_min_speed_kmh"]) / 3.6)
            self._restore_run_state(saved)
        self._stop_policy = self._stop_policies[key]

    def _run_state(self) -> tuple:
        """What a run changes (``reset``, ``decide``): the loop's integral, s, step count and target, the governor's
        state; before the first ``reset`` some of it is not there yet."""
        gov = self.governor
        engine = (gov._state.copy(), gov._out.copy()) if gov is not None else None
        return (getattr(self, "integral", 0.0), getattr(self, "s", self.s0), getattr(self, "steps", 0),
                getattr(self, "soe_target", None), engine)

    def _restore_run_state(self, saved: tuple) -> None:
        self.integral, self.s, self.steps, target, engine = saved
        if target is not None:
            self.soe_target = target
        if engine is not None and self.governor is not None:
            self.governor._state[:], self.governor._out[:] = engine

    def _map_tuning(self, governed: bool) -> None:
        """``rule: map``: its rule (``map_rule.MapRule``), s0 and loop sensitivity G (``map_s0``,
        ``map_sensitivity_w``).

        With the start governor the ENGINE STATE is the governor's (its switching rule, on this rule's Hamiltonians
        on traction steps: ``_map_switch``), and s0 is the analytical rule's (``tuning.s0``): the map rule's own
        charge-sustaining s on the trips (``map_rule_s0``, where it decides the engine state itself) is 2-25 % lower
        and left the engine off too long (training set: final SoE 0.34-0.45 on five of 24 runs), and the governed
        EMS's own s* on the trips leaves the final SoE at 0.42-0.47 on the default vehicle and the Insight. G is
        the one of the EMS as it runs (``governed_sensitivity``, mode adaptive only: the other modes have no loop);
        the map rule alone (``map_rule_sensitivity_w``) reacts less to s on some vehicles (0.48 x on family_11_12:
        twice the gain, more starts; docs/ONLINE_EMS.md, "The decision rule").

        Without the governor s0 and G are the map rule's own (``map_rule_s0``, and ``map_rule_sensitivity_w``
        around it, where its battery power still answers to s: around the analytical s0 it sits at the charge
        limit on some small NiMH packs, G 0.06-0.15 x the analytical rule's)."""
        from .map_rule import MapRule, map_rule_s0, map_rule_sensitivity_w

        if getattr(self, "map_rule", None) is None:
            self.map_rule = MapRule(self.vehicle)
            self._map_cache: dict[Any, tuple[float, float]] = {}
        cache = self._map_cache
        if governed:
            self.map_s0 = self.tuning.s0
            self.map_sensitivity_w = self.tuning.sensitivity_w  # no loop in modes fixed and plan
            if self.mode == "adaptive":
                key = tuple((k, v) for k, v in sorted(self.params.items()) if k not in LOOP_PARAMETERS)
                if key not in cache:  # the split and the governor's parameters, not the loop's
                    cache[key] = governed_sensitivity(self, self.params)
                self.map_sensitivity_w = cache[key][1]
            return
        if "own" not in cache:
            s_own = map_rule_s0(self.vehicle)
            cache["own"] = (s_own, map_rule_sensitivity_w(self.vehicle, self.map_rule, s_own))
        self.map_s0, self.map_sensitivity_w = cache["own"]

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
        if self.governor is not None:
            self.governor.reset()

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

    def kp_at(self, vehicle_speed_mps: float) -> float:
        """The proportional gain at this vehicle speed (per unit SoE): E_max / (G(v) tau)."""
        return interp_scalar(self._kp_v, self._kp_y, vehicle_speed_mps)

    def update_factor(self, soe: float, dt_s: float, vehicle_speed_mps: float = 0.0) -> float:
        """s of this step from the measured SoE (mode adaptive), then the integral for the next step."""
        e = self.target_at(vehicle_speed_mps) - soe
        kp = self.kp_at(vehicle_speed_mps)
        s_raw = self.s0 + kp * e + self.integral
        s = min(max(s_raw, self.s_min), self.s_max)
        # conditional integration: not while clamped and the error pushes further out
        if self._inv_ti > 0.0 and not ((s_raw >= self.s_max and e > 0.0) or (s_raw <= self.s_min and e < 0.0)):
            span = self.s_max - self.s_min
            self.integral = min(max(self.integral + kp * self._inv_ti * e * dt_s, -span), span)
        return self.guard(s, soe)

    # -- decisions ------------------------------------------------------------------------------

    def decide(self, step: int, dt_s: float, shaft_speed_radps: float, shaft_torque_nm: float, gear: int,
               soe: float, vehicle_speed_mps: float = 0.0, vehicle_accel_mps2: float = 0.0) -> Decision:
        """The split for this step from this step's message only: validation, ``update_factor`` (the vehicle
        speed enters the SoE target and the gain), the PMP rule (``ScalarPmpRule.decide``) in the plant's battery
        window, ``_status``. The vehicle acceleration is used by ``stop_policy: sdp`` alone (its demand bin)."""
        w, t, soe_f = shaft_speed_radps, shaft_torque_nm, soe
        gov = self.governor
        if not self._valid(dt_s, w, t, gear, soe_f):
            d_fb = self.fallback_split(w, t, gear, soe_f)
            if gov is not None:
                gov.commit(bool(d_fb.engine_on), float(dt_s) if _finite(dt_s) and dt_s > 0.0 else 0.0)
            return d_fb
        w, t, dt_s, soe_f = float(w), float(t), float(dt_s), float(soe_f)
        gear = int(gear)
        self.steps += 1
        if self.mode == "plan":
            d_plan = self._plan_decision(int(step), w, t, gear, soe_f)
            if gov is not None:
                gov.commit(bool(d_plan.engine_on), dt_s)
            return d_plan
        v = float(vehicle_speed_mps) if _finite(vehicle_speed_mps) else 0.0
        if self._stop_policy is not None or self.stop_recorder is not None:
            a = float(vehicle_accel_mps2) if _finite(vehicle_accel_mps2) else 0.0
            self._bin, self._speed_mps = demand_bin(v, a), v
        s = self.update_factor(soe_f, dt_s, v) if self.mode == "adaptive" else self.s_fixed
        self.s = s
        window = battery_power_window(self._pack, soe_f, dt_s, self.margin)
        p_lo, p_hi = window.p_lo_w, window.p_hi_w
        governor = gov if self.onoff and self.use_governor else None  # start cost and min times
        was_on = gov.engine_on if gov is not None else True  # without a start model no step is a start
        traction = t > 0.0 and w > 0.0 and gear > 0
        # rule map, governed, a traction step: decided on the true maps (_map_traction)
        map_governor = governor if self.rule_name == "map" and traction else None
        if governor is not None and traction:
            # its engine-off test on the fit, made the true map's (plant_window.off_split_window)
            p_fit_off = self.rule.electric_power_fit(w, t / self._k) + self.rule.p_aux
            if p_fit_off > NEAR_LIMIT * p_hi:
                p_hi = min(p_hi, off_split_window(self.vehicle, w, t, p_fit_off, p_hi))
        map_on: MapOnSplit | None = None  # the map rule's engine-on split of this step, where already made
        if map_governor is not None:
            d, map_on = self._map_traction(map_governor, w, t, gear, s, (p_lo, p_hi), dt_s, soe_f)
        else:
            d = self._decide_in(governor, w, t, gear, s, (p_lo, p_hi), dt_s)
        # the rule's P_e fit may underestimate P_e: near a limit check the true machine map, tighten once if needed
        p_fit = d.battery_power_fit_w
        pl, ph = window.plant_p_lo_w, window.plant_p_hi_w
        if map_governor is None and (p_fit > NEAR_LIMIT * ph or p_fit < NEAR_LIMIT * pl):
            p_true = self.vehicle.machine.electric_power_w_scalar(self._k * w, d.motor_torque_nm) + self.rule.p_aux
            if not pl <= p_true <= ph:
                err = p_true - p_fit
                p_lo, p_hi = min(p_lo - min(err, 0.0), 0.0), max(p_hi - max(err, 0.0), 0.0)
                d = self._decide_in(governor, w, t, gear, s, (p_lo, p_hi), dt_s)
        if governor is not None:
            governor.accept()  # the governor's state after this step (start_governor.py)
        elif gov is not None:
            gov.commit(bool(d.engine_on), dt_s)
        if self.rule_name == "map":  # the map-exact split (map_rule.py); with the governor in its engine state
            if governor is None or d.engine_on:
                d = self._map_split(d, w, t, gear, dt_s, soe_f, s, self.onoff and governor is None, map_on)
            p_lo, p_hi = pl, ph  # the map rule works in the plant's own window (true maps, no fit error)
        guarded = self._guard_demand(d, w, t, dt_s, ph, was_on)
        if guarded is not None:
            return Decision(guarded.engine_on, guarded.engine_torque_nm, guarded.motor_torque_nm,
                            guarded.brake_torque_nm, float(s), SATURATED)
        return Decision(d.engine_on, d.engine_torque_nm, d.motor_torque_nm, d.brake_torque_nm, float(s),
                        self._status(w, t, gear, d, p_lo, p_hi))

    def _decide_in(self, governor: StartGovernor | None, w: float, t: float, gear: int, s: float,
                   window: tuple[float, float], dt_s: float) -> OneStepDecision:
        """The analytical rule's decision in the battery power ``window``: the governed one (engine state by the start
        cost and the min times) or the plain rule's."""
        if governor is None:
            return self.rule.decide_step(w, t, gear, s, self.onoff, window)
        d = governor.decide(w, t, gear, s, window, dt_s)
        if t > 0.0 and w > 0.0 and gear > 0:
            return d
        # braking and standstill: the engine on costs its idle fuel (the split is the same either way)
        pol = self._policy_stop(governor)
        if pol is None and self.stop_recorder is None:
            return d
        idle_w = governor.idle_fuel_w(w)
        if self.stop_recorder is not None:
            self.stop_recorder.idle(self._bin, idle_w)
        if pol is None:
            return d
        on = pol.keep_on(self._bin, governor.run_s, idle_w, 0.0, True, s, dt_s)
        governor.override(on, dt_s)
        if on == d.engine_on:
            return d
        return OneStepDecision(on, 0.0, d.motor_torque_nm, d.brake_torque_nm, d.battery_power_fit_w,
                               d.machine_min_torque_nm, d.machine_max_torque_nm, d.engine_max_torque_nm)

    def _map_traction(self, governor: StartGovernor, w: float, t: float, gear: int, s: float,
                      window: tuple[float, float], dt_s: float,
                      soe: float) -> tuple[OneStepDecision, MapOnSplit | None]:
        """``rule: map`` with the start governor, a traction step, on the true maps alone: the map rule's engine-on
        split and the pure-electric split priced on the maps (``_map_switch``) in the EMS's ``window``, with the
        torque limits of the analytical rule's decision (``rule.limits_one``) but without that decision. Where the
        map rule has no engine-on candidate in the battery window, the governed analytical decision (``_decide_in``)."""
        on = self.map_rule.step(w, t, gear, dt_s, soe, s, False)
        if not math.isfinite(on.hamiltonian_g):
            return self._decide_in(governor, w, t, gear, s, window, dt_s), None
        m_lo, m_hi, t_eng = limits_one(self.rule.k, w, gear, self.rule._limit_tables)
        base = OneStepDecision(True, on.engine_torque_nm, on.motor_torque_nm, on.brake_torque_nm, on.battery_power_w,
                               m_lo, m_hi, t_eng)
        return self._map_switch(governor, base, w, t, gear, s, window, dt_s, soe, on)

    def _map_switch(self, governor: StartGovernor, d: OneStepDecision, w: float, t: float, gear: int, s: float,
                    window: tuple[float, float], dt_s: float, soe: float,
                    on: MapSplit) -> tuple[OneStepDecision, MapOnSplit]:
        """``rule: map`` with the start governor, a traction step: the governor's switch (``decide_switch``) on the
        MAP-EXACT Hamiltonians. ``on`` is the map rule's engine-on split (``MapRule.step``, H finite) and ``d`` that
        split with the step's torque limits (``_map_traction``). H_off: pure electric on the true machine map with the
        battery losses at the measured SoE, as the map rule prices it; pure electric only where the machine gives the
        demand within ``window``. Braking and standstill steps keep the analytical switch (the same split either way:
        only the idle fuel differs). Returns the decision and the engine-on split (``_map_split``'s, made once)."""
        split = (on.engine_on, on.engine_torque_nm, on.motor_torque_nm, on.brake_torque_nm, on.battery_power_w)
        em, k, p_aux = self.vehicle.machine, self._k, self.rule.p_aux
        w_e, te = k * w, t / k
        te_max = d.machine_max_torque_nm  # the machine's limit curve at w_e, 0 beyond its max speed
        off_ok = te <= te_max + 1e-9
        h_off, p_off = math.inf, 0.0
        if off_ok:
            p_off = em.electric_power_w_scalar(w_e, te) + p_aux
            off_ok = window[0] <= p_off <= window[1]
        if off_ok:
            i, _ = self._pack.step(soe, p_off, dt_s)
            h_off = s * interp_scalar(self._pack.soc, self._pack.ocv, soe) * i
        ev_max, reserve = math.inf, 0.0  # the stop reserve (start_governor.py), where it is asked for
        headroom, accel = self._stop_reserve
        if headroom > 0.0 or accel > 0.0:
            te_batt = _solve_torque(em.electric_power_w_scalar, w_e, window[1] - p_aux, 0.0, te_max) if te_max > 0 \
                else 0.0
            ev_max, reserve = k * te_batt, governor.road_load_nm(w, gear, accel)
        h_on = on.hamiltonian_g * self._lhv / dt_s
        if self.stop_recorder is not None:
            self._record_on_splits(w, t, gear, dt_s, soe, s, on, h_off / s, off_ok)
        pol = self._policy_stop(governor)
        if pol is not None:
            keep = pol.keep_on(self._bin, governor.run_s, h_on, h_off, off_ok, s, dt_s)
            governor.override(keep, dt_s)
        else:
            keep = governor.decide_switch(h_on, h_off, off_ok, s, dt_s, ev_max_nm=ev_max, reserve_nm=reserve)
        if keep:
            return d, split
        return _with_split(d, False, 0.0, te, 0.0, p_off), split

    def _policy_stop(self, governor: StartGovernor) -> StopPolicy | None:
        """The stop policy where it decides this step (``stop_policy: sdp``, engine on, above its speed), else None."""
        pol = self._stop_policy
        return pol if pol is not None and governor.engine_on and pol.applies(self._speed_mps) else None

    def _record_on_splits(self, w: float, t: float, gear: int, dt_s: float, soe: float, s: float, on: MapSplit,
                          p_off_w: float, off_ok: bool) -> None:
        """``stop_policy.learn``: the map rule's engine-on split at each of the policy's s nodes (this step's own
        where it has none there), its fuel power and battery chemical power."""
        assert self.stop_recorder is not None
        fuel_w, battery_w = [], []
        for sj in self.s0 * S_NODES_REL:
            oj = self.map_rule.step(w, t, gear, dt_s, soe, float(sj), False)
            if not math.isfinite(oj.hamiltonian_g):
                oj, sj = on, s
            fuel_w.append(oj.fuel_g * self._lhv / dt_s)
            battery_w.append((oj.hamiltonian_g - oj.fuel_g) * self._lhv / dt_s / sj)
        self.stop_recorder.traction(self._bin, p_off_w, off_ok, fuel_w, battery_w)

    def _guard_demand(self, d: OneStepDecision, w: float, t: float, dt_s: float, plant_p_hi: float,
                      was_on: bool) -> OneStepDecision | None:
        """``plant_window.demand_guard`` for an engine-on traction split that might leave demand unmet: a start
        step (its cranking power shares the battery's discharge limit), a battery power near the plant's
        limit, or a split short of the demand. None when the split stands."""
        if not d.engine_on or t <= 0.0:
            return None
        p_start = start_power_w(self.vehicle, dt_s) if not was_on else 0.0
        short = d.engine_torque_nm + self._k * d.motor_torque_nm + d.brake_torque_nm < t - 1e-6 * max(1.0, t)
        if not (p_start > 0.0 or short or d.battery_power_fit_w + self._fit_err_w > plant_p_hi):
            return None
        moved = demand_guard(self.vehicle, w, t, d.engine_torque_nm, d.motor_torque_nm, d.engine_max_torque_nm,
                             d.machine_min_torque_nm, d.machine_max_torque_nm, plant_p_hi, p_start)
        if moved is None:
            return None
        return _with_split(d, d.engine_on, moved[0], moved[1], 0.0, d.battery_power_fit_w)

    def _map_split(self, d: OneStepDecision, w: float, t: float, gear: int, dt_s: float, soe: float, s: float,
                   engine_onoff: bool, split: MapOnSplit | None = None) -> OneStepDecision:
        """``rule: map``: the least-H split on the true maps at s (``MapRule.decide``; ``engine_onoff`` false:
        engine on; ``split``: that split already made for this step) with the limits of the analytical decision
        ``d``; ``d`` itself where the map rule has no candidate."""
        if split is None:
            split = self.map_rule.decide(w, t, gear, dt_s, soe, s, engine_onoff)
        if split is None:
            return d
        on, ti, te, tb, p_batt = split
        return _with_split(d, bool(on), float(ti), float(te), float(tb), float(p_batt))

    def _valid(self, dt_s, w, t, gear, soe) -> bool:
        if not _finite(dt_s, w, t, soe) or dt_s <= 0.0 or w < 0.0:
            return False
        if isinstance(gear, bool) or not isinstance(gear, (int, np.integer)) or not 0 <= gear <= self._n_gears:
            return False
        return self._soe_lo - 1e-6 <= soe <= self._soe_hi + 1e-6

    def _status(self, w: float, t: float, gear: int, d: OneStepDecision, p_lo: float, p_hi: float) -> str:
        """SATURATED when the split sits on a limit (module docstring), else OK; the limits are the ones
        the rule used (``OneStepDecision``)."""
        k = self._k
        on, ti, te, tb, p_batt = d.engine_on, d.engine_torque_nm, d.motor_torque_nm, d.brake_torque_nm, \
            d.battery_power_fit_w
        tol = 1e-6 * max(1.0, abs(t))
        if w <= 0.0 or gear <= 0:
            return OK
        m_lo, m_hi = d.machine_min_torque_nm, d.machine_max_torque_nm
        ttol = 1e-6 * max(1.0, abs(te))
        if te != 0.0 and (abs(te - m_lo) <= ttol or abs(te - m_hi) <= ttol):
            return SATURATED
        if te != 0.0 and (abs(p_batt - p_hi) <= 1e-6 * max(1.0, abs(p_hi)) or
                          abs(p_batt - p_lo) <= 1e-6 * max(1.0, abs(p_lo))):
            return SATURATED
        if t < 0.0:
            return SATURATED if tb < -tol else OK
        if on and ti > 0.0:  # then the engine can drive (T_i <= its limit = 0 otherwise)
            ti_max = d.engine_max_torque_nm
            if ti >= ti_max - 1e-6 * max(1.0, ti_max):
                return SATURATED
        if k * te + (ti if on else 0.0) + tb < t - tol:
            return SATURATED
        return OK

    def _plan_decision(self, step: int, w: float, t: float, gear: int, soe: float) -> Decision:
        assert self._plan is not None  # mode plan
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
            m_lo, m_hi = min(self.rule.machine_min_torque_nm(w_e), 0.0), max(self.rule.machine_max_torque_nm(w_e), 0.0)
        window = battery_power_window(self._pack, soe_f, 1.0, self.margin)
        p_lo, p_hi = window.p_lo_w, window.p_hi_w
        b0, b1, b2 = self.rule.electric_fit_coefficients(w)
        pa = self.rule.p_aux
        r_hi = _fit_torque(b0, b1, b2, p_hi - pa)
        r_lo = _fit_torque(b0, b1, b2, p_lo - pa)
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
        ti_max = max(self.rule.engine_max_torque_nm(min(max(w, self._w_idle), self._w_max)), 0.0)
        # mild charging: P_batt target proportional to the deficit, full at one guard band (or 0.05)
        band = self.band if self.band > 0.0 else 0.05
        deficit = min(max((self.soe_target - soe_f) / band, -1.0), 1.0)
        p_target = deficit * self.fallback_rel * p_lo  # p_lo < 0: charging when SoE is low
        r = _fit_torque(b0, b1, b2, p_target - pa)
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
    "regen_table",
    "synthetic_sweep",
    "synthetic_trips",
    "validate_params",
]
