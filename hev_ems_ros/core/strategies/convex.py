"""The convex program of docs/PAPER.md Eq. 29 (section 3.1), in cvxpy + Clarabel, vectorised over the steps.

Given the engine on/off sequence (``engine_on=None``: always on, the paper's case 1; an array: fixed
beforehand, the paper's PMP/CVX), the program over the steps k = 0..N-1 is

    min   sum_k dt_k (a0_k e_k + a1_k T_i,k + a2_k T_i,k^2)            fitted fuel energy (Eq. 25)
          - eps sum_k dt_k w_k (-T_b,k)                                 tiny reward for friction braking
    s.t.  T_b,k = T_dem,k - k_em T_e,k - c_k T_i,k <= 0                shaft balance (Eq. 6, docs/PLANT.md)
          0 <= T_i,k <= c_k T_max(w_eng,k)  (0 when T_dem,k < 0)        engine torque
          T_min(w_e,k) <= T_e,k <= T_max(w_e,k)                         machine torque (0 at w_e = 0 / overspeed)
          P_e,k >= b0_k + b1_k T_e,k + b2_k T_e,k^2                      relaxed machine power (Eq. 26)
          P_e,k + P_aux <= OCV i_k - R i_k^2                             relaxed battery (Eq. 24, frozen OCV, R)
          i_min <= i_k <= min(i_max, OCV / 2R)                          current (Eq. 10)
          SoE_k+1 = SoE_k - OCV i_k dt_k / E_max                        Eq. 9
          SoE_min <= SoE_k <= SoE_max,  SoE_0 given, SoE_N = target      Eq. 11

``c_k`` = 1 when the engine is on and drives the shaft (coupled, idle <= w <= max, or slipping below
idle with a gear in and the shaft turning), else 0. On but not driving (standstill, neutral, above
max speed) it burns the idle fuel a0(w_idle) and gives no torque. On and coupled while the shaft
needs braking (T_dem < 0) it burns a0(w) with T_i = 0 (docs/PLANT.md, Engine): no load-point shifting
into the generator while braking, as in the PMP. Fuel coefficients are taken at
the engine speed (w, or w_idle when slipping), electric ones at the shaft speed (ConvexModel
convention); where the machine cannot give torque (w_e = 0, or above its max speed) T_e = 0 and
P_e >= 0 (the plant's P_e(T = 0) = 0).

Offset electric fits (``ConvexModel.electric_zero_at_idle``, e.g. ``two_branch_offset``): the model's P_e is
its pieces for T_e != 0 and 0 at T_e = 0 exactly (machine idle), not convex as a whole. As with the engine
state, that discrete choice is fixed beforehand: ``machine_idle`` (one bool per step; ``offline`` passes the
steps where the PMP chose T_e = 0 with the engine on) fixes T_e = 0 and P_e >= 0 there (the pieces dropped,
as where the machine cannot act), and the offset pieces hold everywhere else. The program stays convex.

Variables T_i, T_e, P_e, i, SoE (the paper's X plus P_e); P_batt = P_e + P_aux and the friction
brake T_b are affine expressions of them. Scaling (Clarabel reports numerical trouble in raw SI):
torques in 100 N m, current in 100 A, power in 10 kW, SoE in percent, objective in MJ of fuel.

Relaxations and waste. Both relaxed inequalities are tight whenever battery energy has a positive
price (s > 0): a slack would only throw away charge. When energy is in surplus (s = 0 locally:
the SoE window or the final-SoE equality forces energy to be dumped) the problem is degenerate:
friction brake, a loose P_e and a loose battery inequality all waste energy for free and an
interior-point solver spreads the waste among them. The reward ``eps`` (default 1e-3 W of fuel per
W of friction-braking power, far below any positive s) breaks the tie in favour of the brake,
which the plant can actually apply; the slacks are reported per step (``info``) so a remaining
loose step is visible.

Dual of the SoE dynamics -> equivalence factor. The dynamics are written (scaled, x = 100 SoE)
as g_k = x_k+1 - (x_k - alpha_k i_k) = 0 with alpha_k = 100 OCV I_scale dt_k / E_max; cvxpy's dual
y_k enters the Lagrangian as f + y_k g_k, so one SoE percent given to the battery for free after
step k lowers the optimal (scaled) objective by y_k. One percent is E_max / 100 J of chemical
energy (OCV i dt) and the objective unit is J_scale = 1e6 J of fuel, so the price of a joule of
battery energy in joules of fuel is

    s_out,k = y_k J_scale / (E_max / 100).

That is the costate of PMP in H = P_fuel + s OCV i (``solve_pmp(..., battery_losses=True)``); the
paper's lossless H = P_fuel + s P_batt (OCV i ~ P_batt) has the same s up to the battery losses
2 R i / OCV (measured 1-12 %, most for the Insight's 0.46 ohm pack). s_out is constant over the steps
where the SoE window is inactive and jumps where it binds. Checked by tests against a finite difference
of the optimum in the SoE target (dJ*/dSoE_N = s E_max) and against PMP (``compare_equivalence_factor``: the paper's
s_in = s_out). In an energy surplus s_out is ~ the brake reward (energy is worth what braking it
away earns).

Plant-window pass (``solve_convex(..., respect_plant_battery=True)``, the default; as PMP's). The frozen
battery (OCV at soe_ref, R the mean of R_dis and R_chg) and the fitted P_e allow battery powers that the
plant cannot deliver (Insight: ~7.86 kW frozen vs 7.2-7.7 kW true discharge limit, R_dis(SoE)). When the
solution's true P_batt is beyond the plant's limits at some step (at the model SoE or at the plant's SoE
under the same controls), the machine torque bounds of every step are cut to the plant's window less a
1 % margin and the program is solved once more: still one convex program (only bounds change), so the
relaxations stay tight and s_out keeps its meaning. ``info["passes"]`` says whether it happened.

Timing (``info``): ``setup_s`` (step data, feasibility checks, cvxpy expressions), ``compile_s``
(cvxpy's canonicalisation, ``problem.compilation_time``), ``solve_s`` (Clarabel's own time).
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, replace

import numpy as np

from ..convex_model import ConvexModel, max_of_pieces, model_or_fit
from ..cycles import Demand
from ..errors import InfeasibleError, SolverError, UserError
from ..plant import Controls, Plant, engine_starts
from ..vehicle.model import Vehicle
from .base import StrategyResult
from .plant_window import PLANT_WINDOW_MARGIN, plant_power_window
from .rule import eq7_battery_current

T_SCALE_NM = 100.0
I_SCALE_A = 100.0
P_SCALE_W = 1e4
J_SCALE_J = 1e6
X_SCALE = 100.0  # SoE in percent

#: friction-braking reward, W of fuel per W of braking power (see module docstring)
BRAKE_REWARD = 1e-3
#: a relaxed inequality counts as loose above this slack, W
SLACK_TOLERANCE_W = 1.0


@dataclass(frozen=True)
class StepData:
    """Per-step data of the program (arrays of length N, SI), from the demand, vehicle and on/off."""

    dt_s: np.ndarray
    time_s: np.ndarray
    shaft_speed_radps: np.ndarray
    shaft_torque_nm: np.ndarray
    engine_on: np.ndarray
    drives: np.ndarray  # c_k
    engine_torque_max_nm: np.ndarray  # 0 where the engine does not drive
    machine_torque_min_nm: np.ndarray
    machine_torque_max_nm: np.ndarray
    a0: np.ndarray  # includes e_on (0 when off)
    a1: np.ndarray
    a2: np.ndarray
    b0: np.ndarray
    b1: np.ndarray
    b2: np.ndarray
    k_em: float
    # the model's pieces per step (convex_model.py), masked like a / b: (pieces, 3, N)
    fuel_pieces: np.ndarray | None = None
    elec_pieces: np.ndarray | None = None
    # cranking power of the engine starts of the fixed sequence (docs/PLANT.md, Engine starts), W; None without
    start_power_w: np.ndarray | None = None

    def fuel_power_w(self, ti: np.ndarray) -> np.ndarray:
        return max_of_pieces(self.fuel_pieces, ti)

    def elec_power_w(self, te: np.ndarray) -> np.ndarray:
        return max_of_pieces(self.elec_pieces, te)


def _start_power(data: StepData) -> np.ndarray | float:
    """The cranking power of each step's start (0 without a start model)."""
    return 0.0 if data.start_power_w is None else data.start_power_w


