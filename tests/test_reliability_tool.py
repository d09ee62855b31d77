"""tools/reliability.py and the fault suite's reporting hook (tests/faults/conftest.py)."""
from __future__ import annotations

import datetime as dt
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def load_tool():
    spec = importlib.util.spec_from_file_location("reliability_tool", REPO / "tools" / "reliability.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


MINI_SUITE = textwrap.dedent('''
    import pytest

    @pytest.mark.fault(case="Alpha", fault="nothing | really", expected="passes")
    def test_ok():
        pass

    @pytest.mark.fault(case="Alpha", fault="a wrong value", expected="fails")
    def test_bad():
        assert 1 == 2, "one is not two"

    @pytest.mark.fault(case="Beta", fault="needs a thing", expected="skips")
    def test_skip():
        pytest.skip("the thing is absent")

    def test_unmarked():
        pass

    @pytest.mark.parametrize("x", [pytest.param(1, marks=pytest.mark.fault(case="Beta", fault="p1", expected="e1"))])
    def test_param(x):
        pass
''')


def run_mini_suite(tmp_path: Path) -> dict:
    suite = tmp_path / "faults"
    suite.mkdir()
    shutil.copy(REPO / "tests" / "faults" / "conftest.py", suite / "conftest.py")
    (suite / "test_mini.py").write_text(MINI_SUITE)
    report = tmp_path / "report.json"
    env = dict(os.environ, HEV_EMS_FAULT_REPORT=str(report))
    proc = subprocess.run([sys.executable, "-m", "pytest", str(suite), "-q", "-p", "no:cacheprovider",
                           "--rootdir", str(tmp_path)], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    return json.loads(report.read_text())


def test_hook_records_outcomes_and_marker_fields(tmp_path):
    data = run_mini_suite(tmp_path)
    by_name = {t["nodeid"].split("::")[-1]: t for t in data["tests"]}
    assert [t["nodeid"].split("::")[-1] for t in data["tests"]] == [
        "test_ok", "test_bad", "test_skip", "test_unmarked", "test_param[1]"]
    assert by_name["test_ok"]["outcome"] == "passed" and by_name["test_ok"]["case"] == "Alpha"
    assert by_name["test_bad"]["outcome"] == "failed" and "one is not two" in by_name["test_bad"]["reason"]
    assert by_name["test_skip"]["outcome"] == "skipped" and by_name["test_skip"]["reason"] == "the thing is absent"
    # a test without the marker fails on purpose, so no case is left out of the report
    assert by_name["test_unmarked"]["outcome"] == "failed" and "pytest.mark.fault" in by_name["test_unmarked"]["reason"]
    assert by_name["test_param[1]"]["fault"] == "p1"


def test_render_table_and_summary(tmp_path):
    tool = load_tool()
    data = run_mini_suite(tmp_path)
    text = tool.render(data, "python tools/reliability.py", 1.25, dt.datetime(2030, 1, 2, 3, 4))
    assert "Generated: 2030-01-02 03:04 UTC" in text
    assert "Command: `python tools/reliability.py`" in text
    assert "**Summary: 2 passed, 2 failed, 1 skipped** (5 cases)" in text
    assert "| Alpha | nothing \\| really | passes | passed | `test_mini.py::test_ok` |" in text
    assert "| Alpha | a wrong value | fails | **FAILED**: AssertionError: one is not two" in text
    assert "| Beta | needs a thing | skips | skipped: the thing is absent |" in text
    assert "| Alpha | 2 | 1 passed, 1 failed, 0 skipped |" in text


def test_no_report_leaves_the_document_alone(tmp_path):
    tool = load_tool()
    out = tmp_path / "R.md"
    out.write_text("old")
    rc = tool.main(["--out", str(out), "--", "--collect-only"])
    assert rc == 2 and out.read_text() == "old"
