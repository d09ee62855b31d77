"""``hev-ems solve``: the offline optimum of one cycle (PMP, convex program, DP), scored on the plant."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hev_ems_ros.core.convex_model import FITS
from hev_ems_ros.core.errors import UserError
from hev_ems_ros.core.offline import METHODS, export, solve_offline

from ..core.vehicle.loader import VEHICLE_SPEC_HELP


def add_model_options(p: argparse.ArgumentParser) -> None:
    """``--fit`` and ``--battery-losses``: the convex model and Hamiltonian of the offline PMP / cvx (solve, check)."""
    p.add_argument("--fit", choices=FITS, default=None,
                   help="convex model of PMP and cvx: two_branch (default, max of two quadratics), quadratic "
                   "(the paper's Eq. 25-26) or two_branch_offset (two_branch fuel; electric branches with a shared "
                   "offset and P_e(0) = 0 exactly, T_e = 0 a candidate of its own; measured, not the default) or "
                   "envelope (the fuel map's lower convex envelope per speed with the two_branch_offset electric "
                   "fit; with --battery-losses within 0.11 %% of the start-aware DP on the bundled cycles, "
                   "docs/CONVEX_MODEL_GAP.md)")
    p.add_argument("--battery-losses", action="store_true",
                   help="PMP minimises the Hamiltonian with the battery losses included (a few Newton steps per "
                   "step) instead of the paper's lossless closed form; s_ref stays the lossless factor")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "solve", help="offline optimum of a cycle: pmp, cvx, ecms, dp or all",
        description="Solve the energy management of one cycle offline and score each method on the original "
        "plant: fuel (g, L/100 km, charge-corrected), SoE, CPU time. With on/off, cvx uses PMP's on/off "
        "sequence (the paper's PMP/CVX); ecms minimises the Hamiltonian on the original maps (a bound for the DP).")
    p.add_argument("--cycle", default="nedc", help="bundled cycle name or CSV file (default: nedc)")
    p.add_argument("--vehicle", default=None, help=f"{VEHICLE_SPEC_HELP} (default: default)")
    p.add_argument("--method", default="all", help="pmp, cvx, ecms, dp, all, or a comma list (default: all)")
    p.add_argument("--no-engine-onoff", action="store_true", help="engine always on (the paper's case 1)")
    p.add_argument("--soe0", type=float, default=0.5, help="initial SoE, also the final target (default 0.5)")
    p.add_argument("--dp-soe-points", type=int, default=None, help="DP SoE grid size (default: the DP's own)")
    p.add_argument("--grid", default=None, metavar="N,N,...",
                   help="DP grid-convergence study over these SoE grid sizes, e.g. 500,1000,2000,4000")
    add_model_options(p)
    p.add_argument("--no-start-cost", action="store_true",
                   help="engine starts cost nothing and no min on/off times (the vehicle as with start: none; "
                   "the paper's setting)")
    p.add_argument("--json", action="store_true", help="print JSON (the contract of docs/DESIGN.md)")
    p.add_argument("--export", type=Path, default=None, metavar="DIR", help="write one trajectory CSV per method")
    p.set_defaults(func=run)


def parse_methods(text: str) -> tuple[str, ...]:
    if text == "all":
        return METHODS
    methods = tuple(m.strip() for m in text.split(",") if m.strip())
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise UserError(f"--method: unknown {', '.join(bad) or 'empty'}; choose from {', '.join(METHODS)} or all")
    return methods


def parse_grid(text: str) -> list[int]:
    try:
        grid = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--grid: expected whole numbers separated by commas, got {text!r}") from None
    if not grid or any(g < 3 for g in grid):
        raise UserError("--grid: each SoE grid size must be >= 3")
    return grid


def print_table(result: dict, out=None) -> None:
    out = out or sys.stdout  # looked up at call time (pytest swaps it)
    s_ref = result["s_ref"]
    print(f"cycle {result['cycle']}, vehicle {result['vehicle']}, {result['distance_km']:.3f} km, engine "
          f"{'on/off' if result['engine_onoff'] else 'always on'}, SoE0 {result['soe_initial']:.3f}, "
          f"s_ref {'-' if s_ref is None else f'{s_ref:.4f}'}, {start_model_text(result.get('start_model'))}", file=out)
    print(f"{'method':8s} {'fuel g':>9s} {'L/100km':>8s} {'corr.':>8s} {'gap DP %':>8s} {'SoE end':>8s} "
          f"{'SoE min':>8s} {'SoE max':>8s} {'on %':>6s} {'starts':>6s} {'CPU s':>8s} {'feasible':>8s}", file=out)
    for name, r in result["results"].items():
        if "error" in r:
            print(f"{name:8s} failed: {r['error']}", file=out)
            continue
        gap = r.get("gap_to_dp_pct")
        gap_s = f"{gap:8.3f}" if gap is not None else f"{'-':>8s}"
        print(f"{name:8s} {r['fuel_g']:9.2f} {r['fuel_l_per_100km']:8.3f} {r['fuel_corrected_l_per_100km']:8.3f} "
              f"{gap_s} {r['soe_final']:8.4f} {r['soe_min']:8.4f} {r['soe_max']:8.4f} "
              f"{100 * r['engine_on_fraction']:6.1f} {r.get('engine_starts', 0):6d} {r['cpu_s']:8.4f} "
              f"{str(r['feasible']):>8s}", file=out)
    print_offline_notes(result, out)


def start_model_text(start: dict | None) -> str:
    """One line about the start model of a result (``start_model`` of the JSON)."""
    if not start:
        return "no start cost"
    return (f"start {start['fuel_g']:.3g} g + {start['electric_energy_j']:.0f} J, min on/off "
            f"{start['min_on_s']:g}/{start['min_off_s']:g} s")


def print_offline_notes(result: dict, out=None) -> None:
    """Trace-miss steps, notes and the optimality warning of a solve / check result."""
    out = out or sys.stdout
    if result.get("trace_miss_steps"):
        ranges = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in result["trace_miss_steps"][:10])
        more = len(result["trace_miss_steps"]) - 10
        print(f"trace miss: {result['trace_miss_step_count']} steps ask for more than engine + machine + battery "
              f"can give ({ranges}{f', ... {more} more ranges' if more > 0 else ''}), at least "
              f"{result['trace_miss_energy_j'] / 1000.0:.1f} kJ missing at the wheel; every method gives the most "
              f"it can there (its unmet steps count only the others)", file=out)
    for note in result.get("notes", []):
        print(f"note: {note}", file=out)
    if result.get("optimality_warning"):
        print(f"WARNING: {result['optimality_warning']}", file=out)


def run(args: argparse.Namespace) -> int:
    from hev_ems_ros.core.cycles import compute_demand, load_cycle
    from hev_ems_ros.core.vehicle import load_vehicle

    methods = parse_methods(args.method)
    vehicle = load_vehicle(args.vehicle)
    if args.no_start_cost:
        vehicle = vehicle.without_start_cost()
    cycle = load_cycle(args.cycle)
    demand = compute_demand(cycle, vehicle)
    if args.grid:
        from hev_ems_ros.core.progress import want_progress
        from hev_ems_ros.core.strategies.dp import grid_study

        rows = grid_study(vehicle, demand, grids=tuple(parse_grid(args.grid)), soe0=args.soe0,
                          engine_onoff=not args.no_engine_onoff, progress=want_progress(args.json))
        if args.json:
            print(json.dumps({"cycle": cycle.name, "vehicle": vehicle.name, "grid_study": rows}, indent=2))
        else:
            print(f"DP grid study, cycle {cycle.name}, vehicle {vehicle.name}")
            for row in rows:
                print("  " + ", ".join(f"{k} {v:.6g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()))
        return 0
    dp_options = {"n_soe": args.dp_soe_points} if args.dp_soe_points else None
    model = None
    if args.fit:
        from hev_ems_ros.core.convex_model import fit_named

        model = fit_named(vehicle, args.fit)
    result = solve_offline(vehicle, demand, methods, engine_onoff=not args.no_engine_onoff, soe0=args.soe0,
                           dp_options=dp_options, model=model, progress=None if not args.json else False,
                           pmp_battery_losses=args.battery_losses)
    data = result.to_dict()
    if args.export:
        data["exported"] = [str(p) for p in export(result, args.export)]
    if args.json:
        print(json.dumps(data, indent=2, default=float))
    else:
        print_table(data)
        for p in data.get("exported", []):
            print(f"wrote {p}")
    return 0
