"""check / replay of bags hev-ems did not record: rosbag2 folders (splits, missing or cut splits), bags
without our run information (--vehicle/--cycle/--soe0), other message definitions, model agreement."""
from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from foreign_bags import definition_with, split_copy, write_loop_bag

from hev_ems_ros import cli
from hev_ems_ros.core import topics
from hev_ems_ros.core.bag import BagReader
from hev_ems_ros.core.bag_folder import BagFolder, open_bag
from hev_ems_ros.core.check import check_bag, load_recording
from hev_ems_ros.core.errors import UserError

REPO = Path(__file__).resolve().parents[1]
REFERENCE = REPO / "bags" / "reference_nedc_short.mcap"
STEPS = 120  # synthetic loops: enough of NEDC's first hill


@pytest.fixture(scope="module")
def reference():
    if not REFERENCE.is_file():
        pytest.skip(f"{REFERENCE} missing (tools/make_reference_bag.py writes it)")
    return REFERENCE


@pytest.fixture(scope="module")
def stripped(reference, tmp_path_factory):
    """The reference run as `ros2 bag record` would leave it: two splits, no hev-ems run information."""
    folder = tmp_path_factory.mktemp("foreign") / "run"
    paths = split_copy(reference, folder, 2)
    assert len(paths) == 2
    return folder


def _heavy(vehicle, factor=1.1):
    return dataclasses.replace(vehicle, body=dataclasses.replace(vehicle.body, mass_kg=factor * vehicle.body.mass_kg))


# ---------------------------------------------------------------------------------------------
# folders and splits
# ---------------------------------------------------------------------------------------------


def test_split_stripped_copy_gives_the_same_gap_to_dp(reference, stripped):
    """The issue's 'done when': the same run, checked from a stripped split folder and from our own bag."""
    original = check_bag(reference)
    copy = check_bag(stripped, vehicle="default")
    assert copy["source"]["kind"] == "rosbag2 folder" and copy["source"]["run_info"] is False
    assert [s["status"] for s in copy["source"]["splits"]] == ["ok", "ok"]
    assert all(s["message_count"] > 0 for s in copy["source"]["splits"])
    assert copy["truncation"]["steps_recorded"] == original["truncation"]["steps_recorded"] == 300
    assert copy["gap_to_dp_pct"] == pytest.approx(original["gap_to_dp_pct"], abs=0.05)
    assert copy["ems"]["fuel_g"] == pytest.approx(original["ems"]["fuel_g"], rel=1e-12)
    for m in ("pmp", "cvx", "dp"):
        assert copy["results"][m]["fuel_corrected_g"] == pytest.approx(original["results"][m]["fuel_corrected_g"],
                                                                       rel=1e-6), m
    agreement = copy["model_agreement"]
    assert agreement["plant"]["agrees"] and agreement["plant"]["soe_max_abs_diff"] < 1e-12
    assert agreement["demand"]["agrees"] and agreement["demand"]["shaft_torque_max_abs_diff_nm"] < 1e-9


def test_stripped_bag_needs_the_vehicle(stripped, tmp_path, capsys):
    assert cli.main(["check", str(stripped), "--method", "pmp"]) == 2
    err = capsys.readouterr().err
    assert "no hev-ems run information" in err and "--vehicle" in err and "Traceback" not in err
    single = tmp_path / "single.mcap"  # one split alone is a plain MCAP file without run information
    shutil.copy(stripped / "run_0.mcap", single)
    assert cli.main(["replay", str(single)]) == 2
    assert "--vehicle" in capsys.readouterr().err


