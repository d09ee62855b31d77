"""Offline check of a recorded closed-loop run (no ROS needed): how far from the optimum was it?

``check_bag(path)`` reads the bag (``BagReader``), rebuilds the vehicle from the attached files
and the cycle from the attached CSV, takes the recorded demand, commands and states per step,
scores the recorded run on the states (``evaluate.score_result``), re-simulates the commands
on the plant to check that they agree, runs ``solve_offline`` (pmp, cvx, ecms, dp) on the same demand
and returns the JSON of docs/DESIGN.md: the ``solve`` fields, ``results`` (pmp, cvx, ecms, dp), ``ems``
(the recorded run, same fields) and ``gap_to_dp_pct`` (charge-corrected fuel, EMS vs DP), plus
fallback and saturation counts (``fallback_steps``; ``fallback_step_ranges``: the steps whose state
carries FLAG_FALLBACK, as inclusive [first, last] ranges), ``truncation`` and ``consistency``.

A bag cut short (crash, Ctrl-C) is checked over the steps it holds: the demand is truncated to
the first run of consecutive recorded states, and the offline methods solve that same part.

The bag may be a rosbag2 folder of splits (``bag_folder.py``) and may lack our run information
(``ros2 bag record``, another simulator: ``recorded.py``, then ``vehicle`` is needed); ``model_agreement``
compares the recorded run with our model of the vehicle.
"""
from __future__ import annotations

import dataclasses
import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import topics
from .bag import RUN_METADATA, RunInfo
from .errors import UserError
from .plant import FALLBACK, UNMET_DEMAND, Controls, Plant, PlantResult, engine_starts, start_fuel_g
from .recorded import model_agreement, own_replies
from .trace_miss import step_ranges, unmet_beyond


@dataclass
class Recording:
    """A recorded run, rebuilt: vehicle, cycle, the demand of the recorded steps, per-step arrays."""

    path: Path
    info: RunInfo
    vehicle: Any
    cycle: Any
    demand: Any  # truncated to the steps recorded
    steps: int
    steps_planned: int  # steps the run meant to do (run info), else the cycle's
    soe0: float
    recorded_demand: dict[str, np.ndarray]  # per step 0..steps-1
    commands: dict[str, np.ndarray]  # per step; has_reply False where no reply was recorded
    states: dict[str, np.ndarray]  # per step
    truncated_file: bool
    truncation_note: str
    loop_summary: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    source: dict[str, Any] = field(default_factory=dict)  # what was read (recorded.py, bag_folder.bag_source)

    @property
    def params(self) -> dict[str, Any]:
        return dict(self.info.params)


def truncate_demand(demand, n: int):
    """The first ``n`` steps of a Demand (distance recomputed)."""
    if n >= demand.steps:
        return demand
    changes: dict[str, Any] = {}
    for f in dataclasses.fields(demand):
        value = getattr(demand, f.name)
        if isinstance(value, np.ndarray) and value.shape[:1] == (demand.steps,):
            changes[f.name] = value[:n].copy()
    changes["distance_m"] = float(np.sum(changes["speed_mps"] * changes["dt_s"]))
    return dataclasses.replace(demand, **changes)


def _extra_value(extra: dict[str, str], key: str, default=None):
    if key not in extra:
        return default
    try:
        return json.loads(extra[key])
    except (TypeError, ValueError):
        return extra[key]


def _by_step(cols: dict[str, np.ndarray], first: bool) -> dict[int, int]:
    """step -> row index (the first or the last message of each step)."""
    index: dict[int, int] = {}
    for i, k in enumerate(cols.get("step", np.array([], dtype=int)).tolist()):
        if first and k in index:
            continue
        index[int(k)] = i
    return index


def load_recording(path: str | Path, *, vehicle=None, cycle=None, soe0: float | None = None) -> Recording:
    """Read a bag (an MCAP file or a rosbag2 folder) and rebuild everything ``check``/``replay`` need.

    A bag of ``hev-ems run`` carries vehicle, cycle and parameters; a bag without them (``ros2 bag record``,
    another simulator) needs ``vehicle`` (name, YAML path or Vehicle), ``cycle`` and ``soe0`` are optional
    (``recorded.load_foreign_recording``). Every user error names the bag: what is wrong inside a recording
    (a damaged vehicle file, an impossible initial SoE) is the bag's problem, not a file the user gave directly.
    """
    from .recorded import resolve_options

    vehicle, cycle = resolve_options(vehicle, cycle)  # errors here name the option's file, not the bag
    try:
        return _load_recording(Path(path), vehicle, cycle, soe0)
    except UserError as exc:
        if str(exc).startswith(f"bag {path}") or str(exc).startswith(str(path)):
            raise
        raise UserError(f"bag {path}: {exc}") from None


