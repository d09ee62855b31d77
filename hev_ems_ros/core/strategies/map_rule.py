"""The online EMS's ``rule: map``: the map-exact Hamiltonian of the ``ecms`` method, one step at a time.

Per message, the step's candidate controls are built on the ORIGINAL maps exactly as the offline
``ecms`` method builds them for a whole cycle (``dp.candidate_controls`` of a one-step demand: engine
off / on, the pure-electric and engine-only points, ``n_torque`` hybrid points, the maps' kinks,
``n_brake`` regeneration levels, the battery-limited extremes at the measured SoE), and ``ecms.ecms_step``
(the same compiled function the offline method loops over) picks the one that minimises

    H = fuel + s OCV(SoE) i(P_batt) dt / H_f       (battery losses at the measured SoE, ``ecms``'s default)

within the plant's battery power bounds at the measured SoE. No convex fit is involved. The equivalence
factor comes from the same adaptive loop as the analytical rule (``adaptive.OnlineEms``); its nominal s0
is this rule's own charge-sustaining s on the synthetic trips (``map_rule_s0``: the H prices OCV i, not
P_batt, so the analytical rule's s0 would leave the SoE drifting).

Cost: building the candidate table is numpy over arrays of one step (tens of array operations), so a
decision takes hundreds of microseconds, against ~10-25 us for the analytical rule (bench/bench_adaptive.py
``--rule map``). A step without any candidate (demand beyond engine + machine) raises nothing here:
``decide`` returns None and the caller falls back to the analytical rule.
"""
from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np

from ..errors import UserError
from ..trace_miss import find_trace_miss
from ..vehicle.model import Vehicle
from . import dp
from .ecms import DEFAULT_N_BRAKE, DEFAULT_N_TORQUE, ecms_step, warm_up


class MapRule:
    """One-step map-exact decisions for ``vehicle`` (module docstring)."""

    def __init__(self, vehicle: Vehicle, n_torque: int = DEFAULT_N_TORQUE, n_brake: int = DEFAULT_N_BRAKE,
                 battery_losses: bool = True) -> None:
        self.vehicle = vehicle
        self.n_torque, self.n_brake, self.losses = int(n_torque), int(n_brake), bool(battery_losses)
        bat = vehicle.battery
        soc_l, ocv_l, rd_l, rc_l = bat.scalar_tables()
        lo, hi = (float(v) for v in bat.soe_limits)
        self.battery = (*(np.asarray(v, dtype=float) for v in (soc_l, ocv_l, rd_l, rc_l)), float(bat.voltage_min_v),
                        float(bat.voltage_max_v), lo, hi, float(bat.energy_j))
        self.lhv = float(vehicle.engine.fuel_lhv_j_per_g)
        dp.warm_up()
        warm_up()

    def decide(self, w: float, t_dem: float, gear: int, dt_s: float, soe: float, s: float,
               engine_onoff: bool = True) -> tuple[bool, float, float, float, float] | None:
        """(engine_on, T_i, T_e, T_brake, P_batt) of the least-H candidate, or None when the step has none."""
        one: Any = SimpleNamespace(shaft_speed_radps=np.array([w]), shaft_torque_nm=np.array([t_dem]),
                              gear=np.array([gear]), dt_s=np.array([dt_s]), time_s=np.array([0.0]))
        try:
            miss = find_trace_miss(self.vehicle, one, soe)  # the trace-miss rule at the measured SoE
            table = dp.candidate_controls(self.vehicle, one, engine_onoff, self.n_torque, self.n_brake, True, True,
                                          miss)
        except UserError:
            return None
        fuel, power, cnt = table.compact()
        assert table.extremes is not None  # candidate_controls(extremes=True)
        arg, p, _, te_x, _ = ecms_step(0, float(s), float(soe), fuel, power, cnt, float(dt_s), *self.battery,
                                       self.lhv, self.losses, table.extremes.args())
        u = np.array([arg], np.int64)
        controls = dp.controls_from_indices(table, u, cnt, np.array([te_x]), engine_onoff)[0]
        return (bool(controls.engine_on[0]), float(controls.engine_torque_nm[0]), float(controls.motor_torque_nm[0]),
                float(controls.brake_torque_nm[0]), float(p))


def map_rule_s0(vehicle: Vehicle) -> float:
    """The charge-sustaining s of the map rule on the synthetic stop-and-go trips (``adaptive.synthetic_trips``,
    no drive cycle): the offline ``ecms`` bisection on them, as the analytical rule's s0 is its PMP's there.
    Steps the powertrain cannot drive are left out, as there."""
    from ..cycles import compute_demand
    from .adaptive import synthetic_trips
    from .ecms import solve_ecms

    d = compute_demand(synthetic_trips(vehicle), vehicle)
    return float(solve_ecms(vehicle, d).info["equivalence_factor"])


__all__ = ["MapRule", "map_rule_s0"]
