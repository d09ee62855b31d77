"""The fault suite's plumbing: the ``fault`` marker and the outcome report.

Every test under ``tests/faults`` carries ``@pytest.mark.fault(case=..., fault=..., expected=...)``
(a test without one fails, so the report never misses a row). When the environment variable
``HEV_EMS_FAULT_REPORT`` names a file, the outcome of every test (with its marker's fields) is
written there as JSON at the end of the session; ``tools/reliability.py`` turns that file into
docs/RELIABILITY.md. Without the variable the suite runs as ordinary tests (``make test``).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

REPORT_ENV = "HEV_EMS_FAULT_REPORT"
FIELDS = ("case", "fault", "expected")
REASON_CHARS = 300

_results: dict[str, dict] = {}
_order: list[str] = []


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "fault(case, fault, expected): a fault-injection case for docs/RELIABILITY.md "
        "(case = the group, fault = what is injected, expected = the handling the test demands)",
    )


def _marker_fields(item: pytest.Item) -> dict[str, str] | None:
    marker = item.get_closest_marker("fault")
    if marker is None:
        return None
    return {k: str(marker.kwargs.get(k, "")) for k in FIELDS}


def pytest_runtest_setup(item: pytest.Item) -> None:
    fields = _marker_fields(item)
    if fields is None or not all(fields.values()):
        pytest.fail(f"{item.nodeid}: every test in tests/faults needs "
                    "@pytest.mark.fault(case=..., fault=..., expected=...)", pytrace=False)


def _reason(report: pytest.TestReport, call: pytest.CallInfo) -> str:
    """One line: the skip reason, or the failure's exception line."""
    if report.skipped and isinstance(report.longrepr, tuple):
        text = str(report.longrepr[2])
        return text.removeprefix("Skipped: ")
    if call.excinfo is not None:
        text = call.excinfo.exconly()
    else:
        text = str(report.longrepr or "")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    line = " / ".join(lines[:3])
    return line if len(line) <= REASON_CHARS else line[: REASON_CHARS - 3] + "..."


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    outcome = yield
    report: pytest.TestReport = outcome.get_result()
    nodeid = item.nodeid
    entry = _results.get(nodeid)
    if entry is None:
        entry = {"nodeid": nodeid, **(_marker_fields(item) or dict.fromkeys(FIELDS, "")),
                 "outcome": "passed", "reason": "", "duration_s": 0.0}
        _results[nodeid] = entry
        _order.append(nodeid)
    entry["duration_s"] += float(report.duration)
    if entry["outcome"] in ("failed", "skipped"):
        return  # the first problem (setup error, skip) stands
    wasxfail = getattr(report, "wasxfail", None)
    if report.skipped and wasxfail is not None:
        entry["outcome"], entry["reason"] = "xfailed", str(wasxfail)
    elif report.skipped:
        entry["outcome"], entry["reason"] = "skipped", _reason(report, call)
    elif report.failed:
        entry["outcome"] = "failed"
        entry["reason"] = ("error in " + report.when + ": " if report.when != "call" else "") + _reason(report, call)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    target = os.environ.get(REPORT_ENV)
    if not target:
        return
    data = {
        "format": "hev-ems/fault-report-1",
        "finished_unix": time.time(),
        "exitstatus": int(exitstatus),
        "tests": [_results[n] for n in _order],
    }
    Path(target).write_text(json.dumps(data, indent=1), encoding="utf-8")
