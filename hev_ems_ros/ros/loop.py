"""The closed-loop runner: sim + EMS + recorder, in one process (default) or as processes.

In-process (default): one rclpy Context, one executor (the EventsExecutor where rclpy has it,
else the SingleThreadedExecutor) holding SimNode, EmsNode and a Recorder on raw subscriptions
that hands the CDR bytes to ``BagWriter.write``. The run information (vehicle files, cycle CSV,
EMS parameters in force) is written into the bag BEFORE the first step (``bag.record_run_info``);
the sim's summary and the EMS decision times are added at the end as the bag module's one
end-of-run record (``bag.RunSummary``, metadata ``hev_ems.summary``; ``LoopResult`` is that record,
whose ``summary`` also holds the sim's ``run_id`` and ``foreign_replies``). Ctrl-C ends the run
early and still closes the bag (the file is complete and readable).

``processes=True``: the EMS (``python -m hev_ems_ros.ros.ems_node``) and the sim (``python -m
hev_sim_node``) run as separate processes with the whole environment passed on (the ROS wheels'
bootstrap needs it, docs/ROS_WHEELS.md); this process records. The sim waits for its subscribers (EMS
and recorder) to match before the first demand. DDS discovery is widened from OFF to LOCALHOST
for the run (never beyond this machine unless the user set it). An EMS process that dies during
the run (a crash or a kill; not exit status 2, a configuration error) is started again, up to
``ems_respawns`` times: meanwhile the sim applies its fallback split (FLAG_FALLBACK, counted) and
goes back to the EMS once the new one answers; ``LoopResult.ems_restarts`` counts the restarts.

Recording faults: an unwritable bag path is a UserError before anything starts; a write that
fails during the run (disk full) stops the recording only: the run goes on, the error is logged
when it happens and returned in ``LoopResult.recording_error`` together with the whole summary.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from hev_ems_ros.core.bag import BagWriter, RunSummary, record_run_info
from hev_ems_ros.core.errors import UserError
from hev_ems_ros.ros import env as ros_env

# What a closed-loop run did: the bag module's end-of-run record (one schema for every recorder).
LoopResult = RunSummary


@dataclass(frozen=True)
class LoopConfig:
    """One closed-loop run's settings (see ``run_closed_loop``), resolved: Cycle and Vehicle objects."""

    cycle: Any
    vehicle: Any
    ems_params: dict[str, Any]
    strategy: str = "adaptive"
    soe0: float = 0.5
    max_steps: int = 0
    reply_timeout_s: float = 1.0
    mode: str = "lockstep"
    rate_hz: float = 10.0
    executor: str = "auto"
    core_factory: Any = None
    plan: Any = None
    record_clock: bool = False
    start_timeout_s: float = 30.0
    ems_respawns: int = 3
    monitors: int = 0

    def sim_values(self, recording: bool) -> dict[str, Any]:
        """The sim parameters of this run: before step 0 the sim waits for the EMS, the recorder
        (``recording``) and the ``monitors``."""
        wait_for_subscribers = 1 + int(recording) + self.monitors
        return {"cycle": self.cycle.name, "vehicle": _vehicle_spec(self.vehicle), "initial_soe": float(self.soe0),
                "max_steps": int(self.max_steps), "reply_timeout_s": float(self.reply_timeout_s), "mode": self.mode,
                "rate_hz": float(self.rate_hz), "wait_for_subscribers": wait_for_subscribers,
                "start_timeout_s": float(self.start_timeout_s)}


def _resolve(cycle, vehicle):
    from hev_ems_ros.core.cycles import Cycle, load_cycle
    from hev_ems_ros.core.vehicle import Vehicle, load_vehicle

    veh = vehicle if isinstance(vehicle, Vehicle) else load_vehicle(vehicle)
    cyc = cycle if isinstance(cycle, Cycle) else load_cycle(cycle if cycle is not None else "nedc")
    return cyc, veh


def _vehicle_spec(vehicle) -> str:
    src = vehicle.source
    return src.split(":", 1)[1] if src.startswith("builtin:") else src


