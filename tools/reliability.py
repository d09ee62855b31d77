#!/usr/bin/env python3
"""Run the fault suite (``pytest tests/faults``) and write docs/RELIABILITY.md from its outcomes.

Usage (from the repository root)::

    .venv/bin/python tools/reliability.py                 # run all cases, write docs/RELIABILITY.md
    .venv/bin/python tools/reliability.py --json          # also print the outcomes as JSON
    .venv/bin/python tools/reliability.py --examples 2000 --out /tmp/R.md   # a long fuzzing hunt
    .venv/bin/python tools/reliability.py --out /tmp/R.md -- -k bag   # extra pytest arguments after --

Exit status: 0 when no case failed, 1 when one did (the report is written either way), 2 when
pytest could not produce a report (collection error, bad arguments: the report is left as it was).

How it works: the suite runs in a subprocess with ``HEV_EMS_FAULT_REPORT=<tmp json>``;
``tests/faults/conftest.py`` writes every test's outcome there together with the fields of its
``fault`` marker, and this script renders them as one table (case | injected fault | expected
handling | outcome | test), with the date, the command line and a summary count.

Adding a fault case
-------------------
Write an ordinary pytest test in ``tests/faults/test_fault_*.py`` (file names must stay unique
across tests/, which has no ``__init__.py``) and mark it::

    @pytest.mark.fault(case="ROS graph", fault="EMS node killed (SIGKILL) mid-run",
                       expected="sim applies the fallback split, counts it; run exits 0 with a warning")
    def test_ems_killed(...):
        ...

- ``case`` groups rows. Groups are shown in the order of ``CASE_ORDER`` below ("Input files",
  "Plant", "Recordings", "ROS graph", "ROS messages", "ROS parameters", "Long runs"), a group
  going with the first entry it starts with; any other name follows. Rows within a group keep
  the order in which pytest runs them.
- Hypothesis rows: size them with ``int(os.environ.get("HEV_EMS_FUZZ_EXAMPLES", "<default>"))``
  so that ``--examples N`` scales every row for a long hunt.
- ``fault`` says what is injected, ``expected`` the handling that the test asserts: write it so a
  reader can tell what "passed" means. The test must be able to fail when the handling is wrong.
- Parametrised cases: put the marker on each ``pytest.param(..., marks=pytest.mark.fault(...))``
  to get one row per case, or on the function for one row per parameter set (its id is shown).
- A case that needs something absent (ROS, ../shared data) calls ``pytest.skip(reason)``: the row
  shows "skipped" and the reason. A test without the marker fails on purpose.
- Keep the suite fast (it runs in ``make test``): hypothesis ``max_examples`` small, ``deadline=None``.
Then rerun this script and commit the regenerated docs/RELIABILITY.md.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SUITE = "tests/faults"
REPORT_ENV = "HEV_EMS_FAULT_REPORT"
DEFAULT_OUT = REPO / "docs" / "RELIABILITY.md"
OUTCOME_ORDER = ("passed", "failed", "skipped", "xfailed")
# Groups are shown in this order (a group goes with the first entry it starts with, e.g.
# "Recordings (ROS closed loop)" after "Recordings"); others follow in the order pytest ran them.
CASE_ORDER = ("Input files", "Plant", "Recordings", "ROS graph", "ROS messages", "ROS parameters", "Long runs")
FUZZ_ENV = "HEV_EMS_FUZZ_EXAMPLES"


def run_suite(pytest_args: list[str], examples: int | None = None) -> tuple[dict | None, int, str, float]:
    """Run the suite; (report or None, pytest exit status, its output, wall seconds)."""
    with tempfile.TemporaryDirectory(prefix="hev-ems-faults-") as tmp:
        report_path = Path(tmp) / "report.json"
        env = dict(os.environ)
        env[REPORT_ENV] = str(report_path)
        if examples is not None:
            env[FUZZ_ENV] = str(examples)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
        cmd = [sys.executable, "-m", "pytest", SUITE, "-q", "-p", "no:cacheprovider", *pytest_args]
        start = time.monotonic()
        proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
        wall = time.monotonic() - start
        report = json.loads(report_path.read_text(encoding="utf-8")) if report_path.is_file() else None
    return report, proc.returncode, proc.stdout + proc.stderr, wall


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _outcome_cell(test: dict) -> str:
    outcome = test["outcome"]
    word = {"failed": "**FAILED**"}.get(outcome, outcome)
    reason = test.get("reason") or ""
    return f"{word}: {_cell(reason)}" if reason else word


def _test_cell(nodeid: str) -> str:
    path, _, name = nodeid.partition("::")
    return f"`{Path(path).name}::{name}`" if name else f"`{nodeid}`"


def counts(tests: list[dict]) -> dict[str, int]:
    out = {k: 0 for k in OUTCOME_ORDER}
    for t in tests:
        out[t["outcome"]] = out.get(t["outcome"], 0) + 1
    return out


def summary_line(tests: list[dict]) -> str:
    c = counts(tests)
    parts = [f"{c['passed']} passed", f"{c['failed']} failed", f"{c['skipped']} skipped"]
    parts += [f"{v} {k}" for k, v in c.items() if k not in ("passed", "failed", "skipped") and v]
    return ", ".join(parts)


def _versions() -> str:
    found = [f"Python {platform.python_version()}"]
    for mod in ("numpy", "hypothesis", "mcap", "rclpy"):
        try:
            from importlib.metadata import version

            dist = {"rclpy": "ros-rclpy"}.get(mod, mod)
            found.append(f"{mod} {version(dist)}")
        except Exception:  # noqa: BLE001 (absent: say so)
            found.append(f"{mod} absent")
    return ", ".join(found)


def _commit() -> str:
    """``abc1234``, ``abc1234 with uncommitted changes``, or "" outside git."""
    try:
        def git(*args: str) -> str:
            return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=10).stdout.strip()

        head = git("rev-parse", "--short", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return ""
    return f"`{head}` with uncommitted changes" if head and dirty else (f"`{head}`" if head else "")


def render(report: dict, command: str, wall_s: float, when: dt.datetime, examples: int | None = None) -> str:
    tests = report["tests"]
    commit = _commit()
    fuzz = (f"{examples} generated inputs per hypothesis row ({FUZZ_ENV}={examples})" if examples is not None
            else "hypothesis rows at their default size (120 inputs per file-fuzzing row, 60 per plant "
            f"and recording row; `--examples N` or {FUZZ_ENV}=N for a longer hunt)")
    lines = [
        "# Reliability: faults and bad input",
        "",
        "<!-- GENERATED by tools/reliability.py from the fault suite (tests/faults); do not edit by hand. -->",
        "",
        "Each row is one test in `tests/faults/`: the fault it injects, the handling it demands, and "
        "whether the code under test gave that handling. Fuzzing rows (hypothesis) stand for many "
        "generated inputs; they pass only when every input was handled as stated.",
        "",
        f"- Generated: {when:%Y-%m-%d %H:%M} UTC" + (f", commit {commit}" if commit else ""),
        f"- Command: `{command}`, which runs `pytest {SUITE}` ({wall_s:.1f} s)",
        f"- Environment: {_versions()}; {fuzz}",
        f"- **Summary: {summary_line(tests)}** ({len(tests)} cases)",
        "",
    ]
    groups: dict[str, list[dict]] = {}
    for t in tests:
        groups.setdefault(t.get("case") or "(no case)", []).append(t)
    def rank(case: str) -> int:
        return next((i for i, p in enumerate(CASE_ORDER) if case.startswith(p)), len(CASE_ORDER))

    order = sorted(groups, key=rank)  # stable: pytest's order within one rank
    lines += ["| case | cases | outcome |", "|---|---|---|"]
    lines += [f"| {_cell(c)} | {len(groups[c])} | {summary_line(groups[c])} |" for c in order]
    lines += ["", "| case | injected fault | expected handling | outcome | test |", "|---|---|---|---|---|"]
    for case in order:
        rows = groups[case]
        for t in rows:
            lines.append(f"| {_cell(case)} | {_cell(t.get('fault', ''))} | {_cell(t.get('expected', ''))} | "
                         f"{_outcome_cell(t)} | {_test_cell(t['nodeid'])} |")
    lines += [
        "",
        "Conventions: a bad file or option ends a command with exit status 2 and one line on stderr "
        "naming the file (and the field, line or row where there is one), never a traceback; the plant "
        "never lets a NaN into its results; a recording cut short reads up to its last complete chunk.",
        "",
        "To add a case, see the docstring of `tools/reliability.py`; then regenerate this file with it.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    parser = argparse.ArgumentParser(
        prog="tools/reliability.py",
        description="Run the fault suite (pytest tests/faults) and write docs/RELIABILITY.md: one row per "
        "fault case with its expected handling and outcome. Extra pytest arguments go after '--'.")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, metavar="MD",
                        help=f"report to write (default {DEFAULT_OUT.relative_to(REPO)})")
    parser.add_argument("--examples", type=int, default=None, metavar="N",
                        help=f"inputs per hypothesis row (sets {FUZZ_ENV}; default: each row's own, sized for CI)")
    parser.add_argument("--json", action="store_true",
                        help="also print the outcomes as JSON {summary: {passed, failed, ...}, tests: [...]}")
    args = parser.parse_args(argv)

    command = " ".join(["python tools/reliability.py", *(shlex.quote(a) for a in argv),
                        *(["--", *map(shlex.quote, extra)] if extra else [])])
    when = dt.datetime.now(dt.timezone.utc)
    if args.examples is not None and args.examples < 1:
        parser.error("--examples must be >= 1")
    report, status, output, wall = run_suite(extra, args.examples)
    if report is None or not report.get("tests"):
        sys.stderr.write(output)
        print(f"reliability: pytest {SUITE} produced no report (exit {status}); {args.out} left unchanged",
              file=sys.stderr)
        return 2
    text = render(report, command, wall, when, args.examples)
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text, encoding="utf-8")
    except OSError as exc:
        print(f"reliability: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    tests = report["tests"]
    if args.json:
        print(json.dumps({"summary": counts(tests), "exitstatus": status, "wall_s": wall, "tests": tests}, indent=2))
    else:
        for t in tests:
            if t["outcome"] == "failed":
                print(f"FAILED {t['nodeid']}: {t['reason']}")
        print(f"{summary_line(tests)} ({len(tests)} cases, {wall:.1f} s); wrote {args.out}")
    failed = counts(tests)["failed"]
    return 1 if failed or status not in (0, 5) else 0


if __name__ == "__main__":
    sys.exit(main())
