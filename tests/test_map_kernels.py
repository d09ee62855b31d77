"""The compiled one-point map rules (vehicle/map_kernels.py) behind Grid.scalar / Curve.scalar: Grid.scalar bitwise
the vectorised Grid.__call__ (clip, linear extrapolation in y, floors), Curve.scalar bitwise the previous scalar
rule (maps.interp_scalar) and np.interp to rounding, on the bundled vehicles' maps."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hev_ems_ros.core.vehicle import load_vehicle
from hev_ems_ros.core.vehicle.loader import builtin_vehicle_path
from hev_ems_ros.core.vehicle.maps import Curve, Grid, interp_scalar

_V = [load_vehicle(), load_vehicle(builtin_vehicle_path("insight"))]


def _grids():
    out = []
    for v in _V:
        m = v.machine
        out += [v.engine.fuel_map, m.eta_motoring, m.eta_generating]
    out.append(Grid(np.array([0.0, 1.0, 3.0]), np.array([-2.0, 0.0, 5.0]), np.array([[1.0, -3.0, 2.0], [0.5, 4.0, -1.0],
                                                                                      [2.0, 2.0, 7.0]]), "linear"))
    return [g for g in out if g is not None]


def _curves():
    out = []
    for v in _V:
        out += [v.engine.max_torque, v.machine.max_torque, v.machine.min_torque]
    return out


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 100), st.floats(-0.3, 1.3), st.floats(-0.5, 1.5))
def test_grid_scalar_is_bitwise_the_vectorised_rule(i, fx, fy):
    grids = _grids()
    g = grids[i % len(grids)]
    x = float(g.x[0] + fx * (g.x[-1] - g.x[0]))
    y = float(g.y[0] + fy * (g.y[-1] - g.y[0]))  # below / above the grid: clip or linear, then the floor
    assert g.scalar(x, y) == float(g(x, y))
    assert isinstance(g.scalar(x, y), float)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 100), st.floats(-0.3, 1.3))
def test_curve_scalar_is_bitwise_the_scalar_rule_and_np_interp_to_rounding(i, fx):
    """Bitwise the plant's previous scalar rule (``maps.interp_scalar``, y0 + (y1 - y0) f); np.interp (Curve.__call__)
    computes the same line as slope (x - x0) + y0, which can differ in the last bit."""
    curves = _curves()
    c = curves[i % len(curves)]
    x = float(c.x[0] + fx * (c.x[-1] - c.x[0]))
    assert c.scalar(x) == interp_scalar([float(v) for v in c.x], [float(v) for v in c.y], x)
    assert c.scalar(x) == pytest.approx(float(c(x)), rel=1e-14, abs=1e-12)


def test_nodes_and_ends_exactly():
    c = Curve(np.array([0.0, 1.0, 2.0]), np.array([5.0, 7.0, 6.0]))
    assert [c.scalar(x) for x in (-1.0, 0.0, 1.0, 2.0, 3.0, 0.5)] == [5.0, 5.0, 7.0, 6.0, 6.0, 6.0]
    g = Grid(np.array([0.0, 1.0]), np.array([0.0, 1.0]), np.array([[0.0, 1.0], [2.0, 3.0]]), "linear", floor=-0.5)
    assert g.scalar(0.5, 2.0) == 3.0 and g.scalar(0.0, -1.0) == -0.5 and g.scalar(2.0, 0.5) == 2.5