def _load_recording(path: Path, vehicle_spec=None, cycle_spec=None, soe0_given: float | None = None) -> Recording:
    from .bag_folder import bag_source, open_bag
    from .cycles import compute_demand, read_cycle_csv
    from .recorded import load_foreign_recording, read_columns
    from .vehicle import load_vehicle_from_files

    reader = open_bag(path)
    if reader.last_metadata(RUN_METADATA) is None:
        return load_foreign_recording(reader, path, vehicle_spec, cycle_spec, soe0_given)
    options = (("--vehicle", vehicle_spec), ("--cycle", cycle_spec), ("--soe0", soe0_given))
    given = [o for o, v in options if v is not None]
    if given:
        raise UserError(f"bag {path} carries its own vehicle, cycle and initial SoE (hev-ems run information); "
                        f"{', '.join(given)} are only for bags without it")
    reader.require_topics(topics.TOPIC_DEMAND, topics.TOPIC_STATE)  # first: says which topics it has
    info = reader.run_info()
    if not info.vehicle_main:
        raise UserError(f"bag {path}: the vehicle YAML is not among its attachments")
    with tempfile.TemporaryDirectory(prefix="hev-ems-check-") as tmp:
        vehicle = load_vehicle_from_files(info.vehicle_files, info.vehicle_main, Path(tmp) / "vehicle")
        cycle_file = Path(tmp) / f"{info.cycle_name or 'cycle'}.csv"
        cycle_file.write_bytes(info.cycle_csv)
        cycle = read_cycle_csv(cycle_file, name=info.cycle_name or None)
    object.__setattr__(vehicle, "source", f"bag:{path.name}")
    object.__setattr__(cycle, "source", f"bag:{path.name}")
    demand_full = compute_demand(cycle, vehicle)

    dem = read_columns(reader, topics.TOPIC_DEMAND)[0]
    sta = read_columns(reader, topics.TOPIC_STATE)[0]
    cmd = read_columns(reader, topics.TOPIC_TORQUE_SPLIT)[0] if topics.TOPIC_TORQUE_SPLIT in reader.topics else {}
    cmd = own_replies(cmd, dem)
    s_idx, d_idx, c_idx = _by_step(sta, first=False), _by_step(dem, first=True), _by_step(cmd, first=True)
    n = 0
    while n in s_idx and n in d_idx and n < demand_full.steps:
        n += 1
    if n == 0:
        raise UserError(f"bag {path}: no recorded step (no state for step 0); nothing to check")
    rows_s = np.array([s_idx[k] for k in range(n)])
    rows_d = np.array([d_idx[k] for k in range(n)])
    states = {k: v[rows_s] for k, v in sta.items()}
    recorded_demand = {k: v[rows_d] for k, v in dem.items()}
    has = np.array([k in c_idx for k in range(n)])
    commands: dict[str, np.ndarray] = {"has_reply": has}
    for key in ("engine_on", "engine_torque_nm", "motor_torque_nm", "brake_torque_nm", "equivalence_factor",
                "status"):
        col = cmd.get(key)
        out = np.full(n, np.nan) if key not in ("engine_on", "status") else np.zeros(n, dtype=int)
        if col is not None:
            for k in np.flatnonzero(has):
                out[k] = col[c_idx[int(k)]]
        commands[key] = out
    commands["engine_on"] = commands["engine_on"].astype(bool)
    extra = dict(info.extra)
    soe0 = _extra_value(extra, "soe0", None)
    soe0 = float(soe0) if soe0 is not None else float(recorded_demand["soe"][0])
    planned = _extra_value(extra, "steps", None) or demand_full.steps
    summary = reader.run_summary()
    return Recording(path=path, info=info, vehicle=vehicle, cycle=cycle, demand=truncate_demand(demand_full, n),
                     steps=n, steps_planned=int(planned), soe0=soe0, recorded_demand=recorded_demand,
                     commands=commands, states=states, truncated_file=reader.truncated,
                     truncation_note=reader.truncation_note, loop_summary=summary,
                     extra={k: _extra_value(extra, k) for k in extra}, source={**bag_source(reader), "run_info": True})


