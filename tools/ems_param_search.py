"""Seeded random search of the online EMS's parameters on a set of the vehicle family (hev_ems_ros/core/ems_family.py).

    .venv/bin/python tools/ems_param_search.py --samples 400 --seed 7 --out search.jsonl --cache refs.json
        [--set training|test] [--cycles tuning|report|C1,C2] [--fit NAME] [--space NAME=V1,V2,... ...]
        [--evaluate FILE.jsonl --top K] [--json]

Each sample draws one value per parameter of the search space (``SPACE`` below, or ``--space``), the other EMS
parameters at their defaults, and scores the set's runs against the DP with the tuning criterion
(``ems_family.score``: the runs meeting every target except min-time breaches, then the worst gap, then the mean
gap). The defaults are always the first sample. Every sample is appended to ``--out`` (JSON lines) as soon as it
is scored, and a sample already in the file (same set, cycles, fit and parameters) is not run again: a search that
was cut off goes on where it stopped. ``--evaluate FILE --top K`` scores the K best samples of FILE (by the
criterion) on this run's set and cycles instead of drawing new ones: tune on ``--set training --cycles tuning``
(the defaults), then check the winners on ``--set test --cycles report``. Prints the best samples; ``--json``: all
of this run's records. The DP references are computed once per (vehicle, cycle) and kept in ``--cache``.
"""
from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hev_ems_ros.core import ems_family as ef  # noqa: E402
from hev_ems_ros.core.errors import UserError  # noqa: E402
from hev_ems_ros.core.online_eval import _parse_value  # noqa: E402

# the governor's and the SoE loop's parameters, the values around each default (docs/ONLINE_EMS.md)
SPACE: dict[str, tuple[Any, ...]] = {
    "governed_time_constant_s": (80.0, 100.0, 120.0, 140.0, 160.0, 200.0),
    "start_cost_factor": (0.25, 0.35, 0.5, 0.75, 1.0),
    "stop_cost_factor": (0.5, 0.75, 1.0, 1.25),
    "braking_stop_cost_factor": (0.1, 0.25, 0.5),
    "amortised_start_factor": (0.0, 1.0, 1.5, 2.0, 3.0),
    "regen_anticipation": (0.5, 0.6, 0.65, 0.7, 0.8, 0.9),
    "expected_run_prior_s": (5.0, 10.0, 20.0),
    "governed_gain_schedule": (True, False),
    "integral_time_s": (3000.0, 10000.0, 30000.0),
    "gain_floor_rel": (0.25, 0.5, 1.0),
}


def parse_space(items: list[str]) -> dict[str, tuple[Any, ...]]:
    from hev_ems_ros.core.strategies.adaptive import PARAMETERS

    if not items:
        return dict(SPACE)
    out: dict[str, tuple[Any, ...]] = {}
    for item in items:
        name, _, values = item.partition("=")
        if name not in PARAMETERS:
            raise UserError(f"--space {item!r}: unknown EMS parameter {name!r}")
        vals = tuple(_parse_value(v) for v in values.split(",") if v)
        if not vals:
            raise UserError(f"--space {item!r}: no values (NAME=V1,V2,...)")
        out[name] = vals
    return out


def read_records(path: Path) -> list[dict[str, Any]]:
    """The scored samples of a JSON-lines file; a line that is not a record (a write cut off by a crash) is skipped
    with a warning naming the file and line, so the rest is kept."""
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict) or not {"set", "cycles", "fit", "params", "score"} <= set(rec):
                raise ValueError("not a scored sample")
        except ValueError as exc:
            print(f"warning: {path}:{n}: skipped ({exc})", file=sys.stderr)
            continue
        out.append(rec)
    return out


def params_key(params: dict[str, Any]) -> str:
    """The identity of a sample's parameters (order-free)."""
    return json.dumps(params, sort_keys=True, default=str)


