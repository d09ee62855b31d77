"""The online EMS on vehicles and trips it was not tuned on: the training / test split and the report.

The split is fixed here, before any tuning (issue 11), and never chosen from results:

- **Family** (``vehicle.family``, seeded parametric vehicles): seed ``FAMILY_SEED``, draws 0 ..
  ``FAMILY_DRAWS - 1``; a draw is kept when it lies in the design space of the issue (machine 8-60 kW
  on the engine shaft, pack 0.6-5 kWh; the family also draws 5 kW machines and 0.5 kWh packs); the first
  ``FAMILY_KEPT`` kept draws, in draw order, are split alternately: positions 0, 2, 4, ... TRAINING,
  1, 3, 5, ... TEST.
- The built-in default vehicle and the Insight (``../shared/vehicles/vehicle_insight.yaml``, when present)
  are TRAINING vehicles: the earlier defaults were tuned on them, so they cannot count as unseen.
- **Tuning cycles**: NEDC and WLTC 3b only, training vehicles only.
- **Report cycles**: every bundled cycle and the seeded random micro-trip cycles ``RANDOM_CYCLE_SEEDS``
  (``random_cycles.random_cycle``, default spec: 1200 s, up to 135 km/h), test vehicles.

A row compares the online EMS (``online_eval.simulate_online``, the plant step by step) with the DP on the
same vehicle and cycle (engine on/off, ``DP_N_SOE`` SoE points; charge-corrected with the offline PMP's
s_ref as everywhere): gap %, final SoE, SoE range against the window, engine starts (off -> on
transitions of the plant's engine state; the EMS's and the DP's), unmet steps (the EMS's, the DP's; a
miss when the EMS leaves a step unmet that the DP meets).
Targets (issue 11): bundled cycles gap <= 3 %, random <= 5 %; |final SoE - SoE_0| <= 0.02; starts
<= 1.5 x DP + 3; the SoE window never left; no unmet step where the DP meets the demand.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .cycles import Cycle, bundled_cycle_names, compute_demand, load_cycle
from .errors import UserError
from .vehicle.model import Vehicle

FAMILY_SEED = 11
FAMILY_DRAWS = 24
FAMILY_KEPT = 20
MACHINE_KW_RANGE = (8.0, 60.0)
PACK_KWH_RANGE = (0.6, 5.0)
TUNING_CYCLES = ("nedc", "wltc_class3b")
RANDOM_CYCLE_SEEDS = (101, 102, 103, 104)
INSIGHT = Path(__file__).resolve().parents[2] / ".." / "shared" / "vehicles" / "vehicle_insight.yaml"
GAP_TARGET_BUNDLED_PCT = 3.0
GAP_TARGET_RANDOM_PCT = 5.0
SOE_FINAL_TOL = 0.02
DP_N_SOE = 2000  # fixed grid (the DP's own default grows with the pack, up to 8000 points: ~0.1 % closer)


def _kept_draws() -> list[int]:
    from .vehicle.family import family_definition

    kept = []
    for i in range(FAMILY_DRAWS):
        d = family_definition(FAMILY_SEED, i)
        kw = float(d["electric_machine"]["max_power_kw"])
        v = _vehicle(d, i)
        kwh = v.battery.energy_j / 3.6e6
        if MACHINE_KW_RANGE[0] <= kw <= MACHINE_KW_RANGE[1] and PACK_KWH_RANGE[0] <= kwh <= PACK_KWH_RANGE[1]:
            kept.append(i)
    return kept[:FAMILY_KEPT]


def _vehicle(definition: dict, index: int) -> Vehicle:
    from .vehicle.loader import vehicle_from_dict

    return vehicle_from_dict(definition, f"family:{FAMILY_SEED}:{index}")


def split() -> dict[str, list[int]]:
    """Family draw indices of the training and the test set (module docstring)."""
    kept = _kept_draws()
    return {"training": kept[0::2], "test": kept[1::2]}


def training_vehicles(with_named: bool = True) -> list[Vehicle]:
    from .vehicle import load_vehicle
    from .vehicle.family import family_vehicle

    out = [family_vehicle(FAMILY_SEED, i) for i in split()["training"]]
    if with_named:
        out = [load_vehicle()] + ([load_vehicle(INSIGHT)] if INSIGHT.is_file() else []) + out
    return out


def test_vehicles() -> list[Vehicle]:
    from .vehicle.family import family_vehicle

    return [family_vehicle(FAMILY_SEED, i) for i in split()["test"]]


def report_cycles() -> list[str]:
    """Names of the report cycles: the bundled ones, then ``random_<seed>``."""
    return list(bundled_cycle_names()) + [f"random_{s}" for s in RANDOM_CYCLE_SEEDS]


def cycle_by_name(name: str) -> Cycle:
    if name.startswith("random_"):
        from .random_cycles import random_cycle

        try:
            seed = int(name.removeprefix("random_"))
        except ValueError:
            raise UserError(f"cycle {name!r}: random cycles are named random_<integer seed>") from None
        return random_cycle(seed, name=name)
    return load_cycle(name)


def engine_starts(engine_on: np.ndarray) -> int:
    """Off -> on transitions, the engine off before the first step."""
    on = np.asarray(engine_on, dtype=bool)
    return int(np.count_nonzero(on & ~np.concatenate([[False], on[:-1]])))


@dataclass
class Reference:
    """What a row needs of the offline solution (cached between runs)."""

    s_ref: float
    dp_fuel_corrected_g: float
    dp_soe_final: float
    dp_starts: int
    dp_unmet_steps: int
    pmp_gap_pct: float | None
    error: str | None = None
    dp_unmet: list[int] | None = None  # the steps whose demand the DP leaves unmet
    dp_min_time_violations: int = 0


def reference(vehicle: Vehicle, demand, soe0: float = 0.5) -> Reference:
    """The DP (``DP_N_SOE`` SoE points) and offline PMP of one cycle, scored as ``solve`` scores them."""
    from .convex_model import fit_convex_model
    from .offline import solve_offline

    nan = float("nan")
    try:
        off = solve_offline(vehicle, demand, methods=("pmp", "dp"), engine_onoff=True, soe0=soe0,
                            model=fit_convex_model(vehicle), dp_options={"n_soe": DP_N_SOE})
    except UserError as exc:
        return Reference(nan, nan, nan, 0, 0, None, error=str(exc))
    if "dp" not in off.runs or off.s_ref is None:
        return Reference(nan, nan, nan, 0, 0, None, error="; ".join(f"{k}: {v}" for k, v in off.errors.items()))
    dp = off.runs["dp"]
    return Reference(float(off.s_ref), dp.score.fuel_corrected_g, dp.score.soe_final,
                     int(dp.score.engine_starts), int(dp.score.unmet_steps), off.gap_to_dp_pct("pmp"),
                     dp_unmet=[int(k) for k in np.flatnonzero(~dp.plant.demand_met)],
                     dp_min_time_violations=int(dp.score.min_time_violations))


class ReferenceCache:
    """DP / PMP references by (vehicle, cycle), optionally kept in a JSON file (delete it after a change of
    the DP, the plant, the convex model or a vehicle: the key cannot see those)."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.data: dict[str, dict] = {}
        if path is not None and Path(path).is_file():
            self.data = json.loads(Path(path).read_text())

    def get(self, vehicle: Vehicle, cycle: str, demand, soe0: float) -> Reference:
        st = vehicle.start  # the start-aware DP depends on the start model
        start = ("" if st is None else
                 f"|start {st.fuel_g:g} g {st.electric_energy_j:g} J {st.min_on_s:g}/{st.min_off_s:g} s")
        key = f"{vehicle.name}|{cycle}|{soe0:g}{start}"
        if key not in self.data:
            self.data[key] = reference(vehicle, demand, soe0).__dict__
            if self.path is not None:
                Path(self.path).write_text(json.dumps(self.data, indent=1))
        return Reference(**self.data[key])


