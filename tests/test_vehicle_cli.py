"""``hev-ems vehicle show`` figures (against independent computations and the data's documented
figures) and ``hev-ems vehicle export`` round trips (same maps, same fuel)."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from hev_ems_ros.cli import main
from hev_ems_ros.core.cycles import compute_demand
from hev_ems_ros.core.offline import solve_offline
from hev_ems_ros.core.vehicle import load_vehicle
from hev_ems_ros.core.vehicle.export import export_vehicle
from hev_ems_ros.core.vehicle.parametric import default_figures
from hev_ems_ros.core.vehicle.summary import vehicle_figures


def test_default_figures_agree_with_the_parametric_models(vehicle):
    f, ref = vehicle_figures(vehicle), default_figures()
    e, re_ = f["engine"], ref["engine"]
    assert e["peak_power_kw"] == pytest.approx(re_["peak_power_kw"], rel=2e-3)
    assert e["min_bsfc_g_per_kwh"] == pytest.approx(re_["min_bsfc_g_per_kwh"], rel=5e-3)
    assert e["min_bsfc_speed_rpm"] == pytest.approx(re_["min_bsfc_speed_rpm"], abs=1.0)
    assert e["min_bsfc_torque_nm"] == pytest.approx(re_["min_bsfc_torque_nm"], rel=0.03)
    m, rm = f["electric_machine"], ref["electric_machine"]
    assert m["peak_motoring_power_kw"] == pytest.approx(25.0, rel=2e-3)
    assert m["peak_efficiency_motoring"] == pytest.approx(rm["peak_efficiency_motoring"], abs=1e-3)
    assert m["peak_efficiency_generating"] == pytest.approx(rm["peak_efficiency_generating"], abs=1e-3)
    b, rb = f["battery"], ref["battery"]
    assert b["usable_energy_kwh"] == pytest.approx(rb["usable_energy_kwh"], rel=1e-9)
    assert b["ocv_window_v"] == pytest.approx(list(rb["ocv_window_v"]), rel=1e-9)
    # the power limits of docs/VEHICLE.md at the window's ends: +64 / +106 kW, -75 / -23 kW
    assert b["discharge_power_limit_kw"]["0.25"] == pytest.approx(64, abs=0.5)
    assert b["discharge_power_limit_kw"]["0.85"] == pytest.approx(106, abs=0.5)
    assert b["charge_power_limit_kw"]["0.25"] == pytest.approx(75, abs=0.5)
    assert b["charge_power_limit_kw"]["0.85"] == pytest.approx(23, abs=0.5)
    assert f["body"]["mass_kg"] == 1350 and f["transmission"]["gear_ratios"][0] == pytest.approx(13.776)


def test_insight_figures_match_its_sources(insight):
    """SOURCES.md of the data: Pmax 49.9 kW at 6000 rpm, min BSFC 213 g/kWh at 2218 rpm and 60.6 N m,
    machine 46.5 N m then 10 kW, peak efficiency 0.961 motoring, pack about 0.92 kWh."""
    f = vehicle_figures(insight)
    e, m, b = f["engine"], f["electric_machine"], f["battery"]
    assert e["peak_power_kw"] == pytest.approx(49.9, abs=0.1) and e["peak_power_speed_rpm"] == pytest.approx(6000)
    assert e["min_bsfc_g_per_kwh"] == pytest.approx(213, abs=1.0)
    assert e["min_bsfc_speed_rpm"] == pytest.approx(2218, abs=2)
    assert e["min_bsfc_torque_nm"] == pytest.approx(60.6, abs=1.5)
    assert m["max_torque_nm"] == pytest.approx(46.5) and m["peak_motoring_power_kw"] == pytest.approx(10.0, rel=0.02)
    assert m["peak_efficiency_motoring"] == pytest.approx(0.961, abs=1e-3)
    assert b["energy_kwh"] == pytest.approx(0.92, abs=0.01)
    assert b["usable_energy_kwh"] == pytest.approx(b["energy_kwh"] * 0.6)
    lo, hi = b["ocv_window_v"]
    assert 140 < lo < hi < 160
    # the limits over the window are the smallest of the sampled ones
    assert b["min_charge_power_limit_kw"] <= min(b["charge_power_limit_kw"].values()) + 1e-9


def test_show_cli_table_and_json(capsys):
    assert main(["vehicle", "show", "insight"]) == 0
    out = capsys.readouterr().out
    for word in ("engine peak power", "engine min BSFC", "machine peak efficiency", "pack voltage",
                 "discharge power limit", "charge power limit", "mass", "ratios"):
        assert word in out
    assert main(["vehicle", "show", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["vehicle"] == "hev_ems_compact" and data["source"] == "builtin:default"
    assert set(data) >= {"engine", "electric_machine", "battery", "body", "transmission"}


def test_show_and_export_bad_input_exit_2(tmp_path, capsys):
    assert main(["vehicle", "show", "no_such_car"]) == 2
    assert "unknown vehicle 'no_such_car'" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["vehicle", "export", "default", "--out", str(blocker)]) == 2
    assert "cannot write to" in capsys.readouterr().err
    assert main(["vehicle"]) == 2


def _short(cycle, seconds: int):
    k = seconds + 1
    return replace(cycle, time_s=cycle.time_s[:k], speed_mps=cycle.speed_mps[:k],
                   gear=None if cycle.gear is None else cycle.gear[:k])


RESIZED = """format: hev-ems/vehicle-1
name: resized
body: {mass_kg: 1400, wheel_radius_m: 0.3, drag_coefficient: 0.29, frontal_area_m2: 2.2}
transmission: {gear_ratios: [13.0, 7.5, 5.0, 3.9, 3.2], nominal_efficiency: 0.95}
engine: {model: willans, displacement_l: 1.2, bmep_max_bar: 14, fuel_lhv_j_per_g: 42600,
         fuel_density_g_per_l: 745, idle_speed_rpm: 800, max_speed_rpm: 6000}
