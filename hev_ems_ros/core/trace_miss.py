"""Trace-miss steps: where the cycle asks for more than engine + machine + battery can deliver.

Identified once per (vehicle, demand), from the plant's limits at each step: the engine at full load
(where it can drive the shaft: coupled, or slipping below idle with a gear in) plus the machine at its
torque limit, that torque further limited to what the battery can supply at its BEST reachable SoE:
the largest discharge power of ``Battery.power_limits_w`` over the SoEs from the window's bottom up
to the highest SoE reachable at that step from SoE_0 (charging at every step as much as the
machine and the battery allow: full regeneration when braking, the engine at full load with the
machine generating the rest in traction). A traction step whose shaft torque exceeds that by more
than the plant's tolerance cannot be met by any strategy: a trace-miss step.

The rule there is the same for every method (``apply_rule``): deliver the most it can, engine on at
full load, the machine commanded to its torque limit (the plant saturates it to what the battery
gives at the actual SoE), no friction brake. The plant flags those steps as unmet; results report them
separately (``trace_miss_steps`` as [first, last] ranges, ``trace_miss_energy_j``: the missing energy
at the wheel at least, from the best-SoE capability) and a method's own ``unmet_steps`` count only the
steps beyond them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .plant import Controls, _solve_torque, torque_tolerance_nm
from .vehicle.model import Vehicle

SOE_SAMPLES = 201  # SoE points over the window where the best discharge power is looked for


@dataclass
class TraceMiss:
    """The trace-miss steps of one demand and the rule's commands there."""

    mask: np.ndarray  # (N,) bool
    deliverable_torque_nm: np.ndarray  # (N,) the most the shaft can get (best SoE)
    engine_on: np.ndarray  # (N,) the rule's commands (used where mask)
    engine_torque_nm: np.ndarray
    motor_torque_nm: np.ndarray
    energy_j: float  # missing wheel energy over the trace-miss steps, at least
    best_discharge_w: float
    highest_soe: np.ndarray | None = None  # highest reachable SoE at the start of each step

    @property
    def count(self) -> int:
        return int(np.count_nonzero(self.mask))

    def ranges(self) -> list[list[int]]:
        return step_ranges(np.flatnonzero(self.mask))

    def summary(self) -> dict:
        return {"trace_miss_steps": self.ranges(), "trace_miss_step_count": self.count,
                "trace_miss_energy_j": self.energy_j}


def step_ranges(steps: np.ndarray) -> list[list[int]]:
    """Sorted step indices as inclusive [first, last] ranges of consecutive steps."""
    out: list[list[int]] = []
    for k in np.asarray(steps, dtype=int).tolist():
        if out and k == out[-1][1] + 1:
            out[-1][1] = k
        else:
            out.append([k, k])
    return out


def highest_reachable_soe(vehicle: Vehicle, demand, soe0: float, ti_max: np.ndarray, te_min: np.ndarray,
                          w_e: np.ndarray) -> np.ndarray:
    """SoE at the start of each step when every step charges as much as it can (module docstring)."""
    bat, em = vehicle.battery, vehicle.machine
    k_em = em.speed_ratio_to_engine
    t = np.asarray(demand.shaft_torque_nm, dtype=float)
    dt = np.asarray(demand.dt_s, dtype=float)
    te = np.maximum(te_min, (t - ti_max) / k_em)  # most generation that still meets the shaft (engine at full)
    te = np.where(t < 0.0, np.maximum(te_min, t / k_em), te)
    p_min = np.where(w_e > 0.0, em.electric_power_w(w_e, te), 0.0) \
        + vehicle.accessory_power_w
    lo, hi = bat.soe_limits
    out = np.empty(t.size)
    soe = float(soe0)
    for k in range(t.size):
        out[k] = soe
        p_lo = float(bat.power_limits_w(soe)[0])
        p = max(float(p_min[k]), p_lo)
        ocv = float(bat.ocv_v(soe))
        r = float(bat.r_dis_ohm(soe) if p > 0 else bat.r_chg_ohm(soe))
        i = 2.0 * p / (ocv + np.sqrt(max(ocv * ocv - 4.0 * r * p, 0.0)))
        soe = min(max(soe - ocv * i * float(dt[k]) / bat.energy_j, lo), hi)
    return out


