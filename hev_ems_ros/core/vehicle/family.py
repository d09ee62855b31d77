"""A seeded parametric family of parallel HEVs (for optimality tests and training / test splits).

``vehicle_family(n, seed)`` returns ``n`` vehicles drawn with ``numpy.random.default_rng(seed)``; vehicle i
is ``family_vehicle(seed, i)`` (its own sub-seed: the first vehicles do not change when ``n`` grows).
Every component is parametric (``docs/VEHICLE.md``), so a vehicle is only its definition dict
(``family_definition``), which ``vehicle_from_dict`` loads like a YAML file. Ranges:

| quantity | range |
|---|---|
| test mass | 900 - 2000 kg (frontal area 1.9 - 2.4 m^2 with it, c_d 0.27 - 0.33, wheel 0.29 - 0.33 m) |
| engine (Willans, default bmep) | 50 - 150 kW (displacement scaled from the default 1.5 L / 77.6 kW) |
| machine (pm_losses, on the engine shaft) | 5 - 60 kW, base speed 1200 - 3000 rpm |
| pack | 0.5 - 5 kWh (E_max), Li-ion (12 cells / module) or NiMH-like (6 cells / module) |
| gearbox | 5- or 6-speed, final drive 3.6 - 4.3 |

The pack's voltage limits are drawn so that they bind: the module's upper limit sits 0.02 - 0.12 V
per cell above the OCV at the top of the SoE window, the lower one 0.2 - 0.5 V (Li-ion) below the
OCV at its bottom; the cell resistance is raised (x 1.5 at a time) until at SoE 0.5 the pack accepts
less charge power than the machine can regenerate or gives less than it can use. NiMH-like cells are
the ``li_ion_cell`` model with a flat 1.22 - 1.37 V OCV and higher resistance (the project has no
separate NiMH model; the shape is what matters here). ``description`` lists the drawn figures.
"""
from __future__ import annotations

import numpy as np

from .loader import vehicle_from_dict
from .model import Vehicle
from .parametric import cell_ocv_v

DEFAULT_ENGINE_KW_PER_L = 77.6 / 1.5
GEARBOX_5 = (3.36, 1.89, 1.28, 0.97, 0.79)
GEARBOX_6 = (3.54, 2.06, 1.38, 1.03, 0.84, 0.69)
LI_ION = {"cells": 12, "poly": [3.42, 1.05, -1.12, 0.85], "knee": 0.42, "width": 0.03, "r": (0.0018, 0.0035),
          "ah": (4.0, 12.0), "v_low_margin": (0.2, 0.5)}
NIMH = {"cells": 6, "poly": [1.22, 0.30, -0.40, 0.25], "knee": 0.12, "width": 0.03, "r": (0.003, 0.008),
        "ah": (5.0, 8.0), "v_low_margin": (0.1, 0.2)}


def _battery_section(rng: np.random.Generator, chem: dict, energy_kwh: float, r_factor: float) -> dict:
    lo = 0.25
    hi = float(rng.uniform(0.7, 0.85))
    ah = float(rng.uniform(*chem["ah"]))
    cells = chem["cells"]
    def ocv(soc: float) -> float:
        return float(cell_ocv_v(np.asarray(soc), chem["poly"], chem["knee"], chem["width"]))

    ocv_mid = ocv(0.5)
    modules = max(int(round(energy_kwh * 1000.0 / (ah * cells * ocv_mid))), 1)
    v_hi = ocv(hi) + float(rng.uniform(0.02, 0.12))
    v_lo = ocv(lo) - float(rng.uniform(*chem["v_low_margin"]))
    r_dis = float(rng.uniform(*chem["r"])) * 5.5 / ah * r_factor
    return {
        "model": "li_ion_cell", "cells_in_series_per_module": cells, "modules_in_series": modules,
        "capacity_ah": round(ah, 3), "cell_ocv_poly_v": chem["poly"], "cell_ocv_knee_v": chem["knee"],
        "cell_ocv_knee_width": chem["width"], "cell_r_dis_ohm": r_dis, "cell_r_chg_ohm": 1.1 * r_dis,
        "module_voltage_limits_v": [round(v_lo * cells, 4), round(v_hi * cells, 4)],
        "soe_limits": [lo, round(hi, 3)],
    }


