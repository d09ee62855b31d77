"""Drive cycles: bundled data, CSV validation, demand (docs/PLANT.md Eq. 1-5), gear rules, the CLI."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hev_ems_ros.cli import main
from hev_ems_ros.core.cycles import (
    BUNDLED_CYCLES,
    Cycle,
    bundled_cycle_names,
    compute_demand,
    describe,
    load_cycle,
    read_cycle_csv,
)
from hev_ems_ros.core.errors import InputFileError, UserError
from hev_ems_ros.core.vehicle.maps import Curve, Grid
from hev_ems_ros.core.vehicle.model import Battery, Body, ElectricMachine, Engine, Transmission, Vehicle

REPO = Path(__file__).resolve().parents[1]
SHARED_CYCLES = REPO / ".." / "shared" / "cycles"


# ------------------------------------------------------------------------------------------------
# a small hand-built vehicle


def make_vehicle(gear_ratios=(12.0, 8.0, 5.0, 4.0, 3.0), eta=0.95, engine_tmax=(80.0, 120.0),
                 machine_tmax=40.0) -> Vehicle:
    body = Body(mass_kg=1000.0, wheel_radius_m=0.3, drag_coefficient=0.3, frontal_area_m2=2.0,
                air_density_kg_m3=1.2, rolling_resistance_coeff=0.01, gravity_mps2=9.81)
    transmission = Transmission(gear_ratios=tuple(gear_ratios), nominal_efficiency=eta)
    engine = Engine(
        fuel_map=Grid(x=np.array([0.0, 600.0]), y=np.array([0.0, 150.0]), z=np.array([[0.1, 3.0], [0.5, 8.0]])),
        max_torque=Curve(x=np.array([0.0, 600.0]), y=np.array(engine_tmax)),
        idle_speed_radps=80.0, max_speed_radps=600.0, fuel_lhv_j_per_g=43000.0, fuel_density_g_per_l=745.0)
    eta_grid = Grid(x=np.array([0.0, 800.0]), y=np.array([0.0, 50.0]), z=np.full((2, 2), 0.9))
    machine = ElectricMachine(
        speed_ratio_to_engine=1.5, max_speed_radps=700.0,
        max_torque=Curve(x=np.array([0.0, 800.0]), y=np.array([machine_tmax, machine_tmax])),
        min_torque=Curve(x=np.array([0.0, 800.0]), y=np.array([-machine_tmax, -machine_tmax])),
        eta_motoring=eta_grid, eta_generating=eta_grid)
    battery = Battery(module_soc=np.array([0.0, 1.0]), module_ocv_v=np.array([7.0, 8.0]),
                      module_r_dis_ohm=np.array([0.02, 0.02]), module_r_chg_ohm=np.array([0.02, 0.02]),
                      modules_in_series=20, capacity_ah=6.5, module_voltage_limits_v=(6.0, 9.0),
                      soe_limits=(0.3, 0.8))
    return Vehicle(name="test", description="hand-built test vehicle", body=body, transmission=transmission,
                   engine=engine, machine=machine, battery=battery, accessory_power_w=0.0, source="test")


def make_cycle(speed_kmh, gear=None, dt=1.0, name="hand") -> Cycle:
    speed_kmh = np.asarray(speed_kmh, dtype=float)
    return Cycle(name=name, time_s=np.arange(speed_kmh.size) * dt, speed_mps=speed_kmh / 3.6,
                 gear=None if gear is None else np.asarray(gear, dtype=np.int64), source="memory")


def write_csv(tmp_path: Path, text: str, name: str = "c.csv") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# ------------------------------------------------------------------------------------------------
# bundled data


def test_bundled_names_and_files():
    assert bundled_cycle_names() == BUNDLED_CYCLES
    assert len(BUNDLED_CYCLES) == 10
    for name in BUNDLED_CYCLES:
        assert (REPO / "cycles" / f"{name}.csv").is_file()
        c = load_cycle(name)
        assert c.name == name
        assert np.allclose(np.diff(c.time_s), 1.0)
        assert c.speed_mps[0] == 0.0 and c.speed_mps[-1] == 0.0
        assert (c.gear is not None) == (name == "nedc")


@pytest.mark.parametrize("name", BUNDLED_CYCLES)
def test_bundled_matches_shared_reference(name):
    ref_path = SHARED_CYCLES / f"{name}.csv"
    if not ref_path.is_file():
        pytest.skip("../shared/cycles not present")
    ours, ref = describe(load_cycle(name)), describe(read_cycle_csv(ref_path))
    assert ours["samples"] == ref["samples"]
    for key in ("distance_km", "duration_s", "max_speed_kmh"):
        assert ours[key] == pytest.approx(ref[key], rel=1e-3), key


def test_reference_figures():
    """Published figures (SOURCES.md): distance km and v_max km/h."""
    figures = {"nedc": (11.007, 120.0), "wltc_class3b": (23.266, 131.3), "artemis_urban": (4.874, 57.7),
               "artemis_motorway_150": (29.547, 150.4), "udds": (11.99, 91.2), "hwfet": (16.51, 96.4),
               "ftp75": (17.77, 91.2), "us06": (12.89, 129.2)}
    for name, (km, vmax) in figures.items():
        d = describe(load_cycle(name))
        assert d["distance_km"] == pytest.approx(km, rel=1e-3), name
        assert d["max_speed_kmh"] == pytest.approx(vmax, abs=0.06), name


def test_ftp75_is_udds_plus_bag1():
    udds, ftp = load_cycle("udds"), load_cycle("ftp75")
    n = udds.samples
    assert ftp.samples == n + 505
    assert np.array_equal(ftp.speed_mps[:n], udds.speed_mps)
    assert np.array_equal(ftp.speed_mps[n:], udds.speed_mps[1:506])


def test_nedc_gears_and_time_base():
    c = load_cycle("nedc")
    assert c.samples == 1180 and c.time_s[0] == 1.0 and c.time_s[-1] == 1180.0
    assert set(np.unique(c.gear)) == {0, 1, 2, 3, 4, 5, 6}
    assert int(np.sum(c.gear == 6)) == 84
    ref_path = SHARED_CYCLES / "nedc.csv"
    if ref_path.is_file():
        assert np.array_equal(c.gear, read_cycle_csv(ref_path).gear)


def test_describe_fields():
    d = describe(make_cycle([0.0, 36.0, 36.0, 0.0]))
    assert d["samples"] == 4 and d["duration_s"] == 3.0 and d["has_gears"] is False
    assert d["distance_km"] == pytest.approx((5 + 10 + 5) / 1000.0)
    assert d["max_speed_kmh"] == pytest.approx(36.0)
    assert d["mean_speed_kmh"] == pytest.approx(20 / 3 * 3.6)


# ------------------------------------------------------------------------------------------------
# loading and validation


def test_load_by_path_and_name(tmp_path):
    path = write_csv(tmp_path, "time_s,speed_kmh,gear\n0,0,0\n0.5,3.6,1\n1.0,7.2,1\n", "mine.csv")
    c = load_cycle(str(path))
    assert c.name == "mine" and c.source == str(path)
    assert np.allclose(c.speed_mps, [0.0, 1.0, 2.0]) and np.array_equal(c.gear, [0, 1, 1])
    assert load_cycle("NEDC").name == "nedc"


def test_columns_in_any_order_and_blank_lines(tmp_path):
    path = write_csv(tmp_path, "speed_kmh, time_s\n0,10\n\n18,11\n0,12\n\n")
    c = load_cycle(path)
    assert np.allclose(c.time_s, [10, 11, 12]) and np.allclose(c.speed_mps, [0, 5, 0]) and c.gear is None


def test_unknown_bundled_name_lists_names():
    with pytest.raises(UserError) as err:
        load_cycle("nedc2")
    assert not isinstance(err.value, InputFileError)
    for name in BUNDLED_CYCLES:
        assert name in str(err.value)


@pytest.mark.parametrize("text, where, reason", [
    ("time_s,speed\n0,0\n1,0\n", "line 1", "missing column 'speed_kmh'"),
    ("speed_kmh\n0\n1\n", "line 1", "missing column 'time_s'"),
    ("time_s,speed_kmh\n0,0\n1,\n2,0\n", "line 3, speed_kmh", "empty cell"),
    ("time_s,speed_kmh\n0,0\n1\n2,0\n", "line 3, speed_kmh", "empty cell"),
    ("time_s,speed_kmh\n0,0\n1,fast\n2,0\n", "line 3, speed_kmh", "not a number: 'fast'"),
    ("time_s,speed_kmh\n0,0\n1,nan\n2,0\n", "line 3, speed_kmh", "not a finite number"),
    ("time_s,speed_kmh\n0,0\nx,1\n2,0\n", "line 3, time_s", "not a number"),
    ("time_s,speed_kmh\n0,0\n1,-2\n2,0\n", "line 3, speed_kmh", "negative speed"),
    ("time_s,speed_kmh\n0,0\n1,5\n1,0\n", "line 4, time_s", "time does not increase"),
    ("time_s,speed_kmh\n0,0\n2,5\n1,0\n", "line 4, time_s", "time does not increase"),
    ("time_s,speed_kmh\n0,0\n1,5\n2.5,0\n", "line 4, time_s", "non-uniform time step"),
    ("time_s,speed_kmh\n0,0\n1,5\n2.00001,0\n", "line 4, time_s", "non-uniform time step"),
    ("time_s,speed_kmh\n0,0\n", None, "too few rows"),
    ("time_s,speed_kmh\n", None, "too few rows"),
    ("", None, "empty file"),
    ("time_s,speed_kmh,gear\n0,0,0\n1,5,-1\n2,0,1\n", "line 3, gear", "non-negative integer"),
    ("time_s,speed_kmh,gear\n0,0,0\n1,5,1.5\n2,0,1\n", "line 3, gear", "non-negative integer"),
    ("time_s,speed_kmh,gear\n0,0,0\n1,5,first\n2,0,1\n", "line 3, gear", "not a number"),
])
def test_bad_input(tmp_path, text, where, reason):
    path = write_csv(tmp_path, text)
    with pytest.raises(InputFileError) as err:
        load_cycle(path)
    assert err.value.path == str(path)
    assert err.value.field == where
    assert reason in err.value.reason
    assert str(path) in str(err.value)


def test_tiny_time_jitter_is_accepted(tmp_path):
    path = write_csv(tmp_path, "time_s,speed_kmh\n0,0\n1.0000004,5\n2,0\n")
    assert load_cycle(path).samples == 3


def test_missing_file(tmp_path):
    with pytest.raises(InputFileError, match="no such file"):
        load_cycle(tmp_path / "absent.csv")


# ------------------------------------------------------------------------------------------------
# demand: hand calculation (docs/PLANT.md Time, Road and wheel, Gear and gearbox)


def test_demand_hand_calculation_traction():
    # samples 0, 18, 36 km/h = 0, 5, 10 m/s at 1 s; gears 0 | 1 | 2 -> step gears 1, 2
    d = compute_demand(make_cycle([0.0, 18.0, 36.0], gear=[0, 1, 2]), make_vehicle())
    assert d.steps == 2
    assert np.allclose(d.time_s, [0.0, 1.0]) and np.allclose(d.dt_s, [1.0, 1.0])
    assert np.allclose(d.speed_mps, [2.5, 7.5]) and np.allclose(d.accel_mps2, [5.0, 5.0])
    # F = m a + m g c_rr + 0.5 rho A c_d v^2 = 5000 + 98.1 + 0.36 v^2
    f = np.array([5000.0 + 98.1 + 0.36 * 2.5**2, 5000.0 + 98.1 + 0.36 * 7.5**2])  # 5100.35, 5118.35
    assert np.allclose(d.wheel_torque_nm, f * 0.3)
    assert np.allclose(d.wheel_speed_radps, [2.5 / 0.3, 7.5 / 0.3])
    assert np.array_equal(d.gear, [1, 2])
    assert np.allclose(d.gear_ratio, [12.0, 8.0]) and np.allclose(d.gearbox_efficiency, 0.95)
    assert np.allclose(d.shaft_speed_radps, [2.5 / 0.3 * 12.0, 7.5 / 0.3 * 8.0])
    assert np.allclose(d.shaft_torque_nm, [1530.105 / (0.95 * 12.0), 1535.505 / (0.95 * 8.0)])
    assert d.distance_m == pytest.approx(10.0)
    assert d.gear_source == "cycle"


def test_demand_hand_calculation_braking_and_standstill():
    # 36, 18, 0, 0 km/h: two braking steps then a standstill step
    d = compute_demand(make_cycle([36.0, 18.0, 0.0, 0.0], gear=[3, 3, 2, 2]), make_vehicle())
    f = np.array([-5000.0 + 98.1 + 0.36 * 7.5**2, -5000.0 + 98.1 + 0.36 * 2.5**2, 0.0])
    assert np.allclose(d.wheel_torque_nm, f * 0.3)
    assert np.array_equal(d.gear, [3, 2, 2])
    # T_0 < 0: T_dem = T_0 eta / r
    assert np.allclose(d.shaft_torque_nm[:2], [f[0] * 0.3 * 0.95 / 5.0, f[1] * 0.3 * 0.95 / 8.0])
    # standstill: no rolling resistance, w_dem = 0, T_dem = 0
    assert d.shaft_speed_radps[2] == 0.0 and d.shaft_torque_nm[2] == 0.0 and d.speed_mps[2] == 0.0


def test_rolling_resistance_only_when_moving():
    d = compute_demand(make_cycle([0.0, 0.0, 0.0], gear=[1, 1, 1]), make_vehicle())
    assert np.all(d.wheel_torque_nm == 0.0)


# ------------------------------------------------------------------------------------------------
# gear rules


def test_cycle_gear_capped_at_vehicle_gears():
    c = load_cycle("nedc")
    d = compute_demand(c, make_vehicle())  # 5 gears
    sixth = c.gear[1:] == 6
    assert sixth.sum() == 84
    assert np.all(d.gear[sixth] == 5) and d.gear.max() == 5
    assert np.allclose(d.gear_ratio[sixth], 3.0)
    d6 = compute_demand(c, make_vehicle(gear_ratios=(12.0, 8.0, 5.0, 4.0, 3.0, 2.5)))
    assert np.all(d6.gear[sixth] == 6)


def test_nedc_gear_of_step_is_gear_at_next_sample():
    c = load_cycle("nedc")
    d = compute_demand(c, make_vehicle())
    g = np.minimum(c.gear[1:], 5)
    traction_neutral = (g == 0) & (d.wheel_torque_nm > 0)
    assert np.array_equal(d.gear[~traction_neutral], g[~traction_neutral])
    assert np.all(d.gear[traction_neutral] == 1)


def test_neutral_under_traction_uses_first_gear():
    d = compute_demand(make_cycle([0.0, 10.0, 20.0], gear=[0, 0, 0]), make_vehicle())
    assert np.array_equal(d.gear, [1, 1])
    assert np.allclose(d.gear_ratio, 12.0)
    assert np.all(d.shaft_torque_nm > 0) and np.all(d.shaft_speed_radps > 0)


def test_neutral_braking_disconnects_shaft():
    d = compute_demand(make_cycle([30.0, 20.0, 10.0], gear=[3, 0, 0]), make_vehicle())
    assert np.array_equal(d.gear, [0, 0])
    assert np.all(d.wheel_torque_nm < 0)  # kept: the friction brakes take it
    assert np.all(d.shaft_speed_radps == 0.0) and np.all(d.shaft_torque_nm == 0.0)
    assert np.all(d.gear_ratio == 0.0)
    assert np.all(d.wheel_speed_radps > 0)


def reference_shift(vehicle: Vehicle, w0: float, t0: float) -> int:
    """A plain scalar reading of docs/PLANT.md's default shift rule, to check the vectorised one."""
    tr, eng, em = vehicle.transmission, vehicle.engine, vehicle.machine
    k = em.speed_ratio_to_engine
    cands, alone, both = [], [], []
    for g, r in enumerate(tr.gear_ratios, start=1):
        w = w0 * r
        eta = tr.nominal_efficiency
        t = t0 / (eta * r) if t0 >= 0 else t0 * eta / r
        if not (1.1 * eng.idle_speed_radps <= w <= eng.max_speed_radps and k * w <= em.max_speed_radps):
            continue
        cands.append(g)
        tmax_e = float(eng.max_torque_nm(w))
        if 0.0 <= t <= tmax_e:
            alone.append(g)
        if k * float(em.min_torque_nm(k * w)) <= t <= tmax_e + k * float(em.max_torque_nm(k * w)):
            both.append(g)
    if alone:
        return max(alone)
    if both:
        return max(both)
    return min(cands) if cands else 1


