"""Run the offline strategies on one cycle and score them all on the original plant, the same way.

This is the one place that decides how results are compared (used by ``hev-ems solve``,
``hev-ems reproduce`` and ``hev-ems check``):
- PMP with engine on/off always runs first: its equivalence factor is ``s_ref``, the charge
  correction of every method on this cycle (docs/PLANT.md, Scoring; ``evaluate.py``).
- ``cvx`` with on/off is the paper's PMP/CVX: the on/off sequence of that PMP solution fixed, the
  rest solved by the convex program. Without on/off (``engine_onoff=False``) the engine is on at
  every step for every method (the paper's case 1).
- ``ecms`` is the map-exact Hamiltonian method (``strategies/ecms.py``): an independent bound for the DP.
- Every control sequence is applied to the ORIGINAL plant; the figures are the plant's.
- Trace-miss steps (``trace_miss.py``: the demand beyond engine + machine + battery at the best SoE) are
  found once; every method gets the same rule there, and ``unmet_steps`` counts only the steps beyond them.
- A method that fails reports its own error (``errors``); the others stand. Without the PMP on/off
  factor the charge correction falls back to the ECMS factor, then the convex program's dual, with a note.
- ``optimality_warning``: set when a method beats the DP by more than ``OPTIMALITY_TOLERANCE_PCT`` after
  charge correction (the DP is then not the optimum it claims to be), else None.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .convex_model import ConvexModel, fit_convex_model
from .errors import UserError
from .evaluate import Score, evaluate
from .plant import PlantResult
from .strategies.base import StrategyResult
from .trace_miss import TraceMiss, apply_rule, find_trace_miss, unmet_beyond
from .vehicle.model import Vehicle

METHODS = ("pmp", "cvx", "ecms", "dp")
OPTIMALITY_TOLERANCE_PCT = 0.05  # a method below the DP by more than this (corrected) raises the warning
# The charge correction is linear in SoE_N - SoE_0 at one factor s_ref: trusted to compare with the DP only
# within this distance of the target (a method further off is reported, not compared; issue 9).
CORRECTION_TRUSTED_SOE = 0.005
TRAJECTORY_COLUMNS = ("step", "time_s", "vehicle_speed_mps", "gear", "shaft_speed_radps", "shaft_torque_nm",
                      "engine_on", "engine_torque_nm", "motor_torque_nm", "brake_torque_nm", "fuel_rate_gps",
                      "battery_current_a", "soe")


@dataclass
class MethodRun:
    strategy: StrategyResult
    score: Score
    plant: PlantResult
    unmet_steps: int | None = None  # beyond the trace-miss steps (None: the plant's own count)

    @property
    def feasible(self) -> bool:
        """Every demand met beyond the trace-miss steps and no min on/off time breached (a method that
        breaks the vehicle's constraints is not compared with the DP)."""
        unmet = self.score.unmet_steps if self.unmet_steps is None else self.unmet_steps
        return unmet == 0 and self.score.min_time_violations == 0

    def summary(self) -> dict[str, Any]:
        """The per-method JSON object of docs/DESIGN.md (solve / check ``results``)."""
        s = self.score
        unmet = s.unmet_steps if self.unmet_steps is None else self.unmet_steps
        out: dict[str, Any] = {
            "fuel_g": s.fuel_g, "fuel_l_per_100km": s.fuel_l_per_100km,
            "fuel_corrected_g": s.fuel_corrected_g, "fuel_corrected_l_per_100km": s.fuel_corrected_l_per_100km,
            "soe_final": s.soe_final, "soe_min": s.soe_min, "soe_max": s.soe_max, "cpu_s": self.strategy.cpu_s,
            "engine_on_fraction": s.engine_on_fraction, "feasible": self.feasible,
            "unmet_steps": unmet, "unmet_steps_with_trace_miss": s.unmet_steps,
            "saturated_time_s": s.saturated_time_s, "engine_starts": s.engine_starts, "start_fuel_g": s.start_fuel_g,
            "min_time_violations": s.min_time_violations,
        }
        if "equivalence_factor" in self.strategy.info:
            out["equivalence_factor"] = self.strategy.info["equivalence_factor"]
        # per-step arrays stay in Python (``strategy.info``); the JSON carries the scalars
        out["info"] = {k: v for k, v in self.strategy.info.items()
                       if k != "per_step" and not isinstance(v, np.ndarray)}
        return out


@dataclass
class OfflineRun:
    cycle: str
    vehicle: Vehicle
    demand: Any
    engine_onoff: bool
    soe0: float
    s_ref: float | None
    model: ConvexModel
    runs: dict[str, MethodRun] = field(default_factory=dict)
    miss: TraceMiss | None = None
    errors: dict[str, str] = field(default_factory=dict)  # method -> its own error
    notes: list[str] = field(default_factory=list)
    s_ref_source: str = "pmp"

    def gap_to_dp_pct(self, method: str) -> float | None:
        if "dp" not in self.runs or method not in self.runs:
            return None
        dp = self.runs["dp"].score.fuel_corrected_g
        return 100.0 * (self.runs[method].score.fuel_corrected_g - dp) / dp

    def comparable(self, method: str) -> bool:
        """The method meets the demand and the vehicle's min times, and ends within CORRECTION_TRUSTED_SOE of
        the SoE target, so that its corrected fuel can be held against the DP's."""
        run = self.runs.get(method)
        return (run is not None and run.feasible
                and abs(run.score.soe_final - self.soe0) <= CORRECTION_TRUSTED_SOE)

    @property
    def optimality_warning(self) -> str | None:
        """Set when a comparable method (``comparable``) beats the DP by more than OPTIMALITY_TOLERANCE_PCT."""
        beaten = {m: g for m in self.runs if m != "dp" and self.comparable(m)
                  and (g := self.gap_to_dp_pct(m)) is not None and g < -OPTIMALITY_TOLERANCE_PCT}
        if not beaten:
            return None
        which = ", ".join(f"{m} {g:+.3f} %" for m, g in beaten.items())
        return (f"the DP is beaten after charge correction by more than {OPTIMALITY_TOLERANCE_PCT} % ({which}): "
                f"it is not the optimum of this plant here")

    def correction_notes(self) -> list[str]:
        """One note per method that is feasible but too far from the SoE target to be compared with the DP,
        and one for a convex program the solver solved only to reduced accuracy."""
        inaccurate = [f"{m}: the solver reached only its reduced accuracy (Clarabel 'optimal_inaccurate'); "
                      f"the result is scored on the plant as the others" for m, r in self.runs.items()
                      if r.strategy.info.get("status") == "optimal_inaccurate"]
        return inaccurate + [
            f"{m} ends at SoE {r.score.soe_final:.4f}, {r.score.soe_final - self.soe0:+.4f} from the target: "
            f"beyond {CORRECTION_TRUSTED_SOE} the linear charge correction is only indicative, so it is not "
            f"held against the DP (optimality_warning)"
            for m, r in self.runs.items() if m != "dp" and r.feasible and not self.comparable(m)]

    def to_dict(self) -> dict[str, Any]:
        results = {}
        for name, run in self.runs.items():
            results[name] = run.summary()
            gap = self.gap_to_dp_pct(name)
            if gap is not None and name != "dp":
                results[name]["gap_to_dp_pct"] = gap
        for name, err in self.errors.items():
            results[name] = {"error": err}
        source = {"pmp": "PMP on/off factor", "ecms": "ECMS factor (PMP failed)",
                  "cvx": "convex program's dual, median (PMP and ECMS failed)"}.get(self.s_ref_source, "none")
        miss = (self.miss.summary() if self.miss is not None
                else {"trace_miss_steps": [], "trace_miss_step_count": 0, "trace_miss_energy_j": 0.0})
        return {
            "cycle": self.cycle, "vehicle": self.vehicle.name, "vehicle_source": self.vehicle.source,
            "engine_onoff": self.engine_onoff, "distance_km": self.demand.distance_m / 1000.0,
            "soe_initial": self.soe0, "s_ref": self.s_ref, "s_ref_source": self.s_ref_source,
            "start_model": self.vehicle.start.as_dict() if self.vehicle.start is not None else None,
            "convex_model": {"fuel_fit": self.model.fuel_fit, "electric_fit": self.model.electric_fit},
            "charge_correction": f"fuel_g + s_ref (SoE_0 - SoE_N) E_max / H_f, s_ref = {source}",
            **miss,
            "optimality_warning": self.optimality_warning,
            "notes": list(self.notes) + self.correction_notes(),
            "results": results,
        }


def reference_factor(pmp: StrategyResult) -> float:
    """A single s from a PMP result (its s*, or the time-weighted s1/s2 pair around a jump)."""
    s = pmp.info.get("s_ref", pmp.info.get("equivalence_factor"))
    if isinstance(s, (list, tuple)):
        return float(np.mean(s))
    if isinstance(s, dict):
        return float(s.get("s_ref", np.mean([v for v in s.values() if isinstance(v, (int, float))])))
    if s is None:
        raise ValueError("the PMP result has no equivalence factor")
    return float(s)


def solve_offline(vehicle: Vehicle, demand, methods: tuple[str, ...] = METHODS, engine_onoff: bool = True,
                  soe0: float = 0.5, dp_options: dict | None = None, model: ConvexModel | None = None,
                  progress: bool | None = None, pmp_battery_losses: bool = False,
                  match_plant_soe: bool = False, ecms_options: dict | None = None) -> OfflineRun:
    """Run ``methods`` (subset of pmp, cvx, ecms, dp) and score each on the plant with the shared correction.

    ``pmp_battery_losses``: the reported PMP (and the on/off it hands to cvx) minimises the Hamiltonian
    with the battery losses included (``solve_pmp(battery_losses=True)``); ``s_ref`` stays the lossless
    on/off factor so that results with and without this option share one correction.

    ``match_plant_soe``: PMP and cvx meet SoE_N = soe0 on the PLANT rather than on the convex model
    (``solve_pmp(plant_soe_target=True)``, ``solve_convex(plant_soe_target=True)``; cvx takes the on/off of
    that PMP). ``s_ref`` stays the plain lossless PMP on/off factor: the same correction as without it.

    A method that raises a UserError (infeasible, solver trouble) is reported in ``errors``; the others
    stand. cvx with on/off takes the PMP's on/off sequence, or the ECMS's when the PMP failed (noted). With an
    offset electric fit (``ConvexModel.electric_zero_at_idle``) cvx also takes the PMP's machine-idle steps
    (engine on, T_e = 0: ``solve_convex(machine_idle=)``), on/off or engine always on.
    """
    from .strategies.pmp import solve_pmp

    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise UserError(f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)} or all")
    lo, hi = vehicle.battery.soe_limits
    if not lo <= soe0 <= hi:  # a bad argument, not one method's failure
        raise UserError(f"soe0 = {soe0} is outside the battery's soe_limits [{lo}, {hi}]")
    model = model or fit_convex_model(vehicle)
    miss = find_trace_miss(vehicle, demand, soe0)
    out = OfflineRun(getattr(demand, "name", "cycle"), vehicle, demand, engine_onoff, soe0, None, model, miss=miss)
    strategies: dict[str, StrategyResult] = {}

    def attempt(name: str, fn) -> StrategyResult | None:
        try:
            return fn()
        except UserError as exc:
            out.errors[name] = str(exc)
            return None

    pmp_ref = attempt("pmp", lambda: solve_pmp(vehicle, demand, soe0=soe0, engine_onoff=True, model=model))
    if engine_onoff and not pmp_battery_losses and not match_plant_soe:
        pmp = pmp_ref
    else:
        pmp = attempt("pmp", lambda: solve_pmp(vehicle, demand, soe0=soe0, engine_onoff=engine_onoff, model=model,
                                               battery_losses=pmp_battery_losses, plant_soe_target=match_plant_soe))
    if "pmp" in methods and pmp is not None:
        strategies["pmp"] = pmp
    ecms_needed = "ecms" in methods or pmp_ref is None
    ecms = None
    if ecms_needed:
        from .strategies.ecms import solve_ecms

        ecms = attempt("ecms", lambda: solve_ecms(vehicle, demand, soe0=soe0, engine_onoff=engine_onoff,
                                                  **(ecms_options or {})))
        if ecms is not None and "ecms" in methods:
            strategies["ecms"] = ecms
    if "cvx" in methods:
        from .strategies.convex import solve_convex

        on = None
        if engine_onoff:
            source = pmp if pmp is not None else ecms
            if source is None:
                out.errors["cvx"] = "no engine on/off sequence to fix: the PMP and the ECMS both failed"
            else:
                on = source.controls.engine_on
                if source is ecms:
                    out.notes.append("cvx: the engine on/off sequence is the ECMS's (the PMP failed)")
        idle = None  # offset electric fit: the PMP's machine-idle steps (engine on, T_e = 0) fixed as well
        if model.electric_zero_at_idle and pmp is not None:
            c = pmp.controls
            idle = np.asarray(c.engine_on, bool) & (np.asarray(c.motor_torque_nm) == 0.0)
        if "cvx" not in out.errors:
            cvx = attempt("cvx", lambda: solve_convex(vehicle, demand, soe0=soe0, engine_on=on, model=model,
                                                      plant_soe_target=match_plant_soe, machine_idle=idle))
            if cvx is not None:
                strategies["cvx"] = cvx
    if "dp" in methods:
        from .strategies.dp import solve_dp

        dp = attempt("dp", lambda: solve_dp(vehicle, demand, soe0=soe0, engine_onoff=engine_onoff,
                                            progress=progress, **(dp_options or {})))
        if dp is not None:
            strategies["dp"] = dp

    # the shared charge correction: PMP on/off factor, else the ECMS's, else the convex dual
    if pmp_ref is not None:
        out.s_ref = reference_factor(pmp_ref)
    elif ecms is not None:
        out.s_ref, out.s_ref_source = float(ecms.info["equivalence_factor"]), "ecms"
    elif "cvx" in strategies:
        out.s_ref, out.s_ref_source = float(strategies["cvx"].info["s_out_median"]), "cvx"
    else:
        out.s_ref_source = "none"
    if out.s_ref_source != "pmp":
        what = {"ecms": "ECMS factor", "cvx": "convex dual"}.get(out.s_ref_source, "missing: fuel not corrected")
        out.notes.append(f"charge correction: the PMP failed ({out.errors.get('pmp', '?')}); s_ref is the {what}")
    for name in METHODS:
        if name not in strategies:
            continue
        strategy = strategies[name]
        controls = strategy.controls if name == "dp" else apply_rule(strategy.controls, miss)
        sc, res = evaluate(vehicle, demand, controls, soe0, out.s_ref, strategy.cpu_s)
        out.runs[name] = MethodRun(strategy, sc, res, unmet_beyond(res.demand_met, miss))
    for name in [m for m in out.errors if m not in methods]:  # helpers that were not asked for
        out.notes.append(f"{name} (used for the reference) failed: {out.errors.pop(name)}")
    return out


