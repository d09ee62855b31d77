"""The ROS 2 closed loop: sim + EMS + recorder in one process and as processes, parameters, layout."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
import yaml

pytest.importorskip("rclpy")
pytest.importorskip("hev_ems_msgs")

from hev_ems_ros.core.bag import BagReader
from hev_ems_ros.core.cycles import compute_demand
from hev_ems_ros.core.plant import FALLBACK, Plant
from hev_ems_ros.ros import env as ros_env

STEPS = 150
REPO = Path(__file__).resolve().parents[1]


def _offline_loop(vehicle, cycle, steps, soe0=0.5, core=None):
    """The same closed loop in plain Python (no ROS): OnlineEms decides, Plant.step applies."""
    from hev_ems_ros.core.strategies.adaptive import OnlineEms

    demand = compute_demand(cycle, vehicle)
    core = core or OnlineEms(vehicle)
    core.reset(soe0)
    plant = Plant(vehicle)
    soe, fuel, cmds, was_on = soe0, 0.0, [], False
    for k in range(steps):
        d = core.decide(k, float(demand.dt_s[k]), float(demand.shaft_speed_radps[k]), float(demand.shaft_torque_nm[k]),
                        int(demand.gear[k]), soe, vehicle_speed_mps=float(demand.speed_mps[k]),
                        vehicle_accel_mps2=float(demand.accel_mps2[k]))
        cmds.append((d.engine_on, d.engine_torque_nm, d.motor_torque_nm, d.brake_torque_nm))
        out = plant.step(demand, k, soe, d.engine_on, d.engine_torque_nm, d.motor_torque_nm, d.brake_torque_nm,
                         engine_was_on=was_on)
        fuel += out.fuel_rate_gps * float(demand.dt_s[k]) + out.start_fuel_g
        soe, was_on = out.soe, bool(out.engine_on)
    return fuel, soe, cmds


@pytest.fixture(scope="module")
def loop_run(tmp_path_factory, vehicle, nedc):
    from hev_ems_ros.ros.loop import run_closed_loop

    bag = tmp_path_factory.mktemp("loop") / "run.mcap"
    result = run_closed_loop(nedc, vehicle, bag, {}, max_steps=STEPS)
    return result, bag


def test_lockstep_run_matches_the_plain_python_loop(loop_run, vehicle, nedc):
    result, _ = loop_run
    s = result.summary
    assert s["complete"] and s["steps"] == STEPS and not s["interrupted"]
    assert s["fallbacks"] == 0 and s["ignored_replies"] == 0
    fuel, soe, _ = _offline_loop(vehicle, nedc, STEPS)
    # lockstep is deterministic: the transport must not change a single number
    assert s["fuel_g"] == pytest.approx(fuel, rel=1e-12, abs=1e-12)
    assert s["soe_final"] == pytest.approx(soe, abs=1e-12)
    assert fuel > 1.0  # the first 150 s of NEDC need the engine at some point
    lo, hi = vehicle.battery.soe_limits
    assert lo <= s["soe_final"] <= hi and s["soe_final"] != 0.5
    assert result.decision["decisions"] == STEPS and result.decision["p99_us"] > 0
    assert result.recorded[ros_env.TOPIC_DEMAND] == STEPS
    assert result.recorded[ros_env.TOPIC_TORQUE_SPLIT] == STEPS
    assert result.recorded[ros_env.TOPIC_STATE] == STEPS
    assert result.recorded[ros_env.TOPIC_DIAGNOSTICS] >= 2


def test_recording_reads_back_with_mcap_ros2_and_rclpy(loop_run):
    from hev_ems_msgs.msg import PowertrainState, TorqueSplit
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rclpy.serialization import deserialize_message

    result, bag = loop_run
    reader = BagReader(bag)
    assert not reader.truncated and reader.profile == "ros2"
    states = reader.columns(ros_env.TOPIC_STATE)
    assert states["step"].tolist() == list(range(STEPS))
    assert states["fuel_total_g"][-1] == pytest.approx(result.summary["fuel_g"], rel=1e-12)
    assert states["soe"][-1] == pytest.approx(result.summary["soe_final"], abs=1e-15)
    info = reader.run_info()
    assert info.cycle_name == "nedc" and info.vehicle_main.endswith(".yaml")
    assert info.params["strategy"] == "adaptive" and "time_constant_s" in info.params
    with open(bag, "rb") as f:
        mreader = make_reader(f, decoder_factories=[DecoderFactory()])
        n = 0
        for schema, channel, message, decoded in mreader.iter_decoded_messages(  # noqa: B007 (used after)
                topics=[ros_env.TOPIC_STATE, ros_env.TOPIC_TORQUE_SPLIT]):
            cls = PowertrainState if channel.topic == ros_env.TOPIC_STATE else TorqueSplit
            native = deserialize_message(message.data, cls)
            assert native.step == decoded.step
            assert native.engine_torque_nm == decoded.engine_torque_nm
            assert native.motor_torque_nm == decoded.motor_torque_nm
            if cls is PowertrainState:
                assert native.soe == decoded.soe and native.flags == decoded.flags
            else:
                assert math.isfinite(native.motor_torque_nm) and native.status in (0, 1, 2)
            n += 1
        assert n == 2 * STEPS
        assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"


def test_two_process_run_gives_the_same_numbers(loop_run, tmp_path, vehicle, nedc, own_domain):
    from hev_ems_ros.ros.loop import run_closed_loop

    steps = 60
    result = run_closed_loop(nedc, vehicle, tmp_path / "p.mcap", {}, processes=True, max_steps=steps,
                             start_timeout_s=20.0)
    s = result.summary
    assert s["complete"] and s["steps"] == steps and s["fallbacks"] == 0
    assert result.recorded[ros_env.TOPIC_STATE] == steps
    assert result.recorded[ros_env.TOPIC_TORQUE_SPLIT] == steps
    fuel, soe, _ = _offline_loop(vehicle, nedc, steps)
    assert s["soe_final"] == pytest.approx(soe, abs=1e-12)
    assert s["fuel_g"] == pytest.approx(fuel, rel=1e-12, abs=1e-12)
    states = BagReader(tmp_path / "p.mcap").columns(ros_env.TOPIC_STATE)
    assert states["step"].tolist() == list(range(steps))


def test_standalone_sim_node_bag_has_the_same_summary(tmp_path, own_domain, ros_child_env):
    """`hev-sim-node -p record:=FILE` writes the same end-of-run record as `hev-ems run` (bag.RunSummary),
    and `hev-ems check` finds it (the loop figures and foreign_replies)."""
    from hev_ems_ros.core.check import check_bag

    bag = tmp_path / "sim.mcap"
    env = ros_child_env
    ems = subprocess.Popen([sys.executable, "-m", "hev_ems_ros.ros.ems_node"], env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        sim = subprocess.run([sys.executable, "-m", "hev_sim_node", "--ros-args", "-p", f"record:={bag}",
                              "-p", "max_steps:=40", "-p", "wait_for_subscribers:=2", "-p", "start_timeout_s:=30.0"],
                             env=env, capture_output=True, text=True, timeout=120)
    finally:
        ems.terminate()
        ems.wait(10)
    assert sim.returncode == 0, sim.stderr[-2000:]
    record = BagReader(bag).run_summary()
    assert record is not None and set(record) >= {"summary", "decision", "ems_counts", "params", "recorded"}
    s = record["summary"]
    assert s["steps"] == 40 and s["complete"] and s["foreign_replies"] == 0 and s["run_id"] != 0
    assert s["publisher_pinning"]
    info = BagReader(bag).run_info()
    assert json.loads(info.extra["run_id"]) == s["run_id"]
    data = check_bag(bag, methods=("pmp",))
    assert data["run"]["loop"]["steps_per_s"] == pytest.approx(s["steps_per_s"])
    assert data["run"]["loop"]["run_id"] == s["run_id"] and data["foreign_replies"] == 0


# -- a stand-in core: controlled failures ------------------------------------------------------


@dataclass
class _Decision:
    engine_on: bool
    engine_torque_nm: float
    motor_torque_nm: float
    brake_torque_nm: float
    equivalence_factor: float
    status: str


class FlakyEms:
    """Electric-only core that fails on purpose: NaN at step 3, raises at step 4,
    KeyboardInterrupt (a Ctrl-C) at step ``stop_at`` when set."""

    PARAMETERS: ClassVar[dict] = {"k_regen": (1.0, "share of braking regenerated", (0.0, 1.0)),
                  "stop_at": (-1, "raise KeyboardInterrupt at this step (-1: never)", (-1, 100000))}
    stop_at = -1

    @staticmethod
    def validate_params(params):
        return ["k_regen: 0.5 is unlucky"] if params.get("k_regen") == 0.5 else []

    def __init__(self, vehicle, mode="adaptive", params=None, plan=None):
        self.vehicle = vehicle
        self.params = {k: v[0] for k, v in self.PARAMETERS.items()} | dict(params or {})
        self.k = vehicle.machine.speed_ratio_to_engine

    def reset(self, soe0):
        pass

    def decide(self, step, dt_s, w, t, gear, soe, vehicle_speed_mps=0.0, vehicle_accel_mps2=0.0):
        if step == self.params["stop_at"]:
            raise KeyboardInterrupt
        if step == 3:
            return _Decision(False, 0.0, float("nan"), 0.0, 1.0, "OK")
        if step == 4:
            raise RuntimeError("boom")
        te = t / self.k if t > 0 else self.params["k_regen"] * t / self.k
        return _Decision(False, 0.0, te, t - self.k * te, 2.0, "OK")

    def fallback_split(self, w, t, gear, soe):
        return _Decision(False, 0.0, 0.0, min(t, 0.0), float("nan"), "FALLBACK")


def test_ems_never_sends_nan_and_counts_its_fallbacks(tmp_path, vehicle, nedc):
    from hev_ems_ros.ros.loop import run_closed_loop

    result = run_closed_loop(nedc, vehicle, tmp_path / "f.mcap", {}, max_steps=20, core_factory=FlakyEms)
    assert result.ems_counts["fallback"] == 2 and result.ems_counts["errors"] == 2
    assert result.summary["ems_fallback_replies"] == 2
    cmd = BagReader(tmp_path / "f.mcap").columns(ros_env.TOPIC_TORQUE_SPLIT)
    assert np.isfinite(cmd["motor_torque_nm"]).all()
    assert cmd["status"][3] == 2 and cmd["status"][4] == 2 and cmd["status"][5] == 0
    assert math.isnan(cmd["equivalence_factor"][3]) and cmd["equivalence_factor"][5] == 2.0


def test_ctrl_c_leaves_a_complete_readable_bag(tmp_path, vehicle, nedc):
    from hev_ems_ros.ros.loop import run_closed_loop

    bag = tmp_path / "i.mcap"
    result = run_closed_loop(nedc, vehicle, bag, {"stop_at": 30}, max_steps=100, core_factory=FlakyEms)
    assert result.interrupted and result.summary["steps"] == 30
    reader = BagReader(bag)
    assert not reader.truncated
    assert reader.columns(ros_env.TOPIC_STATE)["step"].tolist() == list(range(30))


def test_sim_alone_times_out_to_the_fallback(rclpy_context, vehicle, nedc):
    from rclpy.parameter import Parameter

    from hev_ems_ros.ros.rclpy_util import make_executor
    from hev_ems_ros.ros.sim_node import SimNode

    states = []
    sim = SimNode(context=rclpy_context, vehicle=vehicle, cycle=nedc, fallback=FlakyEms(vehicle).fallback_split,
                  parameter_overrides=[Parameter("max_steps", value=5), Parameter("reply_timeout_s", value=0.01),
                                       Parameter("wait_for_subscribers", value=0)])
    from hev_ems_msgs.msg import PowertrainState

    listener = sim.create_subscription(PowertrainState, ros_env.TOPIC_STATE, states.append, ros_env.qos_state())
    ex = make_executor(rclpy_context)
    ex.add_node(sim)
    summary = sim.run(ex)
    for _ in range(20):
        ex.spin_once(timeout_sec=0.01)
    assert summary.complete and summary.fallbacks == 5
    assert [s.step for s in states] == list(range(5))
    assert all(s.flags & FALLBACK for s in states)
    sim.destroy_subscription(listener)
    sim.destroy_node()


def test_sim_abort_policy_stops_at_the_first_missing_reply(rclpy_context, vehicle, nedc):
    from rclpy.parameter import Parameter

    from hev_ems_ros.ros.rclpy_util import make_executor
    from hev_ems_ros.ros.sim_node import SimNode

    sim = SimNode(context=rclpy_context, vehicle=vehicle, cycle=nedc, fallback=FlakyEms(vehicle).fallback_split,
                  parameter_overrides=[Parameter("reply_timeout_s", value=0.01),
                                       Parameter("fallback_policy", value="abort"),
                                       Parameter("wait_for_subscribers", value=0)])
    ex = make_executor(rclpy_context)
    ex.add_node(sim)
    summary = sim.run(ex)
    assert summary.aborted and summary.steps == 0 and not summary.complete
    sim.destroy_node()


def test_realtime_mode_paces_the_steps(tmp_path, vehicle, nedc):
    from hev_ems_ros.ros.loop import run_closed_loop

    result = run_closed_loop(nedc, vehicle, None, {}, max_steps=20, mode="realtime", rate_hz=200.0,
                             core_factory=FlakyEms)
    s = result.summary
    assert s["complete"] and s["steps"] == 20
    assert s["wall_s"] >= 20 / 200.0 * 0.9  # paced, not as fast as possible
    assert s["fallbacks"] <= 2  # a reply within 5 ms, bar scheduling hiccups


def test_ems_parameter_changes_are_validated(rclpy_context, vehicle):
    from rclpy.parameter import Parameter

    from hev_ems_ros.ros.ems_node import EmsNode

    node = EmsNode(context=rclpy_context, vehicle=vehicle, core_factory=FlakyEms)
    try:
        assert node.set_parameters([Parameter("k_regen", value=0.8)])[0].successful
        assert node.core.params["k_regen"] == 0.8
        bad = node.set_parameters([Parameter("k_regen", value=0.5)])[0]
        assert not bad.successful and "unlucky" in bad.reason and node.core.params["k_regen"] == 0.8
        out_of_range = node.set_parameters([Parameter("k_regen", value=2.0)])[0]
        assert not out_of_range.successful
        wrong = node.set_parameters([Parameter("strategy", value="magic")])[0]
        assert not wrong.successful and "strategy" in wrong.reason
        assert not node.set_parameters([Parameter("vehicle", value="other")])[0].successful
        assert node.set_parameters([Parameter("strategy", value="fixed")])[0].successful
        assert node.params["strategy"] == "fixed"
    finally:
        node.destroy_node()


def test_run_rejects_unknown_ems_parameters(tmp_path, vehicle, nedc):
    from hev_ems_ros.core.errors import UserError
    from hev_ems_ros.ros.loop import run_closed_loop

    with pytest.raises(UserError, match="no_such_param"):
        run_closed_loop(nedc, vehicle, tmp_path / "x.mcap", {"no_such_param": 1.0}, max_steps=3)
    with pytest.raises(UserError, match="time_constant_s"):
        run_closed_loop(nedc, vehicle, tmp_path / "x.mcap", {"time_constant_s": -5.0}, max_steps=3)
    with pytest.raises(UserError, match="monitors"):
        run_closed_loop(nedc, vehicle, tmp_path / "x.mcap", {}, max_steps=3, monitors=-1)
    assert not (tmp_path / "x.mcap").exists()


def test_run_command_without_ros_says_how_to_install(monkeypatch, capsys):
    from hev_ems_ros import cli
    from hev_ems_ros.ros import env
    monkeypatch.setattr(env, "ros_available", lambda: False)
    assert cli.main(["run", "--max-steps", "3"]) == 2
    assert "make ros" in capsys.readouterr().err


def test_run_command_json(tmp_path, capsys):
    from hev_ems_ros import cli
    bag = tmp_path / "c.mcap"
    assert cli.main(["run", "--max-steps", "40", "--bag", str(bag), "--no-check", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["bag"] == str(bag) and data["loop"]["summary"]["steps"] == 40
    assert bag.is_file()


# -- parameter files, launch file, ros2 run layout ----------------------------------------------


def test_parameter_files_hold_declared_parameters_only():
    from hev_ems_ros.core.strategies.adaptive import PARAMETERS
    from hev_ems_ros.ros.ems_node import NODE_PARAMETERS
    from hev_ems_ros.ros.sim_node import SIM_PARAMETERS

    sim = yaml.safe_load((REPO / "config" / "sim.yaml").read_text())["hev_sim"]["ros__parameters"]
    ems = yaml.safe_load((REPO / "config" / "ems.yaml").read_text())["hev_ems"]["ros__parameters"]
    assert set(sim) - {"use_sim_time"} == set(SIM_PARAMETERS)
    assert set(ems) - {"use_sim_time", "vehicle", "core_class"} == set(NODE_PARAMETERS) | set(PARAMETERS)
    for name, value in ems.items():
        if name in PARAMETERS:
            assert value == PARAMETERS[name][0], name


def _launch_nodes() -> list[dict]:
    """The Node(...) calls of the launch file, read from its syntax tree: package, executable, name and
    the keys of the inline parameter dict (works without the launch packages installed)."""
    import ast

    tree = ast.parse((REPO / "launch" / "hev_ems.launch.py").read_text())
    nodes = []
    for call in ast.walk(tree):
        if isinstance(call, ast.Call) and getattr(call.func, "id", None) == "Node":
            kw = {k.arg: k.value for k in call.keywords}
            params = [key.value for d in ast.walk(kw["parameters"]) if isinstance(d, ast.Dict)
                      for key in d.keys if isinstance(key, ast.Constant)]
            nodes.append({k: kw[k].value for k in ("package", "executable", "name")} | {"params": params})
    return nodes


def test_launch_file_names_real_executables_and_parameters():
    from hev_ems_ros.core.strategies.adaptive import PARAMETERS
    from hev_ems_ros.ros.ems_node import NODE_PARAMETERS
    from hev_ems_ros.ros.sim_node import SIM_PARAMETERS

    nodes = {n["package"]: n for n in _launch_nodes()}
    assert set(nodes) == {"hev_ems_ros", "hev_sim_node"}
    declared = {"hev_ems_ros": set(NODE_PARAMETERS) | set(PARAMETERS) | {"vehicle", "core_class", "use_sim_time"},
                "hev_sim_node": set(SIM_PARAMETERS) | {"use_sim_time"}}
    config = {"hev_ems_ros": "ems.yaml", "hev_sim_node": "sim.yaml"}
    for pkg, node in nodes.items():
        assert os.access(REPO / "ros" / "lib" / pkg / node["executable"], os.X_OK), node
        assert set(node["params"]) <= declared[pkg], (pkg, set(node["params"]) - declared[pkg])
        # the node name is the key its parameter file is written under
        assert node["name"] in yaml.safe_load((REPO / "config" / config[pkg]).read_text()), node


def test_launch_description_builds_when_launch_is_installed():
    pytest.importorskip("launch")
    pytest.importorskip("launch_ros")
    import importlib.util

    spec = importlib.util.spec_from_file_location("hev_ems_launch", REPO / "launch" / "hev_ems.launch.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    assert len(description.entities) == len(_launch_nodes()) + 6


@pytest.mark.parametrize("pkg, exe", [("hev_ems_ros", "ems_node"), ("hev_sim_node", "sim_node")])
def test_ros2_run_wrappers_in_the_repo(pkg, exe, ros_child_env):
    wrapper = REPO / "ros" / "lib" / pkg / exe
    assert os.access(wrapper, os.X_OK)
    assert (REPO / "ros" / "resource" / pkg).is_file()
    assert f"<name>{pkg}</name>" in (REPO / "ros" / pkg / "package.xml").read_text()
    out = subprocess.run([sys.executable, "-m", "hev_ems_ros.ros.ems_node" if pkg == "hev_ems_ros" else "hev_sim_node",
                          "--help"], env=ros_child_env, capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 0 and "usage" in out.stdout


@pytest.mark.parametrize("pkg, exe", [("hev_ems_ros", "ems_node"), ("hev_sim_node", "sim_node")])
def test_ros2_run_lookup_in_the_installed_prefix(pkg, exe, ros_child_env):
    """What `ros2 run PKG EXE` does: the ament index marker, then an executable in lib/PKG/."""
    prefix = Path(sys.prefix)
    marker = prefix / "share" / "ament_index" / "resource_index" / "packages" / pkg
    if not marker.is_file():
        pytest.skip(f"{pkg} not installed with its ament index marker in {prefix} (pip install -e . after the "
                    "data-files entries)")
    from ament_index_python.packages import get_package_prefix

    env_prefix = os.environ.get("AMENT_PREFIX_PATH", "")
    os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join(p for p in (str(prefix), env_prefix) if p)
    try:
        assert Path(get_package_prefix(pkg)) == prefix
    finally:
        os.environ["AMENT_PREFIX_PATH"] = env_prefix
    exe_path = prefix / "lib" / pkg / exe
    assert os.access(exe_path, os.X_OK)
    out = subprocess.run([str(exe_path), "--help"], env=ros_child_env, capture_output=True, text=True,
                         timeout=60, check=False)
    assert out.returncode == 0 and "usage" in out.stdout


def test_stop_policy_set_at_run_time_through_the_node(rclpy_context, vehicle):
    """``stop_policy: sdp`` as a ROS parameter: refused with the reason under rule analytical; with rule map the
    node's EMS learns its stop policy."""
    from rclpy.parameter import Parameter

    from hev_ems_ros.ros.ems_node import EmsNode

    node = EmsNode(context=rclpy_context, vehicle=vehicle)
    try:
        refused = node.set_parameters([Parameter("stop_policy", value="sdp")])[0]
        assert not refused.successful and "stop_policy: sdp needs rule map" in refused.reason
        assert node.core.params["stop_policy"] == "governor"
        assert node.set_parameters([Parameter("rule", value="map")])[0].successful
        assert node.set_parameters([Parameter("stop_policy", value="sdp")])[0].successful
        assert node.core.params["stop_policy"] == "sdp" and node.core._stop_policy is not None
    finally:
        node.destroy_node()
