"""The original quasi-static plant (docs/PAPER.md section 2, Eq. 7-17), following ``docs/PLANT.md`` exactly.

Every strategy, offline and online, is scored here. Given the demand of a step (shaft speed and
torque from ``cycles.compute_demand``), the controls (engine on/off, engine torque, machine torque,
friction brake) and the SoE at the start of the step, the plant saturates each command to what
the hardware can do, flags every limit it hit, and returns fuel, battery current and next SoE.

Rules, in the order they are applied (docs/PLANT.md has the reasons):
1. Engine. Off: no fuel, no torque, no drag (clutch open). On and idle <= w_dem <= max speed:
   coupled, T_i clipped to [0, T_max(w)], fuel m_f(w, T_i). On below idle speed with a gear
   engaged and the shaft turning: it idles and may drive through the slipping clutch,
   0 <= T_i <= T_max(w_idle), fuel m_f(w_idle, T_i). While the shaft brakes (T_dem < 0) an on
   engine gives T_i = 0 and burns m_f(w, 0). On at standstill or in neutral (w_dem = 0):
   T_i held at 0, idle fuel m_f(w_idle, 0). On above max speed: gear error, declutched at idle.
2. Machine. w_e = k_em w_dem, T_e clipped to [T_min(w_e), T_max(w_e)]; above its max speed it
   gives no torque (flagged).
3. Battery. P_batt = P_e + P_aux must lie within the power reached at the current limits of the
   terminal-voltage window and of the SoE window (the next SoE never leaves ``soe_limits``). A
   machine torque the battery cannot supply or absorb is moved to the feasible torque nearest the
   command (bisection on the monotone P_e(T_e)). If even that is not enough (the accessory load at
   standstill with an empty battery), the battery power is clipped and the shortfall is flagged as
   ``AUX_SHED``: the accessories go unsupplied rather than the battery leaving its window.
   i = (OCV - sqrt(OCV^2 - 4 R P)) / (2 R), R = R_dis for P > 0 else R_chg; SoE' = SoE - OCV i dt / E_max.
4. Shaft balance. r = T_dem - (k_em T_e + c T_i + T_brake), T_brake <= 0 (a positive command is
   clipped and flagged). r > tol: unmet demand (flagged, ``demand_met`` false). r < -tol: the
   excess goes to the friction brake (flagged ``BRAKE_ADDED``; normal when regeneration is limited).
   tol = 1e-6 max(1, |T_dem|). A positive brake command is clipped to 0 and flagged BRAKE_CLIPPED.

5. Engine starts (when the vehicle has a start model, PLANT.md "Engine starts"): a step with the
   engine on after a step with it off (off before step 0, or ``engine_was_on``) is a start: its
   ``fuel_g`` is added to the step's fuel (``start_fuel_g``, not to ``fuel_rate_gps``, the map's
   rate) and its ``electric_energy_j`` / dt to the battery power of rule 3 (a start the battery
   cannot crank limits the machine torque, flagged as any battery limit). On/off runs shorter than
   the min times are counted (:func:`min_time_violations`), never prevented.

Commands must be finite numbers: a NaN or infinite torque command (or SoE) is rejected with a
``UserError`` naming the step and the field, never applied (NaN would reach SoE; inf would be
saturated without a flag). The closed-loop simulator replaces a non-finite EMS reply by its
fallback split before it reaches the plant.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from .errors import UserError
from .strategies import battery_kernels as _bk
from .vehicle.model import Battery, EngineStart, Vehicle

# Flags (bit mask). Bits 0-7 are hev_ems_msgs/PowertrainState.FLAG_* (uint8, same values, pinned by a
# test); UNMET_DEMAND travels in the message as ``demand_met`` instead.
ENGINE_TORQUE = 1  # engine torque command outside [0, T_max] (or engine not able to drive the shaft)
MOTOR_TORQUE = 2  # machine torque command outside its limits (or machine overspeed)
BATTERY_LIMIT = 4  # battery current / terminal-voltage limit moved the machine torque
BRAKE_ADDED = 8  # more torque than demanded: the excess went to the friction brake (msg: OVER_TORQUE)
GEAR_ERROR = 16  # engine on above its max speed: declutched at idle
SOE_LIMIT = 32  # SoE window moved the machine torque
FALLBACK = 64  # set by the simulator: the EMS did not answer in time, its fallback split was applied
AUX_SHED = 128  # battery could not supply the accessory load (its limits hold regardless)
UNMET_DEMAND = 256  # the shaft got less torque than demanded
BRAKE_CLIPPED = 512  # a positive (driving) friction-brake command was clipped to 0 (not in the uint8 message)

FLAG_NAMES = {ENGINE_TORQUE: "engine_torque", MOTOR_TORQUE: "motor_torque", BATTERY_LIMIT: "battery_limit",
              BRAKE_ADDED: "brake_added", GEAR_ERROR: "gear_error", SOE_LIMIT: "soe_limit", FALLBACK: "fallback",
              AUX_SHED: "aux_shed", UNMET_DEMAND: "unmet_demand", BRAKE_CLIPPED: "brake_clipped"}
SATURATION_FLAGS = ENGINE_TORQUE | MOTOR_TORQUE | BATTERY_LIMIT | SOE_LIMIT | UNMET_DEMAND | GEAR_ERROR | AUX_SHED


def flag_names(flags: int) -> list[str]:
    return [name for bit, name in FLAG_NAMES.items() if flags & bit]


COMMAND_FIELDS = ("engine_torque_nm", "motor_torque_nm", "brake_torque_nm")


def _reject_non_finite(values: tuple, first_step: int | None) -> None:
    """UserError naming the first step (when known) and field whose command is NaN or infinite."""
    for name, v in zip(COMMAND_FIELDS, values, strict=True):
        flat = np.ravel(np.asarray(v, dtype=float))
        bad = ~np.isfinite(flat)
        if np.any(bad):
            k = int(np.argmax(bad))
            where = f"step {first_step + k}: " if first_step is not None else ""
            raise UserError(f"plant: {where}{name} command is {float(flat[k])}; commands must be finite numbers")


def torque_tolerance_nm(torque_nm: np.ndarray | float) -> np.ndarray:
    """docs/PLANT.md: 1e-6 max(1, |T_dem|) N m."""
    return 1e-6 * np.maximum(1.0, np.abs(torque_nm))


@dataclass
class Controls:
    """Per-step commands (arrays of one length). T_brake <= 0 is friction braking at the shaft."""

    engine_on: np.ndarray
    engine_torque_nm: np.ndarray
    motor_torque_nm: np.ndarray
    brake_torque_nm: np.ndarray

    @classmethod
    def from_arrays(cls, engine_on, engine_torque_nm, motor_torque_nm, brake_torque_nm=None) -> Controls:
        on = np.atleast_1d(np.asarray(engine_on, dtype=bool))
        ti = np.atleast_1d(np.asarray(engine_torque_nm, dtype=float))
        te = np.atleast_1d(np.asarray(motor_torque_nm, dtype=float))
        tb = np.zeros_like(te) if brake_torque_nm is None else np.atleast_1d(np.asarray(brake_torque_nm, dtype=float))
        on, ti, te, tb = np.broadcast_arrays(on, ti, te, tb)
        return cls(on.copy(), ti.copy(), te.copy(), tb.copy())

    def __len__(self) -> int:
        return self.engine_on.size


@dataclass
class PlantResult:
    """What the plant did over the steps: applied torques, fuel, battery, SoE and flags."""

    engine_on: np.ndarray  # engine running (commanded on)
    engine_coupled: np.ndarray  # engine drives the shaft (coupled or slipping): c of Eq. 6
    engine_speed_radps: np.ndarray
    engine_torque_nm: np.ndarray  # applied
    motor_torque_nm: np.ndarray  # applied
    brake_torque_nm: np.ndarray  # applied friction brake (<= 0), including the excess
    fuel_rate_gps: np.ndarray
    motor_power_w: np.ndarray  # P_e, electric
    battery_power_w: np.ndarray  # P_batt = P_e + P_aux actually delivered
    battery_current_a: np.ndarray
    soe_start: np.ndarray
    soe: np.ndarray  # at the end of each step
    unmet_torque_nm: np.ndarray  # r > 0 part of the residual
    demand_met: np.ndarray
    flags: np.ndarray  # uint16 bit mask (the constants above)
    engine_start: np.ndarray | None = None  # bool per step: a start (rule 5); None: not known
    start_fuel_g: np.ndarray | None = None  # start fuel of each step, g (0 without a start model)

    def __len__(self) -> int:
        return self.soe.size

    def fuel_g(self, dt_s: np.ndarray) -> float:
        """Map fuel plus start fuel (PLANT.md: fuel_g includes start fuel)."""
        start = 0.0 if self.start_fuel_g is None else float(np.sum(self.start_fuel_g))
        return float(np.sum(self.fuel_rate_gps * dt_s)) + start

    def as_dict(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class StepOutcome:
    """``PlantResult`` of one step, in plain Python numbers (the same field names)."""

    engine_on: bool
    engine_coupled: bool
    engine_speed_radps: float
    engine_torque_nm: float
    motor_torque_nm: float
    brake_torque_nm: float
    fuel_rate_gps: float
    motor_power_w: float
    battery_power_w: float
    battery_current_a: float
    soe_start: float
    soe: float
    unmet_torque_nm: float
    demand_met: bool
    flags: int
    engine_start: bool = False
    start_fuel_g: float = 0.0


# ---------------------------------------------------------------------------------------------
# engine starts (rule 5), vectorised


def engine_starts(engine_on: np.ndarray, engine_was_on: bool = False) -> np.ndarray:
    """Bool per step: the engine is on and was off in the step before (before step 0: ``engine_was_on``)."""
    on = np.asarray(engine_on, dtype=bool)
    before = np.concatenate([[bool(engine_was_on)], on[:-1]])
    return on & ~before


def start_fuel_g(engine_on: np.ndarray, start: EngineStart | None, engine_was_on: bool = False) -> np.ndarray:
    """Start fuel per step, g: ``start.fuel_g`` at every start, 0 elsewhere (and without a start model)."""
    starts = engine_starts(engine_on, engine_was_on)
    return np.where(starts, 0.0 if start is None else start.fuel_g, 0.0)


def engine_runs(engine_on: np.ndarray, dt_s: np.ndarray) -> list[tuple[bool, int, int, float]]:
    """Consecutive runs of equal engine state: (on, first step, steps, duration_s)."""
    on = np.asarray(engine_on, dtype=bool)
    dt = np.asarray(dt_s, dtype=float)[: on.size]
    if on.size == 0:
        return []
    edges = np.flatnonzero(on[1:] != on[:-1]) + 1
    first = np.concatenate([[0], edges])
    last = np.concatenate([edges, [on.size]])
    cum = np.concatenate([[0.0], np.cumsum(dt)])
    return [(bool(on[a]), int(a), int(b - a), float(cum[b] - cum[a])) for a, b in zip(first, last, strict=True)]


MIN_TIME_TOLERANCE_S = 1e-9


def min_time_violations(engine_on: np.ndarray, dt_s: np.ndarray, start: EngineStart | None,
                        engine_was_on: bool = False) -> int:
    """Runs shorter than the min times (PLANT.md, Engine starts): an on-run shorter than ``min_on_s``,
    an off-run between two on-runs shorter than ``min_off_s``. The last run is exempt, and the first
    run when it began before step 0 (an off-run before the first start, or ``engine_was_on``)."""
    if start is None:
        return 0
    runs = engine_runs(engine_on, dt_s)
    count = 0
    for i, (on, _, _, dur) in enumerate(runs[:-1]):
        if i == 0 and (not on or engine_was_on):
            continue
        need = start.min_on_s if on else start.min_off_s
        if dur < need - MIN_TIME_TOLERANCE_S:
            count += 1
    return count


# ---------------------------------------------------------------------------------------------
# battery, vectorised (also used by DP)


def battery_current_a(battery: Battery, soe: np.ndarray | float, power_w: np.ndarray | float) -> np.ndarray:
    """Eq. 7 solved for i (the root with the smaller |i|); NaN where OCV^2 < 4 R P (infeasible)."""
    ocv = battery.ocv_v(soe)
    p = np.asarray(power_w, dtype=float)
    r = battery.resistance_ohm(soe, p)
    disc = ocv**2 - 4.0 * r * p
    with np.errstate(invalid="ignore"):
        return np.where(disc >= 0.0, 2.0 * p / (ocv + np.sqrt(np.maximum(disc, 0.0))), np.nan)


def battery_current_bounds_a(battery: Battery, soe: np.ndarray | float,
                             dt_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """(i_lo <= 0, i_hi >= 0): voltage window and SoE window (next SoE stays in ``soe_limits``)."""
    i_min, i_max = battery.current_limits_a(soe)
    ocv = battery.ocv_v(soe)
    lo, hi = battery.soe_limits
    k = battery.energy_j / (ocv * np.asarray(dt_s, dtype=float))
    i_hi_soe = np.maximum((np.asarray(soe) - lo) * k, 0.0)
    i_lo_soe = np.minimum((np.asarray(soe) - hi) * k, 0.0)
    i_hi = np.minimum(np.minimum(i_max, i_hi_soe), ocv / (2.0 * battery.r_dis_ohm(soe)))
    return np.maximum(i_min, i_lo_soe), i_hi


def battery_power_w(battery: Battery, soe: np.ndarray | float, current_a: np.ndarray | float) -> np.ndarray:
    """P_batt = OCV i - R i^2 (R by the sign of i)."""
    i = np.asarray(current_a, dtype=float)
    r = np.where(i > 0.0, battery.r_dis_ohm(soe), battery.r_chg_ohm(soe))
    return battery.ocv_v(soe) * i - r * i**2


class ScalarPack:
    """The battery rules of ``battery_current_bounds_a`` / Eq. 7 / Eq. 9 for one float at a time: the compiled
    kernels the DP, ECMS and the map rule use as well (``strategies.battery_kernels.pack_power_bounds`` /
    ``pack_step``; one implementation, and ~5x faster than Python: the plant's and the online EMS's every step)."""

    def __init__(self, battery: Battery) -> None:
        self.soc, self.ocv, self.r_dis, self.r_chg = battery.scalar_tables()
        self.v_min, self.v_max = battery.voltage_min_v, battery.voltage_max_v
        self.lo, self.hi = battery.soe_limits
        self.e_max = battery.energy_j
        self._tab = np.ascontiguousarray([self.soc, self.ocv, self.r_dis, self.r_chg], dtype=float)
        self._sc = np.array([self.v_min, self.v_max, self.lo, self.hi, self.e_max], dtype=float)

    def power_bounds(self, soe: float, dt: float) -> tuple[float, float, bool, bool]:
        """(P_lo, P_hi, SoE window binds the charge side, SoE window binds the discharge side)."""
        return _bk.pack_power_bounds(self._tab, self._sc, float(soe), float(dt))

    def step(self, soe: float, power_w: float, dt: float) -> tuple[float, float]:
        """(current, next SoE) for battery power ``power_w`` over ``dt`` (Eq. 7 and 9; rounding at the window's
        edge kept inside it)."""
        return _bk.pack_step(self._tab, self._sc, float(soe), float(power_w), float(dt))


def _solve_torque(pe, w_e: float, p_target: float, t_lo: float, t_hi: float, keep_below: bool = True) -> float:
    """Machine torque in [t_lo, t_hi] with electric power ``p_target`` (P_e is increasing in T).

    Returns the end of the interval when the target is outside what the interval reaches, else the
    bisection end on the feasible side: P_e <= target with ``keep_below`` (discharge limit), else
    P_e >= target (charge limit).
    """
    if pe(w_e, t_lo) >= p_target:
        return t_lo
    if pe(w_e, t_hi) <= p_target:
        return t_hi
    for _ in range(60):
        mid = 0.5 * (t_lo + t_hi)
        if pe(w_e, mid) > p_target:
            t_hi = mid
        else:
            t_lo = mid
        if t_hi - t_lo < 1e-9:
            break
    return t_lo if keep_below else t_hi


# ---------------------------------------------------------------------------------------------


class Plant:
    """The quasi-static plant of one vehicle. ``simulate`` runs whole trajectories, ``step`` one step."""

    def __init__(self, vehicle: Vehicle) -> None:
        self.vehicle = vehicle
        self._pack = ScalarPack(vehicle.battery)

    # -- stage 1 and 2: engine and machine, no SoE dependence, vectorised over steps --------------
    def _engine(self, w_dem, t_dem, gear, on, ti_cmd):
        eng = self.vehicle.engine
        w_idle, w_max = eng.idle_speed_radps, eng.max_speed_radps
        coupled_range = (w_dem >= w_idle) & (w_dem <= w_max)
        slipping = on & (w_dem > 0.0) & (w_dem < w_idle) & (gear > 0)
        coupled = on & coupled_range
        gear_error = on & (w_dem > w_max)
        w_eng = np.where(coupled, w_dem, w_idle)
        # docs/PLANT.md: on and coupled while the shaft needs braking, T_i = 0 (no engine torque into a brake)
        t_max = np.where((coupled | slipping) & (t_dem >= 0.0), eng.max_torque_nm(w_eng), 0.0)
        drives = coupled | slipping
        ti = np.where(drives, np.clip(ti_cmd, 0.0, t_max), 0.0)
        tol = torque_tolerance_nm(ti_cmd)
        flags = np.where(np.abs(ti - ti_cmd) > tol, ENGINE_TORQUE, 0) | np.where(gear_error, GEAR_ERROR, 0)
        fuel = np.where(on, eng.fuel_rate_gps(w_eng, ti), 0.0)
        return ti, drives, np.where(on, w_eng, 0.0), fuel, flags

    def _machine_limits(self, w_dem):
        m = self.vehicle.machine
        w_e = m.speed_ratio_to_engine * w_dem
        over = w_e > m.max_speed_radps
        return w_e, np.where(over, 0.0, m.min_torque_nm(w_e)), np.where(over, 0.0, m.max_torque_nm(w_e))

    def _battery_step(self, soe: float, dt: float, w_e: float, te: float, te_min: float, te_max: float,
                      p_e: float, p_start: float = 0.0) -> tuple[float, float, float, float, float, int]:
        """Rule 3 for one step: (machine torque, P_e, P_batt, current, next SoE, flags).

        ``p_start``: the cranking power of a start in this step (rule 5), drawn like the accessories."""
        pack = self._pack
        p_aux = self.vehicle.accessory_power_w
        if p_start:
            p_aux = p_aux + p_start
        flags = 0
        p_lo, p_hi, soe_lo_binds, soe_hi_binds = pack.power_bounds(soe, dt)
        pb = p_e + p_aux
        if pb > p_hi or pb < p_lo:
            pe_scalar = self.vehicle.machine.electric_power_w_scalar
            discharging = pb > p_hi
            target = p_hi if discharging else p_lo
            flags |= SOE_LIMIT if (soe_hi_binds if discharging else soe_lo_binds) else BATTERY_LIMIT
            if w_e <= 0.0:
                pass  # P_e = 0 whatever the torque: keep the command (only the accessories can give)
            elif discharging:
                te = _solve_torque(pe_scalar, w_e, target - p_aux, te_min, te)
            else:
                te = _solve_torque(pe_scalar, w_e, target - p_aux, te, te_max, keep_below=False)
            p_e = pe_scalar(w_e, te)
            pb = p_e + p_aux
            if pb > p_hi + 1e-9 or pb < p_lo - 1e-9:
                flags |= AUX_SHED
                pb = min(max(pb, p_lo), p_hi)
        i, soe = pack.step(soe, pb, dt)
        return te, p_e, pb, i, soe, flags

    def simulate(self, demand, controls: Controls, soe0: float, start: int = 0,
                 engine_was_on: bool = False) -> PlantResult:
        """Apply ``controls`` to steps ``start .. start+len(controls)-1`` of ``demand`` from SoE ``soe0``.

        ``engine_was_on``: the engine state before the first of these steps (PLANT.md: off before step 0)."""
        veh = self.vehicle
        bat = veh.battery
        n = len(controls)
        sl = slice(start, start + n)
        w_dem = np.asarray(demand.shaft_speed_radps[sl], dtype=float)
        t_dem = np.asarray(demand.shaft_torque_nm[sl], dtype=float)
        gear = np.asarray(demand.gear[sl])
        dt = np.asarray(demand.dt_s[sl], dtype=float)
        if w_dem.size != n:
            raise UserError(f"controls have {n} steps but the demand has only {w_dem.size} from step {start}")
        lo, hi = bat.soe_limits
        if not (lo - 1e-9 <= soe0 <= hi + 1e-9):
            raise UserError(f"initial SoE {soe0} outside the battery's soe_limits [{lo}, {hi}]")
        _reject_non_finite((controls.engine_torque_nm, controls.motor_torque_nm, controls.brake_torque_nm), start)
        on = controls.engine_on.astype(bool)
        ti, drives, w_eng, fuel, flags = self._engine(w_dem, t_dem, gear, on, controls.engine_torque_nm)
        w_e, te_min, te_max = self._machine_limits(w_dem)
        te_cmd = controls.motor_torque_nm
        te = np.clip(te_cmd, te_min, te_max)
        flags = flags | np.where(np.abs(te - te_cmd) > torque_tolerance_nm(te_cmd), MOTOR_TORQUE, 0)
        p_e = veh.machine.electric_power_w(w_e, te)
        start_model = veh.engine.start
        starts = engine_starts(on, engine_was_on)
        p_start = (np.where(starts, start_model.electric_energy_j / dt, 0.0) if start_model is not None
                   else np.zeros(n))

        # -- stage 3: battery, sequential in SoE (scalar Python: ~10x faster than numpy per step) ----
        soe_start = np.empty(n)
        soe_end = np.empty(n)
        current = np.empty(n)
        p_batt = np.empty(n)
        soe = float(soe0)
        flags = flags.astype(np.int64)
        for k in range(n):
            soe_start[k] = soe
            te[k], p_e[k], p_batt[k], current[k], soe, f = self._battery_step(
                soe, float(dt[k]), float(w_e[k]), float(te[k]), float(te_min[k]), float(te_max[k]), float(p_e[k]),
                float(p_start[k]))
            flags[k] |= f
            soe_end[k] = soe

        # -- stage 4: shaft balance ------------------------------------------------------------------
        k_em = veh.machine.speed_ratio_to_engine
        tb_cmd = controls.brake_torque_nm
        tb = np.minimum(tb_cmd, 0.0)
        flags |= np.where(tb_cmd > torque_tolerance_nm(tb_cmd), BRAKE_CLIPPED, 0)
        tol = torque_tolerance_nm(t_dem)
        resid = t_dem - (k_em * te + np.where(drives, ti, 0.0) + tb)
        excess = resid < -tol
        tb = np.where(excess, tb + resid, tb)
        unmet = np.where(resid > tol, resid, 0.0)
        flags |= np.where(excess, BRAKE_ADDED, 0) | np.where(resid > tol, UNMET_DEMAND, 0)
        return PlantResult(
            engine_on=on, engine_coupled=drives, engine_speed_radps=w_eng, engine_torque_nm=ti,
            motor_torque_nm=te, brake_torque_nm=tb, fuel_rate_gps=fuel, motor_power_w=p_e,
            battery_power_w=p_batt, battery_current_a=current, soe_start=soe_start, soe=soe_end,
            unmet_torque_nm=unmet, demand_met=unmet == 0.0, flags=flags.astype(np.uint16),
            engine_start=starts, start_fuel_g=start_fuel_g(on, start_model, engine_was_on),
        )

    def step(self, demand, k: int, soe: float, engine_on: bool, engine_torque_nm: float,
             motor_torque_nm: float, brake_torque_nm: float = 0.0, engine_was_on: bool = False) -> StepOutcome:
        """One step ``k`` of ``demand`` from ``soe``, in plain floats (~10x faster than ``simulate``).

        The same rules as ``simulate``, written for one step without numpy for the closed loop; a
        test pins the two together on random commands.
        """
        if not (math.isfinite(engine_torque_nm) and math.isfinite(motor_torque_nm)
                and math.isfinite(brake_torque_nm)):
            _reject_non_finite((engine_torque_nm, motor_torque_nm, brake_torque_nm), k)
        return self.step_values(float(demand.shaft_speed_radps[k]), float(demand.shaft_torque_nm[k]),
                                int(demand.gear[k]), float(demand.dt_s[k]), soe, engine_on, engine_torque_nm,
                                motor_torque_nm, brake_torque_nm, engine_was_on)

    def step_values(self, w_dem: float, t_dem: float, gear: int, dt: float, soe: float, engine_on: bool,
                    engine_torque_nm: float, motor_torque_nm: float, brake_torque_nm: float = 0.0,
                    engine_was_on: bool = False) -> StepOutcome:
        """``step`` from the demand values themselves (shaft speed and torque, gear, step length).

        ``engine_was_on``: the engine state of the step before (rule 5; off before step 0)."""
        veh = self.vehicle
        eng, mach = veh.engine, veh.machine
        lo, hi = veh.battery.soe_limits
        if not (lo - 1e-9 <= soe <= hi + 1e-9):
            raise UserError(f"SoE {soe} outside the battery's soe_limits [{lo}, {hi}]")
        on = bool(engine_on)
        ti_cmd, te_cmd, tb_cmd = float(engine_torque_nm), float(motor_torque_nm), float(brake_torque_nm)
        if not (math.isfinite(ti_cmd) and math.isfinite(te_cmd) and math.isfinite(tb_cmd)):
            _reject_non_finite((ti_cmd, te_cmd, tb_cmd), None)
        # rule 1: engine
        w_idle, w_max = eng.idle_speed_radps, eng.max_speed_radps
        coupled = on and w_idle <= w_dem <= w_max
        drives = coupled or (on and 0.0 < w_dem < w_idle and gear > 0)
        w_eng = w_dem if coupled else w_idle
        ti = min(max(ti_cmd, 0.0), eng.max_torque.scalar(w_eng)) if drives and t_dem >= 0.0 else 0.0
        flags = ENGINE_TORQUE if abs(ti - ti_cmd) > 1e-6 * max(1.0, abs(ti_cmd)) else 0
        if on and w_dem > w_max:
            flags |= GEAR_ERROR
        fuel = eng.fuel_map.scalar(w_eng, ti) if on else 0.0
        # rule 2: machine
        w_e = mach.speed_ratio_to_engine * w_dem
        if w_e > mach.max_speed_radps:
            te_min = te_max = 0.0
        else:
            te_min, te_max = mach.min_torque.scalar(w_e), mach.max_torque.scalar(w_e)
        te = min(max(te_cmd, te_min), te_max)
        if abs(te - te_cmd) > 1e-6 * max(1.0, abs(te_cmd)):
            flags |= MOTOR_TORQUE
        p_e = mach.electric_power_w_scalar(w_e, te)
        # rule 3: battery (with the cranking power of a start, rule 5)
        start_model = eng.start
        is_start = on and not engine_was_on
        p_start = start_model.electric_energy_j / dt if (is_start and start_model is not None) else 0.0
        te, p_e, p_batt, current, soe_next, f = self._battery_step(soe, dt, w_e, te, te_min, te_max, p_e, p_start)
        flags |= f
        # rule 4: shaft balance
        tb = min(tb_cmd, 0.0)
        if tb_cmd > 1e-6 * max(1.0, abs(tb_cmd)):
            flags |= BRAKE_CLIPPED
        tol = 1e-6 * max(1.0, abs(t_dem))
        resid = t_dem - (mach.speed_ratio_to_engine * te + (ti if drives else 0.0) + tb)
        unmet = 0.0
        if resid < -tol:
            tb += resid
            flags |= BRAKE_ADDED
        elif resid > tol:
            unmet = resid
            flags |= UNMET_DEMAND
        start_fuel = start_model.fuel_g if (is_start and start_model is not None) else 0.0
        return StepOutcome(on, drives, w_eng if on else 0.0, ti, te, tb, fuel, p_e, p_batt, current, soe, soe_next,
                           unmet, unmet == 0.0, flags, is_start, start_fuel)