def _to_parameters(values: dict[str, Any]):
    from rclpy.parameter import Parameter

    return [Parameter(k, value=v) for k, v in values.items()]


def run_closed_loop(cycle="nedc", vehicle=None, bag_path: str | os.PathLike | None = None,
                    ems_params: dict[str, Any] | None = None, processes: bool = False, *,
                    strategy: str = "adaptive", soe0: float = 0.5, max_steps: int = 0,
                    reply_timeout_s: float = 1.0, mode: str = "lockstep", rate_hz: float = 10.0,
                    executor: str = "auto", core_factory=None, plan=None, record_clock: bool = False,
                    start_timeout_s: float = 30.0, ems_respawns: int = 3, monitors: int = 0) -> LoopResult:
    """Run one cycle in the closed loop and record it to ``bag_path`` (None: no recording).

    ``cycle``/``vehicle``: objects, names or paths. ``ems_params``: OnlineEms parameters (the rest
    keep their defaults); ``strategy``: adaptive | fixed | plan. ``max_steps`` > 0 stops early.
    ``core_factory``/``plan``: in-process only (a class with OnlineEms's interface; a plan; a
    core_factory given to a processes run must be importable as module:Class by the children).
    ``ems_respawns``: processes mode, how often a dead EMS process is started again.
    ``monitors``: how many other nodes, each subscribing /hev/demand, /hev/state and
    /hev/torque_split as a recorder does, the sim waits for before its first demand (so that they
    see the run from step 0; ``start_timeout_s`` bounds the wait)."""
    if not isinstance(monitors, int) or monitors < 0:
        raise UserError(f"monitors: {monitors!r} is not a count of nodes (an integer >= 0)")
    cyc, veh = _resolve(cycle, vehicle)
    params = dict(ems_params or {})
    validate_ems_params(strategy, params, core_factory)
    cfg = LoopConfig(cycle=cyc, vehicle=veh, ems_params=params, strategy=strategy, soe0=soe0, max_steps=max_steps,
                     reply_timeout_s=reply_timeout_s, mode=mode, rate_hz=rate_hz, executor=executor,
                     core_factory=core_factory, plan=plan, record_clock=record_clock,
                     start_timeout_s=start_timeout_s, ems_respawns=ems_respawns,
                     monitors=monitors)
    ros_env.ensure_local_dds()
    bag = BagWriter(bag_path) if bag_path is not None else None
    try:
        if processes and plan is not None:
            raise UserError("a plan object can only be given to an in-process run")
        result = _run_processes(cfg, bag) if processes else _run_in_process(cfg, bag)
    except BaseException:
        if bag is not None:
            try:
                bag.close()
            except (OSError, UserError):
                pass  # the error that got us here matters more
        raise
    if bag is not None:
        try:
            bag.close()
        except (OSError, UserError) as exc:  # disk full while closing: the summary is kept, the error reported
            from hev_ems_ros.ros.recorder import write_error_reason

            result.recording_error = result.recording_error or (
                f"cannot finish the bag {bag.path}: {write_error_reason(exc)}; it is readable up to its last "
                "complete chunk")
    return result


def _finish_recording(bag: BagWriter | None, recorder, result: LoopResult) -> None:
    """The summary metadata into the bag, unless the recording already failed (then: the error)."""
    if bag is None:
        return
    if recorder is not None and recorder.error is None:
        try:
            bag.write_summary(result)
        except (OSError, UserError) as exc:
            recorder.fail(exc)
    if recorder is not None and recorder.error is not None:
        result.recording_error = recorder.error


def validate_ems_params(strategy: str, ems_params: dict[str, Any], core_factory=None) -> None:
    """UserError naming an unknown strategy or EMS parameter (before any node starts: rclpy would
    silently ignore an override of an undeclared name) or a value the core's ``validate_params``
    refuses. An integer for a floating-point parameter becomes that float (in ``ems_params``)."""
    from hev_ems_ros.core.strategies.registry import STRATEGIES, default_core_factory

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
    for name, value in ems_params.items():
        if isinstance(spec[name][0], float) and isinstance(value, int) and not isinstance(value, bool):
            ems_params[name] = float(value)
    validate = getattr(factory, "validate_params", None)
    problems = list(validate({**{k: v[0] for k, v in spec.items()}, **ems_params})) if validate else []
    if problems:
        raise UserError("EMS parameters: " + "; ".join(problems))


