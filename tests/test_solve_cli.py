"""``hev-ems solve``: JSON contract of docs/DESIGN.md, trajectory export, grid study and bad options."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from hev_ems_ros import cli
from hev_ems_ros.core.cycles import load_cycle
from hev_ems_ros.core.offline import TRAJECTORY_COLUMNS

PER_METHOD = {"fuel_g", "fuel_l_per_100km", "fuel_corrected_l_per_100km", "soe_final", "soe_min", "soe_max", "cpu_s",
              "engine_on_fraction", "feasible"}


@pytest.fixture(scope="module")
def short_cycle(tmp_path_factory):
    """The first 200 s of NEDC (with its gears) as a user CSV."""
    c = load_cycle("nedc")
    path = tmp_path_factory.mktemp("cyc") / "nedc_200.csv"
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time_s", "speed_kmh", "gear"])
        for t, v, g in zip(c.time_s[:201], c.speed_mps[:201] * 3.6, c.gear[:201]):
            w.writerow([f"{t:g}", f"{v:.6f}", int(g)])
    return path


def run_json(capsys, *args):
    assert cli.main(["solve", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_solve_all_methods_json_contract_and_export(short_cycle, tmp_path, capsys):
    data = run_json(capsys, "--cycle", str(short_cycle), "--method", "all", "--export", str(tmp_path))
    assert {"cycle", "vehicle", "engine_onoff", "distance_km"} <= set(data)
    assert data["engine_onoff"] is True and data["distance_km"] == pytest.approx(1.0146, rel=1e-3)
    assert set(data["results"]) == {"pmp", "cvx", "ecms", "dp"}
    assert data["trace_miss_steps"] == [] and data["trace_miss_energy_j"] == 0.0
    assert "optimality_warning" in data
    for name, r in data["results"].items():
        assert PER_METHOD <= set(r), name
        assert r["feasible"] is True, name
    assert "equivalence_factor" in data["results"]["pmp"]
    # DP is the reference: the others are no cheaper than it beyond the charge-correction noise
    dp = data["results"]["dp"]["fuel_corrected_l_per_100km"]
    for m in ("pmp", "cvx", "ecms"):
        assert data["results"][m]["fuel_corrected_l_per_100km"] >= dp * 0.995
        assert "gap_to_dp_pct" in data["results"][m]
    files = sorted(p.name for p in tmp_path.glob("*.csv"))
    assert files == ["nedc_200_cvx.csv", "nedc_200_dp.csv", "nedc_200_ecms.csv", "nedc_200_pmp.csv"]
    with (tmp_path / "nedc_200_dp.csv").open() as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == TRAJECTORY_COLUMNS and len(rows) == 201  # header + 200 steps
    soe = np.array([float(r[-1]) for r in rows[1:]])
    assert soe[-1] == pytest.approx(data["results"]["dp"]["soe_final"], abs=1e-7)


def test_solve_ecms_keeps_the_min_times(short_cycle, capsys):
    r = run_json(capsys, "--cycle", str(short_cycle), "--method", "ecms")["results"]["ecms"]
    assert r["min_time_violations"] == 0 and r["feasible"] is True


def test_solve_engine_always_on_and_table(short_cycle, capsys):
    data = run_json(capsys, "--cycle", str(short_cycle), "--method", "pmp,cvx", "--no-engine-onoff")
    assert data["engine_onoff"] is False
    assert all(r["engine_on_fraction"] == 1.0 for r in data["results"].values())
    assert cli.main(["solve", "--cycle", str(short_cycle), "--method", "pmp"]) == 0
    out = capsys.readouterr().out
    assert "pmp" in out and "L/100km" in out


def test_solve_grid_study(short_cycle, capsys):
    assert cli.main(["solve", "--cycle", str(short_cycle), "--grid", "100,200", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["grid_study"]
    assert [r["n_soe"] for r in rows] == [100, 200]


@pytest.mark.parametrize("args, message", [
    (["--method", "ga"], "--method"),
    (["--grid", "a,b"], "--grid"),
    (["--grid", "1"], "--grid"),
    (["--cycle", "no_such_cycle"], "no_such_cycle"),
    (["--vehicle", "no_such_vehicle"], "no_such_vehicle"),
    (["--soe0", "0.99"], "0.99"),
])
def test_solve_bad_options_exit_2_with_one_line(short_cycle, capsys, args, message):
    argv = ["solve", "--cycle", str(short_cycle), "--method", "pmp", *args]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
