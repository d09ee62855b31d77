"""plant.ScalarPack, the one-float battery rules the plant's step and the online EMS call (compiled:
strategies/battery_kernels.pack_power_bounds / pack_step), against the plant's vectorised numpy rules
(battery_current_bounds_a, battery_power_w, battery_current_a and Eq. 9), an independent implementation, on the
bundled vehicles and family draws with different packs."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hev_ems_ros.core.plant import ScalarPack, battery_current_a, battery_current_bounds_a, battery_power_w
from hev_ems_ros.core.vehicle import load_vehicle
from hev_ems_ros.core.vehicle.family import family_vehicle
from hev_ems_ros.core.vehicle.loader import builtin_vehicle_path

_DEFAULT = load_vehicle().battery
# a pack whose voltage floor is far below OCV / 2: the maximum-power current OCV / (2 R_dis) caps the discharge
_LOW_FLOOR = dataclasses.replace(_DEFAULT, module_voltage_limits_v=(0.05 * float(_DEFAULT.module_ocv_v.min()),
                                                                    _DEFAULT.module_voltage_limits_v[1]))
_BATTERIES = [_DEFAULT, load_vehicle(builtin_vehicle_path("insight")).battery, family_vehicle(11, 7).battery,
              family_vehicle(11, 14).battery, _LOW_FLOOR]
_PACKS = [ScalarPack(b) for b in _BATTERIES]


def _close(a: float, b: float, scale: float) -> bool:
    return abs(a - b) <= 1e-9 * max(1.0, abs(scale))


@settings(max_examples=400, deadline=None)
@given(st.integers(0, len(_PACKS) - 1), st.floats(-0.05, 1.05), st.sampled_from([0.1, 0.5, 1.0, 2.0]))
def test_power_bounds_are_the_vectorised_current_bounds(i, x, dt):
    battery, pack = _BATTERIES[i], _PACKS[i]
    lo, hi = battery.soe_limits
    soe = float(lo + x * (hi - lo))
    p_lo, p_hi, lo_binds, hi_binds = pack.power_bounds(soe, dt)
    i_lo, i_hi = (float(v) for v in battery_current_bounds_a(battery, soe, dt))
    assert _close(p_lo, float(battery_power_w(battery, soe, i_lo)), p_lo)
    assert _close(p_hi, float(battery_power_w(battery, soe, i_hi)), p_hi)
    assert p_lo <= 0.0 <= p_hi or not lo <= soe <= hi
    # the flags: the SoE window (not the voltage window) sets that side's limit
    ocv = float(battery.ocv_v(soe))
    k = battery.energy_j / (ocv * dt)
    assert lo_binds == ((soe - hi) * k > float(battery.current_limits_a(soe)[0]))
    assert hi_binds == ((soe - lo) * k < min(float(battery.current_limits_a(soe)[1]),
                                             ocv / (2.0 * float(battery.r_dis_ohm(soe)))))


@settings(max_examples=400, deadline=None)
@given(st.integers(0, len(_PACKS) - 1), st.floats(0.0, 1.0), st.floats(-1.0, 1.0), st.sampled_from([0.5, 1.0]))
def test_step_is_eq7_and_eq9(i, x, y, dt):
    battery, pack = _BATTERIES[i], _PACKS[i]
    lo, hi = battery.soe_limits
    soe = float(lo + x * (hi - lo))
    p_lo, p_hi, _, _ = pack.power_bounds(soe, dt)
    p = float(y * (p_hi if y > 0 else -p_lo))  # inside the window: Eq. 7 has a real root
    current, nxt = pack.step(soe, p, dt)
    i_ref = float(battery_current_a(battery, soe, p))
    assert _close(current, i_ref, i_ref)
    ref = soe - float(battery.ocv_v(soe)) * i_ref * dt / battery.energy_j
    assert abs(nxt - ref) <= 1e-12
    assert lo - 1e-12 <= nxt <= hi + 1e-12


def test_step_keeps_the_window_edge_and_the_sign_of_r():
    battery, pack = _BATTERIES[0], _PACKS[0]
    lo, hi = battery.soe_limits
    p_lo, p_hi, _, hi_binds = pack.power_bounds(lo + 1e-6, 1.0)
    assert hi_binds  # a micro-SoE above soe_min: the SoE window sets the discharge limit
    _, nxt = pack.step(lo + 1e-6, p_hi, 1.0)
    assert nxt == pytest.approx(lo, abs=1e-12) and nxt >= lo  # rounding at the edge kept inside the window
    # discharging uses R_dis, charging R_chg (they differ on the default pack)
    soe = 0.5 * (lo + hi)
    r_d, r_c = float(battery.r_dis_ohm(soe)), float(battery.r_chg_ohm(soe))
    assert r_d != r_c
    ocv = float(battery.ocv_v(soe))
    for p, r in ((2e4, r_d), (-2e4, r_c)):
        current, _ = pack.step(soe, p, 1.0)
        assert math.isclose(ocv * current - r * current * current, p, rel_tol=1e-12)
    assert isinstance(pack.power_bounds(soe, 1.0)[2], (bool, np.bool_))


def test_discharge_capped_at_the_maximum_power_current():
    battery, pack = _LOW_FLOOR, _PACKS[-1]
    soe = 0.5 * sum(battery.soe_limits)
    ocv, r_d = float(battery.ocv_v(soe)), float(battery.r_dis_ohm(soe))
    _, p_hi, _, _ = pack.power_bounds(soe, 1.0)
    assert p_hi == pytest.approx(ocv * ocv / (4.0 * r_d), rel=1e-12)  # P_max of the pack, at i = OCV / (2 R)
