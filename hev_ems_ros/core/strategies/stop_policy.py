"""A learned engine-stop rule for the online EMS: ``stop_policy: sdp`` (``rule: map`` with the start governor).

The start governor (``start_governor.py``) stops the engine when the Hamiltonian lost by staying on, accumulated,
reaches a share of the start cost. This module replaces that one decision, above ``sdp_min_speed_kmh``, by a
stochastic dynamic programme (SDP) over a Markov model of the driving; starts stay the governor's, and so do all
decisions at or below that speed. docs/ONLINE_EMS.md, "A stochastic-DP stop policy", has the measurements.

- **Driving model**: a Markov chain over (vehicle speed, acceleration) bins (``demand_bin``), counted from the
  learning trips: NEDC and WLTC 3b (issue 11's tuning cycles) and the seeded micro-trip cycles 1-8
  (``random_cycles``). The same trips for every vehicle; nothing of the trip being driven.
- **Costs per bin**: the EMS itself (with the start governor deciding) drives the learning trips once, on the plant
  (``learn``). At every traction step the map rule's engine-on split is made at each s of ``S_NODES_REL`` x s0 and
  its fuel power and battery chemical power are recorded, with the pure-electric split's battery power
  (``CostRecorder``). On braking and standstill steps the engine on costs its idle fuel. Averages per bin.
- **Value iteration** (``solve``): over (bin, engine state with the time since the last switch up to the min
  on/off times), discount ``GAMMA`` per step, the start cost ``cost_factor`` x (H_f fuel_g + s electric_energy_j)
  in the transition off -> on; one value function per s node.
- **Online** (``StopPolicy.keep_on``): where the min on time and the demand leave the choice free, the engine stays
  on when this step's Hamiltonian on + GAMMA x the expected value of the next state (interpolated in s) is below
  the same for off.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .adaptive import OnlineEms

SPEED_EDGES_MPS = np.array([0.1] + [x / 3.6 for x in range(5, 145, 5)])  # bin 0: standstill, then 5 km/h wide
ACCEL_EDGES_MPS2 = np.array([-1.25, -0.75, -0.35, -0.1, 0.1, 0.35, 0.75, 1.25])
N_ACCEL = ACCEL_EDGES_MPS2.size + 1
N_SPEED = SPEED_EDGES_MPS.size + 1
N_BINS = N_SPEED * N_ACCEL
S_NODES_REL = np.array([0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.35, 1.5, 1.8])  # value functions at these x s0
LEARNING_SEEDS = tuple(range(1, 9))  # random_cycles seeds of the learning trips (issue 11's report uses 101-104)
LEARNING_CYCLES = ("nedc", "wltc_class3b")
GAMMA = 0.98  # discount per step
FEASIBILITY = ("binary", "probability")  # solve: the model of where pure electric can give the demand
MAX_ITERATIONS = 2000
TOLERANCE = 1e-3  # value iteration stops when no value moves more than this, J


_SPEED_EDGES = tuple(float(v) for v in SPEED_EDGES_MPS)  # for bisect, once per decision
_ACCEL_EDGES = tuple(float(v) for v in ACCEL_EDGES_MPS2)


def demand_bin(speed_mps: float, accel_mps2: float) -> int:
    """Index of the (speed, acceleration) bin of the driving model."""
    return bisect.bisect_right(_SPEED_EDGES, speed_mps) * N_ACCEL + bisect.bisect_right(_ACCEL_EDGES, accel_mps2)


def demand_bins(speed_mps: np.ndarray, accel_mps2: np.ndarray) -> np.ndarray:
    """``demand_bin`` of every step."""
    return (np.searchsorted(SPEED_EDGES_MPS, np.asarray(speed_mps, float), side="right") * N_ACCEL
            + np.searchsorted(ACCEL_EDGES_MPS2, np.asarray(accel_mps2, float), side="right"))


def transition_counts(bins: list[np.ndarray]) -> np.ndarray:
    """Counts of bin i followed by bin j over the trips (one array of bins per trip)."""
    cnt = np.zeros((N_BINS, N_BINS))
    for xs in bins:
        np.add.at(cnt, (xs[:-1], xs[1:]), 1.0)
    return cnt


class CostRecorder:
    """The per-step costs that ``solve`` averages per bin: (bin, off power W or nan, off allowed, the on-split's
    fuel power W at each s node, its battery chemical power W at each s node)."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, ...]] = []

    def traction(self, x: int, p_off_w: float, off_ok: bool, fuel_w: list[float], battery_w: list[float]) -> None:
        self.rows.append((float(x), p_off_w if off_ok else math.nan, float(off_ok), *fuel_w, *battery_w))

    def idle(self, x: int, idle_fuel_w: float) -> None:
        """A braking or standstill step: engine on costs the idle fuel, off nothing."""
        n = S_NODES_REL.size
        self.rows.append((float(x), 0.0, 1.0, *([idle_fuel_w] * n), *([0.0] * n)))

    def array(self) -> np.ndarray:
        return np.array(self.rows, dtype=float).reshape(-1, 3 + 2 * S_NODES_REL.size)


