"""The online EMS on the vehicle family: training or test set x cycles vs the DP (hev_ems_ros/core/ems_family.py).

    .venv/bin/python tools/ems_family_report.py [--set test|training] [--cycles report|tuning|C1,C2]
        [--param NAME=VALUE ...] [--rules analytical,map] [--cache FILE.json] [--doc FILE.md] [--json]

``--set test --cycles report`` (the defaults) is the report of docs/ONLINE_EMS.md: test vehicles x every
bundled cycle x the seeded random cycles; ``--set training --cycles tuning`` is what the defaults were
tuned on. Prints every row, then the worst case per cycle. ``--rules analytical,map``: one table per
decision rule (``--param rule=...`` for each); with ``--doc`` each goes into its own marked section,
NAME = the set, with ``_map`` appended for the map rule. docs/ONLINE_EMS.md's test-set tables:

    .venv/bin/python tools/ems_family_report.py --rules analytical,map --doc docs/ONLINE_EMS.md

``--safety``: no DP; the EMS on EVERY vehicle of the family (training and test, the default vehicle and
the Insight) x the cycles, checked against the plant's own limits (``ems_family.safety_row``: steps left
unmet beyond the trace-miss steps, steps where the SoE window limited the machine, the SoE range); prints
the rows that fail and the count.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hev_ems_ros.core import ems_family as ef  # noqa: E402
from hev_ems_ros.core.errors import UserError  # noqa: E402
from hev_ems_ros.core.online_eval import _parse_value  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", choices=("test", "training"), default="test")
    ap.add_argument("--cycles", default="report", help="report, tuning or comma-separated cycle names "
                    "(random_<seed> for a seeded random cycle)")
    ap.add_argument("--vehicles", default=None, help="only these vehicle names of the set (comma-separated)")
    ap.add_argument("--param", action="append", default=[], help="EMS parameter NAME=VALUE (repeatable)")
    ap.add_argument("--cache", type=Path, default=None, help="JSON file caching the DP/PMP references")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--doc", type=Path, default=None, help="also write the tables into this markdown file, between "
                    "the lines <!-- ems_family_report:NAME --> and <!-- /ems_family_report:NAME -->")
    ap.add_argument("--section", default=None, help="NAME of --doc's section (default: --set, + _map for rule map)")
    ap.add_argument("--safety", action="store_true", help="no DP: every family vehicle x the cycles against the "
                    "plant's limits (unmet demand beyond the trace-miss steps, SoE window)")
    ap.add_argument("--rules", default=None, help="comma-separated decision rules, one table each (analytical, map)")
    ap.add_argument("--fit", default=None, help="the convex model the EMS decides on (a `hev-ems fit --fit` name, e.g. "
                    "two_branch_offset; default: the default model); the DP references and s_ref stay the default's")
    args = ap.parse_args(argv)
    try:
        vehicles = ef.test_vehicles() if args.set == "test" else ef.training_vehicles()
        if args.vehicles:
            names = set(args.vehicles.split(","))
            vehicles = [v for v in vehicles if v.name in names]
        cycles = (ef.report_cycles() if args.cycles == "report" else list(ef.TUNING_CYCLES) if args.cycles == "tuning"
                  else [c for c in args.cycles.split(",") if c])
        params = {}
        for item in args.param:
            name, _, value = item.partition("=")
            params[name] = _parse_value(value)
        rules = [r for r in args.rules.split(",") if r] if args.rules else [None]
        bad = [r for r in rules if r not in (None, "analytical", "map")]
        if bad:
            raise UserError(f"--rules: unknown rule(s) {', '.join(bad)} (choose from analytical, map)")

        if args.safety:
            return safety(args, cycles, params)

        def progress(r):
            if not args.json:
                print(ef.format_rows([r]).splitlines()[-1], file=sys.stderr, flush=True)

        tables = []
        for rule in rules:
            p = params if rule is None else {**params, "rule": rule}
            rows = ef.table(vehicles, cycles, p, args.cache, progress, fit=args.fit)
            tables.append((rule, p, rows, ef.worst_by_cycle(rows)))
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = []
    for _rule, p, rows, worst in tables:
        text = (f"`tools/ems_family_report.py --set {args.set} --cycles {args.cycles}"
                + (f" --fit {args.fit}" if args.fit else "")
                + "".join(f" --param {k}={v}" for k, v in p.items()) + "`\n\n"
                + ef.format_rows(rows) + "\n\nWorst case per cycle:\n\n" + ef.format_worst(worst) + "\n")
        if args.doc is not None:
            name = args.section or (args.set + ("_map" if p.get("rule") == "map" else ""))
            try:
                write_section(args.doc, name, text)
            except UserError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 2
        out.append({"set": args.set, "split": ef.split(), "params": p, "fit": args.fit, "rows": rows, "worst": worst})
        if not args.json:
            print(text)
    if args.json:
        print(json.dumps(out[0] if len(out) == 1 else out, indent=1, default=float))
    return 0


def safety(args, cycles: list[str], params: dict) -> int:
    from hev_ems_ros.core.strategies.adaptive import OnlineEms

    vehicles = ef.training_vehicles() + ef.test_vehicles()
    if args.vehicles:
        names = set(args.vehicles.split(","))
        vehicles = [v for v in vehicles if v.name in names]
    rows = []
    for v in vehicles:
        ems = OnlineEms(v, "adaptive", params)
        for c in cycles:
            r = ef.safety_row(v, c, params, ems=ems)
            rows.append(r)
            if not r["ok"] and not args.json:
                print(f"{r['vehicle']} {r['cycle']}: unmet beyond the trace-miss steps {r['unmet_beyond_trace_miss']}, "
                      f"SoE-limited steps {r['soe_limit_steps']}, SoE {r['soe_min']:.3f}..{r['soe_max']:.3f} "
                      f"(window {r['soe_window'][0]:g}..{r['soe_window'][1]:g})", flush=True)
    bad = [r for r in rows if not r["ok"]]
    if args.json:
        print(json.dumps({"params": params, "rows": rows, "failing": len(bad)}, indent=1, default=float))
    else:
        unmet = sum(len(r["unmet_beyond_trace_miss"]) for r in rows)
        print(f"{len(bad)} of {len(rows)} runs fail ({unmet} steps unmet beyond the trace-miss steps, "
              f"{sum(len(r['soe_limit_steps']) for r in rows)} SoE-limited steps)")
    return 0


def write_section(path: Path, name: str, text: str) -> None:
    """Replace the text between the section's marker lines (both must be there)."""
    begin, end = f"<!-- ems_family_report:{name} -->", f"<!-- /ems_family_report:{name} -->"
    try:
        doc = path.read_text()
    except OSError as exc:
        raise UserError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if begin not in doc or end not in doc:
        raise UserError(f"{path}: needs the marker lines {begin} and {end}")
    head, rest = doc.split(begin, 1)
    _, tail = rest.split(end, 1)
    path.write_text(head + begin + "\n" + text + end + tail)


if __name__ == "__main__":
    sys.exit(main())
