"""``hev-ems sweep`` on a LocalCluster: a 2 x 2 x 2 sweep (vehicles x cycles x methods, first 200 s of each
cycle, small DP grid), the figures equal an in-process solve, resume skips finished cases, a worker that
dies loses only its case (retried, then reported)."""
from __future__ import annotations

import json

import pytest

pytest.importorskip("distributed")
pyarrow_parquet = pytest.importorskip("pyarrow.parquet")

import cloudpickle  # noqa: E402  (a dask dependency)
import sweep_faults  # noqa: E402

from hev_ems_ros.cli import main  # noqa: E402
from hev_ems_ros.core.errors import UserError  # noqa: E402
from hev_ems_ros.core.sweep import (  # noqa: E402
    Case,
    build_cases,
    case_cycle,
    case_vehicle,
    local_cluster,
    parse_params,
    read_done,
    run_case,
    run_sweep,
)

cloudpickle.register_pickle_by_value(sweep_faults)  # the workers need not import the tests folder

SHORT = ["--param", "duration_s=200", "--param", "dp_soe_points=201"]


@pytest.fixture(scope="module")
def client():
    from distributed import Client

    cluster = local_cluster(2)
    c = Client(cluster)
    try:
        yield c
    finally:
        c.close()
        cluster.close()


def test_cluster_stays_on_localhost_without_dashboard(client):
    info = client.scheduler_info()
    assert info["address"].startswith("tcp://127.0.0.1:")
    assert len(info["workers"]) == 2 and all(a.startswith("tcp://127.0.0.1:") for a in info["workers"])
    from distributed.comm.utils import get_tcp_server_addresses

    # the scheduler's HTTP endpoint (no dashboard: bokeh routes are off) and the workers' listen on localhost
    assert {h for h, _ in get_tcp_server_addresses(client.cluster.scheduler.http_server)} == {"127.0.0.1"}

    def worker_hosts(dask_worker):
        http = getattr(dask_worker, "http_server", None)
        return sorted({h for h, _ in get_tcp_server_addresses(http)}) if http is not None else []

    assert all(h in ([], ["127.0.0.1"]) for h in client.run(worker_hosts).values())


def test_two_by_two_by_two_cli_sweep(tmp_path, capsys):
    out = tmp_path / "study"
    argv = ["sweep", "--vehicles", "default,insight", "--cycles", "nedc,udds", "--methods", "pmp,dp", *SHORT,
            "--out", str(out), "--workers", "2", "--json"]
    assert main(argv) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert len(rows) == 8 and all(r["status"] == "ok" for r in rows)
    assert {(r["vehicle"], r["cycle"], r["method"]) for r in rows} == {
        (v, c, m) for v in ("default", "insight") for c in ("nedc", "udds") for m in ("pmp", "dp")}
    for r in rows:
        assert r["fuel_g"] > 0 and r["distance_km"] > 0.5 and 0.4 < r["soe_final"] < 0.6
        assert (r["gap_to_dp_pct"] is None) == (r["method"] == "dp")
        assert r["gap_to_dp_pct"] is None or abs(r["gap_to_dp_pct"]) < 5
    # the worker's figures are exactly an in-process solve of the same case
    pmp = next(r for r in rows if (r["vehicle"], r["cycle"], r["method"]) == ("insight", "udds", "pmp"))
    case = Case("insight", "udds", "pmp", (("dp_soe_points", 201), ("duration_s", 200)))
    assert pmp["case_id"] == case.case_id
    assert run_case(case)["fuel_corrected_g"] == pytest.approx(pmp["fuel_corrected_g"], rel=1e-12)
    table = pyarrow_parquet.read_table(out / "results.parquet")
    assert table.num_rows == 8 and "gap_to_dp_pct" in table.column_names
    assert (out / "results.csv").read_text().count("\n") == 9 and (out / "summary.png").stat().st_size > 1000
    # resumable: a second run finds every case done and starts no cluster
    assert main(argv[:-1]) == 0
    text = capsys.readouterr().out
    assert "8 of 8 cases ok" in text and "gap DP %" in text
    assert len(read_done(out / "cases.jsonl")) == 8


def test_resume_runs_only_what_is_missing(client, tmp_path):
    cases = build_cases(["default"], ["nedc"], ["pmp", "cvx"], {"duration_s": [120]})
    first = run_sweep(cases[:1], tmp_path, client)
    assert first[0]["status"] == "ok"
    rows = run_sweep(cases, tmp_path, client, case_fn=sweep_faults.die_on_udds_dp)
    assert [r["status"] for r in rows] == ["ok", "ok"] and rows[0]["attempts"] == 1
    again = run_sweep(cases, tmp_path, client, case_fn=sweep_faults.must_not_run)
    assert [r["fuel_g"] for r in again] == [r["fuel_g"] for r in rows]