@dataclass(frozen=True)
class StopPolicy:
    """The learned stop rule of one vehicle and parameter set (``solve``)."""

    s_nodes: np.ndarray  # the s of each value function (S_NODES_REL x s0)
    expected_value: np.ndarray  # (s node, bin, engine state): E[V(next bin, engine state)], J
    min_on_steps: int
    min_off_steps: int
    min_speed_mps: float  # the policy decides stops above this vehicle speed only
    gamma: float = GAMMA
    _nodes: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def applies(self, speed_mps: float) -> bool:
        return speed_mps > self.min_speed_mps

    def engine_state(self, on: bool, run: int) -> int:
        """Engine-state index: off runs 1..m_off -> 0..m_off-1, on runs 1..m_on -> m_off..m_off+m_on-1."""
        return (self.min_off_steps + run - 1) if on else (run - 1)

    def value(self, s: float, x: int, e: int) -> float:
        """E[V] of bin ``x`` and engine state ``e``, interpolated between the s nodes (clamped at the ends)."""
        nodes = self._nodes
        i = min(max(bisect.bisect_left(nodes, s) - 1, 0), len(nodes) - 2)
        f = min(max((s - nodes[i]) / (nodes[i + 1] - nodes[i]), 0.0), 1.0)
        ev = self.expected_value
        return (1.0 - f) * float(ev[i, x, e]) + f * float(ev[i + 1, x, e])

    def keep_on(self, x: int, run_s: float, h_on_w: float, h_off_w: float, off_ok: bool, s: float,
                dt: float) -> bool:
        """Engine on this step, given that it is on now and has been for ``run_s``: kept on inside the min on time
        and where pure electric cannot give the demand (``off_ok`` false), else by the value of the next state."""
        m_on = self.min_on_steps
        run = m_on if not math.isfinite(run_s) else min(int(round(run_s / dt)), m_on)
        if run < m_on or not off_ok:
            return True
        q_on = h_on_w * dt + self.gamma * self.value(s, x, self.engine_state(True, min(run + 1, m_on)))
        q_off = h_off_w * dt + self.gamma * self.value(s, x, self.engine_state(False, 1))
        return bool(q_on < q_off)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_nodes", tuple(float(v) for v in self.s_nodes))  # for bisect, per decision