def recorded_result(rec: Recording, resim: PlantResult) -> PlantResult:
    """The recorded states as a PlantResult (fields a state does not carry come from ``resim``)."""
    s = rec.states
    soe = s["soe"].astype(float)
    on = s["engine_on"].astype(bool)
    flags = s["flags"].astype(np.uint16) | np.where(s["demand_met"].astype(bool), 0, UNMET_DEMAND).astype(np.uint16)
    return PlantResult(
        engine_on=on, engine_coupled=resim.engine_coupled,
        engine_speed_radps=s["engine_speed_radps"].astype(float), engine_torque_nm=s["engine_torque_nm"].astype(float),
        motor_torque_nm=s["motor_torque_nm"].astype(float), brake_torque_nm=s["brake_torque_nm"].astype(float),
        fuel_rate_gps=s["fuel_rate_gps"].astype(float), motor_power_w=resim.motor_power_w,
        battery_power_w=s["battery_power_w"].astype(float), battery_current_a=s["battery_current_a"].astype(float),
        soe_start=np.concatenate([[rec.soe0], soe[:-1]]), soe=soe, unmet_torque_nm=resim.unmet_torque_nm,
        demand_met=s["demand_met"].astype(bool), flags=flags, engine_start=engine_starts(on),
        start_fuel_g=start_fuel_g(on, rec.vehicle.start))


def applied_controls(rec: Recording) -> Controls:
    """What the sim applied: the EMS reply, or (fallback steps) the torques the state shows."""
    c, s = rec.commands, rec.states
    use_state = (~c["has_reply"]) | ((s["flags"].astype(int) & FALLBACK) != 0)

    def pick(a: str, b: str) -> np.ndarray:
        return np.where(use_state, s[b].astype(float), np.nan_to_num(c[a].astype(float)))

    on = np.where(use_state, s["engine_on"].astype(bool), c["engine_on"])
    return Controls.from_arrays(on, pick("engine_torque_nm", "engine_torque_nm"),
                                pick("motor_torque_nm", "motor_torque_nm"), pick("brake_torque_nm", "brake_torque_nm"))


def consistency(rec: Recording, resim: PlantResult) -> dict[str, Any]:
    """Recorded demand vs recomputed demand; recorded states vs the commands re-simulated."""
    d, rd, s = rec.demand, rec.recorded_demand, rec.states
    fuel_rec = float(np.sum(s["fuel_rate_gps"] * d.dt_s))
    fuel_sim = float(np.sum(resim.fuel_rate_gps * d.dt_s))
    return {
        "demand_torque_max_abs_diff_nm": float(np.max(np.abs(rd["shaft_torque_nm"] - d.shaft_torque_nm))),
        "demand_speed_max_abs_diff_radps": float(np.max(np.abs(rd["shaft_speed_radps"] - d.shaft_speed_radps))),
        "demand_soe_vs_state_max_abs_diff": (float(np.max(np.abs(rd["soe"][1:] - s["soe"][:-1])))
                                             if rec.steps > 1 else 0.0),
        "resim_soe_max_abs_diff": float(np.max(np.abs(resim.soe - s["soe"]))),
        "resim_fuel_diff_g": fuel_sim - fuel_rec,
        "resim_flag_mismatches": int(np.count_nonzero((resim.flags & 0xBF) != (s["flags"].astype(int) & 0xBF))),
        "replies_missing": int(np.count_nonzero(~rec.commands["has_reply"])),
        # the state's running start count (None: a recording made before /hev/state carried it)
        "engine_starts_recorded": int(s["engine_starts"][-1]) if "engine_starts" in s else None,
        "engine_starts_resim": int(np.count_nonzero(engine_starts(resim.engine_on))),
    }


