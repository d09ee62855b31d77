"""``hev-ems sweep``: vehicles x cycles x methods x parameter sets on Dask (``core/sweep.py``)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hev_ems_ros.core.errors import UserError

TABLE = (  # (header, key, format)
    ("vehicle", "vehicle", "{}"), ("cycle", "cycle", "{}"), ("method", "method", "{}"), ("params", "params", "{}"),
    ("L/100km", "fuel_l_per_100km", "{:.3f}"), ("corr.", "fuel_corrected_l_per_100km", "{:.3f}"),
    ("gap DP %", "gap_to_dp_pct", "{:+.3f}"), ("SoE end", "soe_final", "{:.4f}"), ("SoE min", "soe_min", "{:.4f}"),
    ("SoE max", "soe_max", "{:.4f}"), ("on %", "engine_on_fraction", "{:.1%}"), ("CPU s", "cpu_s", "{:.3f}"),
    ("feasible", "feasible", "{}"), ("status", "status", "{}"),
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep", help="vehicles x cycles x methods x parameters on Dask: CSV, Parquet, summary plot",
        description="Run every combination of vehicles, cycles, methods and --param values as one case each on a "
        "dask.distributed cluster (default: a LocalCluster on 127.0.0.1, one worker process per core, no "
        "dashboard). Finished cases are kept in DIR/cases.jsonl: running the same sweep again skips them. "
        "Writes DIR/results.csv, DIR/results.parquet and DIR/summary.png. Exit status 1 when a case failed.")
    p.add_argument("--vehicles", default="default",
                   help="comma list of built-in names, family:SEED:INDEX or YAML files (default: default)")
    p.add_argument("--cycles", default="nedc", help="comma list of bundled cycle names or CSV files (default: nedc)")
    p.add_argument("--methods", default="pmp,cvx,dp", help="comma list of pmp, cvx, dp, ecms (when available), online")
    p.add_argument("--param", action="append", default=[], metavar="NAME=V1,V2",
                   help="a swept parameter (repeatable): section.key (vehicle field), ems.NAME (online EMS), "
                   "soe0, engine_onoff, dp_soe_points, fit, duration_s")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="results folder (resumable)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="connect to this dask scheduler (e.g. tcp://10.0.0.5:8786) instead of starting a LocalCluster")
    p.add_argument("--workers", type=int, default=None, help="LocalCluster worker processes (default: one per core)")
    p.add_argument("--json", action="store_true", help='print JSON {"rows": [...]}, one row per case')
    p.set_defaults(func=run)


def _split(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def _cell(fmt: str, value) -> str:
    if value is None:
        return "-"
    try:
        return fmt.format(value)
    except (ValueError, TypeError):
        return str(value)


def print_table(rows: list[dict], out=None) -> None:
    out = out or sys.stdout
    table = [[h for h, _, _ in TABLE]] + [[_cell(f, r.get(k)) for _, k, f in TABLE] for r in rows]
    widths = [max(len(line[i]) for line in table) for i in range(len(TABLE))]
    for line in table:
        print("  ".join(c.ljust(w) if i < 4 else c.rjust(w) for i, (c, w) in enumerate(zip(line, widths))).rstrip(),
              file=out)


def run(args: argparse.Namespace) -> int:
    from hev_ems_ros.core.progress import want_progress
    from hev_ems_ros.core.sweep import build_cases, local_cluster, parse_params, pending, run_sweep, write_results

    if args.workers is not None and args.workers < 1:
        raise UserError("--workers must be >= 1")
    if args.scheduler and args.workers:
        raise UserError("--workers applies to the LocalCluster; with --scheduler the cluster has its own workers")
    cases = build_cases(_split(args.vehicles), _split(args.cycles), _split(args.methods), parse_params(args.param))
    _check_inputs(cases)
    from distributed import Client

    cluster = client = None
    try:
        if not pending(cases, args.out):
            pass  # every case already done: no cluster needed
        elif args.scheduler:
            try:
                client = Client(args.scheduler, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise UserError(f"--scheduler {args.scheduler}: cannot connect ({exc})") from None
        else:
            cluster = local_cluster(args.workers)
            client = Client(cluster)
        echo = None if args.json else (lambda msg: print(msg, file=sys.stderr))
        rows = run_sweep(cases, args.out, client, progress=want_progress(args.json), echo=echo)
        if client is not None:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()
    paths = write_results(rows, args.out)
    failed = [r for r in rows if r["status"] != "ok"]
    if args.json:
        print(json.dumps({"rows": rows}, indent=1, default=float))
    else:
        print_table(rows)
        for r in failed:
            print(f"FAILED {r['vehicle']} {r['cycle']} {r['method']} {r['params']} after {r.get('attempts')} "
                  f"attempt(s): {r['error']}")
        print(f"{len(rows) - len(failed)} of {len(rows)} cases ok; wrote " + ", ".join(str(p) for p in paths))
    return 1 if failed else 0


def _check_inputs(cases) -> None:
    """Fail fast (exit 2) on a vehicle or cycle that does not load, before starting a cluster."""
    from hev_ems_ros.core.cycles import load_cycle
    from hev_ems_ros.core.vehicle import load_vehicle

    for v in dict.fromkeys(c.vehicle for c in cases):
        load_vehicle(v)
    for c in dict.fromkeys(c.cycle for c in cases):
        load_cycle(c)