def _topics(record_clock: bool) -> tuple[str, ...]:
    from hev_ems_ros.ros.recorder import DEFAULT_TOPICS

    return DEFAULT_TOPICS + ((ros_env.TOPIC_CLOCK,) if record_clock else ())


def _run_in_process(cfg: LoopConfig, bag: BagWriter | None) -> LoopResult:
    import rclpy
    from rclpy.context import Context
    from rclpy.exceptions import ParameterException
    from rclpy.signals import SignalHandlerOptions

    from hev_ems_ros.ros.ems_node import EmsNode
    from hev_ems_ros.ros.rclpy_util import executor_name, make_executor
    from hev_ems_ros.ros.recorder import Recorder
    from hev_ems_ros.ros.sim_node import SimNode

    t_setup = time.perf_counter()
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    nodes: list = []
    executor = None
    try:
        try:
            ems = EmsNode(context=context, vehicle=cfg.vehicle, core_factory=cfg.core_factory, plan=cfg.plan,
                          parameter_overrides=_to_parameters({"strategy": cfg.strategy, **cfg.ems_params}))
        except (ParameterException, ValueError) as exc:  # a core without validate_params: rclpy's words
            raise UserError(f"EMS parameters: {exc}") from None
        nodes.append(ems)
        sim = SimNode(context=context, vehicle=cfg.vehicle, cycle=cfg.cycle, fallback=ems.core.fallback_split,
                      parameter_overrides=_to_parameters({**cfg.sim_values(bag is not None),
                                                          "start_timeout_s": 10.0}))
        nodes.append(sim)
        executor = make_executor(context, cfg.executor)
        recorder = None
        if bag is not None:
            extra = _extra(sim, cfg.strategy, cfg.mode, False, executor)
            if cfg.core_factory is not None:
                from hev_ems_ros.core.strategies.registry import core_path

                extra["core_class"] = core_path(cfg.core_factory)
            record_run_info(bag, cfg.cycle, cfg.vehicle, ems.params, extra)
            recorder = Recorder(bag, _topics(cfg.record_clock), context=context)
            nodes.append(recorder)
        for n in nodes:
            executor.add_node(n)
        setup_s = time.perf_counter() - t_setup
        with sigint_requests_stop(sim.request_stop):
            summary = sim.run(executor)
            loop_s = summary.wall_s
            try:
                ems.publish_diagnostics()
                if recorder is not None and recorder.error is None:
                    _drain(executor, recorder, summary.steps, context)
            except KeyboardInterrupt:
                summary.interrupted = True
        decision = ems.decision_stats()
        result = LoopResult(bag_path=bag.path if bag else None, summary=summary.to_dict(), decision=decision,
                            ems_counts=dict(ems.counts), params=ems.params, processes=False,
                            executor=executor_name(executor), setup_s=setup_s, loop_s=loop_s,
                            recorded=dict(recorder.counts) if recorder else {})
        _finish_recording(bag, recorder, result)
        return result
    finally:
        if executor is not None:
            executor.shutdown()
        for n in reversed(nodes):
            n.destroy_node()
        if context.ok():
            rclpy.shutdown(context=context)


def _extra(sim, strategy, mode, processes, executor) -> dict[str, Any]:
    from hev_ems_ros.ros.rclpy_util import executor_name

    return {"soe0": sim.p["initial_soe"], "steps": sim.n_steps, "steps_cycle": sim.demand.steps,
            "run_id": sim.run_id, "strategy": strategy, "mode": mode, "processes": processes,
            "executor": executor_name(executor) if executor is not None else "",
            "reply_timeout_s": sim.p["reply_timeout_s"], "created_unix_s": time.time()}