def record_key(rec: dict[str, Any]) -> str:
    return json.dumps([rec["set"], rec["cycles"], rec["fit"], params_key(rec["params"])])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", choices=("test", "training"), default="training")
    ap.add_argument("--cycles", default="tuning", help="tuning, report or comma-separated cycle names")
    ap.add_argument("--fit", default=None, help="the convex model the EMS decides on (a `hev-ems fit --fit` name)")
    ap.add_argument("--samples", type=int, default=100, help="random samples after the defaults (default 100)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the draws")
    ap.add_argument("--space", action="append", default=[], help="NAME=V1,V2,... (repeatable; replaces SPACE)")
    ap.add_argument("--out", type=Path, required=True, help="JSON-lines file of the scored samples (appended)")
    ap.add_argument("--cache", type=Path, default=None, help="JSON file caching the DP/PMP references")
    ap.add_argument("--evaluate", type=Path, default=None, help="score the --top best samples of this file instead")
    ap.add_argument("--top", type=int, default=5, help="samples shown, and evaluated with --evaluate (default 5)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        space = parse_space(args.space)
        cycles = (ef.report_cycles() if args.cycles == "report" else list(ef.TUNING_CYCLES) if args.cycles == "tuning"
                  else [c for c in args.cycles.split(",") if c])
        if args.evaluate is not None:
            if not args.evaluate.is_file():
                raise UserError(f"--evaluate {args.evaluate}: no such file")
            earlier = read_records(args.evaluate)
            earlier.sort(key=lambda r: ef.score_key(r["score"]))
            samples = [r["params"] for r in earlier[:args.top]]
        else:
            rng = random.Random(args.seed)
            draws = [{}] + [{k: rng.choice(v) for k, v in space.items()} for _ in range(args.samples)]
            samples = list({params_key(d): d for d in draws}.values())  # a repeated draw once
        done = {record_key(rec): rec for rec in (read_records(args.out) if args.out.is_file() else [])}
        # a last line cut off by a crash: the first new record goes on a line of its own
        cut = args.out.is_file() and args.out.stat().st_size > 0 and not args.out.read_bytes().endswith(b"\n")
        from hev_ems_ros.core.convex_model import fit_named
        from hev_ems_ros.core.strategies.adaptive import OnlineEms

        vehicles = ef.test_vehicles() if args.set == "test" else ef.training_vehicles()
        cache = ef.ReferenceCache(args.cache)
        emss = [OnlineEms(v, "adaptive", {}, model=fit_named(v, args.fit)) for v in vehicles]
        defaults = {k: spec.default for k, spec in OnlineEms.PARAMETERS.items()}
        records = []
        for i, params in enumerate(samples):
            rec: dict[str, Any] = {"set": args.set, "cycles": args.cycles, "fit": args.fit, "params": params}
            key = record_key(rec)
            if key in done:
                records.append(done[key])
                continue
            t0 = time.perf_counter()
            for ems in emss:
                ems.set_params({**defaults, **params})
            rows = ef.rows_of(vehicles, emss, cycles, cache)
            rec.update(score=ef.score(rows), seconds=time.perf_counter() - t0,
                       rows=[{k: r.get(k) for k in ("vehicle", "cycle", "gap_pct", "soe_final", "starts", "dp_starts",
                                                    "min_time_violations", "missed", "error")} for r in rows])
            with args.out.open("a") as fh:
                fh.write(("\n" if cut else "") + json.dumps(rec, default=float) + "\n")
            cut = False
            done[key] = rec
            records.append(rec)
            s = rec["score"]
            print(f"[{i + 1}/{len(samples)}] met {s['met']}/{s['runs']} worst {s['worst_gap_pct']:+.2f} % "
                  f"mean {s['mean_gap_pct']:+.2f} % ({rec['seconds']:.1f} s) {json.dumps(params)}",
                  file=sys.stderr, flush=True)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(records, indent=1, default=float))
        return 0
    print(f"{len(records)} distinct samples on {args.set} x {args.cycles} (fit {args.fit or 'default'}); the best "
          f"{min(args.top, len(records))} by the criterion (met, worst gap, mean gap):")
    print("| met | every target | gap met | final SoE met | worst gap % | mean gap % | parameters |")
    print("|---|---|---|---|---|---|---|")
    for rec in sorted(records, key=lambda r: ef.score_key(r["score"]))[:args.top]:
        s = rec["score"]
        print(f"| {s['met']}/{s['runs']} | {s['every']} | {s['gap_ok']} | {s['soe_ok']} | {s['worst_gap_pct']:+.2f} | "
              f"{s['mean_gap_pct']:+.2f} | {', '.join(f'{k}={v}' for k, v in rec['params'].items()) or 'defaults'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
