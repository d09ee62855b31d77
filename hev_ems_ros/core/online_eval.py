"""ROS-free closed loop of the online EMS on the plant, one step at a time (as the simulator node does),
and the results table against DP (docs/ONLINE_EMS.md).

    PYTHONPATH=. .venv/bin/python -m hev_ems_ros.core.online_eval [--cycles nedc,wltc_class3b] [--vehicles default,PATH]
        [--param time_constant_s=600 ...] [--dp-cache FILE.json] [--json]

Per step k: the EMS gets only step k's message (dt, shaft speed and torque, gear, measured SoE, vehicle
speed and acceleration), its answer goes to ``Plant.step`` and the plant's next SoE is the next
message's SoE. The run is scored like every offline method (``score_result``, the same charge
correction with s_ref = the offline on/off PMP factor).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from .evaluate import Score, score_result
from .plant import FALLBACK as FLAG_FALLBACK
from .plant import Plant, PlantResult
from .strategies.adaptive import OnlineEms
from .vehicle.model import Vehicle

TUNING_CYCLES = ("nedc", "wltc_class3b")  # the defaults were tuned on these two only


@dataclass
class DecisionLog:
    """What the EMS answered at each step (arrays of the run's length)."""

    engine_on: np.ndarray
    engine_torque_nm: np.ndarray
    motor_torque_nm: np.ndarray
    brake_torque_nm: np.ndarray
    equivalence_factor: np.ndarray
    status: np.ndarray  # str: OK | SATURATED | FALLBACK
    decide_s: np.ndarray  # wall time of each decide() call

    def count(self, status: str) -> int:
        return int(np.count_nonzero(self.status == status))


def simulate_online(vehicle: Vehicle, demand, ems: OnlineEms, soe0: float = 0.5, s_ref: float | None = None,
                    plant: Plant | None = None) -> tuple[Score, PlantResult, DecisionLog]:
    """Run ``ems`` against the plant step by step from ``soe0``; score with ``s_ref`` (charge correction)."""
    plant = plant or Plant(vehicle)
    n = demand.steps
    w_a = [float(v) for v in demand.shaft_speed_radps]
    t_a = [float(v) for v in demand.shaft_torque_nm]
    g_a = [int(v) for v in demand.gear]
    dt_a = [float(v) for v in demand.dt_s]
    v_a = [float(v) for v in demand.speed_mps]
    a_a = [float(v) for v in demand.accel_mps2]
    outs, decs = [], []
    times = np.empty(n)
    ems.reset(soe0)
    soe = float(soe0)
    was_on = False  # PLANT.md: the engine is off before step 0
    clock = time.perf_counter
    for k in range(n):
        t0 = clock()
        d = ems.decide(k, dt_a[k], w_a[k], t_a[k], g_a[k], soe, v_a[k], a_a[k])
        times[k] = clock() - t0
        out = plant.step_values(w_a[k], t_a[k], g_a[k], dt_a[k], soe, d.engine_on, d.engine_torque_nm,
                                d.motor_torque_nm, d.brake_torque_nm, engine_was_on=was_on)
        was_on = bool(out.engine_on)
        if d.status == "FALLBACK":
            out.flags |= FLAG_FALLBACK
        outs.append(out)
        decs.append(d)
        soe = out.soe
    cols = {}
    for f in fields(PlantResult):
        vals = [getattr(o, f.name) for o in outs]
        cols[f.name] = np.asarray(vals, dtype=bool if f.name in ("engine_on", "engine_coupled", "demand_met",
                                                                 "engine_start")
                                  else (np.uint16 if f.name == "flags" else float))
    result = PlantResult(**cols)
    log = DecisionLog(
        engine_on=np.array([d.engine_on for d in decs], dtype=bool),
        engine_torque_nm=np.array([d.engine_torque_nm for d in decs]),
        motor_torque_nm=np.array([d.motor_torque_nm for d in decs]),
        brake_torque_nm=np.array([d.brake_torque_nm for d in decs]),
        equivalence_factor=np.array([d.equivalence_factor for d in decs]),
        status=np.array([d.status for d in decs]), decide_s=times)
    score = score_result(vehicle, demand, result, soe0, s_ref, cpu_s=float(times.sum()))
    return score, result, log


# ---------------------------------------------------------------------------------------------
# the table


def _dp_key(vehicle: Vehicle, cycle: str, model=None) -> str:
    """Cache key: vehicle, cycle and the convex model's fits (s_ref and the offline PMP depend on them)."""
    fits = f"|{model.fuel_fit}/{model.electric_fit}" if model is not None else ""
    st = vehicle.start
    start = ("" if st is None else
             f"|start {st.fuel_g:g} g {st.electric_energy_j:g} J {st.min_on_s:g}/{st.min_off_s:g} s")
    return f"{vehicle.name}|{cycle}{fits}{start}"


def offline_reference(off) -> dict[str, Any]:
    """What ``online_row`` needs of an ``offline.OfflineRun`` with methods pmp and dp (engine on/off)."""
    dp, pmp = off.runs["dp"].score, off.runs["pmp"].score
    return {"s_ref": off.s_ref, "dp_fuel_corrected_g": dp.fuel_corrected_g, "dp_soe_final": dp.soe_final,
            "dp_soe_min": dp.soe_min, "dp_soe_max": dp.soe_max, "pmp_fuel_corrected_g": pmp.fuel_corrected_g,
            "dp_engine_starts": dp.engine_starts,
            "pmp_gap_pct": off.gap_to_dp_pct("pmp")}


def online_row(vehicle: Vehicle, cycle: str, demand, ems: OnlineEms, ref: dict[str, Any], soe0: float = 0.5) -> dict:
    """Run the online EMS over ``demand`` on the plant and compare with the offline reference ``ref``."""
    score, _, log = simulate_online(vehicle, demand, ems, soe0, s_ref=ref["s_ref"])
    dp_g = ref["dp_fuel_corrected_g"]
    lo, hi = vehicle.battery.soe_limits
    row = {
        "vehicle": vehicle.name, "cycle": cycle, "seen_in_tuning": cycle in TUNING_CYCLES,
        "gap_pct": 100.0 * (score.fuel_corrected_g - dp_g) / dp_g, "pmp_offline_gap_pct": ref["pmp_gap_pct"],
        "fuel_corrected_g": score.fuel_corrected_g, "dp_fuel_corrected_g": dp_g,
        "fuel_l_per_100km": score.fuel_l_per_100km,
        "fuel_corrected_l_per_100km": score.fuel_corrected_l_per_100km,
        "soe_final": score.soe_final, "soe_min": score.soe_min, "soe_max": score.soe_max,
        "dp_soe_min": ref["dp_soe_min"], "dp_soe_max": ref["dp_soe_max"], "s_ref": ref["s_ref"],
        "s_min": float(np.nanmin(log.equivalence_factor)), "s_max": float(np.nanmax(log.equivalence_factor)),
        "s0": ems.s0, "unmet_steps": score.unmet_steps, "saturated_steps": log.count("SATURATED"),
        "fallback_steps": log.count("FALLBACK"),
        "decide_p50_us": float(np.percentile(log.decide_s, 50) * 1e6),
        "decide_p99_us": float(np.percentile(log.decide_s, 99) * 1e6),
        "engine_starts": score.engine_starts, "start_fuel_g": score.start_fuel_g,
        "min_time_violations": score.min_time_violations, "dp_engine_starts": ref.get("dp_engine_starts"),
        # of those, the starts inside min_off_s because pure electric could not meet the demand (start governor)
        "forced_min_time_violations": ems.governor.forced_breaches if ems.governor is not None else 0,
    }
    dp_starts = ref.get("dp_engine_starts")
    # issue 10: starts <= 1.5 x the start-aware DP's + 3 (with a start model), min times kept
    starts_ok = vehicle.start is None or dp_starts is None or score.engine_starts <= 1.5 * dp_starts + 3
    # min times kept except where the demand needed the engine (those breaches are reported, not hidden)
    row["starts_ok"] = bool(starts_ok and score.min_time_violations == row["forced_min_time_violations"])
    row["meets_targets"] = bool(row["gap_pct"] <= 3.0 and abs(score.soe_final - soe0) <= 0.02
                                and score.soe_min > lo and score.soe_max < hi and row["starts_ok"])
    return row


def online_table(vehicles, cycles, params: dict | None = None, soe0: float = 0.5, dp_cache: Path | None = None,
                 progress: bool = False, fit: str | None = None) -> list[dict[str, Any]]:
    """One row per (vehicle, cycle): online adaptive EMS vs DP and offline PMP (engine on/off).

    ``gap_pct`` = 100 (corrected fuel online - DP) / DP, corrected with the offline PMP's s_ref.
    ``dp_cache``: a JSON file that keeps DP/PMP figures between calls (keyed by vehicle, cycle and the
    convex model's fits; delete it when DP, the plant or a vehicle file changes: the key cannot see that).
    ``fit``: the convex model the EMS decides on (a ``--fit`` name, ``convex_model.fit_pair``); the reference
    (DP, and s_ref from the PMP) stays the default model's, so tables with different fits share one yardstick.
    """
    from .convex_model import fit_convex_model, fit_named
    from .cycles import compute_demand, load_cycle
    from .offline import solve_offline

    cache: dict[str, Any] = {}
    if dp_cache is not None and Path(dp_cache).is_file():
        cache = json.loads(Path(dp_cache).read_text())
    rows = []
    for vehicle in vehicles:
        model = fit_convex_model(vehicle)
        ems = OnlineEms(vehicle, "adaptive", params or {}, model=model if fit is None else fit_named(vehicle, fit))
        for cycle in cycles:
            demand = compute_demand(load_cycle(cycle), vehicle)
            key = _dp_key(vehicle, cycle, model)
            if key not in cache:
                off = solve_offline(vehicle, demand, methods=("pmp", "dp"), engine_onoff=True, soe0=soe0, model=model)
                cache[key] = offline_reference(off)
                if dp_cache is not None:
                    Path(dp_cache).write_text(json.dumps(cache, indent=1))
            row = online_row(vehicle, cycle, demand, ems, cache[key], soe0)
            rows.append(row)
            if progress:
                print(format_row(row), file=sys.stderr, flush=True)
    return rows


HEADER = (f"{'vehicle':20s} {'cycle':22s} {'seen':4s} {'gap%':>6s} {'pmp%':>6s} {'soeN':>6s} {'soe_min':>7s} "
          f"{'soe_max':>7s} {'s range':>13s} {'unmet':>5s} {'sat':>4s} {'p99us':>6s} {'starts':>6s} {'DP':>4s} "
          f"{'brk':>3s} {'forc':>4s} ok")


def format_row(r: dict) -> str:
    return (f"{r['vehicle']:20s} {r['cycle']:22s} {'yes' if r['seen_in_tuning'] else 'no':4s} {r['gap_pct']:6.2f} "
            f"{r['pmp_offline_gap_pct']:6.2f} {r['soe_final']:6.3f} {r['soe_min']:7.3f} {r['soe_max']:7.3f} "
            f"{r['s_min']:6.3f}-{r['s_max']:6.3f} {r['unmet_steps']:5d} {r['saturated_steps']:4d} "
            f"{r['decide_p99_us']:6.1f} {r.get('engine_starts', 0):6d} {r.get('dp_engine_starts') or 0:4d} "
            f"{r.get('min_time_violations', 0):3d} {r.get('forced_min_time_violations', 0):4d} "
            f"{'yes' if r['meets_targets'] else 'NO'}")


def _parse_value(text: str):
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    try:
        return float(text)
    except ValueError:
        return text


def main(argv: list[str] | None = None) -> int:
    from .cycles import bundled_cycle_names
    from .errors import UserError
    from .vehicle import load_vehicle

    ap = argparse.ArgumentParser(description="online EMS (adaptive) vs DP on bundled cycles, ROS-free")
    ap.add_argument("--cycles", default=",".join(bundled_cycle_names()), help="comma-separated cycle names")
    ap.add_argument("--vehicles", default=None, help="comma-separated vehicle names or YAML paths "
                    "(default: the built-in vehicles default and insight)")
    ap.add_argument("--param", action="append", default=[], help="EMS parameter NAME=VALUE (repeatable)")
    ap.add_argument("--dp-cache", type=Path, default=None, help="JSON file caching the DP/PMP reference "
                    "(keyed by vehicle, cycle and model fits; delete it after a change to DP, the plant or a vehicle)")
    ap.add_argument("--fit", default=None, help="the convex model the EMS decides on (a `hev-ems fit --fit` name, e.g. "
                    "two_branch_offset; default: the default model); the DP reference and s_ref stay the default's")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = ap.parse_args(argv)
    try:
        if args.vehicles:
            vehicles = [load_vehicle(v) for v in args.vehicles.split(",")]
        else:
            vehicles = [load_vehicle(), load_vehicle("insight")]
        params = {}
        for item in args.param:
            name, _, value = item.partition("=")
            params[name] = _parse_value(value)
        rows = online_table(vehicles, [c for c in args.cycles.split(",") if c], params, dp_cache=args.dp_cache,
                            progress=not args.json, fit=args.fit)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        print(HEADER)
        for r in rows:
            print(format_row(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
