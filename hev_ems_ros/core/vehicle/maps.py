"""Interpolating tables: 1-D curves and 2-D grids, vectorised with numpy.

Written here rather than taken from ``scipy.interpolate.RegularGridInterpolator`` because the plant's
conventions (docs/PLANT.md) need per-axis rules (clip speed, extrapolate torque linearly below the grid)
and because the strategies call these maps millions of times: a searchsorted + lerp is ~5x faster.
"""
from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass, field

import numpy as np

from . import map_kernels

ArrayLike = np.ndarray | float


@dataclass(frozen=True)
class Curve:
    """y(x), piecewise linear, clipped to the end values outside the x range."""

    x: np.ndarray
    y: np.ndarray
    # contiguous float64 copies for the compiled scalar path (set in __post_init__)
    _xa: np.ndarray = field(init=False, repr=False, compare=False)
    _ya: np.ndarray = field(init=False, repr=False, compare=False)

    def __call__(self, x: ArrayLike) -> np.ndarray:
        return np.interp(x, self.x, self.y)

    def scalar(self, x: float) -> float:
        """``__call__`` for one float, to rounding (``map_kernels.interp1``, the compiled ``interp_scalar``)."""
        return map_kernels.curve(self._xa, self._ya, float(x))

    def __post_init__(self) -> None:
        object.__setattr__(self, "_xa", np.ascontiguousarray(self.x, dtype=float))
        object.__setattr__(self, "_ya", np.ascontiguousarray(self.y, dtype=float))


def interp_scalar(xs: list[float], ys: list[float], x: float) -> float:
    """``np.interp`` for one float on Python lists (clipped at the ends)."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    i = bisect_right(xs, x) - 1
    f = (x - xs[i]) / (xs[i + 1] - xs[i])
    return ys[i] + (ys[i + 1] - ys[i]) * f


def _locate(axis: np.ndarray, q: np.ndarray, extrapolate: bool) -> tuple[np.ndarray, np.ndarray]:
    """Index of the cell holding ``q`` and the fraction within it.

    With ``extrapolate`` the end cells are extended linearly (fraction < 0 or > 1); otherwise ``q`` is
    clipped to the axis range first.
    """
    if not extrapolate:
        q = np.clip(q, axis[0], axis[-1])
    i = np.clip(np.searchsorted(axis, q, side="right") - 1, 0, axis.size - 2)
    frac = (q - axis[i]) / (axis[i + 1] - axis[i])
    return i, frac


@dataclass(frozen=True)
class Grid:
    """z(x, y) on a rectangular grid, bilinear inside.

    ``x`` is clipped to its range. ``y`` is clipped (``y_rule='clip'``) or extrapolated linearly
    from the two end values (``y_rule='linear'``); ``floor`` bounds the result from below.
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray  # shape (len(x), len(y))
    y_rule: str = "clip"
    floor: float | None = None
    # contiguous float64 copies for the compiled scalar path (set in __post_init__)
    _xa: np.ndarray = field(init=False, repr=False, compare=False)
    _ya: np.ndarray = field(init=False, repr=False, compare=False)
    _za: np.ndarray = field(init=False, repr=False, compare=False)

    def __call__(self, x: ArrayLike, y: ArrayLike) -> np.ndarray:
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        i, fx = _locate(self.x, x, extrapolate=False)
        j, fy = _locate(self.y, y, extrapolate=self.y_rule == "linear")
        z = self.z
        z0 = z[i, j] + (z[i + 1, j] - z[i, j]) * fx
        z1 = z[i, j + 1] + (z[i + 1, j + 1] - z[i, j + 1]) * fx
        out = z0 + (z1 - z0) * fy
        if self.floor is not None:
            out = np.maximum(out, self.floor)
        return out

    def __post_init__(self) -> None:
        object.__setattr__(self, "_xa", np.ascontiguousarray(self.x, dtype=float))
        object.__setattr__(self, "_ya", np.ascontiguousarray(self.y, dtype=float))
        object.__setattr__(self, "_za", np.ascontiguousarray(self.z, dtype=float))

    def scalar(self, x: float, y: float) -> float:
        """The same as ``__call__`` for one point (``map_kernels.bilinear``, the compiled rule)."""
        return map_kernels.bilinear(self._xa, self._ya, self._za, float(x), float(y), self.y_rule == "linear",
                                    -np.inf if self.floor is None else float(self.floor))
