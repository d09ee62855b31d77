"""The plant-window pass shared by the offline PMP and the convex program (their second solve).

The frozen battery of the convex model (constant OCV and R, Eq. 22-23) allows more battery power than
the plant where the plant's R(SoE) or OCV(SoE) is less favourable, or where the fitted P_e (Eq. 26)
underestimates the machine map. After the first solve both methods check the commanded machine torques
against the PLANT's battery power limits (``Battery.power_limits_w``: true OCV, R_dis / R_chg and the
voltage window at the SoE of each step) and solve once more with the window tightened where it is
violated: the plant's limits less ``PLANT_WINDOW_MARGIN`` (relative) and less the fit error
P_e_true - P_e_fit where it makes the fit optimistic. Each method turns that power window into its own
constraint (PMP: a P_batt window per step; convex: machine torque bounds).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..plant import ScalarPack, _solve_torque
from ..vehicle.model import Vehicle

PLANT_WINDOW_MARGIN = 0.01  # relative margin kept from the plant's battery power limits (second pass)
PLANT_NEAR_LIMIT = 0.05  # within this fraction of a plant limit, PMP also checks along the plant's own SoE
PLANT_SOE_NEAR = 0.05  # ... and where its model SoE comes this close to the SoE window (the plant's SoE drifts)


def soe_window_power_limits_w(vehicle: Vehicle, soe: np.ndarray, dt_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P_lo, P_hi) of each step from the SoE window alone: the most the battery can give (take) over ``dt_s``
    without leaving [soe_min, soe_max] from ``soe`` (``ScalarPack.power_bounds``' SoE part, vectorised)."""
    bat = vehicle.battery
    lo, hi = bat.soe_limits
    soe = np.asarray(soe, dtype=float)
    ocv = bat.ocv_v(soe)
    k = bat.energy_j / (ocv * np.asarray(dt_s, dtype=float))
    i_hi = np.minimum(np.maximum((soe - lo) * k, 0.0), ocv / (2.0 * bat.r_dis_ohm(soe)))
    i_lo = np.minimum((soe - hi) * k, 0.0)
    return ocv * i_lo - bat.r_chg_ohm(soe) * i_lo**2, ocv * i_hi - bat.r_dis_ohm(soe) * i_hi**2


def plant_limits_w(vehicle: Vehicle, soe_start: np.ndarray, soe_start_plant: np.ndarray | None = None,
                   dt_s: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The plant's battery power limits per step (``Battery.power_limits_w``) at the model SoE and, when
    given, at the plant's own SoE, the narrower of the two; with ``dt_s`` also the SoE window along the
    plant's SoE (where the plant's SoE sits on soe_min it cannot discharge, whatever the model's says)."""
    bat = vehicle.battery
    p_lo, p_hi = (np.asarray(v, dtype=float) for v in bat.power_limits_w(soe_start))
    if soe_start_plant is not None:
        lo_2, hi_2 = bat.power_limits_w(soe_start_plant)
        p_lo, p_hi = np.maximum(p_lo, lo_2), np.minimum(p_hi, hi_2)
        if dt_s is not None:
            lo_3, hi_3 = soe_window_power_limits_w(vehicle, soe_start_plant, dt_s)
            p_lo, p_hi = np.maximum(p_lo, lo_3), np.minimum(p_hi, hi_3)
    return p_lo, p_hi


def plant_power_window(vehicle: Vehicle, p_true_w: np.ndarray, p_fit_w: np.ndarray, active: np.ndarray,
                       soe_start: np.ndarray, soe_start_plant: np.ndarray | None = None,
                       margin: float = PLANT_WINDOW_MARGIN,
                       dt_s: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(violated steps, lower, upper P_batt window per step, W) for commanded machine torques.

    ``p_true_w``/``p_fit_w``: the machine map's and the model's P_e at the commanded torques (W, without
    P_aux); ``active``: steps where the machine can act. The plant's limits are taken at ``soe_start``
    (the model's SoE at the start of each step) and, when given, also at ``soe_start_plant`` (the plant's
    own SoE under the same controls): the narrower of the two. Violated: P_e_true + P_aux beyond the
    plant's limits (relative tolerance 1e-6). The window is not clamped here (the callers keep T_e = 0
    feasible in their own terms). ``dt_s``: the SoE window along the plant's SoE too (``plant_limits_w``).
    """
    p_lo_plant, p_hi_plant = plant_limits_w(vehicle, soe_start, soe_start_plant, dt_s)
    p_batt = p_true_w + vehicle.accessory_power_w
    tol = 1e-6 * np.maximum(1.0, np.abs(p_batt))
    violated = active & ((p_batt > p_hi_plant + tol) | (p_batt < p_lo_plant - tol))
    fit_error = p_true_w - p_fit_w
    hi_w = p_hi_plant * (1.0 - margin) - np.maximum(fit_error, 0.0)
    lo_w = p_lo_plant * (1.0 - margin) - np.minimum(fit_error, 0.0)
    return violated, lo_w, hi_w


class BatteryWindow(NamedTuple):
    """The plant's battery power window at one measured SoE (W): the plant's own limits and the window
    the online rule is given (the limits less the margin)."""

    p_lo_w: float
    p_hi_w: float
    plant_p_lo_w: float
    plant_p_hi_w: float


def battery_power_window(pack: ScalarPack, soe: float, dt_s: float, margin: float) -> BatteryWindow:
    """The plant's battery power limits at the measured SoE over ``dt_s`` (``ScalarPack.power_bounds``:
    voltage window, current and SoE limits) and the same less the relative ``margin`` (the online EMS)."""
    p_lo, p_hi, _, _ = pack.power_bounds(soe, dt_s)
    keep = 1.0 - margin
    return BatteryWindow(p_lo * keep, p_hi * keep, p_lo, p_hi)


def start_power_w(vehicle: Vehicle, dt_s: float) -> float:
    """The cranking power a start draws from the battery over a step of ``dt_s`` (the plant's rule 5:
    ``electric_energy_j / dt`` on top of the accessories); 0 without a start model."""
    st = vehicle.engine.start
    return float(st.electric_energy_j) / dt_s if st is not None and dt_s > 0.0 else 0.0


def off_split_window(vehicle: Vehicle, w: float, t_dem: float, p_fit_off_w: float, p_hi_w: float) -> float:
    """The upper end of the battery window an engine-off test on the FIT should use so that it passes only
    where the pure-electric split (T_e = T_dem / k) passes on the TRUE machine map: ``p_hi_w`` less the fit
    error P_e_true - P_e_fit of that split where it is positive (the fit underestimates P_e), as the offline
    plant window does (``plant_power_window``). ``p_fit_off_w``: the fit's P_e + P_aux of the split."""
    em = vehicle.machine
    w_e = em.speed_ratio_to_engine * w
    p_true = em.electric_power_w_scalar(w_e, t_dem / em.speed_ratio_to_engine) + vehicle.accessory_power_w
    err = p_true - p_fit_off_w
    return p_hi_w - err if err > 0.0 else p_hi_w


