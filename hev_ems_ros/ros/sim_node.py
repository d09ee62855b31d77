"""SimNode: plays a drive cycle on the plant, asks the EMS for each step's split, applies it.

Lockstep (default): publish ``/clock`` and demand k, wait for the TorqueSplit with ``step == k``,
apply it to the plant (``Plant.step``), publish state k, advance. No reply within
``reply_timeout_s``: with ``fallback_policy`` ``rule`` the sim applies the charge-sustaining
``fallback_split`` (counted, FLAG_FALLBACK in the state, /diagnostics WARN) and asks the EMS again
at the next step; with ``abort`` the run ends there. Real time (``mode: realtime``): a steady
timer at ``rate_hz``; each tick applies the reply to the previous demand if it came (else the
fallback, counted) and publishes the next demand.

Faults (each counted in the summary and /diagnostics, logged for the first 3 and then at the 10th,
100th, ... occurrence):
- replies not for the awaited step are ignored: ``late_replies`` (for a step that already timed
  out), ``duplicate_replies`` (a second reply for a step), ``wrong_step_replies`` (a step never
  asked or not yet asked); ``ignored_replies`` is their sum.
- ``invalid_replies``: a reply with a non-finite torque, or one that leaves the demand unmet where
  the fallback split meets it (unbalanced, beyond the limits): the fallback split is applied
  instead (FLAG_FALLBACK, counted in ``fallbacks``; whatever the ``fallback_policy``). Finite
  replies beyond the limits that still meet the demand are applied; the plant saturates and flags.
- ``timeouts``: steps without a reply in time; ``fallbacks`` = timeouts + invalid replies.
- ``foreign_replies``: replies not from this run's EMS, never applied, counted apart from the above
  (/diagnostics WARN, one log line per sender): ``foreign_run_replies`` carry another run id (or
  none: 0) than the random 64-bit ``run_id`` the sim draws for each run and sends in every demand;
  ``foreign_publisher_replies`` carry the right run id but come from another publisher than the
  one pinned. The sim pins the publisher (its GID, rclpy MessageInfo) of the first reply with its
  run id; while that one is in the ROS graph (``get_publishers_info_by_topic``), replies of any
  other publisher are foreign; once it has gone (a killed EMS leaves the graph when its DDS lease
  ends: 5 s with the loopback profile, 20 s with Fast DDS's default; at once on a clean exit), the
  next publisher echoing the run id is pinned instead (``ems_changes``). Where rclpy gives no
  publisher GID (Jazzy's rclpy 7.x before it gained ``MessageInfo.publisher_gid``) only the run id
  is checked (``publisher_pinning`` False in the summary).

Header stamps and /clock carry the simulation time (the cycle's time at the start of the step).
The sim is the clock source: it does not take its own timing from /clock; ``use_sim_time`` on
it only changes what its logger and recorder stamp. The run ends at the end of the cycle (or
``max_steps``) with a summary (fuel, L/100 km, final SoE, fallbacks, saturations) logged and
returned (``SimSummary``), and written as JSON to ``summary_path`` when set.

Parameters: ``config/sim.yaml``; run alone: ``hev-sim-node --ros-args --params-file
config/sim.yaml`` or ``ros2 run hev_sim_node sim_node``. At run time (``ros2 param set``) the ones in
``RUNTIME_PARAMETERS`` are validated and applied from the next step on; the others are read-only and
a change is refused with the reason (they shape the whole run: restart the node to change them).
"""
from __future__ import annotations

import json
import math
import secrets
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from hev_ems_msgs.msg import PowertrainDemand, PowertrainState, TorqueSplit
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock as ClockMsg

from hev_ems_ros.core.errors import UserError
from hev_ems_ros.core.plant import FALLBACK, SATURATION_FLAGS, Plant
from hev_ems_ros.ros import env as ros_env
from hev_ems_ros.ros.rclpy_util import (
    WithMessageInfo,
    declare_all,
    diagnostic_array,
    int_to_double_on_set,
    percentiles_us,
    publisher_gid,
    result,
    stamp,
)

NODE_NAME = "hev_sim"
MODES = ("lockstep", "realtime")
FALLBACK_POLICIES = ("rule", "abort")
NOTE_FIRST = 3  # fault notes: log the first few of each kind, then at 10, 100, 1000, ...
REPLY_APPLIED, REPLY_FALLBACK = 1, 2  # per-step record of what was applied