def family_definition(seed: int, index: int) -> dict:
    """The vehicle-file dict of vehicle ``index`` of the family ``seed`` (module docstring)."""
    rng = np.random.default_rng([int(seed), int(index)])
    mass = float(rng.uniform(900.0, 2000.0))
    engine_kw = float(rng.uniform(50.0, 150.0))
    machine_kw = float(rng.uniform(5.0, 60.0))
    energy_kwh = float(rng.uniform(0.5, 5.0))
    nimh = bool(rng.integers(0, 2))
    six = bool(rng.integers(0, 2))
    final_drive = float(rng.uniform(3.6, 4.3))
    gears = [round(g * final_drive, 4) for g in (GEARBOX_6 if six else GEARBOX_5)]
    chem = NIMH if nimh else LI_ION
    base_speed = float(rng.uniform(1200.0, 3000.0))
    body = {"mass_kg": round(mass, 1), "wheel_radius_m": round(float(rng.uniform(0.29, 0.33)), 4),
            "drag_coefficient": round(float(rng.uniform(0.27, 0.33)), 4),
            "frontal_area_m2": round(1.9 + 0.5 * (mass - 900.0) / 1100.0, 4)}
    definition = {
        "format": "hev-ems/vehicle-1",
        "name": f"family_{seed}_{index}",
        "body": body,
        "transmission": {"gear_ratios": gears, "nominal_efficiency": 0.95},
        "engine": {"model": "willans", "displacement_l": round(engine_kw / DEFAULT_ENGINE_KW_PER_L, 4), "cylinders": 4,
                   "fuel_lhv_j_per_g": 42600, "fuel_density_g_per_l": 745, "idle_speed_rpm": 850,
                   "max_speed_rpm": 6000},
        "electric_machine": {"model": "pm_losses", "max_power_kw": round(machine_kw, 3),
                             "base_speed_rpm": round(base_speed, 1), "speed_ratio_to_engine": 1.0,
                             "max_speed_rpm": 6500},
        "accessories": {"electrical_load_w": round(float(rng.uniform(200.0, 400.0)), 1)},
    }
    r_factor = 1.0
    for _ in range(8):
        bat = np.random.default_rng([int(seed), int(index), 1])  # the pack's own draws, the same every retry
        definition["battery"] = _battery_section(bat, chem, energy_kwh, r_factor)
        vehicle = vehicle_from_dict(definition, f"family:{seed}:{index}")
        lo, hi = vehicle.battery.power_limits_w(0.5)
        p_m = machine_kw * 1000.0
        if -float(lo) < 0.9 * p_m or float(hi) < p_m:
            break
        r_factor *= 1.5
    definition["description"] = (
        f"hev-ems family {seed}/{index}: {mass:.0f} kg, engine {engine_kw:.0f} kW, machine {machine_kw:.0f} kW, "
        f"{'NiMH-like' if nimh else 'Li-ion'} pack {vehicle.battery.energy_j / 3.6e6:.2f} kWh "
        f"({-float(lo) / 1000:.1f} kW charge / {float(hi) / 1000:.1f} kW discharge at SoE 0.5), "
        f"{'6' if six else '5'}-speed")
    return definition


def family_vehicle(seed: int, index: int) -> Vehicle:
    """Vehicle ``index`` of the family ``seed``."""
    return vehicle_from_dict(family_definition(seed, index), f"family:{seed}:{index}")


def vehicle_family(n: int = 20, seed: int = 0) -> list[Vehicle]:
    """``n`` vehicles of the family ``seed`` (vehicle i = ``family_vehicle(seed, i)``)."""
    return [family_vehicle(seed, i) for i in range(n)]


__all__ = ["family_definition", "family_vehicle", "vehicle_family"]
