"""Decision compute time of the online EMS (not a test): p50/p99/max of ``OnlineEms.decide`` over whole cycles.

Run: ``cd /work/main && PYTHONPATH=. .venv/bin/python bench/bench_adaptive.py [--cycles nedc,wltc_class3b]
[--repeat 5] [--rule analytical|map] [--fit NAME] [--param NAME=VALUE ...] [--json]``. Target: p99 < 50 us.
The decision is the numba-compiled PMP rule (``strategies/rule.py``, compiled on first use: the warm-up run is
not timed); ``--rule map`` the map-exact rule; ``--fit`` the convex model the EMS decides on (a ``hev-ems fit
--fit`` name).
Each cycle is run ``--repeat`` times in closed loop on the plant (``online_eval.simulate_online``); only
the ``decide`` calls are timed (perf_counter around each), garbage collector left on, as in the node.
The load average is printed: on a shared machine other
processes inflate the tail (p99, max), not the median. ``--per-step-min``: the percentiles of each step's
FASTEST decision over the repeats (the closed loop is deterministic, so step k is the same decision every
repeat): an estimate of the code's own cost that the other processes on a loaded machine inflate much less.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hev_ems_ros.cli.run import parse_params
from hev_ems_ros.core.convex_model import FITS, fit_named
from hev_ems_ros.core.cycles import compute_demand, load_cycle
from hev_ems_ros.core.errors import UserError
from hev_ems_ros.core.online_eval import simulate_online
from hev_ems_ros.core.strategies.adaptive import OnlineEms
from hev_ems_ros.core.vehicle import load_vehicle
from hev_ems_ros.core.vehicle.loader import builtin_vehicle_path

INSIGHT = builtin_vehicle_path("insight")  # the bundled copy


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", default="nedc,wltc_class3b")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--mode", default="adaptive", choices=("adaptive", "fixed"))
    ap.add_argument("--rule", default="analytical", choices=("analytical", "map"), help="the EMS's decision rule")
    ap.add_argument("--fit", choices=FITS, default=None, help="the EMS's convex model (default: the default fits)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="an EMS parameter (repeatable), e.g. stop_policy=sdp")
    ap.add_argument("--per-step-min", action="store_true",
                    help="percentiles of each step's fastest decision over the repeats (load-robust)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    try:
        params: dict = {"rule": args.rule, **parse_params(args.param)}
    except UserError as exc:
        ap.error(str(exc))
    problems = OnlineEms.validate_params(params)
    if problems:
        ap.error("--param: " + "; ".join(problems))
    vehicles = [load_vehicle()] + ([load_vehicle(INSIGHT)] if INSIGHT.is_file() else [])
    rows = []
    for vehicle in vehicles:
        ems = OnlineEms(vehicle, args.mode, params, model=fit_named(vehicle, args.fit))
        for cycle in args.cycles.split(","):
            demand = compute_demand(load_cycle(cycle), vehicle)
            simulate_online(vehicle, demand, ems)  # warm-up
            runs = np.stack([simulate_online(vehicle, demand, ems)[2].decide_s for _ in range(args.repeat)])
            us = (runs.min(axis=0) if args.per_step_min else runs.ravel()) * 1e6
            rows.append({"vehicle": vehicle.name, "cycle": cycle, "mode": args.mode, "rule": args.rule,
                         "fit": args.fit or "default",
                         "params": {k: v for k, v in params.items() if k != "rule"},
                         "per_step_min": bool(args.per_step_min),
                         "decisions": int(us.size),
                         "p50_us": float(np.percentile(us, 50)), "p90_us": float(np.percentile(us, 90)),
                         "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max())})
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    if args.json:
        print(json.dumps({"load_avg_1min": load, "cpus": os.cpu_count(), "rows": rows}, indent=1))
        return 0
    what = "each step's fastest of" if args.per_step_min else "all decisions of"
    extra = "".join(f", {k} {v}" for k, v in params.items() if k != "rule") + (f", fit {args.fit}" if args.fit else "")
    print(f"OnlineEms.decide (rule {args.rule}{extra}), {what} {args.repeat} closed-loop runs per cycle; "
          f"load average {load:.2f} on {os.cpu_count()} CPUs")
    print(f"{'vehicle':20s} {'cycle':14s} {'n':>6s} {'p50 us':>7s} {'p90 us':>7s} {'p99 us':>7s} {'max us':>8s}")
    for r in rows:
        print(f"{r['vehicle']:20s} {r['cycle']:14s} {r['decisions']:6d} {r['p50_us']:7.1f} {r['p90_us']:7.1f} "
              f"{r['p99_us']:7.1f} {r['max_us']:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
