"""Replay a recorded run through a fresh OnlineEms, in-process and without ROS.

Open loop (default): every recorded demand (with the SoE the sim measured) goes to a new core
built from the recorded vehicle and EMS parameters; its split is compared with the recorded
reply. A deterministic EMS reproduces the recording exactly (differences 0). Closed loop
(``closed_loop=True``): the core's splits drive the plant from the recorded initial SoE, so the
SoE the core sees is its own; reported are the differences to the recorded states.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from .check import Recording, load_recording
from .errors import UserError

TORQUES = ("engine_torque_nm", "motor_torque_nm", "brake_torque_nm")
STATUS = {"OK": 0, "SATURATED": 1, "FALLBACK": 2}


def make_core(rec: Recording, core_factory=None):
    """A fresh core with the recorded strategy and parameters."""
    from hev_ems_ros.core.strategies.registry import import_core

    params = rec.params
    strategy = params.pop("strategy", "adaptive")
    core_class = rec.extra.get("core_class") or ""
    try:
        factory = core_factory or import_core(str(core_class))
    except (ImportError, AttributeError, ValueError) as exc:
        raise UserError(f"bag {rec.path}: cannot load the EMS strategy {core_class or 'OnlineEms'}: {exc}") from None
    return factory(rec.vehicle, mode=strategy, params=params)


def _decide(core, rec: Recording, k: int, soe: float):
    d = rec.recorded_demand
    return core.decide(k, float(d["dt_s"][k]), float(d["shaft_speed_radps"][k]), float(d["shaft_torque_nm"][k]),
                       int(d["gear"][k]), soe, vehicle_speed_mps=float(d["vehicle_speed_mps"][k]),
                       vehicle_accel_mps2=float(d["vehicle_accel_mps2"][k]))


def _diffs(decisions: dict[str, np.ndarray], rec: Recording) -> dict[str, Any]:
    c = rec.commands
    has = c["has_reply"]
    out: dict[str, Any] = {"compared_steps": int(np.count_nonzero(has))}
    worst = 0.0
    for key in TORQUES:
        diff = np.abs(decisions[key][has] - c[key][has])
        m = float(diff.max()) if diff.size else 0.0
        out[f"{key}_max_abs_diff"] = m
        worst = max(worst, m)
    out["max_abs_torque_diff_nm"] = worst
    worst_step = None
    if has.any():
        total = sum(np.abs(decisions[k] - c[k]) for k in TORQUES)
        total = np.where(has, total, -1.0)
        worst_step = int(np.argmax(total)) if worst > 0 else None
    out["worst_step"] = worst_step
    out["engine_on_mismatches"] = int(np.count_nonzero(decisions["engine_on"][has] != c["engine_on"][has]))
    out["status_mismatches"] = int(np.count_nonzero(decisions["status"][has] != c["status"][has]))
    a, b = decisions["equivalence_factor"][has], c["equivalence_factor"][has]
    both = np.isfinite(a) & np.isfinite(b)
    out["equivalence_factor_max_abs_diff"] = float(np.max(np.abs(a[both] - b[both]))) if both.any() else 0.0
    out["equivalence_factor_nan_mismatches"] = int(np.count_nonzero(np.isfinite(a) != np.isfinite(b)))
    return out


def replay_recording(rec: Recording, *, closed_loop: bool = False, core_factory=None) -> dict[str, Any]:
    core = make_core(rec, core_factory)
    n = rec.steps
    dec = {k: np.zeros(n) for k in (*TORQUES, "equivalence_factor")}
    dec["engine_on"] = np.zeros(n, dtype=bool)
    dec["status"] = np.zeros(n, dtype=int)
    core.reset(rec.soe0)
    plant = None
    soe = rec.soe0
    soe_traj = np.zeros(n)
    fuel = 0.0
    if closed_loop:
        from .plant import Plant

        plant = Plant(rec.vehicle)
    dem = rec.demand
    was_on = False  # PLANT.md: the engine is off before step 0
    for k in range(n):
        s_in = soe if closed_loop else float(rec.recorded_demand["soe"][k])
        d = _decide(core, rec, k, s_in)
        torques = [float(getattr(d, t)) for t in TORQUES]
        if not all(math.isfinite(t) for t in torques):
            d = core.fallback_split(float(dem.shaft_speed_radps[k]), float(dem.shaft_torque_nm[k]),
                                    int(dem.gear[k]), s_in)
            torques = [float(getattr(d, t)) for t in TORQUES]
            dec["status"][k] = 2
        else:
            dec["status"][k] = STATUS.get(str(d.status), 2)
        for key, v in zip(TORQUES, torques, strict=True):
            dec[key][k] = v
        dec["engine_on"][k] = bool(d.engine_on)
        s = getattr(d, "equivalence_factor", float("nan"))
        dec["equivalence_factor"][k] = float(s) if s is not None else float("nan")
        if plant is not None:
            out = plant.step(dem, k, soe, bool(d.engine_on), torques[0], torques[1], torques[2], engine_was_on=was_on)
            was_on = bool(out.engine_on)
            fuel += out.fuel_rate_gps * float(dem.dt_s[k])
            soe = float(out.soe)
            soe_traj[k] = soe
    result = {"bag": str(rec.path), "cycle": rec.cycle.name, "steps": n, "closed_loop": closed_loop,
              "strategy": rec.info.params.get("strategy", "adaptive"),
              "ems_params_from": ("bag" if rec.source.get("run_info", True) else
                                  "options" if rec.info.params else "defaults (no run information)"),
              **_diffs(dec, rec)}
    if closed_loop:
        rec_soe = rec.states["soe"].astype(float)
        rec_fuel = float(np.sum(rec.states["fuel_rate_gps"] * dem.dt_s))
        result.update({"soe_final": soe, "soe_final_recorded": float(rec_soe[-1]),
                       "soe_max_abs_diff": float(np.max(np.abs(soe_traj - rec_soe))),
                       "fuel_g": fuel, "fuel_g_recorded": rec_fuel, "fuel_diff_g": fuel - rec_fuel})
    result["reproduced"] = (result["max_abs_torque_diff_nm"] <= 1e-9 and result["engine_on_mismatches"] == 0
                            and (not closed_loop or result["soe_max_abs_diff"] <= 1e-9))
    # bit-identical: every torque, the equivalence factor and (closed loop) the SoE exactly as recorded
    result["bit_identical"] = (result["reproduced"] and result["max_abs_torque_diff_nm"] == 0.0
                               and result["equivalence_factor_max_abs_diff"] == 0.0
                               and result["status_mismatches"] == 0
                               and (not closed_loop or result["soe_max_abs_diff"] == 0.0))
    result["largest_difference"] = max(result["max_abs_torque_diff_nm"], result["equivalence_factor_max_abs_diff"],
                                       result.get("soe_max_abs_diff", 0.0))
    return result


def replay_bag(path: str | Path, *, closed_loop: bool = False, core_factory=None, vehicle=None, cycle=None,
               soe0: float | None = None, strategy: str | None = None,
               params: dict[str, Any] | None = None) -> dict[str, Any]:
    """Replay the bag's demands through a fresh core; see the module docstring. ``vehicle``, ``cycle``,
    ``soe0``, ``strategy``, ``params``: for a bag without hev-ems run information (the EMS the bag's
    commands came from: default strategy adaptive with default parameters)."""
    rec = load_recording(path, vehicle=vehicle, cycle=cycle, soe0=soe0)
    if strategy is not None or params:
        if rec.source.get("run_info", True):
            raise UserError(f"bag {path} carries the EMS strategy and parameters of its run; --strategy/--param "
                            "are only for bags without hev-ems run information")
        rec.info.params = {**(params or {}), "strategy": strategy or "adaptive"}
    return replay_recording(rec, closed_loop=closed_loop, core_factory=core_factory)