def row(vehicle: Vehicle, cycle: str, ems_params: dict | None, cache: ReferenceCache, soe0: float = 0.5,
        ems=None) -> dict[str, Any]:
    """One (vehicle, cycle) comparison of the online EMS with the DP (module docstring)."""
    from .online_eval import simulate_online
    from .strategies.adaptive import OnlineEms

    demand = compute_demand(cycle_by_name(cycle), vehicle)
    ref = cache.get(vehicle, cycle, demand, soe0)
    out: dict[str, Any] = {"vehicle": vehicle.name, "cycle": cycle, "random": cycle.startswith("random_")}
    if ref.error is not None:
        out["error"] = f"offline reference: {ref.error}"
        return out
    ems = ems or OnlineEms(vehicle, "adaptive", ems_params or {})
    score, result, log = simulate_online(vehicle, demand, ems, soe0, s_ref=ref.s_ref)
    lo, hi = vehicle.battery.soe_limits
    starts = int(score.engine_starts)
    gap = 100.0 * (score.fuel_corrected_g - ref.dp_fuel_corrected_g) / ref.dp_fuel_corrected_g
    gap_target = GAP_TARGET_RANDOM_PCT if out["random"] else GAP_TARGET_BUNDLED_PCT
    out.update({
        "gap_pct": gap, "pmp_offline_gap_pct": ref.pmp_gap_pct, "soe_final": score.soe_final,
        "soe_min": score.soe_min, "soe_max": score.soe_max, "soe_window": [float(lo), float(hi)],
        "starts": starts, "dp_starts": ref.dp_starts, "unmet_steps": score.unmet_steps,
        "dp_unmet_steps": ref.dp_unmet_steps, "min_time_violations": int(score.min_time_violations),
        "dp_min_time_violations": ref.dp_min_time_violations, "s0": ems.s0,
        "decide_p99_us": float(np.percentile(log.decide_s, 99) * 1e6),
    })
    checks = {
        "gap": gap <= gap_target,
        "soe_final": abs(score.soe_final - soe0) <= SOE_FINAL_TOL,
        "starts": starts <= 1.5 * ref.dp_starts + 3,
        "min_times": score.min_time_violations == 0,
        "soe_window": score.soe_min > lo and score.soe_max < hi,
        "demand": not (set(np.flatnonzero(~result.demand_met).tolist()) - set(ref.dp_unmet or [])),
    }
    out["missed"] = [k for k, ok in checks.items() if not ok]
    return out


