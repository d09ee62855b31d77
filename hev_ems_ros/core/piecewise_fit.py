"""Max of K convex quadratics fitted by least squares, per row (one row per speed node of the convex model).

``fit_max_of_k_quadratics(x, y, k)``: per row, K convex quadratics (c2 >= 0) whose MAX approximates y
in least squares; the result is convex (a max of convex functions), so PMP's closed form per interval
(pmp.py, any number of pieces) and the convex program (one cone per piece) take it unchanged.

Construction: the samples of a row (ascending x) are cut into K contiguous disjoint segments; piece q
is the constrained least-squares quadratic of segment q (``c2 >= 0``: the best line where the
unconstrained fit is concave, as ``convex_model.fit_quadratic_nonneg``). The cut points are searched
per row to minimise the squared error of the MAX over the whole row (not of each segment):

1. start from the best (K-1)-piece cut and try one more cut at every sample (greedy insertion);
2. coordinate descent: move one cut at a time over every admissible sample, the others held, until a
   round changes nothing (at most ``rounds`` rounds);
3. keep the (K-1)-piece result where it is better (duplicated last piece), so that the error never
   grows with K and K = 1 is the single constrained quadratic.

Every segment has at least ``min_samples`` samples. Segment fits are solved for all segments at once
from prefix sums of the normal equations on a per-row scaled abscissa (x / max|x|; the 3x3 systems
are well conditioned there), which makes a 100 x 50 fuel fit with K = 4 take tens of milliseconds.

Optional ``zero_index`` z (the electric fit): sample z is x = 0, every cut set contains it, no
segment straddles it, and the segments next to it (the one ending with z, the one starting after it)
are fitted through the origin (c0 = 0, the plant's P_e(0) = 0); each side then gets its share of the
K pieces (at least one).
A candidate whose max is above 0 at x = 0 (an outer piece crossing the origin) is not admissible.
"""
from __future__ import annotations

import numpy as np

DEFAULT_MIN_SAMPLES = 4
DEFAULT_ROUNDS = 4
_EMPTY = -1e300  # c0 of an absent piece


def _prefix(u: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray]:
    """Prefix sums (n, m + 1) of 1, u, u^2, u^3, u^4, y, u y, u^2 y along each row."""
    out = {}
    for name, v in (("s0", np.ones_like(u)), ("s1", u), ("s2", u * u), ("s3", u**3), ("s4", u**4), ("t0", y),
                    ("t1", u * y), ("t2", u * u * y)):
        out[name] = np.concatenate([np.zeros((u.shape[0], 1)), np.cumsum(v, axis=1)], axis=1)
    return out