def step_data(vehicle: Vehicle, demand: Demand, engine_on: np.ndarray, model: ConvexModel,
              machine_idle: np.ndarray | None = None) -> StepData:
    """Classify every step (engine drives or not, limits) and evaluate the fitted coefficients.

    ``machine_idle`` (optional, one bool per step): T_e = 0 and P_e = 0 fixed there (an offset model's machine
    idle, module docstring): the machine's torque bounds are 0 and its pieces 0, as where it cannot act."""
    eng, mach = vehicle.engine, vehicle.machine
    w = np.asarray(demand.shaft_speed_radps, dtype=float)
    gear = np.asarray(demand.gear)
    on = np.asarray(engine_on, dtype=bool)
    w_idle, w_max = eng.idle_speed_radps, eng.max_speed_radps
    coupled = on & (w >= w_idle) & (w <= w_max)
    slipping = on & (w > 0.0) & (w < w_idle) & (gear > 0)
    drives = coupled | slipping
    w_eng = np.where(coupled, w, w_idle)
    t_dem = np.asarray(demand.shaft_torque_nm, dtype=float)
    # docs/PLANT.md, Engine: on and coupled while the shaft needs braking, T_i = 0 (no load-point shifting
    # into the generator during braking; the plant would allow it, the convention forbids it)
    ti_max = np.where(drives & (t_dem >= 0.0), np.maximum(eng.max_torque_nm(w_eng), 0.0), 0.0)
    a0, a1, a2, *_ = model.coefficients(w_eng)
    a0 = np.where(on, a0, 0.0)
    a1 = np.where(drives, a1, 0.0)
    a2 = np.where(drives, a2, 0.0)
    k_em = float(mach.speed_ratio_to_engine)
    w_e = k_em * w
    active = (w_e > 0.0) & (w_e <= mach.max_speed_radps)
    if machine_idle is not None:
        active = active & ~np.asarray(machine_idle, dtype=bool)
    te_min = np.where(active, np.minimum(mach.min_torque_nm(w_e), 0.0), 0.0)
    te_max = np.where(active, np.maximum(mach.max_torque_nm(w_e), 0.0), 0.0)
    _, _, _, b0, b1, b2 = model.coefficients(w)
    zero = np.zeros_like(w)
    fp = model.fuel_pieces_at(w_eng)
    fp[:, 0] = np.where(on, fp[:, 0], 0.0)
    fp[:, 1] = np.where(drives, fp[:, 1], 0.0)
    fp[:, 2] = np.where(drives, fp[:, 2], 0.0)
    ep = np.where(active, model.electric_pieces_at(w), 0.0)
    ep[:, 2] = np.maximum(ep[:, 2], 0.0)
    start = eng.start
    starts = engine_starts(on)
    p_start = (np.where(starts, start.electric_energy_j / np.asarray(demand.dt_s, dtype=float), 0.0)
               if start is not None and starts.any() else None)  # None: the program without start terms
    return StepData(
        dt_s=np.asarray(demand.dt_s, dtype=float), time_s=np.asarray(demand.time_s, dtype=float),
        shaft_speed_radps=w, shaft_torque_nm=t_dem, engine_on=on,
        drives=drives, engine_torque_max_nm=ti_max, machine_torque_min_nm=te_min, machine_torque_max_nm=te_max,
        a0=a0, a1=a1, a2=a2, b0=np.where(active, b0, zero), b1=np.where(active, b1, zero),
        b2=np.where(active, np.maximum(b2, 0.0), zero), k_em=k_em, fuel_pieces=fp, elec_pieces=ep,
        start_power_w=p_start)