electric_machine: {model: pm_losses, max_power_kw: 35, speed_ratio_to_engine: 1.0, max_speed_rpm: 6500}
battery: {model: li_ion_cell, cells_in_series_per_module: 12, modules_in_series: 7, capacity_ah: 5.5}
"""


@pytest.mark.parametrize("spec", ["default", "insight", "resized"])
def test_export_loads_back_to_the_same_maps_and_fuel(spec, tmp_path, nedc):
    if spec == "resized":
        (tmp_path / "resized.yaml").write_text(RESIZED)
        spec = str(tmp_path / "resized.yaml")
    original = load_vehicle(spec)
    paths = export_vehicle(original, tmp_path / "out")
    assert all(p.is_file() for p in paths) and paths[0].suffix == ".yaml"
    copy = load_vehicle(paths[0])
    assert copy.name == original.name
    for a, b in ((original.engine.fuel_map, copy.engine.fuel_map),
                 (original.machine.eta_motoring, copy.machine.eta_motoring),
                 (original.machine.eta_generating, copy.machine.eta_generating)):
        assert np.array_equal(a.x, b.x) and np.array_equal(a.y, b.y) and np.array_equal(a.z, b.z)
    assert np.array_equal(original.battery.module_ocv_v, copy.battery.module_ocv_v)
    assert original.battery.soe_limits == copy.battery.soe_limits
    t0, t1 = original.transmission, copy.transmission
    assert (t0.gear_ratios, t0.nominal_efficiency, t0.use_efficiency_map) == (t1.gear_ratios, t1.nominal_efficiency,
                                                                              t1.use_efficiency_map)
    cycle = _short(nedc, 400)
    results = []
    for v in (original, copy):
        run = solve_offline(v, compute_demand(cycle, v), ("pmp", "cvx"), progress=False)
        results.append({m: (r.score.fuel_g, r.score.soe_final) for m, r in run.runs.items()})
    assert results[0] == results[1]  # identical: the same tables give the same floating-point results
    assert results[0]["pmp"][0] > 0


def test_export_cli_json(tmp_path, capsys):
    assert main(["vehicle", "export", "insight", "--out", str(tmp_path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["vehicle"] == "honda_insight_2000" and len(data["files"]) == 7
    assert load_vehicle(data["files"][0]).battery.modules_in_series == 20


def test_family_vehicle_by_name_loads_and_travels_in_a_bag(tmp_path, capsys):
    from hev_ems_ros.core.vehicle.family import family_definition
    from hev_ems_ros.core.vehicle.loader import load_vehicle_from_files, vehicle_files

    veh = load_vehicle("family:11:14")
    assert veh.name == "family_11_14" and veh.source == "family:11:14"
    assert veh.definition["body"] == family_definition(11, 14)["body"]
    # no file behind it: the bag's copy is the exported vehicle, and it loads back to the same maps
    files = vehicle_files(veh)
    back = load_vehicle_from_files(files, "family_11_14.yaml", tmp_path / "from_bag")
    w = np.linspace(100.0, 600.0, 7)
    t = np.linspace(-150.0, 150.0, 7)
    np.testing.assert_allclose(back.machine.electric_power_w(w, t), veh.machine.electric_power_w(w, t), rtol=1e-9)
    np.testing.assert_allclose(back.engine.fuel_rate_gps(w, np.abs(t)), veh.engine.fuel_rate_gps(w, np.abs(t)),
                               rtol=1e-9)
    assert back.battery.energy_j == pytest.approx(veh.battery.energy_j, rel=1e-12)
    assert main(["vehicle", "show", "family:11:14", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["source"] == "family:11:14"
    for bad in ("family:11", "family:a:b", "family:-1:3"):
        assert main(["vehicle", "show", bad]) == 2
        assert f"vehicle '{bad}'" in capsys.readouterr().err