def _drain(executor, recorder, steps: int, context, timeout_s: float = 2.0) -> None:
    """Spin until the recorder has every step's demand, reply and state (or the timeout)."""
    want = {ros_env.TOPIC_DEMAND: steps, ros_env.TOPIC_TORQUE_SPLIT: steps, ros_env.TOPIC_STATE: steps}
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and context.ok() and recorder.error is None:
        if all(recorder.counts.get(t, 0) >= n for t, n in want.items()):
            # one more short spin for /diagnostics published at the end
            executor.spin_once(timeout_sec=0.01)
            return
        executor.spin_once(timeout_sec=0.02)


@contextmanager
def sigint_requests_stop(stop):
    """Ctrl-C (SIGINT) calls ``stop()`` (the run ends before its next step, the summary and the
    bag are finished); a second Ctrl-C raises KeyboardInterrupt at once. A KeyboardInterrupt
    raised asynchronously inside rclpy's executor can come out of pybind11 as a RuntimeError and
    lose the summary; a flag cannot. Main thread only (elsewhere: nothing changes)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    presses = [0]

    def handler(signum, frame) -> None:
        presses[0] += 1
        if presses[0] > 1:
            raise KeyboardInterrupt
        stop()

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@contextmanager
def _discovery_for_processes():
    """Cross-process runs need discovery: OFF (tests) is widened to LOCALHOST for the run (loopback
    transport where ``ros_env.ensure_local_dds`` selects it)."""
    old = ros_env.widen_off_to_localhost()
    try:
        yield
    finally:
        if old is not None:
            os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = old


def subprocess_env() -> dict[str, str]:
    """The environment for node processes: all of ours (bootstrap guard and LD_LIBRARY_PATH
    together, docs/ROS_WHEELS.md), with the repo on PYTHONPATH when running from a checkout."""
    env = dict(os.environ)
    repo = str(Path(__file__).resolve().parents[2])
    paths = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    if repo not in paths:
        env["PYTHONPATH"] = os.pathsep.join([repo, *paths])
    return env


def _run_processes(cfg: LoopConfig, bag: BagWriter | None) -> LoopResult:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from hev_ems_ros.core.strategies.registry import core_path
    from hev_ems_ros.ros.rclpy_util import make_executor
    from hev_ems_ros.ros.recorder import Recorder

    cyc, veh, ems_params, strategy = cfg.cycle, cfg.vehicle, cfg.ems_params, cfg.strategy
    core_class = core_path(cfg.core_factory) if cfg.core_factory is not None else ""
    t_setup = time.perf_counter()
    with _discovery_for_processes(), tempfile.TemporaryDirectory(prefix="hev-ems-loop-") as tmp:
        tmpd = Path(tmp)
        ems_yaml = tmpd / "ems.yaml"
        ems_yaml.write_text(yaml.safe_dump({"hev_ems": {"ros__parameters": {
            "vehicle": _vehicle_spec(veh), "strategy": strategy, "core_class": core_class, **ems_params}}}))
        summary_path = tmpd / "summary.json"
        sim_values = {**cfg.sim_values(bag is not None), "cycle": cyc.source,
                      "summary_path": str(summary_path), "core_class": core_class}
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
                params = {"strategy": strategy, **_core_defaults(cfg.core_factory), **ems_params}
                extra = {"soe0": float(cfg.soe0), "steps": int(cfg.max_steps) or None, "strategy": strategy,
                         "mode": cfg.mode, "processes": True, "reply_timeout_s": float(cfg.reply_timeout_s),
                         "created_unix_s": time.time()}
                if core_class:
                    extra["core_class"] = core_class
                record_run_info(bag, cyc, veh, params, extra)
                recorder = Recorder(bag, _topics(cfg.record_clock), context=context)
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
            def start_ems() -> subprocess.Popen:
                return subprocess.Popen(
                    [sys.executable, "-m", "hev_ems_ros.ros.ems_node", "--ros-args", "--params-file", str(ems_yaml)],
                    env=env, stdout=logs["ems"], stderr=subprocess.STDOUT)

            procs["ems"] = start_ems()
            if recorder is not None:  # the sim only sees its own matches: let the recorder find the EMS first
                deadline = time.monotonic() + float(cfg.start_timeout_s)
                while (recorder.matched(ros_env.TOPIC_TORQUE_SPLIT) < 1 and procs["ems"].poll() is None
                       and time.monotonic() < deadline):
                    executor.spin_once(timeout_sec=0.02)
            procs["sim"] = subprocess.Popen(
                [sys.executable, "-m", "hev_sim_node", "--ros-args", "--params-file", str(sim_yaml)],
                env=env, stdout=logs["sim"], stderr=subprocess.STDOUT)
            setup_s = time.perf_counter() - t_setup
            t_loop = time.perf_counter()
            interrupted = False
            restarts = 0
            warnings: list[str] = []
            stop = [False]
            try:
                with sigint_requests_stop(lambda: stop.__setitem__(0, True)):
                    while procs["sim"].poll() is None and not stop[0]:
                        status = procs["ems"].poll()
                        if status is not None:
                            # exit 2: a configuration error, which a restart repeats; else (a crash, a kill) restart
                            if status in (0, 2) or restarts >= cfg.ems_respawns:
                                break
                            restarts += 1
                            warnings.append(f"the EMS process ended with status {status} during the run; started "
                                            f"it again ({restarts} of at most {cfg.ems_respawns}); the sim applied its "
                                            "fallback split meanwhile")
                            procs["ems"] = start_ems()
                        executor.spin_once(timeout_sec=0.05)
            except KeyboardInterrupt:  # a second Ctrl-C
                stop[0] = True
            if stop[0]:
                interrupted = True
                _stop(procs["sim"], 10.0, executor)
            loop_s = time.perf_counter() - t_loop
            if procs["sim"].poll() is None:  # the EMS died first
                _stop(procs["sim"], 5.0, executor)
            summary = json.loads(summary_path.read_text()) if summary_path.is_file() else None
            if summary is None:
                raise UserError("the sim process ended without a summary (exit status "
                                f"{procs['sim'].returncode}):\n{_tail(logs['sim'])}\nEMS:\n{_tail(logs['ems'])}")
            summary["interrupted"] = summary.get("interrupted", False) or interrupted
            if recorder is not None and recorder.error is None:
                try:
                    _drain(executor, recorder, int(summary["steps"]), context)
                except KeyboardInterrupt:
                    summary["interrupted"] = True
            decision = {"decisions": _num(last_ems_diag.get("demands")),
                        "p50_us": _num(last_ems_diag.get("decision_p50_us")),
                        "p99_us": _num(last_ems_diag.get("decision_p99_us")), "max_us": None,
                        "note": "from the EMS process's last /diagnostics"}
            counts = {k: _num(last_ems_diag.get(k))
                      for k in ("demands", "ok", "saturated", "fallback", "errors", "invalid_demands")}
            result = LoopResult(bag_path=bag.path if bag else None, summary=summary, decision=decision,
                                ems_counts=counts, params={"strategy": strategy, **ems_params}, processes=True,
                                executor="processes", setup_s=setup_s, loop_s=loop_s,
                                recorded=dict(recorder.counts) if recorder else {}, ems_restarts=restarts,
                                warnings=warnings)
            _finish_recording(bag, recorder, result)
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
        from hev_ems_ros.core.strategies.registry import default_core_factory

        factory = core_factory or default_core_factory()
    except ImportError:
        return {}
    return {k: v[0] for k, v in getattr(factory, "PARAMETERS", {}).items()}


def _num(text):
    try:
        return float(text) if text not in (None, "None") else None
    except ValueError:
        return None


def _stop(proc: subprocess.Popen, timeout_s: float, executor=None) -> None:
    """SIGINT (the nodes end cleanly on it), then SIGKILL after ``timeout_s``. With ``executor``
    it keeps spinning meanwhile: the recorder must take the last steps while the sim finishes
    (the sim's publishers keep only 10 samples for a reader that does not take them)."""
    import signal

    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + timeout_s
    if executor is not None:
        while proc.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)
    try:
        proc.wait(max(deadline - time.monotonic(), 0.0))
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5.0)


def _tail(f, n: int = 2000) -> str:
    f.flush()
    f.seek(0)
    return f.read().decode("utf-8", "replace")[-n:]