def test_check_and_replay_commands_on_a_folder(stripped, capsys):
    assert cli.main(["check", str(stripped), "--vehicle", "default", "--method", "pmp"]) == 0
    out = capsys.readouterr().out
    assert "rosbag2 folder, 2 split(s): run_0.mcap, run_1.mcap" in out
    assert "no hev-ems run information: vehicle" in out and "SoE0 0.5000 from /hev/demand of step 0" in out
    assert "model agreement, plant (agrees)" in out and "model agreement, demand (agrees)" in out
    assert cli.main(["check", str(stripped / "metadata.yaml"), "--vehicle", "default", "--method", "pmp",
                     "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["model_agreement"]["plant"]["fuel_diff_g"] == pytest.approx(0.0, abs=1e-9)
    assert data["source"]["soe0_from"] == "/hev/demand of step 0"
    assert cli.main(["replay", str(stripped), "--vehicle", "default"]) == 0
    assert "reproduced exactly" in capsys.readouterr().out  # the reference run had the default parameters
    assert cli.main(["replay", str(stripped), "--vehicle", "default", "--closed-loop", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["reproduced"] and r["ems_params_from"].startswith("defaults")
    # the EMS parameters a bench ran with are not in the bag: other ones show as differences
    assert cli.main(["replay", str(stripped), "--vehicle", "default", "--param", "governed_time_constant_s=20",
                     "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert not r["reproduced"] and r["max_abs_torque_diff_nm"] > 1e-3 and r["ems_params_from"] == "options"
    assert cli.main(["replay", str(stripped), "--vehicle", "default", "--param", "nosuch=1"]) == 2
    assert "nosuch" in capsys.readouterr().err


def test_folder_with_our_run_info_needs_no_options(reference, tmp_path, capsys):
    folder = tmp_path / "own"
    split_copy(reference, folder, 3, keep_run_info=True)
    data = check_bag(folder, methods=("pmp",))
    assert data["cycle"] == "nedc" and data["source"]["run_info"] is True
    assert data["truncation"]["steps_recorded"] == 300 and data["truncation"]["complete"]
    with pytest.raises(UserError, match="--vehicle are only for bags without it"):
        load_recording(folder, vehicle="default")


def test_missing_and_cut_splits_are_reported_not_fatal(reference, tmp_path, capsys):
    folder = tmp_path / "gap"
    paths = split_copy(reference, folder, 3)
    paths[1].unlink()  # the middle split is gone
    last = paths[2].read_bytes()
    paths[2].write_bytes(last[: len(last) // 2])  # and the last one was cut by a crash
    bag = open_bag(folder)
    assert isinstance(bag, BagFolder)
    assert [s.status for s in bag.splits] == ["ok", "missing", "truncated"]
    data = check_bag(folder, methods=("pmp",), vehicle="default")
    n = data["truncation"]["steps_recorded"]
    assert 50 < n < 150  # the steps of the first split; those after the gap are not checked
    assert not data["truncation"]["complete"] and data["truncation"]["steps_planned"] > n
    assert data["source"]["demand_steps_after_gap"] > 0
    assert any("gap_1.mcap missing" in p for p in data["source"]["problems"])
    assert any("gap_2.mcap truncated" in p for p in data["source"]["problems"])
    assert data["model_agreement"]["plant"]["soe_max_abs_diff"] < 1e-12
    assert cli.main(["check", str(folder), "--vehicle", "default", "--method", "pmp"]) == 0
    out = capsys.readouterr().out
    assert "note: split gap_1.mcap missing" in out and "not checked" in out
    for p in paths:  # nothing readable left: one clear error
        p.unlink(missing_ok=True)
    assert cli.main(["check", str(folder), "--vehicle", "default"]) == 2
    assert "none of its splits can be read" in capsys.readouterr().err


def test_folder_without_metadata_yaml_reads_splits_in_index_order(reference, tmp_path):
    folder = tmp_path / "killed"
    split_copy(reference, folder, 11)
    (folder / "metadata.yaml").unlink()  # the recorder died before writing it
    bag = open_bag(folder)
    assert [s.path for s in bag.splits] == [f"killed_{i}.mcap" for i in range(11)]
    steps = [m.msg.step for m in bag.messages(topics.TOPIC_DEMAND)]
    assert steps == sorted(steps) and len(steps) == 300
    assert load_recording(folder, vehicle="default").steps == 300


def test_shared_rosbag2_fixtures(shared_dir, tmp_path, capsys):
    """Folders as rosbag2 itself writes them (metadata.yaml version 4; a folder without metadata.yaml)."""
    talker = tmp_path / "talker"
    talker.mkdir()
    shutil.copy(shared_dir / "bags" / "talker.mcap", talker / "talker.mcap")
    shutil.copy(shared_dir / "bags" / "talker_metadata.yaml", talker / "metadata.yaml")
    bag = open_bag(talker)
    assert [s.status for s in bag.splits] == ["ok"] and bag.folder_metadata["version"] == 4
    assert bag.topics["/topic"].message_count == 10 and bag.topics["/topic"].type_name == "std_msgs/msg/String"
    assert all(m.msg.data.startswith("Hello") for m in bag.messages("/topic"))
    assert cli.main(["check", str(talker), "--vehicle", "default"]) == 2
    err = capsys.readouterr().err
    assert "has no /hev/demand topic" in err and "/topic (std_msgs/msg/String)" in err and "Traceback" not in err
    only = tmp_path / "only_topics"
    only.mkdir()
    shutil.copy(shared_dir / "bags" / "only_topics.mcap", only / "only_topics.mcap")
    bag = open_bag(only)
    assert bag.folder_metadata is None and bag.topics
    assert bag.message_count == BagReader(only / "only_topics.mcap").message_count
    assert cli.main(["replay", str(only), "--vehicle", "default"]) == 2
    err = capsys.readouterr().err
    assert "has no /hev/demand topic" in err and "Traceback" not in err


# ---------------------------------------------------------------------------------------------
# what the bag holds: only demand and split, a late start, --soe0, --cycle
# ---------------------------------------------------------------------------------------------


def test_bag_without_states_is_scored_on_our_plant(reference, tmp_path):
    folder = tmp_path / "nostate"
    split_copy(reference, folder, 2, drop_topics=(topics.TOPIC_STATE,))
    data = check_bag(folder, methods=("pmp",), vehicle="default")
    original = check_bag(reference, methods=("pmp",))
    assert data["source"]["states_from"] == "our plant" and data["model_agreement"]["plant"] is None
    # our plant is the recorded plant here: the same score
    assert data["ems"]["fuel_g"] == pytest.approx(original["ems"]["fuel_g"], rel=1e-9)
    assert data["ems"]["soe_final"] == pytest.approx(original["ems"]["soe_final"], abs=1e-12)


def test_recording_started_late_soe0_and_cycle(vehicle, nedc, tmp_path):
    path = tmp_path / "late.mcap"
    write_loop_bag(path, vehicle, nedc, STEPS, first_step=20)
    rec = load_recording(path, vehicle="default")
    assert rec.steps == STEPS - 20 and rec.source["first_step"] == 20
    assert rec.soe0 == rec.recorded_demand["soe"][0]
    assert rec.demand.time_s[0] == pytest.approx(nedc.time_s[20])  # from the stamps
    assert load_recording(path, vehicle="default", soe0=0.55).soe0 == 0.55
    with pytest.raises(UserError, match="outside"):
        load_recording(path, vehicle="default", soe0=1.5)
    data = check_bag(path, methods=("pmp",), vehicle="default", cycle="nedc")
    assert data["cycle"] == "nedc"
    dvc = data["source"]["demand_vs_cycle"]
    assert dvc["shaft_torque_max_abs_diff_nm"] < 1e-9 and dvc["gear_mismatches"] == 0
    assert not data["truncation"]["complete"]  # 100 of NEDC's steps from step 20


# ---------------------------------------------------------------------------------------------
# model agreement: a plant that is not ours
# ---------------------------------------------------------------------------------------------


def test_perturbed_plant_mass_shows_in_the_agreement(vehicle, nedc, tmp_path, capsys):
    path = tmp_path / "heavy.mcap"
    write_loop_bag(path, _heavy(vehicle), nedc, STEPS)  # their vehicle weighs 10 % more than our model
    data = check_bag(path, methods=("pmp",), vehicle="default")
    d = data["model_agreement"]["demand"]
    assert not d["agrees"] and 5.0 < d["traction_energy_diff_pct"] < 12.0
    assert d["shaft_torque_mean_abs_diff_pct"] > 3.0 and d["shaft_speed_max_abs_diff_radps"] < 1e-9
    assert data["model_agreement"]["plant"]["agrees"]  # same powertrain: the commands give the same SoE/fuel
    with_cycle = check_bag(path, methods=("pmp",), vehicle="default", cycle="nedc")
    assert with_cycle["source"]["demand_vs_cycle"]["shaft_torque_max_abs_diff_nm"] > 1.0
    # the optimum solved the recorded (heavier) demand: the same as our model of the heavy vehicle would
    right = check_bag(path, methods=("pmp",), vehicle=_heavy(vehicle))
    assert right["model_agreement"]["demand"]["agrees"]
    assert right["results"]["pmp"]["fuel_g"] == pytest.approx(data["results"]["pmp"]["fuel_g"], rel=1e-6)
    assert cli.main(["check", str(path), "--vehicle", "default", "--method", "pmp"]) == 0
    assert "model agreement, demand (DIFFERS)" in capsys.readouterr().out


def test_perturbed_battery_shows_in_the_plant_agreement(vehicle, nedc, tmp_path, capsys):
    path = tmp_path / "small_battery.mcap"
    theirs = dataclasses.replace(vehicle, battery=dataclasses.replace(vehicle.battery,
                                                                      capacity_ah=0.8 * vehicle.battery.capacity_ah))
    write_loop_bag(path, theirs, nedc, STEPS)
    data = check_bag(path, methods=("pmp",), vehicle="default")
    p = data["model_agreement"]["plant"]
    assert not p["agrees"] and p["soe_max_abs_diff"] > 1e-3
    assert data["model_agreement"]["demand"]["agrees"]
    assert cli.main(["check", str(path), "--vehicle", "default", "--method", "pmp"]) == 0
    assert "model agreement, plant (DIFFERS)" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------
# other message definitions
# ---------------------------------------------------------------------------------------------


def test_definitions_with_a_field_added_at_the_end(vehicle, nedc, tmp_path):
    defs = {t: definition_with(topics.topic_type(t), add="float64 bench_temperature_c\nuint32 frame_count")
            for t in (topics.TOPIC_DEMAND, topics.TOPIC_TORQUE_SPLIT, topics.TOPIC_STATE)}
    extra = {t: {"bench_temperature_c": 21.5, "frame_count": 7} for t in defs}
    plain, newer = tmp_path / "plain.mcap", tmp_path / "newer.mcap"
    write_loop_bag(plain, vehicle, nedc, STEPS)
    write_loop_bag(newer, vehicle, nedc, STEPS, definitions=defs, extra_values=extra)
    rec = load_recording(newer, vehicle="default")
    assert rec.steps == STEPS and rec.states["bench_temperature_c"][0] == 21.5  # extra fields pass through
    a = check_bag(plain, methods=("pmp",), vehicle="default")
    b = check_bag(newer, methods=("pmp",), vehicle="default")
    assert b["ems"]["fuel_g"] == a["ems"]["fuel_g"] and b["gap_to_dp_pct"] == a["gap_to_dp_pct"]
    assert b["source"]["missing_fields"] == {}


def test_older_definition_without_optional_fields(vehicle, nedc, tmp_path):
    defs = {topics.TOPIC_STATE: definition_with(topics.TYPE_STATE, drop=("flags", "battery_power_w", "fuel_total_g")),
            topics.TOPIC_TORQUE_SPLIT: definition_with(topics.TYPE_TORQUE_SPLIT, drop=("equivalence_factor",))}
    path = tmp_path / "older.mcap"
    write_loop_bag(path, vehicle, nedc, STEPS, definitions=defs)
    rec = load_recording(path, vehicle="default")
    missing = rec.source["missing_fields"]
    assert sorted(missing[topics.TOPIC_STATE]) == ["battery_power_w", "flags", "fuel_total_g"]
    assert missing[topics.TOPIC_TORQUE_SPLIT] == ["equivalence_factor"]
    assert np.all(np.isfinite(rec.states["battery_power_w"]))  # filled from our plant
    assert np.all(np.isnan(rec.commands["equivalence_factor"]))
    data = check_bag(path, methods=("pmp",), vehicle="default")
    assert data["model_agreement"]["plant"]["agrees"]


@pytest.mark.parametrize("topic, change, field", [
    (topics.TOPIC_DEMAND, {"replace": {"shaft_torque_nm": "string"}}, "shaft_torque_nm"),
    (topics.TOPIC_STATE, {"replace": {"soe": "float64[]"}}, "soe"),
    (topics.TOPIC_DEMAND, {"drop": ("gear",)}, "gear"),
    (topics.TOPIC_TORQUE_SPLIT, {"drop": ("motor_torque_nm",)}, "motor_torque_nm"),
])
def test_incompatible_definition_is_one_clear_error(vehicle, nedc, tmp_path, capsys, topic, change, field):
    values = {"shaft_torque_nm": "12.5"} if field == "shaft_torque_nm" else {"soe": [0.5]} if field == "soe" else {}
    path = tmp_path / "bad.mcap"
    write_loop_bag(path, vehicle, nedc, 5, definitions={topic: definition_with(topics.topic_type(topic), **change)},
                   extra_values={topic: values})
    assert cli.main(["check", str(path), "--vehicle", "default", "--method", "pmp"]) == 2
    err = capsys.readouterr().err.strip()
    assert topic in err and repr(field) in err and "incompatible" in err and "Traceback" not in err
    assert len(err.splitlines()) == 1


def test_recorded_gear_beyond_our_vehicle(vehicle, nedc, tmp_path):
    path = tmp_path / "gears.mcap"
    write_loop_bag(path, vehicle, nedc, 30, extra_values={topics.TOPIC_DEMAND: {"gear": 9}})
    with pytest.raises(UserError, match="gear 9 at step 0"):
        load_recording(path, vehicle="default")


def test_definition_changing_between_splits(vehicle, nedc, tmp_path):
    """The bench restarted mid-recording with an older PowertrainState (no flags): one column set, aligned."""
    folder = tmp_path / "restart"
    folder.mkdir()
    write_loop_bag(folder / "restart_0.mcap", vehicle, nedc, 60)
    older = {topics.TOPIC_STATE: definition_with(topics.TYPE_STATE, drop=("flags",))}
    write_loop_bag(folder / "restart_1.mcap", vehicle, nedc, STEPS, first_step=60, definitions=older)
    rec = load_recording(folder, vehicle="default")
    assert rec.steps == STEPS and rec.source["missing_fields"] == {topics.TOPIC_STATE: ["flags"]}
    assert len(rec.states["flags"]) == STEPS
    data = check_bag(folder, methods=("pmp",), vehicle="default")
    assert data["model_agreement"]["plant"]["soe_max_abs_diff"] < 1e-12


def test_real_closed_loop_with_a_heavier_plant(vehicle, nedc, tmp_path):
    """The ROS closed loop (sim + EMS nodes, recorder) on a vehicle 10 % heavier than the one check is told;
    recorded, stripped and split as `ros2 bag record` would leave it. The synthetic loop above is the same."""
    pytest.importorskip("rclpy")
    pytest.importorskip("hev_ems_msgs")
    from hev_ems_ros.ros.loop import run_closed_loop

    heavy = _heavy(vehicle)
    run = run_closed_loop(nedc, heavy, tmp_path / "heavy.mcap", {}, max_steps=STEPS)
    assert run.summary["complete"] and run.summary["fallbacks"] == 0
    split_copy(tmp_path / "heavy.mcap", tmp_path / "bench", 2)
    data = check_bag(tmp_path / "bench", methods=("pmp",), vehicle="default")
    agreement = data["model_agreement"]
    assert agreement["plant"]["agrees"] and not agreement["demand"]["agrees"]
    assert 5.0 < agreement["demand"]["traction_energy_diff_pct"] < 12.0
    assert data["ems"]["fuel_g"] == pytest.approx(run.summary["fuel_g"], rel=1e-9)
    synthetic = write_loop_bag(tmp_path / "synthetic.mcap", heavy, nedc, STEPS)
    assert synthetic["fuel_g"] == pytest.approx(run.summary["fuel_g"], rel=1e-9)
    assert synthetic["soe_final"] == pytest.approx(run.summary["soe_final"], abs=1e-12)
