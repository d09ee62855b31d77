#!/usr/bin/env python3
"""The DP with and without the battery-limited extremes (issue 9, item 1), per vehicle and cycle.

    .venv/bin/python tools/dp_before_after.py [--vehicles default,insight,tests/data/vehicle_small_pack.yaml]
                                              [--cycles all|nedc,us06] [--no-start-cost] [--json]

"before" is the DP's fixed control grid only (``solve_dp(battery_extremes=False)``: regeneration at 3 fixed
levels, hybrid torques on a grid), "after" adds at every SoE node the controls at which the battery's own
power limits bind. Both are scored on the plant (raw fuel, final SoE), engine on/off, the vehicle's start
model unless ``--no-start-cost``; ``change %`` is 100 (after - before) / before (negative: the new DP is
lower, i.e. the old one was not the plant's optimum).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hev_ems_ros.core.cycles import bundled_cycle_names, compute_demand, load_cycle  # noqa: E402
from hev_ems_ros.core.strategies.dp import solve_dp  # noqa: E402
from hev_ems_ros.core.vehicle import load_vehicle  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", default="default,insight",
                    help="comma list: 'default', a built-in name or a vehicle YAML (default: default,insight)")
    ap.add_argument("--cycles", default="all", help="'all' (every bundled cycle) or a comma list")
    ap.add_argument("--no-start-cost", action="store_true", help="the paper's setting (starts free)")
    ap.add_argument("--json", action="store_true", help="print JSON rows")
    args = ap.parse_args()
    cycles = bundled_cycle_names() if args.cycles == "all" else [c for c in args.cycles.split(",") if c]
    rows = []
    for spec in [v for v in args.vehicles.split(",") if v]:
        vehicle = load_vehicle(None if spec == "default" else spec)
        if args.no_start_cost:
            vehicle = vehicle.without_start_cost()
        for name in cycles:
            demand = compute_demand(load_cycle(name), vehicle)
            res = {ext: solve_dp(vehicle, demand, battery_extremes=ext, progress=False).info for ext in (False, True)}
            before, after = res[False], res[True]
            rows.append({"vehicle": vehicle.name, "cycle": name, "fuel_before_g": before["fuel_g"],
                         "fuel_after_g": after["fuel_g"], "soe_final_before": before["soe_final"],
                         "soe_final_after": after["soe_final"],
                         "change_pct": 100.0 * (after["fuel_g"] - before["fuel_g"]) / before["fuel_g"],
                         "battery_limited_steps": after["battery_limited_steps"],
                         "trace_miss_steps": after["trace_miss_step_count"]})
            if not args.json:
                r = rows[-1]
                print(f"{r['vehicle']:22s} {name:22s} before {r['fuel_before_g']:9.2f} g  after "
                      f"{r['fuel_after_g']:9.2f} g  change {r['change_pct']:+7.3f} %  battery-limited steps "
                      f"{r['battery_limited_steps']:4d}  trace-miss steps {r['trace_miss_steps']}", flush=True)
    if args.json:
        print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