SIM_PARAMETERS: dict[str, tuple[Any, str, tuple | None]] = {
    "cycle": ("nedc", "drive cycle: bundled name or CSV file (time_s,speed_kmh[,gear])", None),
    "vehicle": ("default", "vehicle: built-in name or YAML file", None),
    "initial_soe": (0.5, "battery state of energy at the start [-]", (0.0, 1.0)),
    "mode": ("lockstep", "lockstep (wait for each reply) or realtime (fixed rate, latest reply)", None),
    "rate_hz": (10.0, "realtime mode: steps per second of wall time", (0.01, 100000.0)),
    "reply_timeout_s": (1.0, "lockstep: wait this long for the reply to a demand, then fall back",
                        (1e-4, 3600.0)),
    "first_reply_timeout_s": (5.0, ("lockstep: the first demand waits up to this long for the EMS's first answer "
                                    "(a new EMS may still be warming up), then reply_timeout_s applies"),
                              (1e-4, 3600.0)),
    "fallback_policy": ("rule", ("no reply in time: rule (apply the charge-sustaining fallback split, "
                                 "counted, FLAG_FALLBACK) or abort (end the run)"), None),
    "max_steps": (0, "stop after this many steps (0: the whole cycle)", (0, 1_000_000_000)),
    "wait_for_subscribers": (1, ("before the first demand, wait until this many subscribers match "
                                 "/hev/demand (and an EMS publishes /hev/torque_split); 0: do not wait"),
                             (0, 1000)),
    "start_timeout_s": (30.0, "give up when the subscribers do not appear within this time", (0.0, 3600.0)),
    "diagnostics_period_steps": (100, "publish /diagnostics every this many steps (and on fallbacks)",
                                 (1, 1_000_000)),
    "record": ("", "MCAP file to record the run into ('' = none; `hev-ems run` records itself)", None),
    "ems_params_json": ("{}", "EMS parameters to store in the recording (JSON), with `record`", None),
    "summary_path": ("", "write the end-of-run summary here as JSON ('' = log only)", None),
    "core_class": ("", "strategy class module:Class whose fallback_split the sim applies ('' = OnlineEms)",
                   None),
}


# Settable while the node runs (validated, applied from the next step); every other parameter is read-only.
RUNTIME_PARAMETERS = ("reply_timeout_s", "first_reply_timeout_s", "fallback_policy", "start_timeout_s",
                      "diagnostics_period_steps")

FIRST_DEMAND_RESEND_S = 0.5  # lockstep: resend the first demand this often until the EMS answers it


@dataclass
class SimSummary:
    """End-of-run figures of the sim (also the ``hev_ems.summary`` metadata of a recording)."""

    cycle: str
    vehicle: str
    mode: str
    steps: int  # steps simulated
    steps_total: int  # steps of the cycle (or max_steps)
    complete: bool
    interrupted: bool
    aborted: bool
    distance_km: float
    fuel_g: float
    fuel_l_per_100km: float
    soe_initial: float
    soe_final: float
    fallbacks: int  # steps where the fallback split was applied (timeouts + invalid replies)
    ignored_replies: int  # replies not for the awaited step (late + duplicate + wrong step)
    timeouts: int  # steps with no reply within reply_timeout_s
    invalid_replies: int  # replies replaced by the fallback split (non-finite, or demand unmet)
    late_replies: int  # replies for a step that had already timed out
    duplicate_replies: int  # further replies for a step already answered
    wrong_step_replies: int  # replies for a step not asked (yet)
    foreign_replies: int  # replies not from this run's EMS (never applied): the next two together
    foreign_run_replies: int  # replies with another run id than this run's (or none)
    foreign_publisher_replies: int  # this run's id, but not from the pinned EMS publisher while it is alive
    ems_changes: int  # the pinned EMS publisher left the graph and another one was pinned
    ems_saturated: int  # replies with status SATURATED
    ems_fallback_replies: int  # replies with status FALLBACK (the EMS's own fallback)
    saturated_steps: int  # steps with a plant saturation flag (limits hit, demand unmet)
    unmet_steps: int
    wall_s: float
    steps_per_s: float
    roundtrip: dict[str, Any] = field(default_factory=dict)  # demand -> reply, us
    run_id: int = 0  # this run's id (PowertrainDemand.run_id)
    publisher_pinning: bool = False  # replies were told apart by their publisher's GID
    engine_starts: int = 0  # PLANT.md, Engine starts (fuel_g includes their fuel)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def describe(self) -> str:
        return (f"{self.cycle}: {self.steps}/{self.steps_total} steps, fuel {self.fuel_g:.2f} g "
                f"({self.fuel_l_per_100km:.3f} L/100 km), SoE {self.soe_initial:.4f} -> {self.soe_final:.4f}, "
                f"fallbacks {self.fallbacks} (timeouts {self.timeouts}, invalid replies {self.invalid_replies}), "
                f"ignored replies {self.ignored_replies}, foreign replies {self.foreign_replies}, "
                f"saturated steps {self.saturated_steps}, engine starts {self.engine_starts}, "
                f"{self.steps_per_s:.0f} steps/s" + (" (interrupted)" if self.interrupted else "")
                + (" (aborted)" if self.aborted else ""))


