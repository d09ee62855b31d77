"""The closed-loop runner: sim + EMS + recorder, in one process (default) or as processes.

In-process (default): one rclpy Context, one executor (the EventsExecutor where rclpy has it,
else the SingleThreadedExecutor) holding SimNode, EmsNode and a Recorder on raw subscriptions
that hands the CDR bytes to ``BagWriter.write``. The run information (vehicle files, cycle CSV,
EMS parameters in force) is written into the bag BEFORE the first step; the sim's summary and
the EMS decision times are added as metadata ``hev_ems.summary`` at the end. Ctrl-C ends the run
early and still closes the bag (the file is complete and readable).

``processes=True``: the EMS (``python -m hev_ems_ros.node``) and the sim (``python -m
hev_sim_node``) run as separate processes with the whole environment passed on (the ROS wheels'
bootstrap needs it, ROS_WHEELS.md); this process records. The sim waits for its subscribers (EMS
and recorder) to match before the first demand. DDS discovery is widened from OFF to LOCALHOST
for the run (never beyond this machine unless the user set it).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import yaml

from . import ros_env
from .bag import BagWriter
from .errors import UserError

SUMMARY_METADATA = "hev_ems.summary"


@dataclass
class LoopResult:
    """What a closed-loop run did. ``summary``: the sim's SimSummary as a dict; ``decision``: EMS
    decide() compute time (p50/p99/max us); ``recorded``: messages per topic in the bag."""

    bag_path: Path | None
    summary: dict[str, Any]
    decision: dict[str, Any]
    ems_counts: dict[str, Any]
    params: dict[str, Any]
    processes: bool
    executor: str
    setup_s: float
    loop_s: float
    recorded: dict[str, int] = field(default_factory=dict)

    @property
    def interrupted(self) -> bool:
        return bool(self.summary.get("interrupted"))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["bag_path"] = str(self.bag_path) if self.bag_path else None
        return d


def _resolve(cycle, vehicle):
    from .cycles import Cycle, load_cycle
    from .vehicle import Vehicle, load_vehicle

    veh = vehicle if isinstance(vehicle, Vehicle) else load_vehicle(vehicle)
    cyc = cycle if isinstance(cycle, Cycle) else load_cycle(cycle if cycle is not None else "nedc")
    return cyc, veh


def _vehicle_spec(vehicle) -> str:
    src = vehicle.source
    return src.split(":", 1)[1] if src.startswith("builtin:") else src


def _to_parameters(values: dict[str, Any]):
    from rclpy.parameter import Parameter

    return [Parameter(k, value=v) for k, v in values.items()]


def _run_info(bag: BagWriter, cycle, vehicle, params: dict[str, Any], extra: dict[str, Any]) -> None:
    from .vehicle import vehicle_files

    try:
        cycle_csv = Path(cycle.source).read_bytes()
    except OSError as exc:
        raise UserError(f"cannot read the cycle file {cycle.source} for the recording: {exc}") from None
    bag.write_run_info(vehicle_files(vehicle), cycle_csv, params, cycle_name=cycle.name,
                       vehicle_name=vehicle.name, extra=extra)


def run_closed_loop(cycle="nedc", vehicle=None, bag_path: str | os.PathLike | None = None,
                    ems_params: dict[str, Any] | None = None, processes: bool = False, *,
                    strategy: str = "adaptive", soe0: float = 0.5, max_steps: int = 0,
                    reply_timeout_s: float = 1.0, mode: str = "lockstep", rate_hz: float = 10.0,
                    executor: str = "auto", core_factory=None, plan=None, record_clock: bool = False,
                    start_timeout_s: float = 30.0) -> LoopResult:
    """Run one cycle in the closed loop and record it to ``bag_path`` (None: no recording).

    ``cycle``/``vehicle``: objects, names or paths. ``ems_params``: OnlineEms parameters (the rest
    keep their defaults); ``strategy``: adaptive | fixed | plan. ``max_steps`` > 0 stops early.
    ``core_factory``/``plan``: in-process only (a class with OnlineEms's interface; a plan)."""
    cyc, veh = _resolve(cycle, vehicle)
    validate_ems_params(strategy, ems_params or {}, core_factory)
    ros_env.ensure_local_dds()
    bag = BagWriter(bag_path) if bag_path is not None else None
    try:
        if processes:
            if plan is not None:
                raise UserError("a plan object can only be given to an in-process run")
            return _run_processes(cyc, veh, bag, dict(ems_params or {}), strategy, soe0, max_steps,
                                  reply_timeout_s, mode, rate_hz, record_clock, start_timeout_s, core_factory)
        return _run_in_process(cyc, veh, bag, dict(ems_params or {}), strategy, soe0, max_steps,
                               reply_timeout_s, mode, rate_hz, executor, core_factory, plan, record_clock)
    finally:
        if bag is not None:
            bag.close()


def validate_ems_params(strategy: str, ems_params: dict[str, Any], core_factory=None) -> None:
    """UserError naming unknown EMS parameters, bad values or an unknown strategy (before any
    node starts: rclpy would silently ignore an override of an undeclared name)."""
    from .core import STRATEGIES, default_core_factory

    if strategy not in STRATEGIES:
        raise UserError(f"strategy {strategy!r} unknown (choose from {', '.join(STRATEGIES)})")
    try:
        factory = core_factory or default_core_factory()
    except ImportError as exc:
        raise UserError(f"the online EMS strategy is not available: {exc}") from None
    spec = getattr(factory, "PARAMETERS", {})
    unknown = [k for k in ems_params if k not in spec]
    if unknown:
        raise UserError(f"unknown EMS parameter(s) {', '.join(unknown)}; known: {', '.join(spec) or 'none'}")
    problems = []
    for name, value in ems_params.items():
        default, _, bounds = spec[name]
        if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
            value = ems_params[name] = float(value)
        if type(value) is not type(default):
            problems.append(f"{name}: expected {type(default).__name__}, got {value!r}")
        elif bounds is not None and isinstance(value, (int, float)) and not bounds[0] <= value <= bounds[1]:
            problems.append(f"{name}: {value} outside [{bounds[0]}, {bounds[1]}]")
    validate = getattr(factory, "validate_params", None)
    if not problems and validate is not None:
        merged = {k: v[0] for k, v in spec.items()}
        merged.update(ems_params)
        problems = list(validate(merged))
    if problems:
        raise UserError("EMS parameters: " + "; ".join(problems))


def _topics(record_clock: bool) -> tuple[str, ...]:
    from hev_sim_node.recorder import DEFAULT_TOPICS

    return DEFAULT_TOPICS + ((ros_env.TOPIC_CLOCK,) if record_clock else ())


def _run_in_process(cyc, veh, bag, ems_params, strategy, soe0, max_steps, reply_timeout_s, mode, rate_hz,
                    executor_kind, core_factory, plan, record_clock) -> LoopResult:
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from hev_sim_node.node import SimNode
    from hev_sim_node.recorder import Recorder

    from .node import EmsNode
    from .ros_util import executor_name, make_executor

    t_setup = time.perf_counter()
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    nodes: list = []
    executor = None
    try:
        ems = EmsNode(context=context, vehicle=veh, core_factory=core_factory, plan=plan,
                      parameter_overrides=_to_parameters({"strategy": strategy, **ems_params}))
        nodes.append(ems)
        sim = SimNode(context=context, vehicle=veh, cycle=cyc, fallback=ems.core.fallback_split,
                      parameter_overrides=_to_parameters({
                          "initial_soe": float(soe0), "max_steps": int(max_steps),
                          "reply_timeout_s": float(reply_timeout_s), "mode": mode, "rate_hz": float(rate_hz),
                          "wait_for_subscribers": 2 if bag is not None else 1, "start_timeout_s": 10.0,
                          "cycle": cyc.name, "vehicle": _vehicle_spec(veh)}))
        nodes.append(sim)
        executor = make_executor(context, executor_kind)
        recorder = None
        if bag is not None:
            extra = _extra(sim, strategy, mode, False, executor)
            if core_factory is not None:
                from .core import core_path

                extra["core_class"] = core_path(core_factory)
            _run_info(bag, cyc, veh, ems.params, extra)
            recorder = Recorder(bag, _topics(record_clock), context=context)
            nodes.append(recorder)
        for n in nodes:
            executor.add_node(n)
        setup_s = time.perf_counter() - t_setup
        summary = sim.run(executor)
        loop_s = summary.wall_s
        try:
            ems.publish_diagnostics()
            if recorder is not None:
                _drain(executor, recorder, summary.steps, context)
        except KeyboardInterrupt:
            summary.interrupted = True
        decision = ems.decision_stats()
        result = LoopResult(bag_path=bag.path if bag else None, summary=summary.to_dict(), decision=decision,
                            ems_counts=dict(ems.counts), params=ems.params, processes=False,
                            executor=executor_name(executor), setup_s=setup_s, loop_s=loop_s,
                            recorded=dict(recorder.counts) if recorder else {})
        if bag is not None:
            bag.add_metadata(SUMMARY_METADATA, {"json": json.dumps(result.to_dict(), default=str)})
        return result
    finally:
        if executor is not None:
            executor.shutdown()
        for n in reversed(nodes):
            n.destroy_node()
        if context.ok():
            rclpy.shutdown(context=context)


def _extra(sim, strategy, mode, processes, executor) -> dict[str, Any]:
    from .ros_util import executor_name

    return {"soe0": sim.p["initial_soe"], "steps": sim.n_steps, "steps_cycle": sim.demand.steps,
            "strategy": strategy, "mode": mode, "processes": processes,
            "executor": executor_name(executor) if executor is not None else "",
            "reply_timeout_s": sim.p["reply_timeout_s"], "created_unix_s": time.time()}


def _drain(executor, recorder, steps: int, context, timeout_s: float = 2.0) -> None:
    """Spin until the recorder has every step's demand, reply and state (or the timeout)."""
    want = {ros_env.TOPIC_DEMAND: steps, ros_env.TOPIC_TORQUE_SPLIT: steps, ros_env.TOPIC_STATE: steps}
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and context.ok():
        if all(recorder.counts.get(t, 0) >= n for t, n in want.items()):
            # one more short spin for /diagnostics published at the end
            executor.spin_once(timeout_sec=0.01)
            return
        executor.spin_once(timeout_sec=0.02)


@contextmanager
def _discovery_for_processes():
    """Cross-process runs need discovery: OFF (tests) is widened to LOCALHOST for the run."""
    old = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")
    if old == "OFF":
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    try:
        yield
    finally:
        if old == "OFF":
            os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = old


def subprocess_env() -> dict[str, str]:
    """The environment for node processes: all of ours (bootstrap guard and LD_LIBRARY_PATH
    together, ROS_WHEELS.md), with the repo on PYTHONPATH when running from a checkout."""
    env = dict(os.environ)
    repo = str(Path(__file__).resolve().parents[1])
    paths = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    if repo not in paths:
        env["PYTHONPATH"] = os.pathsep.join([repo, *paths])
    return env


def _run_processes(cyc, veh, bag, ems_params, strategy, soe0, max_steps, reply_timeout_s, mode, rate_hz,
                   record_clock, start_timeout_s, core_factory=None) -> LoopResult:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from hev_sim_node.recorder import Recorder

    from .core import core_path
    from .ros_util import make_executor

    core_class = core_path(core_factory) if core_factory is not None else ""
    t_setup = time.perf_counter()
    with _discovery_for_processes(), tempfile.TemporaryDirectory(prefix="hev-ems-loop-") as tmp:
        tmpd = Path(tmp)
        ems_yaml = tmpd / "ems.yaml"
        ems_yaml.write_text(yaml.safe_dump({"hev_ems": {"ros__parameters": {
            "vehicle": _vehicle_spec(veh), "strategy": strategy, "core_class": core_class, **ems_params}}}))
        summary_path = tmpd / "summary.json"
        sim_values = {"cycle": cyc.source, "vehicle": _vehicle_spec(veh), "initial_soe": float(soe0),
                      "max_steps": int(max_steps), "reply_timeout_s": float(reply_timeout_s), "mode": mode,
                      "rate_hz": float(rate_hz), "wait_for_subscribers": 2 if bag is not None else 1,
                      "start_timeout_s": float(start_timeout_s), "summary_path": str(summary_path),
                      "core_class": core_class}
        sim_yaml = tmpd / "sim.yaml"
        sim_yaml.write_text(yaml.safe_dump({"hev_sim": {"ros__parameters": sim_values}}))
        env = subprocess_env()
        context = Context()
        rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
        procs: dict[str, subprocess.Popen] = {}
        logs = {name: open(tmpd / f"{name}.log", "w+b") for name in ("ems", "sim")}  # noqa: SIM115
        recorder = None
        executor = make_executor(context)
        last_ems_diag: dict[str, str] = {}
        diag_node = None
        try:
            if bag is not None:
                # the parameters as the EMS will hold them: the defaults of its core, overridden
                params = {"strategy": strategy, **_core_defaults(core_factory), **ems_params}
                extra = {"soe0": float(soe0), "steps": int(max_steps) or None, "strategy": strategy, "mode": mode,
                         "processes": True, "reply_timeout_s": float(reply_timeout_s), "created_unix_s": time.time()}
                if core_class:
                    extra["core_class"] = core_class
                _run_info(bag, cyc, veh, params, extra)
                recorder = Recorder(bag, _topics(record_clock), context=context)
                executor.add_node(recorder)
            from rclpy.node import Node

            diag_node = Node("hev_loop_monitor", context=context, start_parameter_services=False)

            def on_diag(msg) -> None:
                for st in msg.status:
                    if st.hardware_id == "hev_ems":
                        last_ems_diag.clear()
                        last_ems_diag.update({kv.key: kv.value for kv in st.values})

            diag_node.create_subscription(DiagnosticArray, ros_env.TOPIC_DIAGNOSTICS, on_diag,
                                          ros_env.qos_diagnostics())
            executor.add_node(diag_node)
            procs["ems"] = subprocess.Popen(
                [sys.executable, "-m", "hev_ems_ros.node", "--ros-args", "--params-file", str(ems_yaml)],
                env=env, stdout=logs["ems"], stderr=subprocess.STDOUT)
            procs["sim"] = subprocess.Popen(
                [sys.executable, "-m", "hev_sim_node", "--ros-args", "--params-file", str(sim_yaml)],
                env=env, stdout=logs["sim"], stderr=subprocess.STDOUT)
            setup_s = time.perf_counter() - t_setup
            t_loop = time.perf_counter()
            interrupted = False
            try:
                while procs["sim"].poll() is None:
                    if procs["ems"].poll() is not None:
                        break
                    executor.spin_once(timeout_sec=0.05)
            except KeyboardInterrupt:
                interrupted = True
                _stop(procs["sim"], 10.0)
            loop_s = time.perf_counter() - t_loop
            if procs["sim"].poll() is None:  # the EMS died first
                _stop(procs["sim"], 5.0)
            summary = json.loads(summary_path.read_text()) if summary_path.is_file() else None
            if summary is None:
                raise UserError("the sim process ended without a summary (exit status "
                                f"{procs['sim'].returncode}):\n{_tail(logs['sim'])}\nEMS:\n{_tail(logs['ems'])}")
            summary["interrupted"] = summary.get("interrupted", False) or interrupted
            if recorder is not None:
                try:
                    _drain(executor, recorder, int(summary["steps"]), context)
                except KeyboardInterrupt:
                    summary["interrupted"] = True
            decision = {"decisions": _num(last_ems_diag.get("demands")),
                        "p50_us": _num(last_ems_diag.get("decision_p50_us")),
                        "p99_us": _num(last_ems_diag.get("decision_p99_us")), "max_us": None,
                        "note": "from the EMS process's last /diagnostics"}
            counts = {k: _num(last_ems_diag.get(k)) for k in ("demands", "ok", "saturated", "fallback", "errors")}
            result = LoopResult(bag_path=bag.path if bag else None, summary=summary, decision=decision,
                                ems_counts=counts, params={"strategy": strategy, **ems_params}, processes=True,
                                executor="processes", setup_s=setup_s, loop_s=loop_s,
                                recorded=dict(recorder.counts) if recorder else {})
            if bag is not None:
                bag.add_metadata(SUMMARY_METADATA, {"json": json.dumps(result.to_dict(), default=str)})
            return result
        finally:
            for name in ("sim", "ems"):
                if name in procs:
                    _stop(procs[name], 5.0)
            for f in logs.values():
                f.close()
            executor.shutdown()
            for n in (recorder, diag_node):
                if n is not None:
                    n.destroy_node()
            if context.ok():
                rclpy.shutdown(context=context)


def _core_defaults(core_factory=None) -> dict[str, Any]:
    try:
        from .core import default_core_factory

        factory = core_factory or default_core_factory()
    except ImportError:
        return {}
    return {k: v[0] for k, v in getattr(factory, "PARAMETERS", {}).items()}


def _num(text):
    try:
        return float(text) if text not in (None, "None") else None
    except ValueError:
        return None


def _stop(proc: subprocess.Popen, timeout_s: float) -> None:
    """SIGINT (the nodes end cleanly on it), then SIGKILL after ``timeout_s``."""
    import signal

    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5.0)


def _tail(f, n: int = 2000) -> str:
    f.flush()
    f.seek(0)
    return f.read().decode("utf-8", "replace")[-n:]