def _segment_table(u: np.ndarray, y: np.ndarray, origin: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """Coefficients (in u) of the constrained LS quadratic of every usable segment [i, j) (samples i..j-1):
    (m + 1, m + 1, n, 3), NaN elsewhere; an empty segment (i == j) is a piece that is never the max.

    ``origin`` (m + 1, m + 1) bool: those segments through the origin (c0 = 0). ``usable`` (m + 1, m + 1)
    bool: the segments to fit (at least 3 samples).
    """
    n, m = u.shape
    ps = _prefix(u, y)
    ii, jj = np.nonzero(usable)

    def seg(name):  # (S, n): sum over samples i..j-1
        p = ps[name]
        return (p[:, jj] - p[:, ii]).T

    s0, s1, s2, s3, s4 = (seg(f"s{k}") for k in range(5))
    t0, t1, t2 = (seg(f"t{k}") for k in range(3))
    with np.errstate(divide="ignore", invalid="ignore"):
        # free quadratic: normal equations [[s0 s1 s2] [s1 s2 s3] [s2 s3 s4]] c = (t0, t1, t2), Cramer's rule
        m00, m01, m02 = s2 * s4 - s3 * s3, s1 * s4 - s2 * s3, s1 * s3 - s2 * s2
        det = s0 * m00 - s1 * m01 + s2 * m02
        c0 = (t0 * m00 - t1 * (s1 * s4 - s2 * s3) + t2 * (s1 * s3 - s2 * s2)) / det
        c1 = (s0 * (t1 * s4 - s3 * t2) - t0 * (s1 * s4 - s3 * s2) + s2 * (s1 * t2 - t1 * s2)) / det
        c2 = (s0 * (s2 * t2 - t1 * s3) - s1 * (s1 * t2 - t1 * s2) + t0 * (s1 * s3 - s2 * s2)) / det
        # the best line (c2 = 0) where that is concave
        det2 = s0 * s2 - s1 * s1
        l0, l1 = (s2 * t0 - s1 * t1) / det2, (s0 * t1 - s1 * t0) / det2
        concave = c2 < 0.0
        free = np.stack([np.where(concave, l0, c0), np.where(concave, l1, c1), np.where(concave, 0.0, c2)], -1)
        # through the origin: [[s2 s3] [s3 s4]] (c1, c2) = (t1, t2); c2 < 0 -> c1 = t1 / s2
        det_o = s2 * s4 - s3 * s3
        o1, o2 = (s4 * t1 - s3 * t2) / det_o, (s2 * t2 - s3 * t1) / det_o
        o_concave = o2 < 0.0
        orig = np.stack([np.zeros_like(o1), np.where(o_concave, t1 / s2, o1), np.where(o_concave, 0.0, o2)], -1)
        res = np.where(origin[ii, jj][:, None, None], orig, free)
    out = np.full((m + 1, m + 1, n, 3), np.nan)
    out[ii, jj] = res
    diag = np.arange(m + 1)
    out[diag, diag] = (_EMPTY, 0.0, 0.0)  # an empty segment (a repeated cut): a piece that is never the max
    return out


def _sse_of_max(coef: np.ndarray, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Squared error per row of max over pieces; coef (K, n, 3) in u."""
    v = coef[0, :, 0:1] + u * (coef[0, :, 1:2] + coef[0, :, 2:3] * u)
    for q in range(1, coef.shape[0]):
        v = np.maximum(v, coef[q, :, 0:1] + u * (coef[q, :, 1:2] + coef[q, :, 2:3] * u))
    return np.sum((v - y) ** 2, axis=1)


def _gather(table: np.ndarray, cuts: np.ndarray) -> np.ndarray:
    """Pieces (K, n, 3) of the segments [cut_q, cut_q+1) (cuts (K + 1, n), nondecreasing per row)."""
    rows = np.arange(cuts.shape[1])
    return np.stack([table[cuts[q], cuts[q + 1], rows] for q in range(cuts.shape[0] - 1)])


def _score(table, cuts, u, y, z) -> np.ndarray:
    """Squared error of the max per row; inf where a segment is too short or invalid (or crosses z)."""
    pieces = _gather(table, cuts)
    err = _sse_of_max(pieces, u, y)
    bad = np.any(~np.isfinite(pieces), axis=(0, 2))
    if z is not None:
        at0 = np.max(pieces[:, :, 0], axis=0)  # max of the pieces at x = 0
        bad |= at0 > 1e-9 * np.maximum(np.max(np.abs(y), axis=1), 1.0)
    return np.where(bad, np.inf, err)


def fit_max_of_k_quadratics(x: np.ndarray, y: np.ndarray, k: int, min_samples: int = DEFAULT_MIN_SAMPLES,
                            zero_index: int | None = None, rounds: int = DEFAULT_ROUNDS) -> np.ndarray:
    """Per row, K convex quadratics whose max fits y (module docstring); returns (K, n, 3) in x.

    ``x`` rows ascending. ``zero_index``: sample index where x == 0 in every row (see the docstring).
    """
    x = np.atleast_2d(np.asarray(x, dtype=float))
    y = np.atleast_2d(np.asarray(y, dtype=float))
    k = int(k)
    if k < 1:
        raise ValueError(f"fit_max_of_k_quadratics: k must be >= 1, got {k}")
    n, m = x.shape
    scale = np.max(np.abs(x), axis=1, keepdims=True)
    scale = np.where(scale > 0.0, scale, 1.0)
    u = x / scale
    z = zero_index
    i_idx, j_idx = np.meshgrid(np.arange(m + 1), np.arange(m + 1), indexing="ij")  # segment [i, j)
    usable = (j_idx - i_idx) >= max(min_samples, 3)
    if z is None:
        origin = np.zeros((m + 1, m + 1), bool)
    else:  # the generating side ends with sample z (x = 0), the motoring side starts after it
        origin = (j_idx == z + 1) | (i_idx == z + 1)
        usable &= ~((i_idx <= z) & (j_idx > z + 1))  # no segment straddles x = 0
    table = _segment_table(u, y, origin, usable)

    def accept(e: np.ndarray, err: np.ndarray) -> np.ndarray:
        return e < err * (1.0 - 1e-12)

    # K = 1 (or the two sides of x = 0)
    if z is None:
        cuts = np.stack([np.zeros(n, int), np.full(n, m)])
    else:
        cuts = np.stack([np.zeros(n, int), np.full(n, z + 1), np.full(n, m)])
    best_cuts, best_err = cuts, _score(table, cuts, u, y, z)
    if z is not None and k < 2:
        raise ValueError("fit_max_of_k_quadratics: with zero_index, k must be >= 2 (one piece per side)")
    while best_cuts.shape[0] - 1 < k:
        prev_cuts, prev_err = best_cuts, best_err
        # greedy insertion of one more cut
        cand_cuts = np.vstack([prev_cuts, prev_cuts[-1:]])  # (an empty last piece: K - 1 pieces)
        cand_err = np.full(n, np.inf)
        for pos in range(1, m):
            c = np.sort(np.vstack([prev_cuts, np.full((1, n), pos)]), axis=0)
            e = _score(table, c, u, y, z)
            better = accept(e, cand_err)
            cand_err = np.where(better, e, cand_err)
            cand_cuts[:, better] = c[:, better]
        cuts, err = cand_cuts, cand_err
        # coordinate descent on the free cuts (the x = 0 cut stays)
        for _ in range(rounds):
            changed = False
            for q in range(1, cuts.shape[0] - 1):
                if z is not None and np.all(cuts[q] == z + 1):
                    continue
                for pos in range(1, m):
                    c = cuts.copy()
                    c[q] = pos
                    keep_z = True if z is None else cuts[q] != z + 1
                    order_ok = (c[q] >= c[q - 1]) & (c[q] <= c[q + 1]) & keep_z
                    e = np.where(order_ok, _score(table, c, u, y, z), np.inf)
                    better = accept(e, err)
                    if np.any(better):
                        changed = True
                        err = np.where(better, e, err)
                        cuts[:, better] = c[:, better]
            if not changed:
                break
        # never worse than K - 1 pieces: duplicate that result's last piece there
        dup = np.vstack([prev_cuts, prev_cuts[-1:]])
        worse = ~(err < prev_err)
        cuts[:, worse] = dup[:, worse]
        err = np.where(worse, prev_err, err)
        best_cuts, best_err = cuts, err
    pieces_u = _gather(table, best_cuts)
    # a repeated cut (fewer pieces at this row) gives an empty piece: a copy of a real one instead
    real = pieces_u[:, :, 0] > 0.5 * _EMPTY
    first_real = np.argmax(real, axis=0)
    rows = np.arange(n)
    for q in range(pieces_u.shape[0]):
        empty = ~real[q]
        pieces_u[q, empty] = pieces_u[first_real[empty], rows[empty]]
    s = scale[:, 0]
    out = np.stack([pieces_u[..., 0], pieces_u[..., 1] / s, pieces_u[..., 2] / s**2], axis=-1) + 0.0
    return out


__all__ = ["fit_max_of_k_quadratics"]