def demand_guard(vehicle: Vehicle, w: float, t_dem: float, ti: float, te: float, ti_max: float, te_min: float,
                 te_max: float, plant_p_hi_w: float, start_power: float = 0.0) -> tuple[float, float] | None:
    """An engine-on traction split (T_i, T_e) moved so that the plant delivers the demand wherever its
    battery can (None when nothing needs to change).

    The plant (rule 3) cuts a machine torque whose TRUE electric power, with the accessories and the
    cranking power of a start in this step (``start_power``), is beyond its discharge limit
    ``plant_p_hi_w``; the shaft then gets less than demanded, although the engine might have had torque
    left. Here: T_e is lowered to the most the plant's window gives on the true map, the engine takes the
    rest up to ``ti_max``; then, if the split is still short of the demand (a rule that kept a margin or
    trusted an optimistic fit), T_e is raised towards that same limit. The constrained optimum of a convex
    H lies on that boundary, so this is also the rule's split with the start power in the window."""
    em = vehicle.machine
    k = em.speed_ratio_to_engine
    w_e = k * w
    if t_dem <= 0.0 or w_e <= 0.0 or not ti_max >= 0.0:
        return None
    p_avail = plant_p_hi_w - (vehicle.accessory_power_w + start_power)
    p_avail -= 1e-9 * max(1.0, abs(plant_p_hi_w))  # rounding: the plant adds the accessories back
    pe = em.electric_power_w_scalar
    tol = 1e-6 * max(1.0, abs(t_dem))
    ti_new, te_new = ti, te
    if pe(w_e, te) > p_avail:
        te_new = _solve_torque(pe, w_e, p_avail, te_min, te)
        ti_new = min(max(t_dem - k * te_new, 0.0), ti_max)
    if ti_new + k * te_new < t_dem - tol:
        te_hi = min(te_max, (t_dem - ti_new) / k)
        if te_hi > te_new:
            te_new = _solve_torque(pe, w_e, p_avail, te_new, te_hi) if pe(w_e, te_hi) > p_avail else te_hi
    if ti_new == ti and te_new == te:
        return None
    return ti_new, te_new


__all__ = ["PLANT_NEAR_LIMIT", "PLANT_SOE_NEAR", "PLANT_WINDOW_MARGIN", "BatteryWindow", "battery_power_window",
           "demand_guard", "off_split_window", "plant_limits_w", "plant_power_window", "soe_window_power_limits_w",
           "start_power_w"]
