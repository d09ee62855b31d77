"""``hev-ems vehicle show [V] [--json]`` and ``hev-ems vehicle export V --out DIR``."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from hev_ems_ros.core.errors import UserError

from ..core.vehicle.loader import VEHICLE_SPEC_HELP


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "vehicle", help="a vehicle's sanity figures (show) or the vehicle as YAML + CSV maps (export)",
        description="show: the figures to check first (engine peak power, min BSFC and where, machine peak power "
        "and efficiency, pack voltage range, usable energy, power limits over the SoE window, mass, ratios). "
        "export: write any vehicle, parametric ones included, as a hev-ems YAML with CSV maps that loads "
        "back to the same results.")
    actions = p.add_subparsers(dest="action", metavar="ACTION")
    show = actions.add_parser("show", help="print the vehicle's sanity figures")
    show.add_argument("vehicle", nargs="?", default=None, metavar="V",
                      help=f"{VEHICLE_SPEC_HELP} (default: default)")
    show.add_argument("--json", action="store_true", help="print the figures as JSON")
    show.set_defaults(func=run_show)
    exp = actions.add_parser("export", help="write the vehicle as a hev-ems YAML plus CSV maps")
    exp.add_argument("vehicle", metavar="V", help=VEHICLE_SPEC_HELP)
    exp.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder (created)")
    exp.add_argument("--json", action="store_true", help='print JSON: {"vehicle", "files": [...]}')
    exp.set_defaults(func=run_export)
    p.set_defaults(func=_usage)


def _usage(args: argparse.Namespace) -> int:
    raise UserError("give an action: show [V] or export V --out DIR (see hev-ems vehicle --help)")


def run_show(args: argparse.Namespace) -> int:
    from hev_ems_ros.core.vehicle import load_vehicle
    from hev_ems_ros.core.vehicle.summary import format_figures, vehicle_figures

    figures = vehicle_figures(load_vehicle(args.vehicle))
    print(json.dumps(figures, indent=2) if args.json else format_figures(figures))
    return 0


def run_export(args: argparse.Namespace) -> int:
    from hev_ems_ros.core.vehicle import load_vehicle
    from hev_ems_ros.core.vehicle.export import export_vehicle

    vehicle = load_vehicle(args.vehicle)
    paths = export_vehicle(vehicle, args.out)
    if args.json:
        print(json.dumps({"vehicle": vehicle.name, "source": vehicle.source, "files": [str(p) for p in paths]},
                         indent=2))
    else:
        for p in paths:
            print(f"wrote {p}")
        print(f"load it with --vehicle {paths[0]}")
    return 0
