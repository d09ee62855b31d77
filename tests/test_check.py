"""Offline check and replay of recorded runs (no ROS needed: the committed reference bag)."""
from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from hev_ems_ros import cli
from hev_ems_ros.core.bag import BagReader
from hev_ems_ros.core.check import check_bag, load_recording
from hev_ems_ros.core.offline import TRAJECTORY_COLUMNS
from hev_ems_ros.core.replay import replay_bag

REPO = Path(__file__).resolve().parents[1]
REFERENCE = REPO / "bags" / "reference_nedc_short.mcap"
FIELDS = ("fuel_g", "fuel_l_per_100km", "fuel_corrected_l_per_100km", "soe_final", "soe_min", "soe_max", "cpu_s",
          "engine_on_fraction", "feasible")


@pytest.fixture(scope="module")
def reference():
    if not REFERENCE.is_file():
        pytest.skip(f"{REFERENCE} missing (tools/make_reference_bag.py writes it)")
    return REFERENCE


@pytest.fixture(scope="module")
def checked(reference, tmp_path_factory):
    out = tmp_path_factory.mktemp("check")
    return check_bag(reference, plot=out / "c.png", export_dir=out / "csv"), out


def test_check_reports_ems_against_the_optimum(checked):
    data, _ = checked
    assert set(data["results"]) == {"pmp", "cvx", "ecms", "dp"}
    assert data["trace_miss_steps"] == [] and data["trace_miss_energy_j"] == 0.0
    assert "optimality_warning" in data
    for key in FIELDS:
        assert key in data["ems"], key
        for r in data["results"].values():
            assert key in r, key
    assert data["cycle"] == "nedc" and data["truncation"]["complete"]
    assert data["truncation"]["steps_recorded"] == 300 and not data["truncation"]["file_truncated"]
    # the recorded run on the plant: re-simulating its commands reproduces every recorded state
    c = data["consistency"]
    # the reference bag was recorded on another machine: its floats are compared with a tolerance
    assert c["resim_soe_max_abs_diff"] < 1e-9 and abs(c["resim_fuel_diff_g"]) < 1e-9
    assert c["resim_flag_mismatches"] == 0 and c["replies_missing"] == 0
    assert c["demand_torque_max_abs_diff_nm"] < 1e-9
    # the score is that of the recorded states
    states = BagReader(REFERENCE).columns("/hev/state")
    assert data["ems"]["fuel_g"] == pytest.approx(states["fuel_total_g"][-1], rel=1e-9)
    assert data["ems"]["soe_final"] == states["soe"][-1]
    dp = data["results"]["dp"]["fuel_corrected_g"]
    assert data["gap_to_dp_pct"] == pytest.approx(100 * (data["ems"]["fuel_corrected_g"] - dp) / dp)
    assert data["gap_to_dp_pct"] > -1.0  # nothing beats DP beyond its grid tolerance
    assert data["fallback_steps"] == 0


def test_check_plot_and_export(checked):
    data, out = checked
    assert (out / "c.png").stat().st_size > 10_000
    ems_csv = out / "csv" / "nedc_ems.csv"
    assert str(ems_csv) in data["exported"]
    with ems_csv.open() as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == TRAJECTORY_COLUMNS and len(rows) == 301
    assert float(rows[-1][-1]) == pytest.approx(data["ems"]["soe_final"], abs=1e-7)


def _loads(text):
    try:
        return json.loads(text)
    except ValueError:
        return text


def _rechunked(src, dst, chunk_size=2048):
    """A copy of a recording written in small chunks (so that a cut keeps some of them)."""
    from hev_ems_ros.core.bag import BagWriter

    reader = BagReader(src)
    info = reader.run_info()
    with BagWriter(dst, chunk_size=chunk_size, flush_interval_s=None) as w:
        w.write_run_info({k: v for k, v in info.vehicle_files.items()}, info.cycle_csv, info.params,
                         cycle_name=info.cycle_name, vehicle_name=info.vehicle_name,
                         vehicle_main=info.vehicle_main, extra={k: _loads(v) for k, v in info.extra.items()})
        for m in reader.messages():
            w.write(m.topic, m.type_name, m.data, m.log_time_ns)


