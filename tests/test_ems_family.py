"""The training / test split of the online EMS study and its row checks (hev_ems_ros/core/ems_family.py)."""
from __future__ import annotations

import numpy as np
import pytest

from hev_ems_ros.core import ems_family as ef
from hev_ems_ros.core.errors import UserError


def test_split_is_fixed_disjoint_and_inside_the_design_space():
    sp = ef.split()
    assert sp == {"training": [0, 2, 5, 7, 9, 11, 13, 15, 18, 21], "test": [1, 4, 6, 8, 10, 12, 14, 17, 19, 22]}
    assert not set(sp["training"]) & set(sp["test"])
    test = ef.test_vehicles()
    assert len(test) + len(ef.training_vehicles(with_named=False)) >= 16
    kinds = set()
    for v in test + ef.training_vehicles(with_named=False):
        kwh = v.battery.energy_j / 3.6e6
        assert 0.6 <= kwh <= 5.0
        assert 900.0 <= v.body.mass_kg <= 2000.0
        kinds.add(v.transmission.n_gears)
    assert kinds == {5, 6}


def test_engine_starts_counts_off_to_on():
    assert ef.engine_starts(np.array([True, True, False, True, False, False, True])) == 3
    assert ef.engine_starts(np.array([False, False])) == 0
    assert ef.engine_starts(np.array([], dtype=bool)) == 0


def test_report_cycles_and_names():
    names = ef.report_cycles()
    assert "nedc" in names and names[-len(ef.RANDOM_CYCLE_SEEDS):] == [f"random_{s}" for s in ef.RANDOM_CYCLE_SEEDS]
    c1, c2 = ef.cycle_by_name("random_101"), ef.cycle_by_name("random_101")
    assert np.array_equal(c1.speed_mps, c2.speed_mps)
    with pytest.raises(UserError, match="random_<integer seed>"):
        ef.cycle_by_name("random_x")


def test_table_fit_sets_the_ems_model_and_keeps_the_references(monkeypatch):
    """``--fit`` of the report tool: the EMS decides on that convex model; rows keep one reference cache."""
    from hev_ems_ros.core.vehicle import load_vehicle

    seen = []

    def fake_row(vehicle, cycle, ems_params, cache, soe0=0.5, ems=None):
        seen.append((ems.model.electric_fit, cache.path))
        return {"vehicle": vehicle.name, "cycle": cycle}

    monkeypatch.setattr(ef, "row", fake_row)
    veh = load_vehicle()
    ef.table([veh], ["nedc", "udds"], None, None, fit="two_branch_offset")
    ef.table([veh], ["nedc"], None, None)
    assert seen == [("two_branch_offset", None), ("two_branch_offset", None), ("two_branch", None)]
    with pytest.raises(UserError, match="fit must be one of"):
        ef.table([veh], ["nedc"], None, None, fit="nope")