def trajectory_rows(demand, controls_engine_on: np.ndarray, plant: PlantResult):
    """Rows of the trajectory CSV (docs/DESIGN.md): applied torques and the plant's results per step."""
    n = len(plant)
    for k in range(n):
        yield (k, f"{demand.time_s[k]:.6g}", f"{demand.speed_mps[k]:.6g}", int(demand.gear[k]),
               f"{demand.shaft_speed_radps[k]:.6g}", f"{demand.shaft_torque_nm[k]:.6g}",
               int(bool(controls_engine_on[k])),
               f"{plant.engine_torque_nm[k]:.6g}", f"{plant.motor_torque_nm[k]:.6g}", f"{plant.brake_torque_nm[k]:.6g}",
               f"{plant.fuel_rate_gps[k]:.6g}", f"{plant.battery_current_a[k]:.6g}", f"{plant.soe[k]:.8g}")


def write_trajectory_csv(path: Path, demand, engine_on: np.ndarray, plant: PlantResult) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".part")
    with tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TRAJECTORY_COLUMNS)
        w.writerows(trajectory_rows(demand, engine_on, plant))
    tmp.replace(path)


def export(run: OfflineRun, directory: Path) -> list[Path]:
    """One trajectory CSV per method: ``<cycle>_<method>.csv``."""
    paths = []
    try:
        for name, m in run.runs.items():
            p = Path(directory) / f"{run.cycle}_{name}.csv"
            write_trajectory_csv(p, run.demand, m.plant.engine_on, m.plant)
            paths.append(p)
    except OSError as exc:
        raise UserError(f"cannot write to {directory}: {exc.strerror or exc}") from None
    return paths