def solve(rows: np.ndarray, counts: np.ndarray, s0: float, start_fuel_j: float, start_electric_j: float,
          min_on_s: float, min_off_s: float, cost_factor: float, min_speed_mps: float, dt: float = 1.0,
          gamma: float = GAMMA, feasibility: str = "binary") -> StopPolicy:
    """Value iteration on the recorded costs (``CostRecorder.array``) and transition ``counts``. Bins without a
    recorded step take the nearest bin by speed with data (same acceleration bin); a bin never left stays in itself.
    Where the engine may be off (``feasibility``): ``binary``, in a bin where pure electric gave the demand on at
    least half its steps; ``probability``, off in a bin is the share q of its steps where pure electric gave the
    demand, and the rest (1 - q) a forced start."""
    if feasibility not in FEASIBILITY:
        raise ValueError(f"feasibility: {feasibility!r} is not one of {', '.join(FEASIBILITY)}")
    ns = S_NODES_REL.size
    xb = rows[:, 0].astype(int)
    n = np.bincount(xb, minlength=N_BINS).astype(float)
    fuel = np.stack([np.bincount(xb, rows[:, 3 + j], N_BINS) for j in range(ns)], 1) / np.maximum(n, 1)[:, None]
    batt = np.stack([np.bincount(xb, rows[:, 3 + ns + j], N_BINS) for j in range(ns)], 1) / np.maximum(n, 1)[:, None]
    ok = rows[:, 2] > 0
    n_ok = np.bincount(xb[ok], minlength=N_BINS).astype(float)
    p_off = np.bincount(xb[ok], np.nan_to_num(rows[ok, 1]), N_BINS) / np.maximum(n_ok, 1)
    off_frac = n_ok / np.maximum(n, 1)
    for xi in np.flatnonzero(n == 0):
        iv, ia = divmod(int(xi), N_ACCEL)
        cands = [jv * N_ACCEL + ia for dv in range(1, N_SPEED) for jv in (iv - dv, iv + dv)
                 if 0 <= jv < N_SPEED and n[jv * N_ACCEL + ia] > 0]
        best = cands[0] if cands else int(np.argmax(n))
        fuel[xi], batt[xi], p_off[xi], off_frac[xi] = fuel[best], batt[best], p_off[best], off_frac[best]
    q = (off_frac >= 0.5).astype(float) if feasibility == "binary" else off_frac  # P(off can give the demand)
    q_ok = q > 0.0
    counts = counts.copy()
    for xi in np.flatnonzero(counts.sum(1) == 0):
        counts[xi, xi] = 1.0
    trans = counts / counts.sum(1, keepdims=True)
    m_on, m_off = max(int(round(min_on_s / dt)), 1), max(int(round(min_off_s / dt)), 1)
    ne = m_off + m_on
    evs = []
    for jn, s in enumerate(s0 * S_NODES_REL):
        c_on = (fuel[:, jn] + s * batt[:, jn]) * dt
        c_off = np.where(q_ok, s * p_off * dt, 0.0)  # weighted by q below
        cost = cost_factor * (start_fuel_j + s * start_electric_j)
        val = np.zeros((N_BINS, ne))
        for _ in range(MAX_ITERATIONS):
            ev = trans @ val
            new = np.empty_like(val)
            for e in range(ne):
                if e >= m_off:  # on for run = e - m_off + 1 steps
                    run = e - m_off + 1
                    stay = c_on + gamma * ev[:, m_off + min(run + 1, m_on) - 1]
                    if run < m_on:
                        new[:, e] = stay
                    else:  # a stop where pure electric gives this step's demand
                        new[:, e] = q * np.minimum(stay, c_off + gamma * ev[:, 0]) + (1.0 - q) * stay
                else:  # off for run = e + 1 steps; where pure electric cannot give the demand: a forced start
                    run = e + 1
                    stay = c_off + gamma * ev[:, min(run + 1, m_off) - 1]
                    go = c_on + cost + gamma * ev[:, m_off]
                    free = stay if run < m_off else np.minimum(stay, go)
                    new[:, e] = np.where(q_ok, q * free, 0.0) + (1.0 - q) * go
            new -= new.min()
            delta = float(np.max(np.abs(new - val)))
            val = new
            if delta < TOLERANCE:
                break
        evs.append(trans @ val)
    return StopPolicy(s0 * S_NODES_REL, np.array(evs), m_on, m_off, float(min_speed_mps), gamma)


def learn(ems: OnlineEms, cost_factor: float, min_speed_mps: float, gamma: float = GAMMA,
          feasibility: str = "binary") -> StopPolicy:
    """Drive the learning trips with ``ems`` (its start governor deciding, its ``stop_recorder`` on), then
    ``solve``. ``ems`` is reset by each trip; the caller restores its run state."""
    from ..cycles import compute_demand, load_cycle
    from ..online_eval import simulate_online
    from ..random_cycles import random_cycle

    vehicle = ems.vehicle
    start = vehicle.engine.start
    if start is None:
        raise ValueError("stop_policy: the vehicle has no start model")
    cycles = [load_cycle(c) for c in LEARNING_CYCLES] + [random_cycle(s) for s in LEARNING_SEEDS]
    demands = [compute_demand(c, vehicle) for c in cycles]
    recorder = CostRecorder()
    ems.stop_recorder = recorder
    try:
        for d in demands:
            simulate_online(vehicle, d, ems, 0.5)
    finally:
        ems.stop_recorder = None
    counts = transition_counts([demand_bins(d.speed_mps, d.accel_mps2) for d in demands])
    return solve(recorder.array(), counts, ems.s0, vehicle.engine.fuel_lhv_j_per_g * start.fuel_g,
                 start.electric_energy_j, start.min_on_s, start.min_off_s, cost_factor, min_speed_mps, gamma=gamma,
                 feasibility=feasibility)