def find_trace_miss(vehicle: Vehicle, demand, soe0: float = 0.5) -> TraceMiss:
    """The trace-miss steps of ``demand`` from SoE ``soe0`` (module docstring)."""
    eng, em, bat = vehicle.engine, vehicle.machine, vehicle.battery
    k_em = em.speed_ratio_to_engine
    w = np.asarray(demand.shaft_speed_radps, dtype=float)
    t = np.asarray(demand.shaft_torque_nm, dtype=float)
    gear = np.asarray(demand.gear)
    n = w.size
    coupled = (w >= eng.idle_speed_radps) & (w <= eng.max_speed_radps)
    slipping = (w > 0.0) & (w < eng.idle_speed_radps) & (gear > 0)
    drives = coupled | slipping
    ti_max = np.where(drives, eng.max_torque_nm(np.where(coupled, w, eng.idle_speed_radps)), 0.0)
    w_e = k_em * w
    te_max = np.where(w_e > em.max_speed_radps, 0.0, em.max_torque_nm(w_e))
    te_min = np.where(w_e > em.max_speed_radps, 0.0, em.min_torque_nm(w_e))
    lo, hi = bat.soe_limits
    grid = np.linspace(lo, hi, SOE_SAMPLES)
    p_grid = np.maximum.accumulate(np.asarray(bat.power_limits_w(grid)[1], dtype=float))  # best up to each SoE
    reach = highest_reachable_soe(vehicle, demand, soe0, ti_max, te_min, w_e)
    p_step = p_grid[np.clip(np.searchsorted(grid, reach, side="right") - 1, 0, grid.size - 1)]
    p_step = np.maximum(p_step, np.asarray(bat.power_limits_w(reach)[1], dtype=float))
    p_best = float(np.max(p_grid))
    te_cap = te_max.copy()
    need_e = (t - ti_max) / k_em  # machine torque the demand needs with the engine at full load
    candidates = np.flatnonzero((t > 0.0) & (w_e > 0.0) & (need_e > 0.0))
    if candidates.size:
        p_need = em.electric_power_w(w_e[candidates], np.minimum(need_e[candidates], te_max[candidates]))
        for k in candidates[p_need + vehicle.accessory_power_w > p_step[candidates]]:
            te_cap[k] = _solve_torque(em.electric_power_w_scalar, float(w_e[k]),
                                      float(p_step[k]) - vehicle.accessory_power_w, 0.0, float(te_max[k]))
    deliverable = ti_max + k_em * np.maximum(te_cap, 0.0)
    mask = (t > 0.0) & (t - deliverable > torque_tolerance_nm(t))
    eta = np.asarray(getattr(demand, "gearbox_efficiency", np.ones(n)), dtype=float)
    dt = np.asarray(demand.dt_s, dtype=float)
    energy = float(np.sum(np.where(mask, (t - deliverable) * w * eta * dt, 0.0)))
    return TraceMiss(mask=mask, deliverable_torque_nm=deliverable, engine_on=drives.copy(),
                     engine_torque_nm=ti_max, motor_torque_nm=te_max, energy_j=energy, best_discharge_w=p_best,
                     highest_soe=reach)


def apply_rule(controls: Controls, miss: TraceMiss) -> Controls:
    """``controls`` with the trace-miss rule's commands at the trace-miss steps (a copy when any)."""
    if not miss.mask.any():
        return controls
    m = miss.mask
    return Controls.from_arrays(np.where(m, miss.engine_on, controls.engine_on),
                                np.where(m, miss.engine_torque_nm, controls.engine_torque_nm),
                                np.where(m, miss.motor_torque_nm, controls.motor_torque_nm),
                                np.where(m, 0.0, controls.brake_torque_nm))


def unmet_beyond(demand_met: np.ndarray, miss: TraceMiss | None) -> int:
    """Steps with unmet demand that are not trace-miss steps."""
    unmet = ~np.asarray(demand_met, dtype=bool)
    if miss is not None:
        unmet &= ~miss.mask[: unmet.size]
    return int(np.count_nonzero(unmet))
