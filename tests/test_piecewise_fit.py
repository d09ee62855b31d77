"""The max-of-K convex quadratics fit (hev_ems_ros/core/piecewise_fit.py) and its use in the convex model."""
from __future__ import annotations

import numpy as np
import pytest

from hev_ems_ros.core.convex_model import fit_convex_model, fit_quadratic_nonneg, fit_report, max_of_pieces
from hev_ems_ros.core.errors import UserError
from hev_ems_ros.core.piecewise_fit import fit_max_of_k_quadratics
from hev_ems_ros.core.vehicle import load_vehicle


def _max(pieces: np.ndarray, x: np.ndarray) -> np.ndarray:
    return max_of_pieces(pieces.transpose(0, 2, 1)[:, :, :, None], x)


def _sse(pieces, x, y):
    return np.sum((_max(pieces, x) - y) ** 2, axis=1)


def test_recovers_a_max_of_three_convex_pieces():
    """Data that IS a max of three convex quadratics (kinks well inside) is fitted to rounding with K = 3."""
    x = np.tile(np.linspace(0.0, 100.0, 60), (3, 1))
    base = np.array([[1000.0, 50.0, 0.001], [-1000.0, 90.0, 0.002], [-6000.0, 150.0, 0.01]])  # kinks ~x = 50, 80
    true = np.stack([base * f for f in (1.0, 2.0, 0.5)], axis=1)  # (pieces, rows, 3)
    y = np.maximum.reduce([t[:, 0:1] + x * (t[:, 1:2] + t[:, 2:3] * x) for t in true])
    fit = fit_max_of_k_quadratics(x, y, 3)
    assert fit.shape == (3, 3, 3)
    assert np.max(np.abs(_max(fit, x) - y)) < 1e-6 * np.max(np.abs(y))


def test_error_never_grows_with_k_and_pieces_are_convex():
    rng = np.random.default_rng(3)
    x = np.tile(np.linspace(0.0, 80.0, 40), (25, 1))
    y = 3000.0 + 300.0 * x + 40.0 * np.sin(x / 7.0) * x + rng.normal(0.0, 50.0, x.shape)
    prev = np.sum((fit_quadratic_nonneg(x, y)[:, 0:1] + x * (fit_quadratic_nonneg(x, y)[:, 1:2]
                                                              + fit_quadratic_nonneg(x, y)[:, 2:3] * x) - y) ** 2,
                  axis=1)
    for k in (1, 2, 3, 4):
        fit = fit_max_of_k_quadratics(x, y, k)
        assert np.all(fit[:, :, 2] >= 0.0)
        e = _sse(fit, x, y)
        assert np.all(e <= prev * (1.0 + 1e-9) + 1e-6)
        if k == 1:
            assert np.allclose(e, prev, rtol=1e-8)
        prev = e


def test_zero_index_keeps_the_origin_and_a_kink_there():
    """Electric-like data (kink at 0, P(0) = 0): the pieces' max is 0 at x = 0 and the kink is kept."""
    xg, xm = np.linspace(-50.0, 0.0, 30), np.linspace(0.0, 60.0, 30)
    x = np.tile(np.concatenate([xg, xm[1:]]), (4, 1))
    speed = np.array([50.0, 100.0, 200.0, 300.0])[:, None]
    y = np.where(x >= 0.0, speed * x / 0.85 + 0.3 * x * x, speed * x * 0.85 + 0.3 * x * x)
    for k in (2, 3, 4):
        fit = fit_max_of_k_quadratics(x, y, k, zero_index=29)
        at0 = _max(fit, np.zeros((4, 1)))[:, 0]
        assert np.allclose(at0, 0.0, atol=1e-9)
        assert np.max(np.abs(_max(fit, x) - y)) < 1e-6 * np.max(np.abs(y))
    with pytest.raises(ValueError):
        fit_max_of_k_quadratics(x, y, 1, zero_index=29)


def test_k_piece_convex_model_is_no_worse_in_least_squares_and_rejects_unknown_fits():
    v = load_vehicle()
    two = fit_report(fit_convex_model(v), v)
    four = fit_convex_model(v, fuel_fit="max4", electric_fit="max4")
    assert four.fuel_pieces.shape[0] == 4 and four.electric_pieces.shape[0] == 4
    rep = fit_report(four, v)
    assert rep.fuel_rms_w_overall <= two.fuel_rms_w_overall * 1.001
    assert np.all(four.fuel_pieces[:, :, 2] >= 0.0) and np.all(four.electric_pieces[:, :, 2] >= 0.0)
    assert np.allclose(four.electric_power_w(four.speeds_radps, 0.0), 0.0, atol=1e-6)
    with pytest.raises(UserError, match="fuel_fit must be one of"):
        fit_convex_model(v, fuel_fit="max9")