def test_shift_rule_hand_cases():
    v = make_vehicle()
    # 2 steps at ~cruise: w0 = 50 rad/s (15 m/s); 12/8/5/4/3 -> w_dem 600/400/250/200/150 (all >= 88)
    # machine speed 1.5 w_dem <= 700 -> w_dem <= 466.7: 1st gear (600) is out by the machine limit.
    c = make_cycle([54.0, 54.0, 54.0])
    d = compute_demand(c, v)
    assert np.array_equal(d.gear, [5, 5])  # light load: the engine alone in the highest gear
    assert d.gear_source == "shift rule: default"
    # crawling: w_dem < 1.1 w_idle in every gear -> first gear
    d = compute_demand(make_cycle([0.0, 0.5, 1.0]), v)
    assert np.array_equal(d.gear, [1, 1])
    # standstill: first gear, w_dem = 0
    d = compute_demand(make_cycle([0.0, 0.0]), v)
    assert np.array_equal(d.gear, [1]) and d.shaft_speed_radps[0] == 0.0


def test_shift_rule_prefers_engine_alone_then_combined_then_lowest():
    v = make_vehicle()
    # hard acceleration at 54 km/h: 15 -> 17 m/s in 1 s (a = 2): T_0 ~ (2000 + 98.1 + 0.36*256)*0.3 = 656 N m
    d = compute_demand(make_cycle([54.0, 61.2]), v)
    w0, t0 = d.wheel_speed_radps[0], d.wheel_torque_nm[0]
    # by hand: gear 5 (r 3) T_dem = 230 > engine ~ 98 and > 98 + 1.5*40 = 158; gear 4 (r 4) 173 > 158;
    # gear 3 (r 5) 138 <= 158 (combined) but > engine; gear 2 (r 8) 86 <= engine -> gear 2
    assert reference_shift(v, w0, t0) == 2 and d.gear[0] == 2
    # weaker engine: nowhere alone, combined in gear 2 at most
    weak = make_vehicle(engine_tmax=(40.0, 40.0))
    d = compute_demand(make_cycle([54.0, 61.2]), weak)
    assert d.gear[0] == reference_shift(weak, w0, t0) == 2
    # nothing can give it: the lowest candidate (2nd: 1st is out by the machine speed limit)
    tiny = make_vehicle(engine_tmax=(5.0, 5.0), machine_tmax=5.0)
    d = compute_demand(make_cycle([54.0, 61.2]), tiny)
    assert d.gear[0] == reference_shift(tiny, w0, t0) == 2
    # braking: engine can't brake; highest gear where the machine can absorb T_dem
    d = compute_demand(make_cycle([54.0, 46.8]), v)
    assert d.wheel_torque_nm[0] < 0
    assert d.gear[0] == reference_shift(v, d.wheel_speed_radps[0], d.wheel_torque_nm[0])


