"""``hev-ems check BAG``: a recorded run against the offline optimum (PMP, convex, DP); no ROS needed."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from .solve import add_model_options, parse_methods


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check", help="check a recorded run against the offline optimum (needs only the bag)",
        description="Rebuild vehicle and cycle from the bag, score the recorded run on the plant (and re-simulate "
        "its commands to confirm), solve the same demand offline with PMP, convex, ECMS and DP, and report the "
        "EMS's gap to DP in charge-corrected fuel.")
    p.add_argument("bag", type=Path, help="MCAP file or rosbag2 folder (ros2 bag record): hev-ems run's, or any "
                   "with /hev/demand and /hev/state or /hev/torque_split")
    p.add_argument("--method", default="all", help="offline methods: pmp, cvx, ecms, dp, all or a comma list")
    add_model_options(p)
    p.add_argument("--no-start-cost", action="store_true",
                   help="score the run and solve the optimum with engine starts free and no min times "
                   "(the paper's setting)")
    p.add_argument("--json", action="store_true",
                   help="print JSON (docs/DESIGN.md: solve's fields + ems, gap_to_dp_pct)")
    p.add_argument("--plot", type=Path, default=None, metavar="PNG", help="SoE and engine state: EMS vs DP vs PMP")
    p.add_argument("--export", type=Path, default=None, metavar="DIR", help="trajectory CSVs: EMS and each method")
    add_foreign_options(p)
    p.set_defaults(func=run)


def add_foreign_options(p: argparse.ArgumentParser) -> None:
    """--vehicle/--cycle/--soe0: for bags without hev-ems run information (also used by replay)."""
    g = p.add_argument_group("bags without hev-ems run information (ros2 bag record, other simulators)")
    g.add_argument("--vehicle", default=None, metavar="V",
                   help="the vehicle it was recorded with: built-in name or YAML file (required for such bags)")
    g.add_argument("--cycle", default=None, metavar="C", help="the cycle driven (name, length and a demand "
                   "comparison; the optimum always solves the recorded demand)")
    g.add_argument("--soe0", type=float, default=None, help="initial SoE (default: that of the first recorded demand)")


def run(args: argparse.Namespace) -> int:
    from hev_ems_ros.core.check import check_bag

    from .run import print_check

    methods = parse_methods(args.method)
    if "pmp" not in methods:
        methods = ("pmp", *methods)  # s_ref comes from PMP; its row is cheap
    data = check_bag(args.bag, methods=methods, plot=args.plot, export_dir=args.export, vehicle=args.vehicle,
                     cycle=args.cycle, soe0=args.soe0, start_cost=not args.no_start_cost, fit=args.fit,
                     battery_losses=args.battery_losses)
    if args.json:
        print(json.dumps(data, indent=2, default=str))
    else:
        print_check(data)
        if data.get("plot"):
            print(f"wrote {data['plot']}")
        for p in data.get("exported", []):
            print(f"wrote {p}")
    return 0
