"""Trace-miss steps (issue 9, item 3): the demand beyond engine + machine + battery, one rule everywhere.

A method's failure never loses the others (``solve_offline`` reports it per method, the charge
correction falls back with a note); ``solve`` and ``check`` give every method and exit 0 on cycles
that ask for more than the vehicle can give (the Insight on US06 and on random 135 km/h cycles).
"""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from hev_ems_ros import cli
from hev_ems_ros.core import offline
from hev_ems_ros.core.cycles import compute_demand, load_cycle
from hev_ems_ros.core.errors import InfeasibleError
from hev_ems_ros.core.plant import Plant
from hev_ems_ros.core.random_cycles import random_cycle
from hev_ems_ros.core.trace_miss import apply_rule, find_trace_miss, step_ranges
from hev_ems_ros.core.vehicle import load_vehicle


@pytest.fixture(scope="module")
def insight(request):
    from tests.conftest import SHARED  # noqa: F401 (path only)

    path = SHARED / "vehicles" / "vehicle_insight.yaml"
    if not path.is_file():
        pytest.skip(f"{path} not present")
    return load_vehicle(path)


def test_step_ranges():
    assert step_ranges(np.array([1, 2, 3, 7, 9, 10])) == [[1, 3], [7, 7], [9, 10]]
    assert step_ranges(np.array([], dtype=int)) == []


def test_trace_miss_needs_more_than_engine_machine_and_battery(vehicle):
    demand = compute_demand(load_cycle("us06"), vehicle)
    miss = find_trace_miss(vehicle, demand)
    assert miss.count == 0  # the default vehicle meets US06 everywhere
    t = demand.shaft_torque_nm
    assert np.all(t[t > 0] <= miss.deliverable_torque_nm[t > 0] * (1 + 1e-6) + 1e-6)


@pytest.mark.parametrize("start_cost", [False, True])
def test_insight_us06_every_method_the_same_rule(insight, start_cost):
    insight = insight if start_cost else insight.without_start_cost()
    demand = compute_demand(load_cycle("us06"), insight)
    miss = find_trace_miss(insight, demand)
    assert miss.ranges() == [[141, 141], [297, 297], [299, 299], [576, 577]] and miss.energy_j > 0
    run = offline.solve_offline(insight, demand, progress=False)
    assert set(run.runs) == {"pmp", "cvx", "ecms", "dp"} and not run.errors
    k = np.flatnonzero(miss.mask)
    for name, r in run.runs.items():
        assert r.feasible and r.unmet_steps == 0, name  # no unmet step beyond the trace-miss steps
        assert not r.plant.demand_met[k].any(), name
        # the most it can: engine at full load, machine at its (battery-saturated) limit
        np.testing.assert_allclose(r.plant.engine_torque_nm[k], miss.engine_torque_nm[k], rtol=1e-9)
    data = run.to_dict()
    assert data["trace_miss_steps"] == miss.ranges() and data["optimality_warning"] is None


def test_apply_rule_only_touches_the_miss_steps(insight):
    demand = compute_demand(load_cycle("us06"), insight)
    miss = find_trace_miss(insight, demand)
    run = offline.solve_offline(insight, demand, ("pmp",), progress=False)
    c = run.runs["pmp"].strategy.controls
    ruled = apply_rule(c, miss)
    keep = ~miss.mask
    assert np.array_equal(ruled.motor_torque_nm[keep], c.motor_torque_nm[keep])
    assert np.all(ruled.engine_on[miss.mask]) and np.all(ruled.brake_torque_nm[miss.mask] == 0.0)
    res = Plant(insight).simulate(demand, ruled, 0.5)
    assert not res.demand_met[miss.mask].any()


def _write_csv(cycle, path):
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time_s", "speed_kmh"])
        for t, v in zip(cycle.time_s, cycle.speed_mps * 3.6):
            w.writerow([f"{t:g}", f"{v:.6f}"])
    return path


@pytest.mark.slow
@pytest.mark.parametrize("cycle", ["us06", "random"])
def test_insight_solve_all_exits_0_with_every_method(insight, cycle, tmp_path, capsys):
    from tests.conftest import SHARED

    spec = "us06" if cycle == "us06" else str(_write_csv(random_cycle(135), tmp_path / "random_135.csv"))
    assert cli.main(["solve", "--cycle", spec, "--vehicle", str(SHARED / "vehicles" / "vehicle_insight.yaml"),
                     "--method", "all", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert set(data["results"]) == {"pmp", "cvx", "ecms", "dp"}
    assert all("error" not in r for r in data["results"].values()), data["results"]
    assert isinstance(data["trace_miss_steps"], list) and "trace_miss_energy_j" in data


def test_a_failing_method_keeps_the_others_and_the_correction_falls_back(vehicle, monkeypatch):
    from hev_ems_ros.core.strategies import pmp

    def broken(*args, **kwargs):
        raise InfeasibleError("PMP: forced failure for the test")

    monkeypatch.setattr(pmp, "solve_pmp", broken)
    demand = compute_demand(load_cycle("nedc"), vehicle)
    demand = offline_truncate(demand, 300)
    run = offline.solve_offline(vehicle, demand, progress=False)
    data = run.to_dict()
    assert data["results"]["pmp"] == {"error": "PMP: forced failure for the test"}
    assert {"cvx", "ecms", "dp"} <= set(run.runs)
    assert data["s_ref_source"] == "ecms" and data["s_ref"] == pytest.approx(
        run.runs["ecms"].strategy.info["equivalence_factor"])
    assert any("ECMS" in n for n in data["notes"])


def offline_truncate(demand, n):
    from hev_ems_ros.core.check import truncate_demand

    return truncate_demand(demand, n)