@pytest.mark.parametrize("name", ["wltc_class3b", "artemis_urban"])
def test_shift_rule_matches_scalar_reference_on_a_whole_cycle(name):
    v = make_vehicle()
    c = load_cycle(name)
    d = compute_demand(c, v)
    expect = [reference_shift(v, w, t) if s > 0 else 1
              for w, t, s in zip(d.wheel_speed_radps, d.wheel_torque_nm, d.speed_mps)]
    assert np.array_equal(d.gear, expect)
    assert len(np.unique(d.gear)) >= 4  # the rule really shifts
    # and the shaft follows Eq. 4-5 in the chosen gear
    r = np.array(v.transmission.gear_ratios)[d.gear - 1]
    assert np.allclose(d.shaft_speed_radps, d.wheel_speed_radps * r)


def test_insight_vehicle_demand_if_loader_available():
    from hev_ems_ros.core.vehicle import load_vehicle

    v = load_vehicle("insight")  # the bundled copy
    d = compute_demand(load_cycle("nedc"), v)
    assert d.steps == 1179 and d.gear.max() == v.transmission.n_gears
    assert d.distance_m == pytest.approx(11013.19, rel=1e-5)


# ------------------------------------------------------------------------------------------------
# CLI


def test_cli_lists_bundled(capsys):
    assert main(["cycles"]) == 0
    out = capsys.readouterr().out
    for name in BUNDLED_CYCLES:
        assert name in out
    assert "distance km" in out
    nedc_line = next(line for line in out.splitlines() if line.startswith("nedc"))
    assert "11.013" in nedc_line and nedc_line.split()[-1] == "yes"