def test_check_of_a_bag_cut_short(reference, tmp_path):
    full = tmp_path / "full.mcap"
    _rechunked(reference, full)
    assert load_recording(full).steps == 300
    cut = tmp_path / "cut.mcap"
    data = full.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    rec = load_recording(cut)
    assert rec.truncated_file and 0 < rec.steps < 300
    assert rec.demand.steps == rec.steps
    result = check_bag(cut, methods=("pmp",))
    t = result["truncation"]
    assert t["file_truncated"] and not t["complete"] and t["steps_recorded"] == rec.steps
    assert t["steps_planned"] == 300
    assert result["consistency"]["resim_soe_max_abs_diff"] < 1e-9


def test_replay_reproduces_the_recorded_commands(reference):
    r = replay_bag(reference)
    assert r["compared_steps"] == 300
    # recorded on another machine: another CPU / libm may differ in the last bits (seen: 2.3e-13 N m)
    assert r["max_abs_torque_diff_nm"] <= 1e-9 and r["engine_on_mismatches"] == 0, r
    assert r["reproduced"] and r["bit_identical"] == (r["max_abs_torque_diff_nm"] == 0.0)
    closed = replay_bag(reference, closed_loop=True)
    assert closed["soe_max_abs_diff"] <= 1e-9 and abs(closed["fuel_diff_g"]) < 1e-9 and closed["reproduced"]


def test_replay_notices_a_different_strategy(reference, tmp_path):
    from hev_ems_ros.core.strategies.adaptive import OnlineEms

    class Stiffer(OnlineEms):
        def __init__(self, vehicle, mode="adaptive", params=None, plan=None):
            super().__init__(vehicle, mode, {**(params or {}), "governed_time_constant_s": 20.0}, plan)

    r = replay_bag(reference, core_factory=Stiffer)
    assert not r["reproduced"] and r["max_abs_torque_diff_nm"] > 1e-3 and r["worst_step"] is not None