def safety_row(vehicle: Vehicle, cycle: str, ems_params: dict | None = None, soe0: float = 0.5,
               ems=None) -> dict[str, Any]:
    """The online EMS against the plant's own limits, without the DP (cheap enough for the whole family):
    steps left unmet beyond the trace-miss steps (``trace_miss.find_trace_miss``: the only steps the DP
    leaves unmet, its plant check raises on any other), steps where the plant's SoE window limited the
    machine (``SOE_LIMIT``), and the SoE range against the window."""
    from .online_eval import simulate_online
    from .plant import SOE_LIMIT
    from .strategies.adaptive import OnlineEms
    from .trace_miss import find_trace_miss

    demand = compute_demand(cycle_by_name(cycle), vehicle)
    miss = find_trace_miss(vehicle, demand, soe0)
    ems = ems or OnlineEms(vehicle, "adaptive", ems_params or {})
    score, result, log = simulate_online(vehicle, demand, ems, soe0)
    unmet = ~np.asarray(result.demand_met, dtype=bool)
    beyond = np.flatnonzero(unmet & ~miss.mask)
    lo, hi = (float(x) for x in vehicle.battery.soe_limits)
    soe_limited = np.flatnonzero(np.asarray(result.flags) & SOE_LIMIT)
    return {"vehicle": vehicle.name, "cycle": cycle, "trace_miss_steps": miss.count,
            "unmet_beyond_trace_miss": [int(k) for k in beyond], "soe_limit_steps": [int(k) for k in soe_limited],
            "soe_min": float(score.soe_min), "soe_max": float(score.soe_max), "soe_window": [lo, hi],
            "soe_final": float(score.soe_final), "fallback_steps": log.count("FALLBACK"),
            "ok": beyond.size == 0 and soe_limited.size == 0 and lo < score.soe_min and score.soe_max < hi}