def test_cli_json(capsys, tmp_path):
    path = write_csv(tmp_path, "time_s,speed_kmh\n0,0\n1,36\n2,0\n")
    assert main(["cycles", str(path), "udds", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert [c["name"] for c in data["cycles"]] == ["c", "udds"]
    assert data["cycles"][0]["distance_km"] == pytest.approx(0.01)
    assert data["cycles"][0]["has_gears"] is False


def test_cli_bad_file_exit_2(capsys, tmp_path):
    path = write_csv(tmp_path, "time_s,speed_kmh\n0,0\n1,-5\n2,0\n")
    assert main(["cycles", str(path)]) == 2
    err = capsys.readouterr().err
    assert "negative speed" in err and "line 3" in err and str(path) in err
    assert "Traceback" not in err


def test_bundled_dir_falls_back_to_installed_share(monkeypatch, tmp_path):
    import sys

    import hev_ems_ros.core.cycles as cycles_module

    monkeypatch.setattr(cycles_module, "__file__", str(tmp_path / "site" / "hev_ems_ros" / "core" / "cycles.py"))
    monkeypatch.setattr(sys, "prefix", str(tmp_path / "prefix"))
    share = tmp_path / "prefix" / "share" / "hev-ems" / "cycles"
    assert cycles_module.bundled_cycles_dir() == share
    with pytest.raises(UserError, match="not found"):
        load_cycle("udds")
    share.mkdir(parents=True)
    (share / "udds.csv").write_text("time_s,speed_kmh\n0,0\n1,3.6\n")
    assert load_cycle("udds").samples == 2