def _default_fallback(vehicle, core_class: str = "") -> Callable:
    """``fallback_split`` of the EMS core (``core_class`` module:Class, '' = OnlineEms)."""
    from hev_ems_ros.core.strategies.registry import import_core

    return import_core(core_class)(vehicle).fallback_split


class SimNode(Node):
    """The simulator node. ``vehicle`` / ``cycle`` objects may be given (in-process use); else
    they are loaded from the parameters. ``fallback``: ``f(w, T, gear, soe) -> Decision``."""

    def __init__(self, *, context=None, vehicle=None, cycle=None, fallback: Callable | None = None,
                 parameter_overrides: list[Parameter] | None = None, cli_args: list[str] | None = None,
                 node_name: str = NODE_NAME) -> None:
        super().__init__(node_name, context=context, parameter_overrides=parameter_overrides, cli_args=cli_args)
        try:  # -p reply_timeout_s:=1 is 1.0 (declare_all)
            self.p = declare_all(self, SIM_PARAMETERS,
                                 read_only=[k for k in SIM_PARAMETERS if k not in RUNTIME_PARAMETERS])
        except ParameterException as exc:  # out of range or wrong type: rclpy names the parameter
            self.destroy_node()
            raise UserError(f"sim parameter rejected: {exc}") from None
        problem = self._param_problem(self.p)
        if problem:
            self.destroy_node()
            raise UserError(problem)
        self.add_pre_set_parameters_callback(int_to_double_on_set(self))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        from hev_ems_ros.core.cycles import compute_demand, load_cycle
        from hev_ems_ros.core.vehicle import load_vehicle

        self.vehicle = vehicle if vehicle is not None else load_vehicle(self.p["vehicle"])
        self.cycle = cycle if cycle is not None else load_cycle(self.p["cycle"])
        self.demand = compute_demand(self.cycle, self.vehicle)
        self.plant = Plant(self.vehicle)
        self._fallback = fallback or _default_fallback(self.vehicle, self.p["core_class"])
        n = self.demand.steps
        self.n_steps = min(n, self.p["max_steps"]) if self.p["max_steps"] > 0 else n
        lo, hi = self.vehicle.battery.soe_limits
        if not lo <= self.p["initial_soe"] <= hi:
            raise UserError(f"initial_soe {self.p['initial_soe']} outside the battery's SoE window [{lo}, {hi}]")

        self._pub_demand = self.create_publisher(PowertrainDemand, ros_env.TOPIC_DEMAND, ros_env.qos_demand())
        self._pub_state = self.create_publisher(PowertrainState, ros_env.TOPIC_STATE, ros_env.qos_state())
        self._pub_clock = self.create_publisher(ClockMsg, ros_env.TOPIC_CLOCK, ros_env.qos_clock())
        self._pub_diag = self.create_publisher(DiagnosticArray, ros_env.TOPIC_DIAGNOSTICS, ros_env.qos_diagnostics())
        # with the MessageInfo: the sending publisher's GID (pinning, see the module docstring)
        self._sub = self.create_subscription(TorqueSplit, ros_env.TOPIC_TORQUE_SPLIT, WithMessageInfo(self._on_reply),
                                             ros_env.qos_torque_split())
        # demand arrays as Python lists: fast scalar access per step
        d = self.demand
        self._t = d.time_s.tolist()
        self._dt = d.dt_s.tolist()
        self._v = d.speed_mps.tolist()
        self._a = d.accel_mps2.tolist()
        self._gear = [int(g) for g in d.gear]
        self._w = d.shaft_speed_radps.tolist()
        self._tq = d.shaft_torque_nm.tolist()
        self.reset()

    @staticmethod
    def _param_problem(p: dict[str, Any]) -> str | None:
        if p["mode"] not in MODES:
            return f"sim parameter mode: {p['mode']!r} unknown (choose from {', '.join(MODES)})"
        if p["fallback_policy"] not in FALLBACK_POLICIES:
            return (f"sim parameter fallback_policy: {p['fallback_policy']!r} unknown "
                    f"(choose from {', '.join(FALLBACK_POLICIES)})")
        return None

    def _on_set_parameters(self, params: list[Parameter]):
        """A change at run time: RUNTIME_PARAMETERS are validated (range and type by rclpy, names
        here) and applied from the next step on; the read-only ones never get here (rclpy refuses)."""
        values = dict(self.p)
        for param in params:
            if param.name not in SIM_PARAMETERS:  # rclpy's own (use_sim_time): rclpy applies it
                continue
            if param.name not in RUNTIME_PARAMETERS:
                return result(False, f"{param.name} cannot be changed while the sim runs (restart the node)")
            values[param.name] = param.value
        problem = self._param_problem(values)
        if problem:
            return result(False, problem)
        self.p = values
        self.get_logger().info("parameters changed: " + ", ".join(f"{q.name}={q.value}" for q in params))
        return result(True)

    def reset(self) -> None:
        self.run_id = 0
        while self.run_id == 0:  # 0 means "no run id" in TorqueSplit
            self.run_id = secrets.randbits(64)
        self.pinned_gid: bytes | None = None  # the EMS publisher whose replies are applied
        self.publisher_pinning = False
        self._foreign_senders: set = set()  # (gid, run id) already logged
        self.k = 0
        self.soe = float(self.p["initial_soe"])
        self.fuel_total_g = 0.0
        self.engine_starts = 0
        self._engine_was_on = False  # PLANT.md: the engine is off before step 0
        self.distance_m = 0.0
        self._waiting: int | None = None
        self._reply = None
        self._latest = None
        self._sent_at = 0.0
        self.roundtrip_s: list[float] = []
        self.counts = {"fallbacks": 0, "ignored_replies": 0, "timeouts": 0, "invalid_replies": 0,
                       "late_replies": 0, "duplicate_replies": 0, "wrong_step_replies": 0,
                       "foreign_replies": 0, "foreign_run_replies": 0, "foreign_publisher_replies": 0,
                       "ems_changes": 0,
                       "ems_saturated": 0, "ems_fallback_replies": 0, "saturated_steps": 0, "unmet_steps": 0}
        self._applied = bytearray(self.n_steps)  # per step: REPLY_APPLIED / REPLY_FALLBACK once done
        self.aborted = False
        self.interrupted = False
        self._stop_requested = False
        self._wall0: float | None = None
        self._wall1: float | None = None
        self.done = False

    # -- messages -------------------------------------------------------------------------------

    def _note(self, kind: str, message: str) -> None:
        """Count one fault of ``kind``; log the first NOTE_FIRST, then the 10th, 100th, ..."""
        self.counts[kind] += 1
        n = self.counts[kind]
        if n <= NOTE_FIRST or (n >= 10 and str(n).rstrip("0") == "1"):
            if n == NOTE_FIRST:
                message += f" ({kind}: {n}; further ones are counted, logged at 10, 100, ...)"
            elif n > NOTE_FIRST:
                message += f" ({kind}: {n} so far)"
            self.get_logger().warning(message)

    def _foreign(self, msg, gid: bytes | None) -> bool:
        """True (counted, logged once per sender) when a reply is not from this run's EMS; pins the
        publisher of the first reply with the run id, and the next one once the pinned has gone."""
        if msg.run_id == self.run_id:
            if gid is None:
                return False  # no GID from rclpy: the run id is all there is to check
            self.publisher_pinning = True
            if self.pinned_gid is None or gid == self.pinned_gid:
                self.pinned_gid = gid
                return False
            alive = {bytes(i.endpoint_gid) for i in self.get_publishers_info_by_topic(ros_env.TOPIC_TORQUE_SPLIT)}
            if self.pinned_gid not in alive:
                self.counts["ems_changes"] += 1
                self.get_logger().warning(f"the pinned EMS publisher {self.pinned_gid.hex()} has left; replies from "
                                          f"{gid.hex()} (with this run's id) are taken from now on")
                self.pinned_gid = gid
                return False
            kind = "foreign_publisher_replies"
            why = f"publisher {gid.hex()} is not the pinned EMS {self.pinned_gid.hex()}"
        else:
            kind, why = "foreign_run_replies", (f"run id {msg.run_id} is not this run's ({self.run_id})" if msg.run_id
                                                else "it carries no run id")
        self.counts["foreign_replies"] += 1
        self.counts[kind] += 1
        sender = (gid, msg.run_id)
        if sender not in self._foreign_senders:
            self._foreign_senders.add(sender)
            self.get_logger().warning(f"ignoring a foreign EMS reply (step {msg.step}): {why}; further ones from it "
                                      "are counted in foreign_replies")
            if self.counts["foreign_replies"] == 1 and self.context.ok():
                self.publish_diagnostics("WARN")
        return True

    def _on_reply(self, msg, info=None) -> None:
        if self._foreign(msg, publisher_gid(info)):
            return
        step = int(msg.step)
        self._latest = msg
        if self._waiting is not None and step == self._waiting and self._reply is None:
            self._reply = msg
            self.roundtrip_s.append(time.perf_counter() - self._sent_at)
            return
        self.counts["ignored_replies"] += 1
        done = self._applied[step] if step < len(self._applied) else 0
        if step == self._waiting or done == REPLY_APPLIED:
            self._note("duplicate_replies", f"ignored a duplicate EMS reply for step {step}")
        elif done == REPLY_FALLBACK:
            self._note("late_replies", f"ignored a late EMS reply for step {step} (it had timed out; "
                       f"now at step {self.k})")
        else:
            self._note("wrong_step_replies", f"ignored an EMS reply for step {step} (awaiting "
                       f"{'none' if self._waiting is None else self._waiting})")

    def publish_demand(self, k: int) -> None:
        """/clock and demand k (SoE measured at the start of the step)."""
        st = stamp(self._t[k])
        clock = ClockMsg()
        clock.clock = st
        self._pub_clock.publish(clock)
        m = PowertrainDemand()
        m.header.stamp = st
        m.step = k
        m.run_id = self.run_id
        m.dt_s = self._dt[k]
        m.vehicle_speed_mps = self._v[k]
        m.vehicle_accel_mps2 = self._a[k]
        m.gear = self._gear[k]
        m.shaft_speed_radps = self._w[k]
        m.shaft_torque_nm = self._tq[k]
        m.soe = self.soe
        self._waiting = k
        self._reply = None
        self._sent_at = time.perf_counter()
        self._pub_demand.publish(m)

    def _fallback_outcome(self, k: int):
        d = self._fallback(self._w[k], self._tq[k], self._gear[k], self.soe)
        return self.plant.step_values(self._w[k], self._tq[k], self._gear[k], self._dt[k], self.soe,
                                      bool(d.engine_on), float(d.engine_torque_nm), float(d.motor_torque_nm),
                                      float(d.brake_torque_nm), engine_was_on=self._engine_was_on)

    def apply(self, k: int, reply) -> bool:
        """Apply the reply to step k (None: no reply in time), publish state k, advance. False when
        the run must stop (abort policy). An invalid reply is replaced by the fallback split."""
        out = None
        if reply is None:
            if self.p["fallback_policy"] == "abort":
                self.aborted = True
                self.get_logger().error(f"step {k}: no EMS reply within {self.p['reply_timeout_s']} s; aborting")
                return False
            self._note("timeouts", f"step {k}: no EMS reply within {self.p['reply_timeout_s']} s, "
                       "fallback split applied")
        else:
            on, ti, te, tb = bool(reply.engine_on), reply.engine_torque_nm, reply.motor_torque_nm, reply.brake_torque_nm
            if reply.status == TorqueSplit.SATURATED:
                self.counts["ems_saturated"] += 1
            elif reply.status == TorqueSplit.FALLBACK:
                self.counts["ems_fallback_replies"] += 1
            if not (math.isfinite(ti) and math.isfinite(te) and math.isfinite(tb)):
                self._note("invalid_replies", f"step {k}: EMS reply with a non-finite torque (engine {ti}, motor "
                           f"{te}, brake {tb}); fallback split applied")
            else:
                out = self.plant.step_values(self._w[k], self._tq[k], self._gear[k], self._dt[k], self.soe,
                                             on, ti, te, tb, engine_was_on=self._engine_was_on)
                if not out.demand_met:  # unbalanced or beyond the limits: can the fallback do better?
                    alt = self._fallback_outcome(k)
                    if alt.demand_met:
                        self._note("invalid_replies", f"step {k}: EMS reply leaves {out.unmet_torque_nm:.3g} N m of "
                                   f"the demand unmet (engine {ti:.6g}, motor {te:.6g}, brake {tb:.6g} N m for "
                                   f"{self._tq[k]:.6g} N m); fallback split applied")
                        out = None
        flags_extra = 0
        if out is None:
            self.counts["fallbacks"] += 1
            out = self._fallback_outcome(k)
            flags_extra = FALLBACK
        self._applied[k] = REPLY_FALLBACK if flags_extra else REPLY_APPLIED
        flags = int(out.flags) | flags_extra
        if flags & SATURATION_FLAGS:
            self.counts["saturated_steps"] += 1
        if not out.demand_met:
            self.counts["unmet_steps"] += 1
        self.fuel_total_g += out.fuel_rate_gps * self._dt[k] + out.start_fuel_g
        self.engine_starts += int(out.engine_start)
        self._engine_was_on = bool(out.engine_on)
        self.distance_m += self._v[k] * self._dt[k]
        s = PowertrainState()
        s.header.stamp = stamp(self._t[k])
        s.step = k
        s.soe = out.soe
        s.fuel_rate_gps = out.fuel_rate_gps
        s.fuel_total_g = self.fuel_total_g
        s.battery_current_a = out.battery_current_a
        s.battery_power_w = out.battery_power_w
        s.engine_on = bool(out.engine_on)
        s.engine_speed_radps = out.engine_speed_radps
        s.engine_torque_nm = out.engine_torque_nm
        s.motor_torque_nm = out.motor_torque_nm
        s.brake_torque_nm = out.brake_torque_nm
        s.demand_met = bool(out.demand_met)
        s.flags = flags & 0xFF
        s.engine_starts = self.engine_starts
        self._pub_state.publish(s)
        self.soe = float(out.soe)
        self.k = k + 1
        self._waiting = None
        if flags_extra or (k + 1) % self.p["diagnostics_period_steps"] == 0:
            self.publish_diagnostics("WARN" if flags_extra else None)
        return True

    def publish_diagnostics(self, level: str | None = None) -> None:
        c = self.counts
        level = level or ("WARN" if c["fallbacks"] or c["ignored_replies"] or c["foreign_replies"] else "OK")
        if c["fallbacks"]:
            msg = (f"fallback split applied on {c['fallbacks']} steps ({c['timeouts']} without a reply in time, "
                   f"{c['invalid_replies']} invalid replies)")
        elif c["foreign_replies"]:
            msg = (f"{c['foreign_replies']} foreign EMS replies ignored ({c['foreign_run_replies']} with another "
                   f"run id, {c['foreign_publisher_replies']} from another publisher than the pinned EMS)")
        elif c["ignored_replies"]:
            msg = f"{c['ignored_replies']} EMS replies ignored (late, duplicate or for another step)"
        else:
            msg = "running"
        values = {"step": self.k, "steps_total": self.n_steps, "soe": self.soe, "fuel_total_g": self.fuel_total_g,
                  **self.counts, "run_id": self.run_id,
                  "pinned_ems": self.pinned_gid.hex() if self.pinned_gid else "none"}
        t = self._t[min(self.k, len(self._t) - 1)]
        self._pub_diag.publish(diagnostic_array(stamp(t), "hev_sim: closed-loop simulator", self.get_name(),
                                                level, msg, values))

    # -- running --------------------------------------------------------------------------------

    def wait_for_peers(self, executor) -> None:
        """Wait until ``wait_for_subscribers`` subscribers match /hev/demand and an EMS publishes
        /hev/torque_split (cross-process discovery takes 0.1-0.3 s: no first message is lost)."""
        need = self.p["wait_for_subscribers"]
        if need <= 0:
            return
        recorders = need - 1  # subscribers of /hev/demand beyond the EMS also record /hev/state and the replies
        deadline = time.monotonic() + self.p["start_timeout_s"]
        while (self._pub_demand.get_subscription_count() < need
               or self.count_publishers(ros_env.TOPIC_TORQUE_SPLIT) < 1
               or self._pub_state.get_subscription_count() < recorders
               or self.count_subscribers(ros_env.TOPIC_TORQUE_SPLIT) < 1 + recorders):
            if time.monotonic() > deadline:
                raise UserError(f"no EMS found: {self._pub_demand.get_subscription_count()} of {need} subscriber(s) "
                                f"on {ros_env.TOPIC_DEMAND} after {self.p['start_timeout_s']} s (is hev-ems-node "
                                f"running with the same ROS_DOMAIN_ID={_domain()}?)")
            if self._stop_requested:
                raise KeyboardInterrupt
            executor.spin_once(timeout_sec=0.02)

    def run(self, executor, *, wait: bool = True) -> SimSummary:
        """Run the whole cycle on ``executor`` (which must hold this node and, in-process, the EMS).
        Ctrl-C ends the run early (``interrupted``); the summary is returned either way."""
        try:
            if wait:
                self.wait_for_peers(executor)
            self._wall0 = time.perf_counter()
            if self.p["mode"] == "lockstep":
                self._run_lockstep(executor)
            else:
                self._run_realtime(executor)
        except KeyboardInterrupt:
            self.interrupted = True
        finally:
            self._wall1 = time.perf_counter()
            self.done = True
        summary = self.summary()
        if self.context.ok():  # not after Ctrl-C shut the context down
            self.publish_diagnostics()
        self.get_logger().info("run finished: " + summary.describe())
        if self.p["summary_path"]:
            Path(self.p["summary_path"]).write_text(json.dumps(summary.to_dict(), indent=2))
        return summary

    def request_stop(self) -> None:
        """End the run before the next step (``interrupted``); safe to call from a signal handler."""
        self._stop_requested = True

    def _run_lockstep(self, executor) -> None:
        timeout = self.p["reply_timeout_s"]
        spin = executor.spin_once
        ctx = self.context
        for k in range(self.n_steps):
            self.publish_demand(k)
            first = k == 0 and self.p["wait_for_subscribers"] > 0  # an EMS is known to be there
            deadline = time.monotonic() + (max(timeout, self.p["first_reply_timeout_s"]) if first else timeout)
            resend_at = time.monotonic() + FIRST_DEMAND_RESEND_S
            while self._reply is None:
                now = time.monotonic()
                remaining = deadline - now
                if remaining <= 0.0 or not ctx.ok() or self._stop_requested:
                    break
                if first and now >= resend_at:  # the very first message can be lost to the discovery race
                    self.get_logger().info(f"no reply to the first demand after {FIRST_DEMAND_RESEND_S} s; sending "
                                           "it again")
                    self.publish_demand(k)
                    resend_at = now + FIRST_DEMAND_RESEND_S
                spin(timeout_sec=min(remaining, 0.1))
            if not ctx.ok() or self._stop_requested:
                self.interrupted = True
                return
            if not self.apply(k, self._reply):
                return
            if first:
                self._wait_first_delivered()

    def _wait_first_delivered(self) -> None:
        """After step 0: wait until every matched reliable reader (a recorder) acknowledged its demand and
        state. Discovery is two-sided: a reader this writer has matched may not have matched the writer yet,
        and would drop the first steps once more than the history depth were sent (seen under load: a
        recording that began at step 78)."""
        from rclpy.duration import Duration

        for pub in (self._pub_demand, self._pub_state):
            if self.context.ok():
                pub.wait_for_all_acked(Duration(seconds=float(self.p["start_timeout_s"])))

    def _run_realtime(self, executor) -> None:
        period = 1.0 / self.p["rate_hz"]
        state = {"k": 0}

        def tick() -> None:
            k = state["k"]
            if k > 0:
                reply = self._reply if self._reply is not None and self._reply.step == k - 1 else None
                if not self.apply(k - 1, reply):
                    self.done = True
                    timer.cancel()
                    return
            if k >= self.n_steps:
                self.done = True
                timer.cancel()
                return
            self.publish_demand(k)
            state["k"] = k + 1

        timer = self.create_timer(period, tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
        try:
            while not self.done and self.context.ok() and not self._stop_requested:
                executor.spin_once(timeout_sec=min(period, 0.1))
        finally:
            timer.cancel()
            self.destroy_timer(timer)
        if not self.context.ok() or (self._stop_requested and not self.done):
            self.interrupted = True

    def summary(self) -> SimSummary:
        wall = (self._wall1 or time.perf_counter()) - (self._wall0 or time.perf_counter())
        from hev_ems_ros.core.evaluate import litres_per_100km

        return SimSummary(
            cycle=self.cycle.name, vehicle=self.vehicle.name, mode=self.p["mode"], steps=self.k,
            steps_total=self.n_steps, complete=self.k == self.n_steps, interrupted=self.interrupted,
            aborted=self.aborted, distance_km=self.distance_m / 1000.0, fuel_g=self.fuel_total_g,
            fuel_l_per_100km=litres_per_100km(self.fuel_total_g, self.vehicle, self.distance_m),
            soe_initial=float(self.p["initial_soe"]), soe_final=self.soe, **self.counts, wall_s=wall,
            steps_per_s=self.k / wall if wall > 0 else 0.0, roundtrip=percentiles_us(self.roundtrip_s),
            run_id=self.run_id, publisher_pinning=self.publisher_pinning, engine_starts=self.engine_starts)

    def wait_delivered(self, timeout_s: float = 2.0) -> None:
        """Before exiting a process: wait until reliable subscribers acknowledged everything."""
        from rclpy.duration import Duration

        for pub in (self._pub_demand, self._pub_state, self._pub_diag):
            if self.context.ok():
                pub.wait_for_all_acked(Duration(seconds=timeout_s))


def _domain() -> str:
    import os

    return os.environ.get("ROS_DOMAIN_ID", "0")


USAGE = """usage: hev-sim-node [--ros-args -p cycle:=nedc -p vehicle:=default --params-file config/sim.yaml]

The hev-ems closed-loop simulator: plays a cycle, publishes /clock, /hev/demand, /hev/state and
/diagnostics, applies each /hev/torque_split to the plant, ends at the end of the cycle with a
summary. With -p record:=FILE.mcap it records the run (self-contained, `hev-ems check FILE`).
DDS stays on this machine unless ROS_AUTOMATIC_DISCOVERY_RANGE / ROS_DOMAIN_ID are set."""


def main(argv: list[str] | None = None) -> int:
    """Console script ``hev-sim-node``: runs one cycle, then exits (0 complete, 1 aborted/interrupted)."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from rclpy.utilities import remove_ros_args

    from hev_ems_ros.core.bag import BagWriter, RunSummary, record_run_info
    from hev_ems_ros.ros.env import ensure_local_dds
    from hev_ems_ros.ros.loop import sigint_requests_stop
    from hev_ems_ros.ros.rclpy_util import executor_name, make_executor
    from hev_ems_ros.ros.recorder import Recorder, write_error_reason

    argv = list(sys.argv if argv is None else argv)
    if any(a in ("-h", "--help") for a in remove_ros_args(argv)[1:]):
        print(USAGE)
        return 0
    ensure_local_dds()
    # Ctrl-C / SIGINT: the run stops before its next step and the states are delivered (not a
    # KeyboardInterrupt inside the executor, which can lose the last step or the summary)
    # SIGTERM is a member at run time in rclpy 7.x and 9.x; the wheels' stubs of the enum omit it
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.SIGTERM)  # type: ignore[attr-defined]
    node = recorder = bag = None
    code = 1
    try:
        node = SimNode()
        executor = make_executor(node.context)
        executor.add_node(node)
        ems_params: dict[str, Any] = {}
        if node.p["record"]:
            try:
                ems_params = json.loads(node.p["ems_params_json"] or "{}")
            except ValueError as exc:
                raise UserError(f"sim parameter ems_params_json is not JSON: {exc}") from None
            bag = BagWriter(node.p["record"])
            record_run_info(bag, node.cycle, node.vehicle, ems_params,
                            {"soe0": node.p["initial_soe"], "steps": node.n_steps, "run_id": node.run_id,
                             "mode": node.p["mode"], "processes": False, "reply_timeout_s": node.p["reply_timeout_s"],
                             "created_unix_s": time.time()})
            recorder = Recorder(bag, context=node.context)
            executor.add_node(recorder)
        with sigint_requests_stop(node.request_stop):
            summary = node.run(executor)
            node.wait_delivered()
        code = 0 if summary.complete else 1
        if recorder is not None and bag is not None:
            end = time.monotonic() + 0.5
            while time.monotonic() < end and node.context.ok() and recorder.error is None:
                executor.spin_once(timeout_sec=0.02)
            if recorder.error is None:
                try:  # the same end-of-run record as `hev-ems run` writes (the EMS's own figures are not known here)
                    bag.write_summary(RunSummary(bag_path=bag.path, summary=summary.to_dict(), params=ems_params,
                                                 executor=executor_name(executor), loop_s=summary.wall_s,
                                                 recorded=dict(recorder.counts)))
                except (OSError, UserError) as exc:
                    recorder.fail(exc)
            if recorder.error is not None:
                print(f"hev-sim-node: error: {recorder.error}", file=sys.stderr)
                code = 1
    except UserError as exc:
        print(f"hev-sim-node: error: {exc}", file=sys.stderr)
        code = 2
    except KeyboardInterrupt:
        code = 130
    finally:
        if bag is not None:
            try:
                bag.close()
            except (OSError, UserError) as exc:  # e.g. disk full: the summary above is already out
                print(f"hev-sim-node: error: cannot finish the bag {bag.path}: {write_error_reason(exc)}",
                      file=sys.stderr)
                code = 1
        for n in (recorder, node):
            if n is not None:
                n.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