def test_check_and_replay_commands(reference, tmp_path, capsys):
    assert cli.main(["check", str(reference), "--json", "--method", "pmp"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert "ems" in data and "pmp" in data["results"] and "dp" not in data["results"]
    assert cli.main(["replay", str(reference)]) == 0
    out = capsys.readouterr().out
    assert ("reproduced exactly" in out) == replay_bag(reference)["bit_identical"]
    assert "reproduced exactly" in out or "reproduced (largest difference " in out
    assert cli.main(["replay", str(reference), "--json", "--closed-loop"]) == 0
    assert json.loads(capsys.readouterr().out)["closed_loop"] is True


def test_replay_verdict_says_exactly_only_when_bit_identical():
    from hev_ems_ros.cli.replay import verdict

    base = {"reproduced": True, "bit_identical": True, "largest_difference": 0.0}
    assert verdict(base) == "reproduced exactly"
    assert verdict({**base, "bit_identical": False, "largest_difference": 2.27e-13}) == \
        "reproduced (largest difference 2.27e-13)"
    assert verdict({**base, "reproduced": False, "bit_identical": False}) == "differences found"


def test_check_of_a_file_that_is_not_a_recording(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    assert cli.main(["check", str(junk)]) == 2
    err = capsys.readouterr().err
    assert "junk.mcap" in err and "Traceback" not in err
    other = REPO.parent / "shared" / "bags" / "talker.mcap"
    if other.is_file():  # a rosbag2 recording of something else: it says which topics it has instead
        shutil.copy(other, tmp_path / "talker.mcap")
        assert cli.main(["check", str(tmp_path / "talker.mcap")]) == 2
        err = capsys.readouterr().err
        assert "has no /hev/demand topic" in err and "/topic (std_msgs/msg/String)" in err


def test_applied_controls_use_the_state_on_fallback_steps(reference):
    from hev_ems_ros.core.check import applied_controls
    from hev_ems_ros.core.plant import FALLBACK

    rec = load_recording(reference)
    rec.states["flags"] = rec.states["flags"].copy()
    rec.states["flags"][5] |= FALLBACK
    rec.commands["motor_torque_nm"] = rec.commands["motor_torque_nm"].copy()
    rec.commands["motor_torque_nm"][5] = 1e6  # what the EMS said; the sim applied the fallback
    controls = applied_controls(rec)
    assert controls.motor_torque_nm[5] == rec.states["motor_torque_nm"][5]
    assert np.array_equal(controls.motor_torque_nm[6:], rec.commands["motor_torque_nm"][6:])


def test_check_uses_only_the_replies_with_the_runs_id(reference, tmp_path):
    """The recorder records every TorqueSplit on the topic, foreign ones too: `check` takes only those
    that echo the run id of the run's demands (here: a wrong-run-id copy, all-electric, recorded
    before each genuine reply)."""
    rclpy_serialization = pytest.importorskip("rclpy.serialization")
    msgs = pytest.importorskip("hev_ems_msgs.msg")
    from hev_ems_ros.core.bag import BagWriter, RunSummary

    reader = BagReader(reference)
    info = reader.run_info()
    run_id = int(reader.columns("/hev/demand")["run_id"][0])
    assert run_id != 0
    bag = tmp_path / "with_rogue.mcap"
    with BagWriter(bag) as w:
        w.write_run_info(info.vehicle_files, info.cycle_csv, info.params, cycle_name=info.cycle_name,
                         vehicle_name=info.vehicle_name, vehicle_main=info.vehicle_main,
                         extra={k: _loads(v) for k, v in info.extra.items()})
        for m in reader.messages():
            if m.topic == "/hev/torque_split":
                rogue = msgs.TorqueSplit(step=m.msg.step, engine_on=False, motor_torque_nm=1.0,
                                         brake_torque_nm=0.0, run_id=(run_id + 1) % 2**64)
                w.write(m.topic, m.type_name, rclpy_serialization.serialize_message(rogue), m.log_time_ns - 1)
            w.write(m.topic, m.type_name, m.data, m.log_time_ns)
        w.write_summary(RunSummary(bag_path=bag, summary={"steps": 300, "foreign_replies": 300}))
    got = check_bag(bag, methods=("pmp",))
    want = check_bag(reference, methods=("pmp",))
    assert got["consistency"]["replies_missing"] == 0
    assert got["consistency"]["resim_soe_max_abs_diff"] == pytest.approx(
        want["consistency"]["resim_soe_max_abs_diff"], abs=1e-12)
    assert got["ems"]["fuel_g"] == pytest.approx(want["ems"]["fuel_g"], abs=1e-9)
    assert got["foreign_replies"] == 300 and want["foreign_replies"] == 0
    rec = load_recording(bag)
    assert np.array_equal(rec.commands["motor_torque_nm"], load_recording(reference).commands["motor_torque_nm"])


def test_check_against_the_envelope_model_with_the_battery_losses(reference, capsys):
    """`hev-ems check --fit envelope --battery-losses`: the offline PMP and cvx on that model and Hamiltonian (the
    JSON names them), the same DP, and the EMS scored with the s_ref of that run."""
    from hev_ems_ros.cli import main

    assert main(["check", str(reference), "--method", "pmp,cvx,dp", "--fit", "envelope", "--battery-losses",
                 "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["convex_model"] == {"fuel_fit": "envelope", "electric_fit": "two_branch_offset"}
    assert data["results"]["pmp"]["info"]["variant"] == "battery_losses"
    assert {"pmp", "cvx", "dp"} <= set(data["results"]) and data["gap_to_dp_pct"] is not None
    default = check_bag(reference, methods=("pmp", "cvx", "dp"))
    assert default["convex_model"]["fuel_fit"] == "two_branch"
    dp, dp_default = data["results"]["dp"]["fuel_g"], default["results"]["dp"]["fuel_g"]
    assert dp == pytest.approx(dp_default, rel=1e-9)  # the DP does not depend on the convex model