def _quad_min(b0, b1, b2, lo, hi):
    """min of b0 + b1 T + b2 T^2 (b2 >= 0) over [lo, hi], elementwise."""
    with np.errstate(divide="ignore", invalid="ignore"):
        vertex = np.where(b2 > 0.0, -b1 / (2.0 * b2), np.where(b1 > 0.0, lo, hi))
    t = np.clip(vertex, lo, hi)
    return b0 + b1 * t + b2 * t * t


def _pieces_min(pieces: np.ndarray, lo, hi):
    """min over [lo, hi] of the max of convex quadratic pieces (pieces, 3, N), elementwise: the minimum
    is at an end, at a piece's vertex or at a crossing of two pieces (all tried, exact)."""
    cands = [lo, hi]
    for j in range(pieces.shape[0]):
        b1, b2 = pieces[j, 1], pieces[j, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            cands.append(np.where(b2 > 0.0, -b1 / np.where(b2 > 0.0, 2.0 * b2, 1.0), lo))
        for i in range(j + 1, pieces.shape[0]):
            d = pieces[i] - pieces[j]
            with np.errstate(divide="ignore", invalid="ignore"):
                disc = d[1] * d[1] - 4.0 * d[2] * d[0]
                sq = np.sqrt(np.where(disc >= 0.0, disc, 0.0))
                for sign in (1.0, -1.0):
                    r = np.where(d[2] != 0.0, (-d[1] + sign * sq) / np.where(d[2] != 0.0, 2.0 * d[2], 1.0),
                                 np.where(d[1] != 0.0, -d[0] / np.where(d[1] != 0.0, d[1], 1.0), lo))
                    cands.append(np.where(np.isfinite(r) & (disc >= 0.0), r, lo))
    t = np.clip(np.stack(cands), lo, hi)
    return np.min(max_of_pieces(pieces[:, :, None, :], t), axis=0)


def clip_to_frozen_limits(data: StepData, model: ConvexModel) -> tuple[StepData, np.ndarray]:
    """The step data with each traction demand cut to what the program can deliver: engine at full load
    (where it drives) plus the machine up to its torque limit and the frozen battery's discharge limit
    (on the model's pieces). Returns (data, the steps cut). A cut step is a trace miss of the frozen model:
    the program gives the most it can there instead of being infeasible; the plant then flags what is
    missing (``offline`` applies the trace-miss rule where the plant's own limits cannot meet it either)."""
    ocv, r = model.ocv_v, model.r_ohm
    i_hi = min(model.i_max_a, ocv / (2.0 * r))
    p_hi = ocv * i_hi - r * i_hi * i_hi
    te_bat = _torque_at_power(data.elec_pieces, np.full(data.dt_s.shape, p_hi - model.accessory_power_w), np.nan)
    te_cap = np.maximum(np.minimum(data.machine_torque_max_nm, te_bat), 0.0)
    cap = data.k_em * te_cap + np.where(data.drives, data.engine_torque_max_nm, 0.0)
    t = data.shaft_torque_nm
    cut = (t > 0.0) & (t - cap > 1e-9 * np.maximum(1.0, np.abs(t)))
    if not cut.any():
        return data, cut
    return replace(data, shaft_torque_nm=np.where(cut, cap * (1.0 - 1e-12), t)), cut


def _where(data: StepData, k: int) -> str:
    return f"step {k} (t = {data.time_s[k]:g} s)"


def check_feasibility(data: StepData, model: ConvexModel, soe0: float, soe_target: float,
                      soe_limits: tuple[float, float]) -> dict:
    """Per-step and SoE-reachability checks of the (relaxed) program; InfeasibleError naming the limit.

    The reachable SoE set of the relaxed model is an interval propagated step by step exactly: the
    most charge a step can take is at the least battery power its torque limits allow (engine at
    full torque, friction brake absorbing the rest), bounded by the charge current limit; the most
    discharge is at the discharge current limit (the relaxation may waste). Returns the reachable
    final interval.
    """
    lo, hi = soe_limits
    tol = 1e-6 * np.maximum(1.0, np.abs(data.shaft_torque_nm))
    t_cap = data.k_em * data.machine_torque_max_nm + np.where(data.drives, data.engine_torque_max_nm, 0.0)
    short = data.shaft_torque_nm - t_cap > tol
    if np.any(short):
        k = int(np.argmax(short))
        eng = "engine off" if not data.engine_on[k] else (
            "engine on" if data.drives[k] else "engine on but not driving the shaft")
        raise InfeasibleError(
            f"{_where(data, k)}: shaft torque demand {data.shaft_torque_nm[k]:.1f} N m exceeds what the machines "
            f"can give ({eng}: engine max {data.engine_torque_max_nm[k]:.1f} N m + machine max "
            f"{data.k_em * data.machine_torque_max_nm[k]:.1f} N m at the shaft)")
    ocv, r = model.ocv_v, model.r_ohm
    i_hi = min(model.i_max_a, ocv / (2.0 * r))
    p_hi = ocv * i_hi - r * i_hi * i_hi
    te_lo = np.maximum(data.machine_torque_min_nm,
                       (data.shaft_torque_nm - data.engine_torque_max_nm) / data.k_em)
    te_lo = np.minimum(te_lo, data.machine_torque_max_nm)
    p_need = (_pieces_min(data.elec_pieces, te_lo, data.machine_torque_max_nm) + model.accessory_power_w
              + _start_power(data))
    over = p_need > p_hi * (1.0 + 1e-9)
    if np.any(over):
        k = int(np.argmax(over))
        raise InfeasibleError(
            f"{_where(data, k)}: needs at least {p_need[k]:.0f} W from the battery, beyond its discharge "
            f"limit {p_hi:.0f} W (current limit {i_hi:.1f} A, frozen OCV {ocv:.1f} V, R {r:.3f} ohm)")
    i_lo = np.maximum(model.i_min_a, eq7_battery_current(p_need, ocv, r))
    alpha = ocv * data.dt_s / model.energy_j
    x_lo, x_hi = float(soe0), float(soe0)
    for k in range(alpha.size):  # interval propagation: 2 floats per step
        x_hi = min(hi, x_hi - alpha[k] * i_lo[k])
        x_lo = max(lo, x_lo - alpha[k] * i_hi)
        if x_hi < lo - 1e-12:
            raise InfeasibleError(
                f"{_where(data, k)}: the SoE falls below its minimum {lo:g} even charging as much as the "
                f"torque and current limits allow from the start (engine on/off as given)")
    if soe_target > x_hi + 1e-9:
        raise InfeasibleError(
            f"SoE target {soe_target:g} unreachable: at most {x_hi:.4f} at the end of the cycle, charging as "
            f"much as the engine torque and the charge current limit ({model.i_min_a:.1f} A) allow")
    if soe_target < x_lo - 1e-9:
        raise InfeasibleError(
            f"SoE target {soe_target:g} unreachable: at least {x_lo:.4f} at the end of the cycle even at the "
            f"discharge current limit ({i_hi:.1f} A)")
    return {"soe_final_reachable": [float(x_lo), float(x_hi)]}


def _validate_idle(machine_idle, n: int) -> np.ndarray | None:
    if machine_idle is None:
        return None
    idle = np.asarray(machine_idle)
    if idle.shape != (n,):
        raise UserError(f"machine_idle must have one entry per step ({n}), got shape {idle.shape}")
    return idle.astype(bool)


def _validate(vehicle: Vehicle, demand: Demand, soe0, engine_on, soe_target) -> tuple[np.ndarray, float, float]:
    n = int(np.asarray(demand.dt_s).size)
    if n < 1:
        raise UserError("the demand has no steps")
    lo, hi = vehicle.battery.soe_limits
    for name, v in (("soe0", soe0), ("soe_target", soe_target)):
        if not (isinstance(v, (int, float, np.floating)) and lo - 1e-12 <= float(v) <= hi + 1e-12):
            raise UserError(f"{name} must be a number inside the battery's soe_limits [{lo:g}, {hi:g}], got {v!r}")
    if engine_on is None:
        on = np.ones(n, dtype=bool)
    else:
        on = np.asarray(engine_on)
        if on.shape != (n,):
            raise UserError(f"engine_on must have one entry per step ({n}), got shape {on.shape}")
        on = on.astype(bool)
    return on, float(soe0), float(soe_target)


def _square_below(q, u):
    """``q >= u^2`` per step as the 3-dimensional second-order cone ``||(2u, q - 1)|| <= q + 1``."""
    import cvxpy as cp

    return cp.SOC(q + 1.0, cp.vstack([2.0 * u, q - 1.0]), axis=0)


def _above_pieces(power, torque, pieces: np.ndarray) -> list:
    """``power >= c0 + c1 torque + c2 torque^2`` for every piece (pieces, 3, N), in the scaled units of
    ``build_problem``: a cone per piece (``_square_below``), a linear inequality where a piece is linear at every
    step (c2 = 0: the envelope fit's pieces)."""
    import cvxpy as cp

    ts, ps = T_SCALE_NM, P_SCALE_W
    out = []
    for c0, c1, c2 in (pieces[j] for j in range(pieces.shape[0])):
        q = power - c0 / ps - cp.multiply(c1 * ts / ps, torque)
        out.append(_square_below(q, cp.multiply(np.sqrt(c2 / ps) * ts, torque)) if np.any(c2) else q >= 0.0)
    return out


def build_problem(data: StepData, model: ConvexModel, soe0: float, soe_target: float,
                  soe_limits: tuple[float, float], brake_reward: float = BRAKE_REWARD):
    """The scaled cvxpy problem, vectorised: one constraint per kind, no loop over steps.

    Variables: T_i, T_e, P_e, i, SoE (5N + 1). P_batt = P_e + P_aux and T_b = T_dem - k_em T_e - c T_i
    (<= 0) are affine expressions, not variables (fewer rows, same program). The two relaxed
    quadratic inequalities are written directly as 3-dimensional second-order cones,
    ``q >= u^2  <=>  ||(2u, q - 1)|| <= q + 1``, one cone per step (cvxpy's ``square`` would add an
    auxiliary variable per step and take ~40 % longer in Clarabel). Returns (problem, handles).
    """
    import cvxpy as cp

    n = data.dt_s.size
    ts, is_, ps = T_SCALE_NM, I_SCALE_A, P_SCALE_W
    dt = data.dt_s
    ti = cp.Variable(n, name="engine_torque")
    te = cp.Variable(n, name="machine_torque")
    pe = cp.Variable(n, name="machine_power")
    i = cp.Variable(n, name="battery_current")
    x = cp.Variable(n + 1, name="soe_pct")
    ocv, r = model.ocv_v, model.r_ohm
    i_hi = min(model.i_max_a, ocv / (2.0 * r))
    lo, hi = soe_limits
    alpha = X_SCALE * ocv * is_ * dt / model.energy_j
    c = data.drives.astype(float)

    fp, ep = data.fuel_pieces, data.elec_pieces
    cones = {}
    if fp.shape[0] == 1:  # the paper's objective (Eq. 25 summed)
        fuel = (cp.sum(cp.multiply(dt * fp[0, 1] * ts / J_SCALE_J, ti))
                + cp.sum(cp.multiply(dt * fp[0, 2] * ts * ts / J_SCALE_J, cp.square(ti)))
                + float(np.sum(dt * fp[0, 0])) / J_SCALE_J)
        pf = None
    else:  # epigraph of the max of the fuel pieces: P_f >= c0_i + c1_i T_i + c2_i T_i^2 for every piece i
        pf = cp.Variable(n, name="fuel_power")
        fuel = cp.sum(cp.multiply(dt * ps / J_SCALE_J, pf))
        for piece, con in enumerate(_above_pieces(pf, ti, fp)):
            cones[f"fuel_power_{piece}"] = con
    tb = data.shaft_torque_nm / ts - data.k_em * te - cp.multiply(c, ti)  # friction brake, scaled
    reward = cp.sum(cp.multiply(brake_reward * dt * data.shaft_speed_radps * ts / J_SCALE_J, tb))  # tb <= 0
    # P_e >= b0 + b1 T_e + b2 T_e^2 for every piece (scaled)
    for j, con in enumerate(_above_pieces(pe, te, ep)):
        cones["machine_power" if j == 0 else f"machine_power_{j}"] = con
    # P_e + P_aux <= OCV i - R i^2 (scaled):  q2 = OCV i - P_e - P_aux >= (sqrt(R) i)^2
    q2 = ocv * is_ / ps * i - pe - (model.accessory_power_w + _start_power(data)) / ps
    cons = {
        "brake": tb <= 0.0,
        "engine_lo": ti >= 0.0,
        "engine_hi": ti <= data.engine_torque_max_nm / ts,
        "machine_lo": te >= data.machine_torque_min_nm / ts,
        "machine_hi": te <= data.machine_torque_max_nm / ts,
        **cones,
        "battery_power": _square_below(q2, np.sqrt(r / ps) * is_ * i),
        "current_lo": i >= model.i_min_a / is_,
        "current_hi": i <= i_hi / is_,
        "dynamics": x[1:] == x[:-1] - cp.multiply(alpha, i),
        "soe_window_lo": x[1:] >= X_SCALE * lo,
        "soe_window_hi": x[1:] <= X_SCALE * hi,
        "soe_initial": x[0] == X_SCALE * soe0,
        "soe_final": x[n] == X_SCALE * soe_target,
    }
    problem = cp.Problem(cp.Minimize(fuel + reward), list(cons.values()))
    return problem, {"ti": ti, "te": te, "pe": pe, "i": i, "x": x, "fuel": fuel, "cons": cons, "i_hi": i_hi, "pf": pf}


def split_controls(data: StepData, ti_nm: np.ndarray, te_nm: np.ndarray) -> Controls:
    """Controls for the plant from solver torques: clipped to the limits, brake = what balances exactly.

    A positive residual (solver round-off) goes to the machine, then the engine, within their limits.
    """
    ti = np.clip(ti_nm, 0.0, data.engine_torque_max_nm)
    te = np.clip(te_nm, data.machine_torque_min_nm, data.machine_torque_max_nm)
    c = data.drives.astype(float)
    k = data.k_em
    r = data.shaft_torque_nm - (k * te + c * ti)
    room_e = k * (data.machine_torque_max_nm - te)
    add_e = np.clip(r, 0.0, room_e)
    te = te + add_e / k
    r = r - add_e
    add_i = np.where(data.drives, np.clip(r, 0.0, data.engine_torque_max_nm - ti), 0.0)
    ti = ti + add_i
    r = r - add_i
    brake = np.minimum(r, 0.0)
    return Controls.from_arrays(data.engine_on, np.where(data.drives, ti, 0.0), te, brake)


def _torque_at_power(pieces: np.ndarray, p_w: np.ndarray, none_below: float) -> np.ndarray:
    """Per step, min over the pieces of each piece's larger root of c0 + c1 T + c2 T^2 = p (the increasing side).

    For the max of convex pieces on its increasing side: max_j q_j(T) <= p iff T <= that value, and
    max_j q_j(T) >= p iff T >= it. A piece that never reaches down to p (p below its vertex) gives its vertex
    for an upper bound (``none_below=nan``: the nearest torque) or -inf for a lower one (``none_below=-inf``:
    every T qualifies). A piece with c2 = 0 and c1 <= 0 (a machine that cannot act) gives +inf.
    """
    out = np.full(p_w.shape, np.inf)
    for j in range(pieces.shape[0]):
        c0, c1, c2 = pieces[j, 0], pieces[j, 1], pieces[j, 2]
        x = p_w - c0
        disc = c1 * c1 + 4.0 * c2 * x
        with np.errstate(invalid="ignore", divide="ignore"):
            denom = c1 + np.sqrt(np.maximum(disc, 0.0))
            root = np.where(denom > 0.0, 2.0 * x / np.where(denom > 0.0, denom, 1.0), np.inf)
            vertex = np.where(c2 > 0.0, -c1 / np.where(c2 > 0.0, 2.0 * c2, 1.0), -np.inf)
        no_root = disc < 0.0
        fallback = vertex if np.isnan(none_below) else np.full(p_w.shape, none_below)
        root = np.where(no_root, fallback, root)
        out = np.minimum(out, root)
    return out


def plant_battery_window(vehicle: Vehicle, data: StepData, te_nm: np.ndarray, soe_start: np.ndarray,
                         soe_start_plant: np.ndarray | None = None,
                         margin: float = PLANT_WINDOW_MARGIN) -> tuple[np.ndarray, StepData, np.ndarray]:
    """The plant-window check and the tightened step data (the second pass of ``solve_convex``).

    ``te_nm``: the commanded machine torques, ``soe_start``: the model's SoE at the start of each step;
    ``soe_start_plant`` (optional): the plant's SoE under the same controls. The plant's SoE drifts from
    the model's (frozen OCV, mean R: measured up to 0.02 below it on ARTEMIS motorway for the Insight,
    ~70 W of discharge limit), so with both given the limits are the narrower of the two.
    Violated: the TRUE P_e at ``te_nm`` (machine map) plus P_aux is beyond the plant's battery power limits
    (``Battery.power_limits_w``: true OCV(SoE), R_dis / R_chg(SoE) and the voltage window) at that SoE.
    Tightened window (every step where the machine can act): the plant's limits less ``margin`` (relative;
    the plant's SoE drifts from the model's) and less the fit error P_e_true - P_e_fit at ``te_nm`` where it
    makes the fit optimistic, turned into machine torque bounds on the model's pieces and intersected with
    the old ones. The bounds never forbid T_e = 0 nor the least machine torque that meets the demand
    (the step stays feasible for the program; the plant may then still saturate there).
    Returns (violated, tightened data, tightened steps).
    """
    k = data.k_em
    w_e = k * data.shaft_speed_radps
    p_aux = vehicle.accessory_power_w
    active = data.machine_torque_max_nm - data.machine_torque_min_nm > 0.0
    p_fit = data.elec_power_w(te_nm)
    p_true = np.where(active, vehicle.machine.electric_power_w(w_e, te_nm), 0.0)
    violated, lo_w, hi_w = plant_power_window(vehicle, p_true, p_fit, active, soe_start, soe_start_plant, margin)
    hi_w = np.maximum(hi_w, p_aux)  # never below P_e = 0
    lo_w = np.minimum(lo_w, p_aux)
    te_hi = _torque_at_power(data.elec_pieces, hi_w - p_aux, np.nan)
    te_lo = _torque_at_power(data.elec_pieces, lo_w - p_aux, -np.inf)
    te_need = (data.shaft_torque_nm - data.drives * data.engine_torque_max_nm) / k  # least T_e meeting T_dem
    old_lo, old_hi = data.machine_torque_min_nm, data.machine_torque_max_nm
    new_hi = np.minimum(old_hi, np.maximum(te_hi, 0.0))
    new_hi = np.maximum(new_hi, np.minimum(te_need, old_hi))
    new_lo = np.minimum(np.maximum(old_lo, np.minimum(te_lo, 0.0)), new_hi)
    new_hi = np.where(active, new_hi, old_hi)
    new_lo = np.where(active, new_lo, old_lo)
    tightened = (new_hi < old_hi - 1e-9) | (new_lo > old_lo + 1e-9)
    return violated, replace(data, machine_torque_min_nm=new_lo, machine_torque_max_nm=new_hi), tightened


@dataclass
class _Pass:
    """One solve of the program: solver values (SI) and timings."""

    data: StepData
    reach: dict
    problem: object
    handles: dict
    setup_s: float
    compile_s: float
    solve_s: float
    ti: np.ndarray
    te: np.ndarray
    pe: np.ndarray
    i: np.ndarray
    soe: np.ndarray
    controls: Controls


def _solve_pass(data: StepData, model: ConvexModel, soe0: float, target: float, soe_limits, brake_reward: float,
                solver_options: dict | None) -> _Pass:
    import cvxpy as cp

    t0 = time.perf_counter()
    reach = check_feasibility(data, model, soe0, target, soe_limits)
    problem, v = build_problem(data, model, soe0, target, soe_limits, brake_reward)
    setup_s = time.perf_counter() - t0
    try:
        with warnings.catch_warnings():  # cvxpy warns on inaccurate solutions: info["status"] reports them
            warnings.simplefilter("ignore", UserWarning)
            problem.solve(solver=cp.CLARABEL, **(solver_options or {}))
    except cp.error.SolverError as exc:
        raise SolverError(f"convex program: Clarabel failed: {exc}") from exc
    status = problem.status
    if status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
        raise InfeasibleError(f"convex program infeasible (solver status {status}) although every per-step check "
                              f"passed: the SoE window and target {target:g} cannot be met together")
    # "optimal_inaccurate" (Clarabel's AlmostSolved: the reduced tolerances met, no progress to the full ones;
    # seen on long, stiff cycles): kept, info "status" says so, and scored on the plant like every method
    if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        raise SolverError(f"convex program: Clarabel status {status!r} (wanted 'optimal')")
    stats = problem.solver_stats
    ti = v["ti"].value * T_SCALE_NM
    te = v["te"].value * T_SCALE_NM
    return _Pass(
        data=data, reach=reach, problem=problem, handles=v, setup_s=setup_s,
        compile_s=float(getattr(problem, "compilation_time", None) or float("nan")),
        solve_s=float(stats.solve_time) if stats.solve_time is not None else float("nan"),
        ti=ti, te=te, pe=v["pe"].value * P_SCALE_W, i=v["i"].value * I_SCALE_A, soe=v["x"].value / X_SCALE,
        controls=split_controls(data, ti, te))


def _plant_soe(vehicle: Vehicle, demand: Demand, run: _Pass, soe0: float) -> np.ndarray:
    """The plant's SoE at the start of each step under the pass's controls (~5 ms per 1000 steps)."""
    return Plant(vehicle).simulate(demand, run.controls, soe0).soe_start


def solve_convex(vehicle: Vehicle, demand: Demand, soe0: float = 0.5, engine_on=None, model: ConvexModel | None = None,
                 soe_target: float | None = None, brake_reward: float = BRAKE_REWARD,
                 solver_options: dict | None = None, respect_plant_battery: bool = True,
                 plant_soe_target: bool = False, plant_soe_max_solves: int = 2,
                 machine_idle: np.ndarray | None = None) -> StrategyResult:
    """Solve Eq. 29 for the given on/off (None: engine always on, the paper's case 1). Method "cvx".

    ``machine_idle`` (optional, one bool per step): T_e = 0, P_e = 0 fixed on those steps (offset models,
    module docstring; ``offline`` passes the PMP's engine-on T_e = 0 steps). ``info["machine_idle_steps"]``.

    ``engine_on``: one bool per step (e.g. PMP's ``controls.engine_on``). ``soe_target`` defaults to
    ``soe0``. ``solver_options`` go to Clarabel (e.g. ``{"max_iter": 50}``).
    Raises UserError (bad arguments), InfeasibleError (a step's torque or battery demand beyond the
    limits, SoE target out of reach: checked before the solver, the message names the step, time and
    limit) and SolverError (any status other than ``optimal`` or ``optimal_inaccurate``, named; the latter
    is kept, ``info["status"]`` says so).

    ``respect_plant_battery`` (the plant-window pass, as in PMP): the frozen battery (Eq. 22-24, mean R)
    and the fitted P_e allow battery powers the plant cannot deliver (SoE-dependent OCV and R, R_dis >
    R_chg, fit error). When the solution's true P_batt is beyond the plant's limits at any step along the
    model SoE trajectory or along the plant's SoE under the same controls (one plant simulation, ~5 ms
    per 1000 steps: the plant's SoE drifts below the model's by up to 0.02 on long motorway cycles), the
    machine torque bounds are tightened to the plant's window (``plant_battery_window``, margin
    ``PLANT_WINDOW_MARGIN``) and the program is solved once more. ``info``: ``passes`` (1 or 2),
    ``battery_window``, ``plant_window_violations_first_pass``, ``plant_window_tightened_steps`` (steps whose
    bounds the second pass tightened), ``plant_battery_limit_steps`` (violations of the returned solution).
    If the tightened program is infeasible the first solution is kept (``battery_window`` says so).

    ``cpu_s`` excludes the model fit (``info["fit_s"]`` when it was done here). ``info``: status,
    timings summed over the passes (``setup_s`` numpy + cvxpy expression building, ``compile_s`` cvxpy
    canonicalisation, ``solve_s`` Clarabel, ``wall_s``), fitted fuel of the solution (``objective_fuel_g``),
    model SoE, slack summaries, ``s_out_*``; per-step arrays under ``info["per_step"]``.

    ``plant_soe_target`` (option, default off): meet the target on the ORIGINAL plant: the solution's
    controls are simulated on the plant and ``soe_target`` of the program is shifted by the plant's miss
    (secant, at most ``plant_soe_max_solves`` re-solves) until the plant's final SoE is within 1e-3
    (``plant_target.match_plant_final_soe``; ``info["soe_final_plant"]``, ``info["plant_soe_iterations"]``,
    ``info["soe_target_model"]``). ``cpu_s`` includes the re-solves and simulations.
    """
    model, fit_s = model_or_fit(vehicle, model)
    if plant_soe_target:
        from .plant_target import match_plant_final_soe

        target = float(soe0 if soe_target is None else soe_target)

        def solve(model_target: float) -> StrategyResult:
            return solve_convex(vehicle, demand, soe0, engine_on, model, model_target, brake_reward, solver_options,
                                respect_plant_battery, machine_idle=machine_idle)

        res = match_plant_final_soe(solve, solve(target), vehicle, demand, float(soe0), target, plant_soe_max_solves)
        res.info["fit_s"] = fit_s
        return res
    t_start = time.perf_counter()
    target = soe0 if soe_target is None else soe_target
    on, soe0, target = _validate(vehicle, demand, soe0, engine_on, target)
    soe_limits = tuple(float(v) for v in vehicle.battery.soe_limits)
    idle = _validate_idle(machine_idle, on.size)
    data, cut = clip_to_frozen_limits(step_data(vehicle, demand, on, model, idle), model)
    run = _solve_pass(data, model, soe0, target, soe_limits, brake_reward, solver_options)
    passes = [run]
    window, n_first, n_tight, violated = "frozen", 0, 0, np.zeros(data.dt_s.shape, bool)
    if respect_plant_battery:
        violated, tight_data, tightened = plant_battery_window(vehicle, data, run.controls.motor_torque_nm,
                                                               run.soe[:-1], _plant_soe(vehicle, demand, run, soe0))
        n_first = int(np.count_nonzero(violated))
        if n_first:
            n_tight = int(np.count_nonzero(tightened))
            try:
                second = _solve_pass(tight_data, model, soe0, target, soe_limits, brake_reward, solver_options)
            except InfeasibleError:
                window = "frozen (plant window infeasible: first pass kept)"
            else:
                passes.append(second)
                run = second
                window = "frozen + plant (2 passes)"
                violated = plant_battery_window(vehicle, data, run.controls.motor_torque_nm, run.soe[:-1],
                                                _plant_soe(vehicle, demand, run, soe0))[0]
    wall = time.perf_counter() - t_start

    v, data = run.handles, run.data
    ti, te, pe, i, soe, controls = run.ti, run.te, run.pe, run.i, run.soe, run.controls
    problem = run.problem
    slack = relaxation_slacks(data, model, te, pe, i)
    s_out = equivalence_factor_from_dual(v["cons"]["dynamics"].dual_value, model)
    dt = data.dt_s
    fuel_w = data.fuel_power_w(ti)
    fuel_g = float(np.sum(fuel_w * dt) / model.fuel_lhv_j_per_g)
    brake_j = float(np.sum(-np.minimum(controls.brake_torque_nm, 0.0) * data.shaft_speed_radps * dt))
    per_step = {
        "soe_model": soe[1:].tolist(),
        "battery_current_a": i.tolist(),
        "machine_power_w": pe.tolist(),
        "s_out": s_out.tolist(),
        **{k: slack.pop(k) for k in ("slack_machine_w", "slack_battery_w")},
    }
    info = {
        "status": problem.status,
        "solver": "CLARABEL",
        "engine_always_on": engine_on is None,
        "fit_s": fit_s,
        "setup_s": sum(p.setup_s for p in passes),
        "compile_s": sum(p.compile_s for p in passes),
        "solve_s": sum(p.solve_s for p in passes),
        "wall_s": wall,
        "passes": len(passes),
        "battery_window": window,
        "plant_window_margin": PLANT_WINDOW_MARGIN,
        "plant_window_violations_first_pass": n_first,
        "plant_window_tightened_steps": n_tight,
        "plant_battery_limit_steps": int(np.count_nonzero(violated)),
        "demand_cut_steps": int(np.count_nonzero(cut)),
        "machine_idle_steps": 0 if idle is None else int(np.count_nonzero(idle)),
        "iterations": sum(int(p.problem.solver_stats.num_iters or 0) for p in passes),
        "objective_fuel_g": fuel_g,
        "objective_fuel_l_per_100km": (fuel_g / vehicle.engine.fuel_density_g_per_l / (demand.distance_m / 1000.0)
                                       * 100.0 if demand.distance_m > 0 else float("nan")),
        "soe_target": target,
        "soe_final_model": float(soe[-1]),
        "soe_min_model": float(np.min(soe)),
        "soe_max_model": float(np.max(soe)),
        "soe_final_reachable": run.reach["soe_final_reachable"],
        "brake_reward": brake_reward,
        "friction_brake_energy_j": brake_j,
        **slack,
        "s_out_median": float(np.median(s_out)),
        "s_out_min": float(np.min(s_out)),
        "s_out_max": float(np.max(s_out)),
        "s_out_definition": "dual of the SoE dynamics, J of fuel per J of chemical battery energy (OCV i dt); "
                            "PMP's s in H = P_fuel + s OCV i (= s P_batt when losses are neglected)",
        "per_step": per_step,
    }
    return StrategyResult(method="cvx", controls=controls, cpu_s=time.perf_counter() - t_start,
                          engine_onoff=engine_on is not None, info=info)


def relaxation_slacks(data: StepData, model: ConvexModel, te_nm, pe_w, i_a, tol_w: float = SLACK_TOLERANCE_W) -> dict:
    """Slack of both relaxed inequalities per step (W), their maxima and the steps above ``tol_w``.

    machine: P_e - (b0 + b1 T_e + b2 T_e^2); battery: OCV i - R i^2 - (P_e + P_aux). Both ~0 (solver
    tolerance, ~1e-6 W) where the relaxation is tight.
    """
    fit = data.elec_power_w(te_nm)
    slack_pe = pe_w - fit
    slack_batt = model.ocv_v * i_a - model.r_ohm * i_a * i_a - (pe_w + model.accessory_power_w + _start_power(data))
    out = {"slack_tolerance_w": tol_w}
    for name, s in (("slack_machine_w", slack_pe), ("slack_battery_w", slack_batt)):
        out[name] = s.tolist()
        out[f"{name}_max"] = float(np.max(s))
        out[f"{name}_loose_steps"] = np.flatnonzero(s > tol_w).tolist()
    return out


def equivalence_factor_from_dual(dual_value, model: ConvexModel) -> np.ndarray:
    """s_out per step from cvxpy's dual of the scaled dynamics x_k+1 = x_k - alpha i_k (x in percent).

    cvxpy writes ``x[1:] == x[:-1] - alpha i`` as lhs - rhs = 0 and its dual y enters the Lagrangian
    as f + y (lhs - rhs); one SoE percent gained for free at step k lowers the optimum by y_k (in
    objective units, MJ), so the price of a joule of chemical energy is y_k J_scale / (E_max / 100).
    """
    y = np.asarray(dual_value, dtype=float)
    return y * J_SCALE_J / (model.energy_j / X_SCALE)


def compare_equivalence_factor(s_out: float | np.ndarray, s_pmp: float, rel_tol: float = 0.02) -> dict:
    """The paper's optimality check s_in = s_out: relative difference of the median s_out to PMP's s."""
    s = float(np.median(np.asarray(s_out, dtype=float)))
    rel = abs(s - s_pmp) / max(abs(s_pmp), 1e-12)
    return {"s_in": float(s_pmp), "s_out": s, "rel_diff": rel, "rel_tol": rel_tol, "match": bool(rel <= rel_tol)}


__all__ = ["BRAKE_REWARD", "PLANT_WINDOW_MARGIN", "SLACK_TOLERANCE_W", "StepData", "build_problem",
           "check_feasibility", "compare_equivalence_factor", "equivalence_factor_from_dual", "plant_battery_window",
           "relaxation_slacks", "solve_convex", "split_controls", "step_data"]