def table(vehicles: list[Vehicle], cycles: list[str], ems_params: dict | None = None, cache_path: Path | None = None,
          progress=None, fit: str | None = None) -> list[dict[str, Any]]:
    """Rows of ``row`` for every vehicle x cycle. ``fit``: the convex model the EMS decides on (a ``--fit`` name,
    ``convex_model.fit_pair``; default: the default model); the references (DP, and s_ref from the default
    model's PMP) stay the same, so tables with different fits compare on one yardstick."""
    from .convex_model import fit_named
    from .strategies.adaptive import OnlineEms

    emss = [OnlineEms(v, "adaptive", ems_params or {}, model=fit_named(v, fit)) for v in vehicles]
    return rows_of(vehicles, emss, cycles, ReferenceCache(cache_path), ems_params, progress)


def rows_of(vehicles: list[Vehicle], emss: list, cycles: list[str], cache: ReferenceCache,
            ems_params: dict | None = None, progress=None) -> list[dict[str, Any]]:
    """Rows of ``row`` for every vehicle x cycle with the given EMS of each vehicle (``table``'s loop; a caller that
    scores many parameter sets keeps its EMSs and cache and changes the parameters with ``set_params``)."""
    rows = []
    for v, ems in zip(vehicles, emss, strict=True):
        for c in cycles:
            r = row(v, c, ems_params, cache, ems=ems)
            rows.append(r)
            if progress is not None:
                progress(r)
    return rows


