"""The training / test split of the online EMS study and its row checks (hev_ems_ros/core/ems_family.py)."""
from __future__ import annotations

import numpy as np
import pytest

from hev_ems_ros.core import ems_family as ef
from hev_ems_ros.core.errors import UserError


def test_split_is_fixed_disjoint_and_inside_the_design_space():
    sp = ef.split()
    assert sp == {"training": [0, 2, 5, 7, 9, 11, 13, 15, 18, 21], "test": [1, 4, 6, 8, 10, 12, 14, 17, 19, 22]}
    assert not set(sp["training"]) & set(sp["test"])
    test = ef.test_vehicles()
    assert len(test) + len(ef.training_vehicles(with_named=False)) >= 16
    kinds = set()
    for v in test + ef.training_vehicles(with_named=False):
        kwh = v.battery.energy_j / 3.6e6
        assert 0.6 <= kwh <= 5.0
        assert 900.0 <= v.body.mass_kg <= 2000.0
        kinds.add(v.transmission.n_gears)
    assert kinds == {5, 6}


def test_engine_starts_counts_off_to_on():
    assert ef.engine_starts(np.array([True, True, False, True, False, False, True])) == 3
    assert ef.engine_starts(np.array([False, False])) == 0
    assert ef.engine_starts(np.array([], dtype=bool)) == 0


def test_report_cycles_and_names():
    names = ef.report_cycles()
    assert "nedc" in names and names[-len(ef.RANDOM_CYCLE_SEEDS):] == [f"random_{s}" for s in ef.RANDOM_CYCLE_SEEDS]
    c1, c2 = ef.cycle_by_name("random_101"), ef.cycle_by_name("random_101")
    assert np.array_equal(c1.speed_mps, c2.speed_mps)
    with pytest.raises(UserError, match="random_<integer seed>"):
        ef.cycle_by_name("random_x")


def test_table_fit_sets_the_ems_model_and_keeps_the_references(monkeypatch):
    """``--fit`` of the report tool: the EMS decides on that convex model; rows keep one reference cache."""
    from hev_ems_ros.core.vehicle import load_vehicle

    seen = []

    def fake_row(vehicle, cycle, ems_params, cache, soe0=0.5, ems=None):
        seen.append((ems.model.electric_fit, cache.path))
        return {"vehicle": vehicle.name, "cycle": cycle}

    monkeypatch.setattr(ef, "row", fake_row)
    veh = load_vehicle()
    ef.table([veh], ["nedc", "udds"], None, None, fit="two_branch_offset")
    ef.table([veh], ["nedc"], None, None)
    assert seen == [("two_branch_offset", None), ("two_branch_offset", None), ("two_branch", None)]
    with pytest.raises(UserError, match="fit must be one of"):
        ef.table([veh], ["nedc"], None, None, fit="nope")


def _row(gap, missed, error=None):
    r = {"vehicle": "v", "cycle": "c", "gap_pct": gap, "missed": missed}
    if error:
        r = {"vehicle": "v", "cycle": "c", "error": error}
    return r


def test_score_is_the_tuning_criterion():
    """met leaves min-time breaches aside, every does not; rows with an error count as runs, not as met."""
    rows = [_row(1.0, []), _row(2.0, ["min_times"]), _row(4.0, ["gap"]), _row(0.5, ["soe_final", "min_times"]),
            _row(0.0, [], error="offline reference: x")]
    s = ef.score(rows)
    assert (s["runs"], s["errors"], s["met"], s["every"], s["gap_ok"], s["soe_ok"]) == (5, 1, 2, 1, 3, 3)
    assert s["worst_gap_pct"] == 4.0 and s["mean_gap_pct"] == pytest.approx(7.5 / 4)
    better = ef.score([_row(1.0, []), _row(3.5, [])])  # 1 met, worst 3.5
    worse = ef.score([_row(1.0, []), _row(9.0, ["gap"])])  # 1 met, worst 9
    most = ef.score([_row(2.9, []), _row(2.9, [])])  # 2 met
    assert sorted([worse, better, most], key=ef.score_key) == [most, better, worse]


def test_param_search_resumes_and_parses_its_space(monkeypatch, tmp_path, capsys):
    """tools/ems_param_search.py: the defaults first, a sample already in --out is not run again, --evaluate takes
    the best samples by the criterion, and a bad --space names the parameter."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "ems_param_search", Path(__file__).resolve().parents[1] / "tools" / "ems_param_search.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    from hev_ems_ros.core.vehicle import load_vehicle

    calls = []

    def fake_row(vehicle, cycle, ems_params, cache, soe0=0.5, ems=None):
        tc = float(ems.params["governed_time_constant_s"])
        calls.append(tc)
        return {"vehicle": vehicle.name, "cycle": cycle, "gap_pct": tc / 100.0, "missed": [] if tc < 150 else ["gap"]}

    veh = load_vehicle()
    monkeypatch.setattr(tool.ef, "training_vehicles", lambda: [veh])
    monkeypatch.setattr(tool.ef, "row", fake_row)
    out = tmp_path / "s.jsonl"
    argv = ["--samples", "3", "--out", str(out), "--cycles", "nedc", "--space", "governed_time_constant_s=100,200"]
    assert tool.main(argv) == 0
    lines = out.read_text().splitlines()
    assert calls[0] == 120.0 and len(calls) == len(lines) == 3  # the defaults, then each distinct draw once
    assert tool.main(argv) == 0 and len(calls) == 3  # all in the file: nothing run again
    assert tool.main(argv + ["--seed", "2"]) == 0 and len(calls) == 3
    with out.open("a") as fh:  # a write cut off by a crash: skipped with a warning, the rest kept
        fh.write('{"set": "training", "cyc')
    capsys.readouterr()
    assert tool.main(argv) == 0 and len(calls) == 3
    assert f"{out}:4: skipped" in capsys.readouterr().err
    assert tool.main(argv[:-1] + ["governed_time_constant_s=140"]) == 0 and len(calls) == 4  # one new sample ...
    assert len(tool.read_records(out)) == 4  # ... on a line of its own after the cut one
    ev = tmp_path / "ev.jsonl"
    assert tool.main(["--evaluate", str(out), "--top", "1", "--out", str(ev), "--cycles", "udds"]) == 0
    assert calls[-1] == 100.0  # the best sample: met, then the lowest worst gap
    assert tool.main(["--out", str(out), "--space", "no_such=1,2"]) == 2
    assert "unknown EMS parameter 'no_such'" in capsys.readouterr().err
