#!/usr/bin/env python3
"""DP vs min(PMP, cvx, ECMS) on the seeded vehicle family (tests/test_family.py's slow part), as a table.

    .venv/bin/python tools/family_check.py [--n 20] [--seed 2026] [--cycles all|bundled|random]

Per (vehicle, cycle): corrected fuel gap of each method to the DP (%), the DP's margin
100 (DP - min(others)) / DP (negative: the DP is best), trace-miss steps, optimality_warning.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hev_ems_ros.core.cycles import bundled_cycle_names, compute_demand, load_cycle  # noqa: E402
from hev_ems_ros.core.offline import solve_offline  # noqa: E402
from hev_ems_ros.core.random_cycles import RandomCycleSpec, random_cycle  # noqa: E402
from hev_ems_ros.core.vehicle.family import vehicle_family  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--cycles", choices=("all", "bundled", "random", "test"), default="test",
                    help="test: the slow test's pairs (even vehicles a bundled cycle, odd ones a random one); "
                    "all: every bundled cycle and the random one")
    args = ap.parse_args()
    names = bundled_cycle_names()
    worst = None
    print("| vehicle | cycle | PMP gap % | cvx gap % | ECMS gap % | DP - min(others) % | trace-miss steps | warning |")
    print("|---|---|---|---|---|---|---|---|")
    for i, veh in enumerate(vehicle_family(args.n, args.seed)):
        rand = random_cycle(100 + i, RandomCycleSpec(duration_s=500))
        if args.cycles == "test":
            cycles = [load_cycle(names[(i // 2) % len(names)]) if i % 2 == 0 else rand]
        elif args.cycles == "bundled":
            cycles = [load_cycle(n) for n in names]
        elif args.cycles == "random":
            cycles = [rand]
        else:
            cycles = [load_cycle(n) for n in names] + [rand]
        for cyc in cycles:
            run = solve_offline(veh, compute_demand(cyc, veh), progress=False)
            d = run.to_dict()
            gaps = {m: run.gap_to_dp_pct(m) for m in ("pmp", "cvx", "ecms")}
            ok = [m for m in gaps if gaps[m] is not None and run.runs[m].feasible]
            margin = -min(gaps[m] for m in ok) / (1 + min(gaps[m] for m in ok) / 100) if ok and "dp" in run.runs \
                else float("nan")
            worst = margin if worst is None or margin > worst else worst
            fmt = lambda g: "failed" if g is None else f"{g:+.3f}"  # noqa: E731
            print(f"| {veh.name} | {cyc.name} | {fmt(gaps['pmp'])} | {fmt(gaps['cvx'])} | {fmt(gaps['ecms'])} | "
                  f"{margin:+.4f} | {d['trace_miss_step_count']} | {d['optimality_warning'] or '-'} |", flush=True)
    print(f"\nlargest DP - min(others): {worst:+.4f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