def worst_by_cycle(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per cycle, the worst of the rows: largest gap, final-SoE error, starts beyond 1.5 DP + 3, min-time
    breaches, decision p99, and how many rows miss a target."""
    out: dict[str, dict[str, Any]] = {}
    for r in rows:
        if "error" in r:
            continue
        w = out.setdefault(r["cycle"], {"gap_pct": -np.inf, "soe_err": 0.0, "starts_excess": -np.inf, "missed": 0,
                                        "rows": 0, "min_time_violations": 0, "decide_p99_us": 0.0,
                                        "demand_misses": 0, "window_misses": 0})
        w["rows"] += 1
        if r["gap_pct"] > w["gap_pct"]:
            w["gap_pct"], w["gap_vehicle"] = r["gap_pct"], r["vehicle"]
        err = abs(r["soe_final"] - 0.5)
        if err >= w["soe_err"]:
            w["soe_err"], w["soe_vehicle"] = err, r["vehicle"]
        excess = r["starts"] - (1.5 * r["dp_starts"] + 3)
        if excess > w["starts_excess"]:
            w["starts_excess"], w["starts"], w["dp_starts"], w["starts_vehicle"] = \
                excess, r["starts"], r["dp_starts"], r["vehicle"]
        w["min_time_violations"] = max(w["min_time_violations"], int(r.get("min_time_violations", 0)))
        w["decide_p99_us"] = max(w["decide_p99_us"], float(r["decide_p99_us"]))
        w["demand_misses"] += "demand" in r["missed"]
        w["window_misses"] += "soe_window" in r["missed"]
        w["missed"] += bool(r["missed"])
    return out


TUNING_ASIDE = ("min_times",)  # the tuning criterion leaves these misses aside (docs/ONLINE_EMS.md "Tuning")


def score(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The tuning criterion of a set of rows (docs/ONLINE_EMS.md "Tuning"): ``met``, the rows meeting every target
    except ``TUNING_ASIDE`` (min-time breaches: the plant counts the forced ones too), then the worst gap, then the
    mean gap (``score_key`` orders by these); also the rows meeting every target, the gap and final-SoE targets."""
    ok = [r for r in rows if "error" not in r]
    gaps = [float(r["gap_pct"]) for r in ok]
    return {"runs": len(rows), "errors": len(rows) - len(ok),
            "met": sum(1 for r in ok if not set(r["missed"]) - set(TUNING_ASIDE)),
            "every": sum(1 for r in ok if not r["missed"]),
            "gap_ok": sum(1 for r in ok if "gap" not in r["missed"]),
            "soe_ok": sum(1 for r in ok if "soe_final" not in r["missed"]),
            "worst_gap_pct": max(gaps) if gaps else float("nan"),
            "mean_gap_pct": float(np.mean(gaps)) if gaps else float("nan")}


def score_key(s: dict[str, Any]) -> tuple[float, float, float]:
    """Sort key of ``score``: more rows met first, then the lower worst gap, then the lower mean gap."""
    return (-float(s["met"]), s["worst_gap_pct"], s["mean_gap_pct"])


def format_rows(rows: list[dict[str, Any]]) -> str:
    lines = ["| vehicle | cycle | gap to DP % | offline PMP % | final SoE | SoE min..max (window) | starts (DP) | "
             "min-time breaches | unmet (DP) | p99 us | missed |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['vehicle']} | {r['cycle']} | {r['error']} | | | | | | | | |")
            continue
        pmp = "-" if r["pmp_offline_gap_pct"] is None else f"{r['pmp_offline_gap_pct']:+.2f}"
        lines.append(f"| {r['vehicle']} | {r['cycle']} | {r['gap_pct']:+.2f} | {pmp} | {r['soe_final']:.3f} | "
                     f"{r['soe_min']:.3f}..{r['soe_max']:.3f} ({r['soe_window'][0]:g}..{r['soe_window'][1]:g}) | "
                     f"{r['starts']} ({r['dp_starts']}) | {r.get('min_time_violations', 0)} | "
                     f"{r['unmet_steps']} ({r['dp_unmet_steps']}) | {r['decide_p99_us']:.0f} | "
                     f"{', '.join(r['missed']) or '-'} |")
    return "\n".join(lines)


def format_worst(worst: dict[str, dict[str, Any]]) -> str:
    lines = ["| cycle | worst gap % (vehicle) | worst final-SoE error (vehicle) | "
             "worst starts vs 1.5 DP + 3 (vehicle) | most min-time breaches | p99 us (max) | unmet where DP met | "
             "SoE window left | runs missing a target |",
             "|---|---|---|---|---|---|---|---|---|"]
    for c, w in worst.items():
        lines.append(f"| {c} | {w['gap_pct']:+.2f} ({w['gap_vehicle']}) | {w['soe_err']:.3f} ({w['soe_vehicle']}) | "
                     f"{w['starts']} vs {1.5 * w['dp_starts'] + 3:g} ({w['starts_vehicle']}) | "
                     f"{w['min_time_violations']} | {w['decide_p99_us']:.0f} | {w['demand_misses']} | "
                     f"{w['window_misses']} | {w['missed']} of {w['rows']} |")
    return "\n".join(lines)


__all__ = ["FAMILY_SEED", "RANDOM_CYCLE_SEEDS", "TUNING_ASIDE", "TUNING_CYCLES", "ReferenceCache", "cycle_by_name",
           "engine_starts", "format_rows", "format_worst", "reference", "report_cycles", "row", "rows_of", "safety_row",
           "score", "score_key", "split", "table", "test_vehicles", "training_vehicles", "worst_by_cycle"]
