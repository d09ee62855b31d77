"""Fault cases of the ROS 2 closed loop: a silent, late or dead EMS, bad messages both ways, bad
parameters at start and at run time.

Most cases run in one process (DDS discovery OFF) with a scripted stand-in EMS node that answers
like OnlineEms except where the script injects a fault; the kill-and-restart case runs the EMS and
the sim as processes (LOCALHOST discovery, a domain id of its own, never beyond this machine).
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("hev_ems_msgs")

from hev_ems_ros.core.cycles import compute_demand
from hev_ems_ros.core.errors import UserError
from hev_ems_ros.core.plant import FALLBACK, MOTOR_TORQUE, SATURATION_FLAGS
from hev_ems_ros.core.strategies.adaptive import OnlineEms
from hev_ems_ros.ros import env as ros_env

HERE = Path(__file__).resolve().parent
STEPS = 100
TIMEOUT_S = 0.05
STATUS_OK, STATUS_SATURATED, STATUS_FALLBACK = 0, 1, 2
GRAPH, MESSAGES, PARAMS = "ROS graph: EMS silent, late or dead", "ROS messages", "ROS parameters"




@pytest.fixture(scope="module")
def demand(vehicle, nedc):
    return compute_demand(nedc, vehicle)


# -- a scripted stand-in EMS -------------------------------------------------------------------


class ScriptedEms:
    """Answers each demand with OnlineEms's split, except where ``script[step]`` says:
    silent (no reply), late (the reply goes out with the next demand's), duplicate (twice),
    old (first a copy of the previous step's reply), wrong_then_ok (a reply for step+1000 first),
    wrong_only (only that), nan (NaN motor torque), unbalanced (all zero, status OK), beyond
    (motor +1e6 N m, brake balancing it: beyond the limits), excess (motor +1e6 N m alone)."""

    def __init__(self, context, vehicle, script: dict[int, str]):
        from hev_ems_msgs.msg import PowertrainDemand, TorqueSplit
        from rclpy.node import Node

        self.node = Node("scripted_ems", context=context, start_parameter_services=False)
        self.core = OnlineEms(vehicle)
        self.k_em = vehicle.machine.speed_ratio_to_engine
        self.script = dict(script)
        self.held: list = []
        self.sent: dict[int, tuple] = {}  # step -> (on, ti, te, tb) of the good answer
        self.run_id = 0
        self._cls = TorqueSplit
        self.pub = self.node.create_publisher(TorqueSplit, ros_env.TOPIC_TORQUE_SPLIT, ros_env.qos_torque_split())
        self.node.create_subscription(PowertrainDemand, ros_env.TOPIC_DEMAND, self.on_demand, ros_env.qos_demand())

    def msg(self, step, on, ti, te, tb, status=STATUS_OK, s=float("nan")):
        m = self._cls()
        m.step = int(step)
        m.engine_on = bool(on)
        m.engine_torque_nm, m.motor_torque_nm, m.brake_torque_nm = float(ti), float(te), float(tb)
        m.equivalence_factor = float(s)
        m.status = status
        m.run_id = self.run_id  # echoed like EmsNode does
        return m

    def on_demand(self, d) -> None:
        k = int(d.step)
        self.run_id = int(d.run_id)
        for m in self.held:
            self.pub.publish(m)
        self.held = []
        if k == 0:
            self.core.reset(d.soe)
        dec = self.core.decide(k, d.dt_s, d.shaft_speed_radps, d.shaft_torque_nm, int(d.gear), d.soe,
                               vehicle_speed_mps=d.vehicle_speed_mps)
        good_t = (dec.engine_on, dec.engine_torque_nm, dec.motor_torque_nm, dec.brake_torque_nm)
        self.sent[k] = good_t
        good = self.msg(k, *good_t, status={"OK": 0, "SATURATED": 1}.get(dec.status, 2), s=dec.equivalence_factor)
        action = self.script.get(k, "ok")
        t = float(d.shaft_torque_nm)
        out = {
            "ok": [good], "silent": [], "duplicate": [good, good],
            "old": [self.msg(k - 1, *self.sent.get(k - 1, good_t)), good],
            "wrong_then_ok": [self.msg(k + 1000, *good_t), good], "wrong_only": [self.msg(k + 1000, *good_t)],
            "nan": [self.msg(k, good_t[0], good_t[1], float("nan"), good_t[3])],
            "unbalanced": [self.msg(k, False, 0.0, 0.0, 0.0)],
            "beyond": [self.msg(k, False, 0.0, 1e6, t - self.k_em * 1e6)],
            "excess": [self.msg(k, False, 0.0, 1e6, 0.0)],
        }
        if action == "late":
            self.held.append(good)
            return
        for m in out[action]:
            self.pub.publish(m)


def run_scripted(context, vehicle, cycle, script, steps=STEPS, timeout_s=TIMEOUT_S):
    """SimNode (its own declared fallback) against ScriptedEms; (summary, states, diagnostics)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from hev_ems_msgs.msg import PowertrainState
    from rclpy.parameter import Parameter

    from hev_ems_ros.ros.rclpy_util import make_executor
    from hev_ems_ros.ros.sim_node import SimNode

    ems = ScriptedEms(context, vehicle, script)
    sim = SimNode(context=context, vehicle=vehicle, cycle=cycle,
                  parameter_overrides=[Parameter("max_steps", value=steps),
                                       Parameter("reply_timeout_s", value=timeout_s),
                                       Parameter("wait_for_subscribers", value=1),
                                       Parameter("start_timeout_s", value=10.0)])
    states, diags = [], []
    sim.create_subscription(PowertrainState, ros_env.TOPIC_STATE, states.append, ros_env.qos_state())
    sim.create_subscription(DiagnosticArray, ros_env.TOPIC_DIAGNOSTICS, diags.append, ros_env.qos_diagnostics())
    ex = make_executor(context)
    ex.add_node(sim)
    ex.add_node(ems.node)
    try:
        summary = sim.run(ex)
        for _ in range(50):
            if len(states) >= summary.steps:
                break
            ex.spin_once(timeout_sec=0.02)
        ex.spin_once(timeout_sec=0.02)
    finally:
        ex.shutdown()
        sim.destroy_node()
        ems.node.destroy_node()
    return summary, sorted(states, key=lambda s: s.step), diags, ems


def fallback_steps(states) -> list[int]:
    return [s.step for s in states if s.flags & FALLBACK]


def assert_fallback_split_applied(vehicle, demand, states, k):
    """State k carries the declared fallback (a fresh OnlineEms's fallback_split at the step's SoE)."""
    soe_start = states[k - 1].soe if k > 0 else 0.5
    d = OnlineEms(vehicle).fallback_split(float(demand.shaft_speed_radps[k]), float(demand.shaft_torque_nm[k]),
                                          int(demand.gear[k]), soe_start)
    s = states[k]
    assert s.motor_torque_nm == pytest.approx(d.motor_torque_nm, abs=1e-9), k
    assert s.engine_on == d.engine_on and s.engine_torque_nm == pytest.approx(d.engine_torque_nm, abs=1e-9), k


def warnings_from(diags, hardware_id="hev_sim"):
    from diagnostic_msgs.msg import DiagnosticStatus

    return [st for msg in diags for st in msg.status
            if st.hardware_id == hardware_id and st.level == DiagnosticStatus.WARN]


# -- EMS silent or late ------------------------------------------------------------------------


@pytest.mark.fault(case=GRAPH, fault="EMS silent for steps 23 and 50-52, its reply to step 60 late (sent after "
                   "the sim's 50 ms timeout)",
                   expected="sim waits the timeout, applies OnlineEms.fallback_split (FLAG_FALLBACK in the state, "
                   "/diagnostics WARN, counted: timeouts, fallbacks), ignores and counts the late reply, and "
                   "takes the EMS's split again from the next step")
def test_silent_and_late_ems_fall_back_and_recover(rclpy_context, vehicle, nedc, demand, capfd):
    script = {23: "silent", 50: "silent", 51: "silent", 52: "silent", 60: "late"}
    summary, states, diags, ems = run_scripted(rclpy_context, vehicle, nedc, script)
    assert summary.complete and summary.steps == STEPS
    assert [s.step for s in states] == list(range(STEPS))
    assert fallback_steps(states) == [23, 50, 51, 52, 60]
    assert summary.timeouts == 5 and summary.fallbacks == 5 and summary.invalid_replies == 0
    assert summary.late_replies == 1 and summary.ignored_replies == 1
    for k in (23, 50, 51, 52, 60):
        assert_fallback_split_applied(vehicle, demand, states, k)
    for k in (22, 24, 53, 61, 99):  # back to the EMS: its own split applied
        te = ems.sent[k][2]
        assert not states[k].flags & FALLBACK
        assert states[k].motor_torque_nm == pytest.approx(te, abs=1e-9)
    assert all(s.demand_met for s in states)
    warn = warnings_from(diags)
    assert warn and "fallback split applied" in warn[-1].message
    values = {kv.key: kv.value for kv in warn[-1].values}
    assert values["fallbacks"] == "5" and values["late_replies"] == "1"
    err = capfd.readouterr().err
    assert "step 50: no EMS reply within 0.05 s, fallback split applied" in err
    assert "ignored a late EMS reply for step 60" in err


@pytest.mark.fault(case=GRAPH, fault="EMS replies twice, replays the previous step's reply, replies for a step "
                   "never asked (step+1000); 15 duplicates in a row",
                   expected="sim applies only the reply to the awaited step; ignores the others, counts them by "
                   "kind (duplicate, wrong step) in the summary; logs the first 3 and the 10th of a kind only")
def test_wrong_step_duplicate_and_out_of_order_replies_are_ignored(rclpy_context, vehicle, nedc, capfd):
    script = {12: "duplicate", 13: "old", 14: "wrong_then_ok", 16: "wrong_only"}
    script.update({k: "duplicate" for k in range(60, 75)})
    summary, states, _, ems = run_scripted(rclpy_context, vehicle, nedc, script)
    assert summary.complete and [s.step for s in states] == list(range(STEPS))
    assert summary.duplicate_replies == 17 and summary.wrong_step_replies == 2 and summary.late_replies == 0
    assert summary.ignored_replies == 19
    assert fallback_steps(states) == [16] and summary.timeouts == 1  # only the reply for another step came
    for k in (12, 13, 14, 60, 74):
        assert states[k].motor_torque_nm == pytest.approx(ems.sent[k][2], abs=1e-9)
    err = capfd.readouterr().err
    dup_lines = [ln for ln in err.splitlines() if "ignored a duplicate EMS reply" in ln]
    assert len(dup_lines) == 4, dup_lines  # 1st, 2nd, 3rd, 10th
    assert "duplicate_replies: 10 so far" in dup_lines[-1]
    assert "ignored an EMS reply for step 1014 (awaiting 14)" in err


@pytest.mark.fault(case=MESSAGES, fault="EMS reply with a NaN motor torque; all-zero reply for a traction demand "
                   "(unbalanced); motor +1e6 N m balanced by the brake (beyond the limits); motor +1e6 N m alone",
                   expected="sim never applies NaN: non-finite and demand-missing replies are replaced by the "
                   "fallback split (counted as invalid_replies, FLAG_FALLBACK); the over-limit but sufficient one "
                   "is applied, saturated and flagged by the plant; every step's demand is met")
def test_invalid_replies_are_replaced_by_the_fallback(rclpy_context, vehicle, nedc, demand):
    script = {11: "nan", 49: "unbalanced", 55: "beyond", 15: "excess"}
    summary, states, _, _ = run_scripted(rclpy_context, vehicle, nedc, script)
    assert summary.complete and [s.step for s in states] == list(range(STEPS))
    assert fallback_steps(states) == [11, 49, 55]
    assert summary.invalid_replies == 3 and summary.fallbacks == 3 and summary.timeouts == 0
    for k in (11, 49, 55):
        assert_fallback_split_applied(vehicle, demand, states, k)
    fields = ("soe", "fuel_rate_gps", "fuel_total_g", "battery_current_a", "battery_power_w", "engine_torque_nm",
              "motor_torque_nm", "brake_torque_nm")
    assert all(math.isfinite(getattr(s, f)) for s in states for f in fields)
    assert all(s.demand_met for s in states)  # the whole loop meets the demand
    s15 = states[15]  # over the limit but enough: applied, clipped by the plant, flagged
    assert not s15.flags & FALLBACK and s15.flags & MOTOR_TORQUE and s15.flags & SATURATION_FLAGS
    assert s15.motor_torque_nm < 1e3


# -- bad demands to the EMS ----------------------------------------------------------------------

BAD_DEMANDS = [
    ("NaN dt", {"dt_s": float("nan")}, True),
    ("negative dt", {"dt_s": -1.0}, True),
    ("inf dt", {"dt_s": float("inf")}, True),
    ("NaN torque", {"shaft_torque_nm": float("nan")}, False),
    ("inf torque", {"shaft_torque_nm": float("inf")}, False),
    ("NaN shaft speed", {"shaft_speed_radps": float("nan")}, True),
    ("negative shaft speed", {"shaft_speed_radps": -50.0}, True),
    ("absurd shaft speed", {"shaft_speed_radps": 1e5}, False),
    ("absurd shaft speed, braking", {"shaft_speed_radps": 1e5, "shaft_torque_nm": -40.0}, True),
    ("soe above 1", {"soe": 1.5}, True),
    ("soe below 0", {"soe": -0.2}, True),
    ("NaN soe", {"soe": float("nan")}, True),
    ("NaN vehicle speed", {"vehicle_speed_mps": float("nan")}, True),
    ("absurd vehicle speed", {"vehicle_speed_mps": 1e4}, True),
    ("NaN acceleration", {"vehicle_accel_mps2": float("nan")}, True),
]


@pytest.mark.fault(case=MESSAGES, fault="PowertrainDemand with NaN/inf/negative dt, NaN/inf torque, NaN/negative/"
                   "absurd (1e5 rad/s) shaft speed, soe 1.5 / -0.2 / NaN, NaN or absurd vehicle speed, NaN accel",
                   expected="EmsNode never publishes NaN: status FALLBACK with the fallback split, balanced "
                   "(engine + motor + brake = demand) whenever the demand torque is known and some component can "
                   "turn; counted (invalid_demands), /diagnostics WARN; the next valid demand is decided normally")
def test_ems_answers_bad_demands_with_a_safe_fallback(rclpy_context, vehicle):
    from diagnostic_msgs.msg import DiagnosticArray
    from hev_ems_msgs.msg import PowertrainDemand, TorqueSplit
    from rclpy.node import Node

    from hev_ems_ros.ros.ems_node import EmsNode
    from hev_ems_ros.ros.rclpy_util import make_executor

    ems = EmsNode(context=rclpy_context, vehicle=vehicle)
    probe = Node("probe", context=rclpy_context, start_parameter_services=False)
    replies: dict[int, list] = {}
    diags = []
    probe.create_subscription(TorqueSplit, ros_env.TOPIC_TORQUE_SPLIT,
                              lambda m: replies.setdefault(m.step, []).append(m), ros_env.qos_torque_split())
    probe.create_subscription(DiagnosticArray, ros_env.TOPIC_DIAGNOSTICS, diags.append, ros_env.qos_diagnostics())
    pub = probe.create_publisher(PowertrainDemand, ros_env.TOPIC_DEMAND, ros_env.qos_demand())
    ex = make_executor(rclpy_context)
    ex.add_node(ems)
    ex.add_node(probe)
    k_em = vehicle.machine.speed_ratio_to_engine

    def ask(step, **fields):
        m = PowertrainDemand()
        base = {"dt_s": 1.0, "vehicle_speed_mps": 10.0, "vehicle_accel_mps2": 0.2, "gear": 2,
                "shaft_speed_radps": 150.0, "shaft_torque_nm": 40.0, "soe": 0.5}
        for name, value in (base | fields).items():
            setattr(m, name, value)
        m.step = step
        pub.publish(m)
        for _ in range(200):
            if step in replies:
                return replies[step][0]
            ex.spin_once(timeout_sec=0.01)
        raise AssertionError(f"no reply to step {step}")

    try:
        for _ in range(100):
            if pub.get_subscription_count() >= 1:
                break
            ex.spin_once(timeout_sec=0.01)
        first = ask(0)
        assert first.status in (STATUS_OK, STATUS_SATURATED) and math.isfinite(first.equivalence_factor)
        for i, (name, fields, balanced) in enumerate(BAD_DEMANDS, start=1):
            r = ask(i, **fields)
            torques = (r.engine_torque_nm, r.motor_torque_nm, r.brake_torque_nm)
            assert all(math.isfinite(t) for t in torques), (name, torques)
            assert r.status == STATUS_FALLBACK, (name, r.status)
            t_dem = fields.get("shaft_torque_nm", 40.0)
            delivered = k_em * r.motor_torque_nm + (r.engine_torque_nm if r.engine_on else 0.0) + r.brake_torque_nm
            if balanced:
                assert delivered == pytest.approx(t_dem, abs=1e-6 * max(1.0, abs(t_dem))), (name, torques)
            else:  # unknown torque, or no component can turn: nothing asked of the powertrain
                assert not r.engine_on and torques[:2] == (0.0, 0.0), (name, torques)
        last = ask(len(BAD_DEMANDS) + 1)
        assert last.status in (STATUS_OK, STATUS_SATURATED) and math.isfinite(last.equivalence_factor)
        assert ems.counts["invalid_demands"] == len(BAD_DEMANDS)
        assert ems.counts["fallback"] == len(BAD_DEMANDS)
        for _ in range(10):
            ex.spin_once(timeout_sec=0.01)
        assert warnings_from(diags, "hev_ems")
    finally:
        ex.shutdown()
        probe.destroy_node()
        ems.destroy_node()


# -- EMS killed and restarted (processes) --------------------------------------------------------



@pytest.mark.fault(case=GRAPH, fault="EMS process SIGKILLed at step 40 of a --processes run (no reply), then "
                   "started again by the loop",
                   expected="the run completes; the sim falls back (FLAG_FALLBACK on the steps without an EMS, from "
                   "step 40 on, counted) and pins the new EMS's publisher once the dead one has left the graph "
                   "(ems_changes 1; its replies before that are foreign, never applied); `hev-ems check` reports the "
                   "fallback count and steps")
def test_ems_killed_and_restarted_mid_run(tmp_path, monkeypatch, own_domain, vehicle, nedc, capsys):
    import fault_cores

    from hev_ems_ros import cli
    from hev_ems_ros.core.bag import BagReader
    from hev_ems_ros.ros.loop import run_closed_loop

    marker = tmp_path / "killed"
    monkeypatch.setenv(fault_cores.KILL_AT_ENV, "40")
    monkeypatch.setenv(fault_cores.MARKER_ENV, str(marker))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(HERE), os.environ.get("PYTHONPATH", "")) if p))
    bag = tmp_path / "restart.mcap"
    steps = 600
    result = run_closed_loop(nedc, vehicle, bag, {}, processes=True, max_steps=steps, reply_timeout_s=TIMEOUT_S,
                             core_factory=fault_cores.KillingEms, start_timeout_s=30.0)
    assert marker.is_file(), "the EMS did not reach step 40"
    s = result.summary
    assert s["complete"] and s["steps"] == steps, s
    assert result.ems_restarts == 1 and "started it again" in result.warnings[0]
    # the sim pinned the first EMS's publisher and took the restarted one once the dead one left the graph
    assert s["publisher_pinning"] and s["ems_changes"] == 1, s
    states = BagReader(bag).columns(ros_env.TOPIC_STATE)
    assert states["step"].tolist() == list(range(steps))
    fb = np.flatnonzero(states["flags"].astype(int) & FALLBACK)
    assert fb.size == s["fallbacks"] and s["fallbacks"] == s["timeouts"] >= 1
    assert fb[0] == 40 and fb[-1] < steps - 50, fb  # from the kill on, and the new EMS took over
    assert not (states["flags"][fb[-1] + 1:].astype(int) & FALLBACK).any()
    assert np.isfinite(states["soe"]).all() and states["demand_met"].all()

    capsys.readouterr()
    assert cli.main(["check", str(bag), "--method", "pmp", "--json"]) == 0
    import json

    data = json.loads(capsys.readouterr().out)
    assert data["fallback_steps"] == s["fallbacks"]
    assert data["fallback_step_ranges"][0][0] == 40
    assert sum(b - a + 1 for a, b in data["fallback_step_ranges"]) == s["fallbacks"]
    assert cli.main(["check", str(bag), "--method", "pmp"]) == 0
    out = capsys.readouterr().out
    assert f"fallback split on {s['fallbacks']} steps: 40" in out


