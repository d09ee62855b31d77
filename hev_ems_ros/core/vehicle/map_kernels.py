"""The compiled (numba) interpolation rules of ``maps.Curve`` and ``maps.Grid``: ONE implementation for one point.

``Curve.scalar`` / ``Grid.scalar`` (the plant's scalar path, ``plant.Plant.step_values``) call these, and so do the
compiled strategies that evaluate the true maps one point at a time (the online EMS's ``rule: map``,
``strategies/map_rule.py``, and ``strategies/battery_kernels.py``). The grid rules follow the vectorised
``Grid.__call__`` (``maps._locate``) operation for operation, so that the scalar and the array paths agree
bitwise; the 1-D rule is ``maps.interp_scalar``'s (y0 + (y1 - y0) f, bitwise), which is np.interp's line to
rounding (np.interp evaluates slope (x - x0) + y0: the last bit can differ):

* ``interp1``: 1-D, clipped to the end values outside the x range (``Curve``, the battery tables);
* ``lerp_axis``: one axis of a grid, clipped to the axis range or, with ``extrapolate``, linear beyond the end cells;
* ``grid_row``: the first (x) stage of the bilinear rule at one x: the row z(x, y_j) over the y nodes;
* ``bilinear``: the whole rule (x clipped, y clipped or linear, the floor; ``-inf``: none).

``cache=True``: compiled once per machine into numba's cache (about a second), loaded afterwards.
"""
from __future__ import annotations

import functools
import time
from collections.abc import Callable

import numba
import numpy as np


def njit(*args, **kw):
    """``numba.njit`` with the on-disk cache (compiled once per machine, loaded afterwards)."""
    return numba.njit(*args, cache=True, **kw)


def compile_once(fn: Callable[[], object]) -> Callable[[], float]:
    """A warm-up (``fn`` calls a module's kernels on a toy problem, so that numba compiles them or loads them from
    its cache) run once per process: the wrapper returns the seconds it spent, 0.0 on every later call. The DP and
    ECMS report that time as ``compile_s``, outside ``cpu_s``."""
    done = False

    @functools.wraps(fn)
    def warm_up() -> float:
        nonlocal done
        if done:
            return 0.0
        t0 = time.perf_counter()
        fn()
        done = True
        return time.perf_counter() - t0

    return warm_up


@njit(inline="always")
def interp1(xs, ys, x):
    """``maps.interp_scalar`` for one float (``Curve``, np.interp to rounding): clipped to the end values outside
    [xs[0], xs[-1]]."""
    m = xs.size
    if x <= xs[0]:
        return ys[0]
    if x >= xs[m - 1]:
        return ys[m - 1]
    i = np.searchsorted(xs, x, side="right") - 1
    f = (x - xs[i]) / (xs[i + 1] - xs[i])
    return ys[i] + (ys[i + 1] - ys[i]) * f


@njit(inline="always")
def lerp_axis(xs, ys, x, extrapolate):
    """ys(x) along one grid axis (``maps._locate``): x clipped to the axis, or linear beyond the end cells."""
    m = xs.size
    if not extrapolate:
        x = min(max(x, xs[0]), xs[m - 1])
    i = np.searchsorted(xs, x, side="right") - 1
    i = min(max(i, 0), m - 2)
    f = (x - xs[i]) / (xs[i + 1] - xs[i])
    return ys[i] + (ys[i + 1] - ys[i]) * f


@njit(inline="always")
def _cell(xs, x):
    """(cell index, fraction) of x on axis xs, x clipped to the axis (``maps._locate``, no extrapolation)."""
    m = xs.size
    x = min(max(x, xs[0]), xs[m - 1])
    i = np.searchsorted(xs, x, side="right") - 1
    i = min(max(i, 0), m - 2)
    return i, (x - xs[i]) / (xs[i + 1] - xs[i])


@njit(inline="always")
def grid_row_into(xs, z, x, out):
    """The first stage of the bilinear rule at x (clipped): out[j] = z(x, y_j), as ``Grid.__call__``."""
    i, fx = _cell(xs, x)
    for j in range(z.shape[1]):
        out[j] = z[i, j] + (z[i + 1, j] - z[i, j]) * fx


@njit
def bilinear(xs, ys, z, x, y, y_linear, floor):
    """``Grid.__call__`` for one point: x clipped, y clipped or (``y_linear``) linear beyond the end cells,
    the result floored at ``floor`` (-inf: no floor)."""
    i, fx = _cell(xs, x)
    m = ys.size
    if not y_linear:
        y = min(max(y, ys[0]), ys[m - 1])
    j = np.searchsorted(ys, y, side="right") - 1
    j = min(max(j, 0), m - 2)
    fy = (y - ys[j]) / (ys[j + 1] - ys[j])
    z0 = z[i, j] + (z[i + 1, j] - z[i, j]) * fx
    z1 = z[i, j + 1] + (z[i + 1, j + 1] - z[i, j + 1]) * fx
    out = z0 + (z1 - z0) * fy
    return max(out, floor)


@njit
def curve(xs, ys, x):
    """``Curve.__call__`` for one float (the callable form of ``interp1``)."""
    return interp1(xs, ys, x)


__all__ = ["bilinear", "curve", "grid_row_into", "interp1", "lerp_axis", "njit"]