@pytest.mark.slow
def test_a_dying_worker_loses_only_its_case(client, tmp_path):
    cases = build_cases(["default"], ["nedc", "udds"], ["pmp", "dp"], {"duration_s": [120], "dp_soe_points": [101]})
    messages = []
    rows = run_sweep(cases, tmp_path, client, case_fn=sweep_faults.die_on_udds_dp, echo=messages.append)
    by = {(r["cycle"], r["method"]): r for r in rows}
    bad = by[("udds", "dp")]
    assert bad["status"] == "failed" and "KilledWorker" in bad["error"] and bad["attempts"] == 2
    assert all(r["status"] == "ok" for k, r in by.items() if k != ("udds", "dp")), rows
    assert by[("udds", "pmp")]["gap_to_dp_pct"] is None and by[("nedc", "pmp")]["gap_to_dp_pct"] is not None
    assert len(messages) == 1 and "udds dp" in messages[0]
    # the cluster has recovered: the next sweep runs the failed case again (and it succeeds now)
    rows = run_sweep(cases, tmp_path, client)
    assert all(r["status"] == "ok" for r in rows) and rows[-1]["attempts"] == 3


def test_online_and_vehicle_parameters(client, tmp_path):
    cases = build_cases(["default"], ["nedc"], ["online"],
                        parse_params(["ems.time_constant_s=40,400", "battery.modules_in_series=6,8",
                                      "duration_s=300"]))
    rows = run_sweep(cases, tmp_path, client)
    assert len(rows) == 4 and all(r["status"] == "ok" for r in rows), rows
    big = [r for r in rows if r["param.battery.modules_in_series"] == 8]
    assert len(big) == 2 and all(r["soe_max"] - r["soe_min"] > 0 for r in rows)
    assert all(0 < r["decide_p50_us"] <= r["decide_p99_us"] and r["s_min"] <= r["s_max"] for r in rows)
    # a bigger pack swings less in SoE for the same EMS settings
    for tau in (40, 400):
        s6, s8 = (next(r for r in rows if r["param.ems.time_constant_s"] == tau
                       and r["param.battery.modules_in_series"] == n) for n in (6, 8))
        assert s8["soe_max"] - s8["soe_min"] < s6["soe_max"] - s6["soe_min"]


def test_cli_connects_to_an_existing_scheduler(client, tmp_path, capsys):
    address = client.scheduler.address
    argv = ["sweep", "--cycles", "hwfet", "--methods", "pmp", "--param", "duration_s=100", "--out", str(tmp_path),
            "--scheduler", address, "--json"]
    assert main(argv) == 0
    (row,) = json.loads(capsys.readouterr().out)["rows"]
    assert row["status"] == "ok" and row["cycle"] == "hwfet" and row["fuel_g"] > 0
    assert len(client.scheduler_info()["workers"]) == 2  # the cluster outlives the command
    assert main(["sweep", "--out", str(tmp_path), "--scheduler", "tcp://127.0.0.1:9", "--cycles", "udds"]) == 2
    assert "cannot connect" in capsys.readouterr().err


def test_bad_options_exit_2(tmp_path, capsys):
    with pytest.raises(UserError, match="unknown nope"):
        build_cases(["default"], ["nedc"], ["nope"])
    with pytest.raises(UserError, match="--param speed: unknown"):
        parse_params(["speed=1,2"])
    with pytest.raises(UserError, match="time_constant_s"):
        parse_params(["ems.time_constant_s=0"])
    assert main(["sweep", "--vehicles", "nope", "--out", str(tmp_path)]) == 2
    assert "unknown vehicle 'nope'" in capsys.readouterr().err
    assert main(["sweep", "--out", str(tmp_path), "--workers", "0"]) == 2
    with pytest.raises(UserError, match="map files and has no field 'max_power_kw'"):
        case_vehicle("insight", {"electric_machine.max_power_kw": 20})
    assert case_vehicle("default", {"electric_machine.max_power_kw": 20}).machine.max_torque_nm(0.0) < \
        case_vehicle("default", {}).machine.max_torque_nm(0.0)
    short = case_cycle("nedc", 10.0)
    assert short.duration_s == 10.0 and short.samples == 11


def test_battery_losses_and_the_envelope_fit_as_solve_options():
    """`--param fit=envelope --param battery_losses=true,false`: each case's PMP with that Hamiltonian (run in-process:
    ``_solve`` is what a worker calls; the two differ, as ``solve --battery-losses`` does), and a value that is not a
    boolean is refused by name."""
    from hev_ems_ros.core.convex_model import fit_named
    from hev_ems_ros.core.cycles import compute_demand
    from hev_ems_ros.core.strategies.pmp import solve_pmp
    from hev_ems_ros.core.sweep import _solve

    params = parse_params(["fit=envelope", "battery_losses=true,false", "duration_s=200"])
    assert params == {"fit": ["envelope"], "battery_losses": [True, False], "duration_s": [200]}
    cases = build_cases(["default"], ["nedc"], ["pmp"], params)
    rows = {dict(c.params)["battery_losses"]: _solve(c) for c in cases}
    vehicle = case_vehicle("default", {})
    demand = compute_demand(case_cycle("nedc", 200.0), vehicle)
    for losses, row in rows.items():
        want = solve_pmp(vehicle, demand, 0.5, True, fit_named(vehicle, "envelope"), battery_losses=losses)
        assert row["equivalence_factor"] == pytest.approx(want.info["equivalence_factor"], rel=1e-9)
    assert rows[True]["equivalence_factor"] != pytest.approx(rows[False]["equivalence_factor"], rel=1e-3)
    with pytest.raises(UserError, match="battery_losses: expected true or false"):
        parse_params(["battery_losses=1"])