# -- parameters ----------------------------------------------------------------------------------


@pytest.mark.fault(case=PARAMS, fault="EmsNode started with time_constant_s=-5, time_constant_s='fast', "
                   "s_min_rel=s_max_rel=1, strategy 'magic'; `hev-ems-node -p time_constant_s:=-5.0`",
                   expected="construction fails naming the parameter and the reason; the executable exits 2 with "
                   "one line on stderr, no traceback")
def test_ems_node_rejects_bad_parameters_at_start(rclpy_context, vehicle, capsys):
    from rclpy.parameter import Parameter

    from hev_ems_ros.ros import ems_node
    cases = [([Parameter("time_constant_s", value=-5.0)], ("time_constant_s", "out of range")),
             ([Parameter("time_constant_s", value="fast")], ("time_constant_s", "STRING")),
             ([Parameter("s_min_rel", value=1.0), Parameter("s_max_rel", value=1.0)], ("s_min_rel", "below")),
             ([Parameter("strategy", value="magic")], ("strategy", "magic", "unknown"))]
    for overrides, words in cases:
        with pytest.raises(Exception) as info:
            ems_node.EmsNode(context=rclpy_context, vehicle=vehicle, parameter_overrides=overrides)
        for w in words:
            assert w in str(info.value), (w, str(info.value))
    from rclpy.context import Context

    ctx = Context()  # an integer for a float parameter on the command line is that number
    import rclpy

    rclpy.init(context=ctx, args=["hev-ems-node", "--ros-args", "-p", "time_constant_s:=60"])
    try:
        n = ems_node.EmsNode(context=ctx, vehicle=vehicle)
        assert n.get_parameter("time_constant_s").value == 60.0
        n.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
    capsys.readouterr()
    assert ems_node.main(["hev-ems-node", "--ros-args", "-p", "time_constant_s:=-5.0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "time_constant_s" in err[0] and "Traceback" not in err[0]


@pytest.mark.fault(case=PARAMS, fault="SimNode started with reply_timeout_s=-1, reply_timeout_s='x', cycle "
                   "'nope', vehicle 'nope', mode 'warp'; `hev-sim-node -p reply_timeout_s:=-1.0`",
                   expected="UserError naming the parameter (or cycle/vehicle) and the reason; the executable "
                   "exits 2 with one line on stderr, no traceback")
def test_sim_node_rejects_bad_parameters_at_start(rclpy_context, capsys):
    from rclpy.parameter import Parameter

    from hev_ems_ros.ros import sim_node
    cases = [(Parameter("reply_timeout_s", value=-1.0), ("reply_timeout_s", "out of range")),
             (Parameter("reply_timeout_s", value="x"), ("reply_timeout_s", "STRING")),
             (Parameter("cycle", value="nope"), ("cycle", "nope")),
             (Parameter("vehicle", value="nope"), ("vehicle", "nope")),
             (Parameter("mode", value="warp"), ("mode", "warp"))]
    for override, words in cases:
        with pytest.raises(UserError) as info:
            sim_node.SimNode(context=rclpy_context, parameter_overrides=[override])
        for w in words:
            assert w in str(info.value), (w, str(info.value))
    capsys.readouterr()
    assert sim_node.main(["hev-sim-node", "--ros-args", "-p", "reply_timeout_s:=-1.0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "reply_timeout_s" in err[0] and "Traceback" not in err[0], err


@pytest.mark.fault(case=PARAMS, fault="SetParameters service calls (`ros2 param set` style) to a running EmsNode: "
                   "s_fixed=-1 (out of range), s_fixed='high' (type), s_min_rel=1 with s_max_rel=1 (inconsistent), "
                   "soe_target=0.95 (outside the battery window), vehicle (read-only); then s_fixed=2.5, "
                   "s_fixed=3 (an integer)",
                   expected="each invalid call: successful False with the reason, the split unchanged; the valid "
                   "ones: successful, the next TorqueSplit uses equivalence factor 2.5 (then 3.0)")
def test_runtime_parameter_changes_via_the_service(rclpy_context, vehicle):
    from hev_ems_msgs.msg import PowertrainDemand, TorqueSplit
    from rcl_interfaces.srv import SetParameters
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from hev_ems_ros.ros.ems_node import EmsNode
    from hev_ems_ros.ros.rclpy_util import make_executor

    ems = EmsNode(context=rclpy_context, vehicle=vehicle, parameter_overrides=[Parameter("strategy", value="fixed")])
    probe = Node("param_probe", context=rclpy_context, start_parameter_services=False)
    client = probe.create_client(SetParameters, f"/{ems.get_name()}/set_parameters")
    replies: dict[int, TorqueSplit] = {}
    probe.create_subscription(TorqueSplit, ros_env.TOPIC_TORQUE_SPLIT, lambda m: replies.__setitem__(m.step, m),
                              ros_env.qos_torque_split())
    pub = probe.create_publisher(PowertrainDemand, ros_env.TOPIC_DEMAND, ros_env.qos_demand())
    ex = make_executor(rclpy_context)
    ex.add_node(ems)
    ex.add_node(probe)

    def set_param(name, value):
        req = SetParameters.Request()
        req.parameters = [Parameter(name, value=value).to_parameter_msg()]
        future = client.call_async(req)
        ex.spin_until_future_complete(future, timeout_sec=5.0)
        assert future.done(), "no answer from the parameter service"
        return future.result().results[0]

    def step(k):
        m = PowertrainDemand(step=k, dt_s=1.0, vehicle_speed_mps=10.0, gear=2, shaft_speed_radps=150.0,
                             shaft_torque_nm=40.0, soe=0.5)
        pub.publish(m)
        for _ in range(200):
            if k in replies:
                return replies[k]
            ex.spin_once(timeout_sec=0.01)
        raise AssertionError(f"no reply to step {k}")

    try:
        assert client.wait_for_service(timeout_sec=5.0)
        for _ in range(100):
            if pub.get_subscription_count() >= 1:
                break
            ex.spin_once(timeout_sec=0.01)
        s0 = step(0).equivalence_factor
        assert math.isfinite(s0) and s0 != 2.5
        bad = [("s_fixed", -1.0, ("s_fixed", "out of range")), ("s_fixed", "high", ("Wrong parameter type",)),
               ("soe_target", 0.95, ("soe_target", "soe_limits")), ("vehicle", "other", ("read-only",))]
        for i, (name, value, words) in enumerate(bad, start=1):
            r = set_param(name, value)
            assert not r.successful, (name, value)
            for w in words:
                assert w in r.reason, (w, r.reason)
            assert step(i).equivalence_factor == s0  # nothing changed
        assert set_param("s_max_rel", 1.0).successful  # valid with s_min_rel 0.7
        clash = set_param("s_min_rel", 1.0)  # in range, but not below s_max_rel: our validation
        assert not clash.successful and "s_min_rel: 1 must be below s_max_rel (1)" in clash.reason, clash.reason
        assert ems.get_parameter("s_min_rel").value == 0.7
        ok = set_param("s_fixed", 2.5)
        assert ok.successful, ok.reason
        after = step(len(bad) + 1)
        assert after.equivalence_factor == 2.5 and after.status in (STATUS_OK, STATUS_SATURATED)
        assert ems.get_parameter("s_fixed").value == 2.5
        as_int = set_param("s_fixed", 3)  # `ros2 param set /hev_ems s_fixed 3` sends an integer
        assert as_int.successful, as_int.reason
        assert step(len(bad) + 2).equivalence_factor == 3.0
    finally:
        ex.shutdown()
        probe.destroy_node()
        ems.destroy_node()


# -- foreign replies: another run, another publisher --------------------------------------------

FOREIGN = "ROS graph: foreign EMS replies"


class Rogue:
    """A second publisher on /hev/torque_split answering every demand with a well-formed split for
    the right step: all-electric (engine off, the machine alone, brake balancing), so that a reply
    applied by mistake shows in the state. ``run_id`` per step: 'wrong' (the demand's + 1),
    'missing' (0) or 'same' (the demand's own: only the GID pin can tell it apart). ``monitor``:
    it also subscribes /hev/state and /hev/torque_split, as a recorder does, so that a run started
    with ``monitors=1`` waits for it before step 0."""

    def __init__(self, context, vehicle, kinds, monitor: bool = False):
        from hev_ems_msgs.msg import PowertrainDemand, PowertrainState, TorqueSplit
        from rclpy.node import Node

        self.node = Node("rogue_ems", context=context, start_parameter_services=False)
        self.k_em = vehicle.machine.speed_ratio_to_engine
        self.kinds = kinds  # step -> kind (absent: silent)
        self.sent = {"wrong": 0, "missing": 0, "same": 0}
        self._cls = TorqueSplit
        self.pub = self.node.create_publisher(TorqueSplit, ros_env.TOPIC_TORQUE_SPLIT, ros_env.qos_torque_split())
        self.node.create_subscription(PowertrainDemand, ros_env.TOPIC_DEMAND, self.on_demand, ros_env.qos_demand())
        # a second node, never spun: its subscriptions count in the graph, but cost the rogue nothing
        self.monitor = Node("rogue_monitor", context=context, start_parameter_services=False) if monitor else None
        if self.monitor is not None:
            self.monitor.create_subscription(PowertrainState, ros_env.TOPIC_STATE, lambda _m: None,
                                             ros_env.qos_state())
            self.monitor.create_subscription(TorqueSplit, ros_env.TOPIC_TORQUE_SPLIT, lambda _m: None,
                                             ros_env.qos_torque_split())

    def destroy(self) -> None:
        for n in (self.node, self.monitor):
            if n is not None:
                n.destroy_node()

    def on_demand(self, d) -> None:
        kind = self.kinds.get(int(d.step))
        if kind is None:
            return
        m = self._cls()
        m.step = int(d.step)
        m.engine_on = False
        m.motor_torque_nm = 5.0
        m.brake_torque_nm = float(d.shaft_torque_nm) - self.k_em * 5.0
        m.equivalence_factor = float("nan")
        m.run_id = {"wrong": (int(d.run_id) + 1) % 2**64, "missing": 0, "same": int(d.run_id)}[kind]
        self.pub.publish(m)
        self.sent[kind] += 1


def run_with_rogue(context, vehicle, cycle, rogue_kinds, script=None, steps=STEPS, timeout_s=TIMEOUT_S,
                   restart_at=None):
    """SimNode against ScriptedEms plus a Rogue; (sim counts after the last replies, summary, states,
    diagnostics, ems, rogue). ``restart_at``: the EMS's publisher is replaced by a new one (another
    GID) after it answered that step, as a restarted EMS would be."""
    from diagnostic_msgs.msg import DiagnosticArray
    from hev_ems_msgs.msg import PowertrainState
    from rclpy.parameter import Parameter

    from hev_ems_ros.ros.rclpy_util import make_executor
    from hev_ems_ros.ros.sim_node import SimNode

    ems = ScriptedEms(context, vehicle, script or {})
    rogue = Rogue(context, vehicle, rogue_kinds)
    if restart_at is not None:
        answer = ems.on_demand

        def on_demand(d, answer=answer) -> None:
            answer(d)
            if int(d.step) == restart_at:
                ems.node.destroy_publisher(ems.pub)
                ems.pub = ems.node.create_publisher(type(ems.msg(0, False, 0, 0, 0)), ros_env.TOPIC_TORQUE_SPLIT,
                                                    ros_env.qos_torque_split())

        ems.node.destroy_subscription(next(iter(ems.node.subscriptions)))
        from hev_ems_msgs.msg import PowertrainDemand

        ems.node.create_subscription(PowertrainDemand, ros_env.TOPIC_DEMAND, on_demand, ros_env.qos_demand())
    overrides = [Parameter("max_steps", value=steps), Parameter("reply_timeout_s", value=timeout_s),
                 Parameter("wait_for_subscribers", value=1), Parameter("start_timeout_s", value=10.0)]
    sim = SimNode(context=context, vehicle=vehicle, cycle=cycle, parameter_overrides=overrides)
    states, diags = [], []
    sim.create_subscription(PowertrainState, ros_env.TOPIC_STATE, states.append, ros_env.qos_state())
    sim.create_subscription(DiagnosticArray, ros_env.TOPIC_DIAGNOSTICS, diags.append, ros_env.qos_diagnostics())
    ex = make_executor(context)
    for n in (sim, ems.node, rogue.node):
        ex.add_node(n)
    try:
        summary = sim.run(ex)
        for _ in range(50):  # the replies to the last demand, the last states
            ex.spin_once(timeout_sec=0.02)
        counts = dict(sim.counts)
    finally:
        ex.shutdown()
        for n in (sim, ems.node, rogue.node):
            n.destroy_node()
    return counts, summary, sorted(states, key=lambda s: s.step), diags, ems, rogue


@pytest.mark.fault(case=FOREIGN, fault="a rogue publisher on /hev/torque_split answers every demand with a "
                   "well-formed all-electric split for the right step: with a wrong run id (steps 0-39), with no "
                   "run id (40-69), with this run's id from its own publisher (70-99); the EMS is silent at steps "
                   "20 and 75",
                   expected="no rogue reply is ever applied (every state is the EMS's split, the silent steps get the "
                   "fallback split); foreign_replies counts each rogue reply by kind (foreign_run_replies, "
                   "foreign_publisher_replies); /diagnostics WARN; one log line per rogue sender")
def test_rogue_replies_are_never_applied_and_counted(rclpy_context, vehicle, nedc, demand, capfd):
    kinds = {k: "wrong" for k in range(40)} | {k: "missing" for k in range(40, 70)} | \
        {k: "same" for k in range(70, STEPS)}
    counts, summary, states, diags, ems, rogue = run_with_rogue(rclpy_context, vehicle, nedc, kinds,
                                                               script={20: "silent", 75: "silent"})
    assert summary.complete and [s.step for s in states] == list(range(STEPS))
    assert summary.publisher_pinning and summary.run_id != 0
    assert rogue.sent == {"wrong": 40, "missing": 30, "same": 30}
    assert counts["foreign_run_replies"] == 70 and counts["foreign_publisher_replies"] == 30
    assert counts["foreign_replies"] == 100 and counts["ems_changes"] == 0
    assert counts["ignored_replies"] == 0  # foreign replies are not mistaken for late or duplicate ones
    assert fallback_steps(states) == [20, 75] and summary.timeouts == 2
    for k in (20, 75):
        assert_fallback_split_applied(vehicle, demand, states, k)
    for k in range(STEPS):
        if k not in (20, 75):
            assert states[k].motor_torque_nm == pytest.approx(ems.sent[k][2], abs=1e-9), k
            assert states[k].engine_on == ems.sent[k][0], k
    warn = warnings_from(diags)
    assert warn and any("foreign EMS replies ignored" in w.message for w in warn)
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if "ignoring a foreign EMS reply" in ln]
    assert len(lines) == 3, lines  # one per sender: wrong run id, no run id, another publisher
    assert "is not this run's" in lines[0] and "carries no run id" in lines[1] and "not the pinned EMS" in lines[2]


@pytest.mark.fault(case=FOREIGN, fault="the EMS's publisher goes away at step 30 and a new one (another GID, as a "
                   "restarted EMS) answers from step 31; a rogue with a wrong run id answers throughout",
                   expected="the sim pins the new publisher once the old one has left the graph (ems_changes 1) and "
                   "the run goes on with the EMS's split; the rogue's replies are still never applied")
def test_restarted_ems_publisher_is_accepted(rclpy_context, vehicle, nedc):
    kinds = {k: "wrong" for k in range(STEPS)}
    counts, summary, states, _, ems, rogue = run_with_rogue(rclpy_context, vehicle, nedc, kinds, restart_at=30)
    assert summary.complete and [s.step for s in states] == list(range(STEPS))
    assert counts["ems_changes"] == 1 and counts["foreign_run_replies"] == rogue.sent["wrong"] == STEPS
    assert counts["foreign_publisher_replies"] == 0
    fb = fallback_steps(states)
    assert all(31 <= k <= 33 for k in fb), fb  # at most the new publisher's first replies, lost to matching
    for k in range(34, STEPS):
        assert states[k].motor_torque_nm == pytest.approx(ems.sent[k][2], abs=1e-9), k


@pytest.mark.fault(case=PARAMS, fault="SetParameters calls to a running SimNode: reply_timeout_s=0.2 and =1 (an "
                   "integer), fallback_policy 'abort' then 'bogus', cycle 'wltc_class3b' and initial_soe 0.6 "
                   "(read-only)",
                   expected="reply_timeout_s and fallback_policy are applied (the node uses the new values); 'bogus' "
                   "is refused with the choices; the read-only ones are refused with the reason and stay as they were")
def test_sim_runtime_parameters_are_applied_or_refused(rclpy_context, vehicle, nedc):
    from rcl_interfaces.srv import SetParameters
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from hev_ems_ros.ros.rclpy_util import make_executor
    from hev_ems_ros.ros.sim_node import SimNode

    sim = SimNode(context=rclpy_context, vehicle=vehicle, cycle=nedc)
    probe = Node("sim_param_probe", context=rclpy_context, start_parameter_services=False)
    client = probe.create_client(SetParameters, f"/{sim.get_name()}/set_parameters")
    ex = make_executor(rclpy_context)
    ex.add_node(sim)
    ex.add_node(probe)

    def set_param(name, value):
        req = SetParameters.Request()
        req.parameters = [Parameter(name, value=value).to_parameter_msg()]
        future = client.call_async(req)
        ex.spin_until_future_complete(future, timeout_sec=5.0)
        assert future.done(), "no answer from the parameter service"
        return future.result().results[0]

    try:
        assert client.wait_for_service(timeout_sec=5.0)
        assert set_param("reply_timeout_s", 0.2).successful
        assert sim.p["reply_timeout_s"] == 0.2 and sim.get_parameter("reply_timeout_s").value == 0.2
        assert set_param("reply_timeout_s", 1).successful and sim.p["reply_timeout_s"] == 1.0
        assert set_param("fallback_policy", "abort").successful and sim.p["fallback_policy"] == "abort"
        bad = set_param("fallback_policy", "bogus")
        assert not bad.successful and "rule, abort" in bad.reason and sim.p["fallback_policy"] == "abort"
        for name, value in (("cycle", "wltc_class3b"), ("initial_soe", 0.6)):
            r = set_param(name, value)
            assert not r.successful and "read-only" in r.reason, (name, r.reason)
        assert sim.get_parameter("cycle").value == "nedc" and sim.p["initial_soe"] == 0.5
        assert sim.cycle.name == "nedc"
        # applied means used: with abort and no EMS, the first step ends the run
        sim.set_parameters([Parameter("reply_timeout_s", value=0.05)])
        summary = sim.run(ex, wait=False)
        assert summary.aborted and summary.steps == 0
    finally:
        ex.shutdown()
        probe.destroy_node()
        sim.destroy_node()


@pytest.mark.fault(case=FOREIGN, fault="`hev-ems run --processes` (EMS and sim processes) with a rogue in a third "
                   "process answering every demand: wrong run id for steps 0-9, then this run's id from its own "
                   "publisher",
                   expected="the recorded run is number for number the plain Python closed loop (no rogue reply "
                   "applied); the sim counts the rogue's replies as foreign (by kind)")
def test_rogue_in_another_process_is_never_applied(tmp_path, own_domain, vehicle, nedc):
    import threading

    import rclpy
    from rclpy.context import Context

    from hev_ems_ros.core.bag import BagReader
    from hev_ems_ros.ros.loop import run_closed_loop
    from hev_ems_ros.ros.rclpy_util import make_executor

    steps = 80
    ros_env.ensure_local_dds()  # the rogue: the same domain and transport as the run's processes
    context = Context()
    rclpy.init(context=context)
    rogue = Rogue(context, vehicle, {k: "wrong" if k < 10 else "same" for k in range(steps)}, monitor=True)
    ex = make_executor(context, "single")
    ex.add_node(rogue.node)
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set() and context.ok():
            ex.spin_once(timeout_sec=0.02)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    try:
        result = run_closed_loop(nedc, vehicle, tmp_path / "r.mcap", {}, processes=True, max_steps=steps,
                                 start_timeout_s=30.0, monitors=1,  # step 0 waits for the rogue's discovery
                                 reply_timeout_s=10.0)  # no fallback on a loaded machine (the rogue is the test)
    finally:
        stop.set()
        thread.join(5.0)
        ex.shutdown()
        rogue.destroy()
        rclpy.shutdown(context=context)
    s = result.summary
    assert s["complete"] and s["fallbacks"] == 0 and s["publisher_pinning"], s
    # The rogue's process keeps no pace with the lockstep run: on a loaded machine it lags behind the
    # EMS (and may skip demands: keep last 10), and its replies to the last steps come after the sim
    # has finished. So the counts are bounded, not exact (the in-process test pins them exactly);
    # a reply counted under the wrong kind would still break a bound (no 'same' before step 10,
    # no 'wrong' after it).
    assert rogue.sent["wrong"] >= 1 and rogue.sent["same"] >= 1, rogue.sent
    assert 0 < s["foreign_run_replies"] <= rogue.sent["wrong"], (s, rogue.sent)
    assert 0 < s["foreign_publisher_replies"] <= rogue.sent["same"], (s, rogue.sent)
    from hev_ems_ros.core.plant import Plant

    core, fuel, x = OnlineEms(vehicle), 0.0, 0.5
    d = compute_demand(nedc, vehicle)
    plant = Plant(vehicle)
    core.reset(x)
    was_on = False
    for k in range(steps):
        dec = core.decide(k, float(d.dt_s[k]), float(d.shaft_speed_radps[k]), float(d.shaft_torque_nm[k]),
                         int(d.gear[k]), x, vehicle_speed_mps=float(d.speed_mps[k]),
                         vehicle_accel_mps2=float(d.accel_mps2[k]))
        out = plant.step(d, k, x, dec.engine_on, dec.engine_torque_nm, dec.motor_torque_nm, dec.brake_torque_nm,
                         engine_was_on=was_on)
        fuel += out.fuel_rate_gps * float(d.dt_s[k]) + out.start_fuel_g
        x, was_on = out.soe, bool(out.engine_on)
    assert s["soe_final"] == pytest.approx(x, abs=1e-12) and s["fuel_g"] == pytest.approx(fuel, rel=1e-12, abs=1e-12)
    states = BagReader(tmp_path / "r.mcap").columns(ros_env.TOPIC_STATE)
    assert states["step"].tolist() == list(range(steps))