def _ems_summary(score, rec: Recording) -> dict[str, Any]:
    c, s = rec.commands, rec.states
    eq = c["equivalence_factor"][np.isfinite(c["equivalence_factor"])]
    decision = (rec.loop_summary or {}).get("decision") or {}
    out = {
        "fuel_g": score.fuel_g, "fuel_l_per_100km": score.fuel_l_per_100km,
        "fuel_corrected_g": score.fuel_corrected_g, "fuel_corrected_l_per_100km": score.fuel_corrected_l_per_100km,
        "soe_final": score.soe_final, "soe_min": score.soe_min, "soe_max": score.soe_max,
        "cpu_s": decision.get("total_s"), "engine_on_fraction": score.engine_on_fraction,
        "feasible": score.feasible, "unmet_steps": score.unmet_steps, "saturated_time_s": score.saturated_time_s,
        "engine_starts": score.engine_starts, "start_fuel_g": score.start_fuel_g,
        "min_time_violations": score.min_time_violations,
        "equivalence_factor": float(eq[-1]) if eq.size else None,
        "equivalence_factor_range": [float(eq.min()), float(eq.max())] if eq.size else None,
        "fallback_steps": int(np.count_nonzero(s["flags"].astype(int) & FALLBACK)),
        "ems_saturated_replies": int(np.count_nonzero(c["has_reply"] & (c["status"] == 1))),
        "ems_fallback_replies": int(np.count_nonzero(c["has_reply"] & (c["status"] == 2))),
        "decision_p50_us": decision.get("p50_us"), "decision_p99_us": decision.get("p99_us"),
    }
    return out


def check_recording(rec: Recording, methods: tuple[str, ...] = ("pmp", "cvx", "ecms", "dp"),
                    dp_options: dict | None = None, fit: str | None = None,
                    battery_losses: bool = False) -> tuple[dict[str, Any], Any, PlantResult]:
    """(JSON dict, OfflineRun, the recorded run as PlantResult). ``fit`` (a ``--fit`` name) and ``battery_losses``:
    the offline PMP / cvx's model and Hamiltonian (``solve_offline``'s ``model``, ``pmp_battery_losses``)."""
    from .convex_model import fit_named
    from .evaluate import score_result
    from .offline import solve_offline

    controls = applied_controls(rec)
    resim = Plant(rec.vehicle).simulate(rec.demand, controls, rec.soe0)
    result = recorded_result(rec, resim)
    offline_error = None
    try:
        model = None if fit is None else fit_named(rec.vehicle, fit)
        offline = solve_offline(rec.vehicle, rec.demand, methods, engine_onoff=True, soe0=rec.soe0,
                                dp_options=dp_options, progress=False, model=model,
                                pmp_battery_losses=battery_losses)
    except UserError as exc:  # a bad argument; a method's own failure is reported per method instead
        offline, offline_error = None, str(exc)
    score = score_result(rec.vehicle, rec.demand, result, rec.soe0, s_ref=offline.s_ref if offline else None)
    if offline is not None:
        data = offline.to_dict()
    else:
        data = {"cycle": rec.cycle.name, "vehicle": rec.vehicle.name, "engine_onoff": True,
                "distance_km": rec.demand.distance_m / 1000.0, "soe_initial": rec.soe0, "s_ref": None,
                "charge_correction": "none: the offline reference failed", "results": {},
                "offline_error": offline_error, "trace_miss_steps": [], "trace_miss_step_count": 0,
                "trace_miss_energy_j": 0.0, "optimality_warning": None, "notes": []}
    data["cycle"] = rec.cycle.name
    data["vehicle_source"] = rec.source.get("vehicle_from") or f"bag:{rec.path.name}"
    ems = _ems_summary(score, rec)
    if offline is not None:
        ems["unmet_steps_with_trace_miss"] = ems["unmet_steps"]
        ems["unmet_steps"] = unmet_beyond(result.demand_met, offline.miss)
        ems["feasible"] = ems["unmet_steps"] == 0
    gap = None
    if offline is not None and "dp" in offline.runs:
        dp = offline.runs["dp"].score.fuel_corrected_g
        gap = 100.0 * (score.fuel_corrected_g - dp) / dp
        ems["gap_to_dp_pct"] = gap
    data["ems"] = ems
    data["gap_to_dp_pct"] = gap
    data["fallback_steps"] = ems["fallback_steps"]
    data["fallback_step_ranges"] = step_ranges(np.flatnonzero(rec.states["flags"].astype(int) & FALLBACK))
    data["saturated_steps"] = int(np.count_nonzero(result.flags & _saturation_mask()))
    data["ems_saturated_replies"] = ems["ems_saturated_replies"]
    data["truncation"] = {
        "steps_recorded": rec.steps, "steps_planned": rec.steps_planned, "steps_cycle": rec.cycle.samples - 1,
        "complete": rec.steps >= rec.steps_planned, "file_truncated": rec.truncated_file,
        "note": rec.truncation_note, "last_step": rec.steps - 1,
    }
    data["consistency"] = consistency(rec, resim)
    data["model_agreement"] = model_agreement(rec, resim)
    data["source"] = rec.source
    data["bag"] = str(rec.path)
    data["ems_params"] = rec.params
    data["run"] = {k: v for k, v in rec.extra.items()}
    if rec.loop_summary:
        data["run"]["loop"] = {k: rec.loop_summary.get("summary", {}).get(k)
                               for k in ("steps_per_s", "wall_s", "fallbacks", "timeouts", "invalid_replies",
                                         "ignored_replies", "late_replies", "duplicate_replies",
                                         "wrong_step_replies", "foreign_replies", "foreign_run_replies",
                                         "foreign_publisher_replies", "ems_changes", "run_id", "roundtrip")}
        data["run"]["decision"] = rec.loop_summary.get("decision")
    # replies from another run or another publisher than the pinned EMS: never applied (None: not known)
    data["foreign_replies"] = (rec.loop_summary or {}).get("summary", {}).get("foreign_replies")
    return data, offline, result




