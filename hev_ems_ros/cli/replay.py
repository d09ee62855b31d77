"""``hev-ems replay BAG``: feed the recorded demands to a fresh OnlineEms and compare (no ROS needed)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from .check import add_foreign_options


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay", help="replay a recording through a fresh EMS and report the largest difference",
        description="Feed every recorded demand to a new OnlineEms (the recorded strategy and parameters) in this "
        "process and compare its splits with the recorded ones. --closed-loop: the EMS drives the plant itself "
        "from the recorded initial SoE; the SoE and fuel are compared too.")
    p.add_argument("bag", type=Path, help="MCAP file or rosbag2 folder (see hev-ems check)")
    p.add_argument("--closed-loop", action="store_true", help="re-simulate on the plant (the EMS sees its own SoE)")
    p.add_argument("--json", action="store_true", help="print JSON")
    add_foreign_options(p)
    p.add_argument("--strategy", default=None, help="for bags without run information: the EMS strategy "
                   "(adaptive, fixed, plan; default adaptive)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="for bags without run information: an EMS parameter the recorded EMS ran with (repeatable)")
    p.set_defaults(func=run)


def verdict(r: dict) -> str:
    """"reproduced exactly" only when bit-identical; within 1e-9 "reproduced (largest difference X)"."""
    if r["bit_identical"]:
        return "reproduced exactly"
    if r["reproduced"]:
        return f"reproduced (largest difference {r['largest_difference']:.3g})"
    return "differences found"


def run(args: argparse.Namespace) -> int:
    from hev_ems_ros.core.replay import replay_bag

    from .run import parse_params

    r = replay_bag(args.bag, closed_loop=args.closed_loop, vehicle=args.vehicle, cycle=args.cycle, soe0=args.soe0,
                   strategy=args.strategy, params=parse_params(args.param))
    if args.json:
        print(json.dumps(r, indent=2, default=str))
        return 0
    print(f"replay of {r['bag']} ({r['cycle']}, {r['steps']} steps, strategy {r['strategy']}, "
          f"{'closed loop' if r['closed_loop'] else 'open loop'}): "
          f"{verdict(r)}")
    print(f"  largest torque difference {r['max_abs_torque_diff_nm']:.3g} N m"
          + (f" (step {r['worst_step']})" if r["worst_step"] is not None else "")
          + f", engine on/off mismatches {r['engine_on_mismatches']}, status mismatches {r['status_mismatches']}, "
          f"equivalence factor {r['equivalence_factor_max_abs_diff']:.3g}")
    if r["closed_loop"]:
        print(f"  SoE end {r['soe_final']:.5f} (recorded {r['soe_final_recorded']:.5f}), max |dSoE| "
              f"{r['soe_max_abs_diff']:.3g}, fuel {r['fuel_g']:.2f} g (recorded {r['fuel_g_recorded']:.2f} g)")
    return 0
