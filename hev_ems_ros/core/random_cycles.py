"""Seeded random drive cycles built from micro-trips (for tests and for training / test splits).

A cycle is a sequence of micro-trips, each: idle at standstill, accelerate to a cruise speed, cruise
(with slow speed changes), decelerate to a stop. One sample per second, starting and ending at rest.
Everything is drawn from ``numpy.random.default_rng(seed)``: the same seed and parameters give the
same cycle on every machine (only numpy's PCG64 and elementary arithmetic are involved).

Parameters (``RandomCycleSpec``, SI where not in km/h; defaults give an urban-to-motorway mix):

| parameter | default | meaning |
|---|---|---|
| ``duration_s`` | 1200 | target length; the last trip is completed, then cut at the next stop |
| ``max_speed_kmh`` | 135 | highest cruise speed a trip may draw |
| ``min_cruise_kmh`` | 15 | lowest cruise speed |
| ``idle_s`` | (3, 40) | idle time before each trip, uniform |
| ``cruise_s`` | (10, 180) | cruise time, uniform |
| ``accel_mps2`` | (0.6, 2.2) | peak acceleration at low speed, uniform per trip |
| ``decel_mps2`` | (0.8, 2.8) | braking deceleration, uniform per trip |
| ``cruise_change_kmh`` | 12 | standard deviation of a speed change while cruising |

The acceleration falls linearly with speed to 35 % of its peak at ``max_speed_kmh`` (what an engine's
power allows); the speed changes while cruising are ramps at 0.4 m/s^2 at most. The figures of a
cycle (distance, speeds, accelerations) can be checked with ``hev-ems cycles``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cycles import Cycle

KMH = 1.0 / 3.6


@dataclass(frozen=True)
class RandomCycleSpec:
    duration_s: float = 1200.0
    max_speed_kmh: float = 135.0
    min_cruise_kmh: float = 15.0
    idle_s: tuple[float, float] = (3.0, 40.0)
    cruise_s: tuple[float, float] = (10.0, 180.0)
    accel_mps2: tuple[float, float] = (0.6, 2.2)
    decel_mps2: tuple[float, float] = (0.8, 2.8)
    cruise_change_kmh: float = 12.0


def _ramp(v0: float, v1: float, rate: float) -> list[float]:
    """Speeds at 1 s samples from v0 (excluded) to v1 (included) at |dv/dt| <= rate."""
    n = max(int(np.ceil(abs(v1 - v0) / rate)), 1)
    return [v0 + (v1 - v0) * (i + 1) / n for i in range(n)]


def random_cycle(seed: int, spec: RandomCycleSpec | None = None, name: str | None = None) -> Cycle:
    """A random micro-trip cycle (module docstring), reproducible from ``seed``."""
    spec = spec or RandomCycleSpec()
    rng = np.random.default_rng(seed)
    v_max = spec.max_speed_kmh * KMH
    speeds: list[float] = [0.0]
    while len(speeds) - 1 < spec.duration_s:
        speeds += [0.0] * int(round(rng.uniform(*spec.idle_s)))
        cruise = rng.uniform(spec.min_cruise_kmh, spec.max_speed_kmh) * KMH
        a_peak = rng.uniform(*spec.accel_mps2)
        v = 0.0
        while v < cruise - 1e-9:  # acceleration falling with speed
            a = a_peak * (1.0 - 0.65 * v / v_max)
            v = min(v + a, cruise)
            speeds.append(v)
        t_cruise = rng.uniform(*spec.cruise_s)
        elapsed = 0
        while elapsed < t_cruise:
            hold = int(rng.integers(5, 30))
            speeds += [v] * hold
            elapsed += hold
            target = float(np.clip(v + rng.normal(0.0, spec.cruise_change_kmh * KMH), spec.min_cruise_kmh * KMH, v_max))
            ramp = _ramp(v, target, 0.4)
            speeds += ramp
            elapsed += len(ramp)
            v = target
        speeds += _ramp(v, 0.0, rng.uniform(*spec.decel_mps2))
    speeds += [0.0, 0.0]
    speed = np.asarray(speeds, dtype=float)
    speed[np.abs(speed) < 1e-12] = 0.0
    time = np.arange(speed.size, dtype=float)
    return Cycle(name or f"random_{seed}", time, speed, None, f"random_cycles.random_cycle(seed={seed})")


__all__ = ["RandomCycleSpec", "random_cycle"]