def _saturation_mask() -> int:
    from .plant import SATURATION_FLAGS

    return SATURATION_FLAGS


def check_bag(path: str | Path, *, methods: tuple[str, ...] = ("pmp", "cvx", "ecms", "dp"),
              dp_options: dict | None = None,
              plot: str | Path | None = None, export_dir: str | Path | None = None, vehicle=None, cycle=None,
              soe0: float | None = None, start_cost: bool = True, fit: str | None = None,
              battery_losses: bool = False) -> dict[str, Any]:
    """Check a recorded run (see the module docstring); optionally plot and export trajectories.
    ``vehicle``, ``cycle``, ``soe0``: for a bag without hev-ems run information (``load_recording``).
    ``start_cost=False``: the vehicle without its start model (``--no-start-cost``); ``fit``, ``battery_losses``:
    ``check_recording``."""
    rec = load_recording(path, vehicle=vehicle, cycle=cycle, soe0=soe0)
    if not start_cost:
        rec = dataclasses.replace(rec, vehicle=rec.vehicle.without_start_cost())
    data, offline, result = check_recording(rec, methods, dp_options, fit, battery_losses)
    if plot is not None:
        data["plot"] = str(plot_check(rec, offline, result, Path(plot)))
    if export_dir is not None and offline is not None:
        data["exported"] = [str(p) for p in export_check(rec, offline, result, Path(export_dir))]
    return data


def plot_check(rec: Recording, offline, result: PlantResult, path: Path) -> Path:
    """PNG: SoE and engine state over time, EMS vs DP vs PMP."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.concatenate([rec.demand.time_s, [rec.demand.time_s[-1] + rec.demand.dt_s[-1]]])
    runs = [("EMS (recorded)", result, "C0")]
    for name, colour in (("dp", "C2"), ("pmp", "C1")):
        if offline is not None and name in offline.runs:
            runs.append((name.upper(), offline.runs[name].plant, colour))
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    for i, (label, res, colour) in enumerate(runs):
        ax1.plot(t, np.concatenate([[rec.soe0], res.soe]), label=label, color=colour, lw=1.2)
        ax2.step(rec.demand.time_s, res.engine_on.astype(float) * 0.8 + i, where="post", color=colour, lw=1.0)
    ax1.set_ylabel("SoE [-]")
    ax1.legend(loc="best")
    ax1.grid(alpha=0.3)
    ax1.set_title(f"{rec.cycle.name}: EMS vs offline optimum")
    ax2.set_yticks([i + 0.4 for i in range(len(runs))], [r[0] for r in runs])
    ax2.set_ylabel("engine on")
    ax2.set_xlabel("time [s]")
    fig.tight_layout()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise UserError(f"cannot write the plot {path}: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)
    return path


def export_check(rec: Recording, offline, result: PlantResult, directory: Path) -> list[Path]:
    """Trajectory CSVs (docs/DESIGN.md): ``<cycle>_ems.csv`` and one per offline method."""
    from .offline import export, write_trajectory_csv

    paths = export(offline, directory)
    p = directory / f"{rec.cycle.name}_ems.csv"
    try:
        write_trajectory_csv(p, rec.demand, result.engine_on, result)
    except OSError as exc:
        raise UserError(f"cannot write to {directory}: {exc.strerror or exc}") from None
    return [p, *paths]
