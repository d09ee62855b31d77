"""The convex model of docs/PAPER.md section 3.1: quadratic power fits (Eq. 25-26) and a frozen battery (Eq. 22-24).

Fits, per shaft speed ``w`` of a speed grid (constrained least squares, ``a2 >= 0`` and ``b2 >= 0``
enforced so that the model stays convex):

- fuel power   P_fuel(T_i, w) = H_f m_f(w, T_i)        ~ a0(w) + a1(w) T_i + a2(w) T_i^2   [W]
- electric power P_e(T_e, w) = P_e_machine(k_em w, T_e) ~ b0(w) + b1(w) T_e + b2(w) T_e^2   [W]

``T_e`` is the MACHINE torque (the machine turns at ``k_em w``), ``T_i`` the engine torque, both in N m.
The fuel fit uses the feasible part of the map, T_i in [0, T_max(w)]; the electric fit
T_e in [T_min(k_em w), T_max(k_em w)]; torques sampled uniformly.

Speed grid: shaft speeds from 0 to max(engine max speed, machine max speed / k_em), with the engine
idle and max speeds and the machine max speed inserted as nodes so that the rules below are exact
under linear interpolation:

- Below engine idle speed the engine cannot couple. The fuel coefficients there are those of the idle
  speed (the engine runs at idle and drives the shaft through the slipping clutch, docs/PLANT.md, Engine):
  deciding whether the engine may be on, and with which torque, is the strategies' job.
- Above the engine max speed the engine cannot be coupled either (a gear error); the coefficients are
  held at those of the max speed. Above the machine's max speed the electric fit is held likewise.

Coefficients between nodes are interpolated linearly in ``w`` (``ConvexModel.coefficients``).

Piecewise variants (``fuel_fit`` / ``electric_fit``, beyond the paper; the measurements behind them are
in docs/CONVEX_MODEL_GAP.md). The strategies use the model's PIECES: at each speed the modelled power is
the MAX of one or two convex quadratics (each with its own coefficients per node, interpolated in w), so
it stays convex and the convex program stays a convex program (one cone per piece and step):

- ``electric_fit="two_branch"``: P_e >= max(q_gen(T_e), q_mot(T_e)), q_gen fitted on
  [T_min, 0], q_mot on [0, T_max], each through the origin (c0 = 0: the plant's P_e(0) = 0) with
  c2 >= 0, their order enforced over the whole torque range (``_uncross``: no wrong crossing, so
  the max is q_gen on the generating side and q_mot on the motoring side). The machine's P_e has a kink
  at T_e = 0 (slope w / eta motoring, w eta generating); the
  single quadratic runs through it with slope ~w and a spurious b0 > 0, so small motoring looks cheap
  and small generating lucrative. ``"quadratic"``: the paper's single quadratic (Eq. 26).
- ``electric_fit="two_branch_offset"`` (measured, not the default: docs/CONVEX_MODEL_GAP.md "offset"):
  the same two branches with a SHARED offset b0(w) >= 0, q = b0 + c1 T_e + c2 T_e^2 (c2 >= 0, order
  enforced as above: with one b0 the pieces still meet at T_e = 0, at P = b0), fitted by least squares
  on the samples with T_e != 0, and P_e(0) = 0 EXACTLY (machine idle: no current), a discrete point
  below the pieces (``ConvexModel.electric_zero_at_idle``). Machines with constant losses (efficiency
  falling at small torque) have P_e(0+) > 0 on both sides, which curves through the origin cannot follow.
  The strategies treat T_e = 0 as an extra candidate (rule.py), as they treat engine off.
- ``fuel_fit="two_branch"``: max of two quadratics with a split torque chosen per node
  (least squares of the max over the whole range; the single quadratic when that is better). Maps
  with a full-load enrichment knee (the Insight: linear to ~70 % load, then steep) are far from one
  parabola. ``"quadratic"``: the paper's Eq. 25.
- ``fuel_fit="envelope"`` (no fitting error where the map is convex; docs/CONVEX_MODEL_GAP.md "The convex
  envelope"): at each speed node the LOWER CONVEX ENVELOPE of the true fuel power over [0, T_max(w)], as
  linear pieces (c2 = 0), one per interval between the fuel map's own torque nodes (``fuel_envelope_pieces``).
  The map is bilinear, so at a fixed speed it is linear between those nodes and the envelope is exact wherever
  the map is convex (its knees included, where the quadratic fits cut corners); over a non-convex stretch it is
  the chord. Common knots at every node keep the pieces' meaning when interpolated in w (a convex combination
  of convex pieces: still convex, never above the nodes' envelopes). The command name ``envelope``
  (``fit_pair``) pairs it with ``two_branch_offset``: the machine's P_e is concave at small torque on some
  machines (efficiency rising with |T|), so its envelope would bridge exactly where pure-electric driving sits.
- ``"max3"`` / ``"max4"`` (both fits): the max of K = 3 / 4 convex quadratics, least squares of the max
  (``piecewise_fit.fit_max_of_k_quadratics``); electric: K pieces in all over [T_min, T_max], the two
  next to T_e = 0 through the origin. Measured against the two branches (tools/convex_pieces_gap.py,
  docs/CONVEX_MODEL_GAP.md "K pieces"): not adopted, the commands' ``--fit`` does not offer them.

Default: "two_branch" for both (``DEFAULT_FUEL_FIT`` / ``DEFAULT_ELECTRIC_FIT``): it cuts the gap to DP
on every measured case (the doc above). ``a0..b2`` are ALWAYS the paper's single quadratics (Eq. 25-26,
what ``coefficients`` returns; ``hev-ems fit`` prints the pieces used and, as the reference, the errors
of these quadratics, ``paper_quadratic_model``); ``fuel_pieces`` / ``electric_pieces``
(shape (pieces, nodes, 3): c0, c1, c2)
are what ``fuel_power_w`` / ``electric_power_w`` evaluate and the strategies use. With both fits
"quadratic" the pieces are exactly a and b.

Error report (the paper's Fig. 2 and 3), ``FitReport``: evaluated with the INTERPOLATED coefficients,
at every node and at every midpoint between two nodes (where the interpolation error is largest), over
the same torque range as the fit (``n_torques`` points). At one speed:

    max_rel_err = max_T |P_fit(T) - P_true(T)| / max_T |P_true(T)|

relative to the largest absolute power at that speed rather than pointwise, because P_e crosses zero
at T_e = 0 (a pointwise ratio would blow up there; the paper's pointwise formula is undefined there).
``rms_w`` is the RMS of P_fit - P_true over the torque samples, in W. Fuel errors are reported only at
speeds where the engine can couple (idle..max), electric errors at speeds in (0, machine max / k_em].
Overall: the max of the per-speed maxima; the RMS over all samples of all reported speeds.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from .errors import UserError
from .piecewise_fit import fit_max_of_k_quadratics
from .vehicle.model import RPM, Vehicle

COEFFICIENT_NAMES = ("a0", "a1", "a2", "b0", "b1", "b2")


_NO_PIECES = np.empty((0, 0, 3))  # ConvexModel's default pieces: take the single quadratics


@dataclass(frozen=True)
class ConvexModel:
    """Per-speed quadratic coefficients on ``speeds_radps`` plus the frozen battery.

    Units: a0, b0 in W; a1, b1 in W/(N m); a2, b2 in W/(N m)^2. Speeds are SHAFT speeds (rad/s);
    the b coefficients take the MACHINE torque T_e.
    """

    speeds_radps: np.ndarray
    a0: np.ndarray
    a1: np.ndarray
    a2: np.ndarray
    b0: np.ndarray
    b1: np.ndarray
    b2: np.ndarray
    # torque ranges the fits were made on, per node (engine range is that of the clipped engine speed)
    engine_torque_max_nm: np.ndarray
    machine_torque_min_nm: np.ndarray
    machine_torque_max_nm: np.ndarray
    # frozen battery (Eq. 22-23) at soe_ref
    soe_ref: float
    ocv_v: float
    r_ohm: float  # mean of r_dis and r_chg at soe_ref
    energy_j: float
    i_min_a: float  # <= 0 (charging limit)
    i_max_a: float  # >= 0
    # what the strategies need alongside
    speed_ratio_to_engine: float
    engine_idle_speed_radps: float
    engine_max_speed_radps: float
    machine_max_speed_radps: float  # machine speed (not shaft)
    fuel_lhv_j_per_g: float
    accessory_power_w: float
    vehicle_name: str = ""
    # the pieces the strategies use (module docstring), (pieces, nodes, 3); empty: the single quadratics a / b
    fuel_pieces: np.ndarray = field(default_factory=lambda: _NO_PIECES.copy())
    electric_pieces: np.ndarray = field(default_factory=lambda: _NO_PIECES.copy())
    fuel_fit: str = "quadratic"
    electric_fit: str = "quadratic"

    def __post_init__(self) -> None:
        if self.fuel_pieces.size == 0:
            object.__setattr__(self, "fuel_pieces", np.stack([np.stack([self.a0, self.a1, self.a2], axis=1)]))
        if self.electric_pieces.size == 0:
            object.__setattr__(self, "electric_pieces", np.stack([np.stack([self.b0, self.b1, self.b2], axis=1)]))

    @property
    def single_quadratic(self) -> bool:
        """True when both models are one quadratic each (the paper's variant)."""
        return self.fuel_pieces.shape[0] == 1 and self.electric_pieces.shape[0] == 1

    def fuel_pieces_at(self, speed_radps) -> np.ndarray:
        """Fuel pieces at shaft speed(s): array (pieces, 3, *shape) of (c0, c1, c2), linear in speed."""
        return _pieces_at(self.speeds_radps, self.fuel_pieces, speed_radps)

    def electric_pieces_at(self, speed_radps) -> np.ndarray:
        """Electric pieces at shaft speed(s) (machine torque): array (pieces, 3, *shape)."""
        return _pieces_at(self.speeds_radps, self.electric_pieces, speed_radps)

    def coefficients(self, speed_radps: np.ndarray | float) -> tuple[np.ndarray, ...]:
        """(a0, a1, a2, b0, b1, b2) at shaft speed(s), linear in speed between nodes, held at the ends."""
        w = np.asarray(speed_radps, dtype=float)
        return tuple(np.interp(w, self.speeds_radps, getattr(self, n)) for n in COEFFICIENT_NAMES)

    def fuel_power_w(self, speed_radps: np.ndarray | float, engine_torque_nm: np.ndarray | float) -> np.ndarray:
        """Modelled P_fuel(T_i, w) (engine on), W: the max of the fuel pieces."""
        return max_of_pieces(self.fuel_pieces_at(speed_radps), np.asarray(engine_torque_nm, dtype=float))

    def fuel_rate_gps(self, speed_radps: np.ndarray | float, engine_torque_nm: np.ndarray | float) -> np.ndarray:
        """Fitted fuel mass rate, g/s (P_fuel / H_f)."""
        return self.fuel_power_w(speed_radps, engine_torque_nm) / self.fuel_lhv_j_per_g

    @property
    def electric_zero_at_idle(self) -> bool:
        """True when the electric model is 0 at T_e = 0 exactly, below its pieces there (an offset fit)."""
        return self.electric_fit in OFFSET_FITS

    def electric_power_w(self, speed_radps: np.ndarray | float, machine_torque_nm: np.ndarray | float) -> np.ndarray:
        """Modelled P_e(T_e, w) at SHAFT speed w, machine torque T_e, W: the max of the electric pieces
        (0 at T_e = 0 exactly with an offset fit, ``electric_zero_at_idle``)."""
        return electric_power_of_pieces(self.electric_pieces_at(speed_radps),
                                        np.asarray(machine_torque_nm, dtype=float), self.electric_zero_at_idle)

    def to_dict(self) -> dict:
        out = {k: _jsonable(getattr(self, k)) for k in self.__dataclass_fields__}
        return out


@dataclass(frozen=True)
class FitReport:
    """Fit errors by speed (nodes and midpoints) and overall; definitions in the module docstring.

    Per-speed arrays are NaN where that fit is not reported (fuel below idle / above engine max
    speed, electric at 0 and above the machine max speed); ``to_dict`` writes those as null.
    """

    speeds_radps: np.ndarray
    at_node: np.ndarray  # True at grid nodes, False at midpoints
    fuel_max_rel_err: np.ndarray
    fuel_rms_w: np.ndarray
    elec_max_rel_err: np.ndarray
    elec_rms_w: np.ndarray
    fuel_max_rel_err_overall: float
    fuel_rms_w_overall: float
    elec_max_rel_err_overall: float
    elec_rms_w_overall: float
    # the same, at grid nodes only (pure least-squares error, no speed interpolation)
    fuel_max_rel_err_nodes: float
    elec_max_rel_err_nodes: float
    definition: str = field(default=(
        "per speed: max_T |fit - true| / max_T |true| over the fitted torque range; rms_w: RMS of fit - true "
        "in W; evaluated with interpolated coefficients at grid nodes and midpoints; overall: max of per-speed "
        "maxima, RMS over all samples"))

    def to_dict(self) -> dict:
        return {k: _jsonable(getattr(self, k)) for k in self.__dataclass_fields__}


def _pieces_at(nodes: np.ndarray, pieces: np.ndarray, speed_radps) -> np.ndarray:
    w = np.asarray(speed_radps, dtype=float)
    out = np.empty((pieces.shape[0], 3) + w.shape)
    for p in range(pieces.shape[0]):
        for j in range(3):
            out[p, j] = np.interp(w, nodes, pieces[p, :, j])
    return out


def max_of_pieces(coefs: np.ndarray, torque_nm: np.ndarray) -> np.ndarray:
    """max_p (c0_p + c1_p T + c2_p T^2) for coefs (pieces, 3, ...) broadcast against T."""
    c = coefs
    out = c[0, 0] + torque_nm * (c[0, 1] + c[0, 2] * torque_nm)
    for p in range(1, c.shape[0]):
        out = np.maximum(out, c[p, 0] + torque_nm * (c[p, 1] + c[p, 2] * torque_nm))
    return out


def electric_power_of_pieces(coefs: np.ndarray, torque_nm: np.ndarray, zero_at_idle: bool) -> np.ndarray:
    """The model's P_e: ``max_of_pieces``, and 0 at T_e == 0 exactly when ``zero_at_idle`` (offset fits; the
    one numpy spelling of ``rule.electric_power_at``). Without it the max of the pieces unchanged."""
    p = max_of_pieces(coefs, torque_nm)
    return np.where(np.asarray(torque_nm) == 0.0, 0.0, p) if zero_at_idle else p


def _jsonable(value):
    if isinstance(value, np.ndarray):
        if value.dtype == bool:
            return value.tolist()
        if value.ndim > 1:
            return [_jsonable(v) for v in value]
        return [None if not np.isfinite(x) else float(x) for x in value.tolist()]
    if isinstance(value, (float, np.floating)):
        return None if not np.isfinite(value) else float(value)
    return value


# ---------------------------------------------------------------------------------------------
# fitting


def fit_quadratic_nonneg(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least-squares c0 + c1 x + c2 x^2 per row with c2 >= 0 enforced.

    ``x``, ``y``: shape (n, m) (n independent fits of m samples). Returns (n, 3). Each row is a convex
    QP with one inequality: if the unconstrained minimiser has c2 < 0 the constraint is active at the
    optimum, and the fit is the best straight line (c2 = 0). The basis is scaled per row (x / max|x|)
    and solved by batched QR, so it is exact to rounding for an exactly quadratic y.
    """
    x = np.atleast_2d(np.asarray(x, dtype=float))
    y = np.atleast_2d(np.asarray(y, dtype=float))
    scale = np.max(np.abs(x), axis=1, keepdims=True)
    scale = np.where(scale > 0.0, scale, 1.0)
    u = x / scale
    basis = np.stack([np.ones_like(u), u, u * u], axis=-1)  # (n, m, 3)
    c = _lstsq_batched(basis, y)
    concave = c[:, 2] < 0.0
    if np.any(concave):
        c_lin = _lstsq_batched(basis[concave][:, :, :2], y[concave])
        c[concave] = np.concatenate([c_lin, np.zeros((c_lin.shape[0], 1))], axis=1)
    s = scale[:, 0]
    return np.stack([c[:, 0], c[:, 1] / s, c[:, 2] / s**2], axis=1) + 0.0  # + 0.0: no -0.0


def fit_quadratic_origin_nonneg(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least-squares c1 x + c2 x^2 per row (c0 = 0) with c2 >= 0; (n, 3) with c0 = 0.

    As ``fit_quadratic_nonneg`` (scaled basis, batched QR, the best line c2 = 0 where the unconstrained
    c2 < 0). Rows whose samples are all x = 0 give zeros.
    """
    x = np.atleast_2d(np.asarray(x, dtype=float))
    y = np.atleast_2d(np.asarray(y, dtype=float))
    scale = np.max(np.abs(x), axis=1, keepdims=True)
    ok = scale[:, 0] > 0.0
    c = np.zeros((x.shape[0], 2))
    if np.any(ok):
        u = x[ok] / scale[ok]
        basis = np.stack([u, u * u], axis=-1)
        c_ok = _lstsq_batched(basis, y[ok])
        concave = c_ok[:, 1] < 0.0
        if np.any(concave):
            uc, yc = u[concave], y[ok][concave]
            c_ok[concave, 0] = np.sum(uc * yc, axis=1) / np.sum(uc * uc, axis=1)
            c_ok[concave, 1] = 0.0
        c[ok] = c_ok
    s = np.where(ok, scale[:, 0], 1.0)
    return np.stack([np.zeros(x.shape[0]), c[:, 0] / s, c[:, 1] / s**2], axis=1) + 0.0


def fit_offset_branches(t_gen: np.ndarray, p_gen: np.ndarray, t_mot: np.ndarray, p_mot: np.ndarray) -> np.ndarray:
    """Per row, q_gen = b0 + g1 T + g2 T^2 on [T_min, 0) and q_mot = b0 + m1 T + m2 T^2 on (0, T_max], one b0;
    (2, n, 3) pieces (generating, motoring).

    Least squares over the samples with T != 0 of both branches (``t_gen`` ascending to 0, ``t_mot`` from 0,
    as ``_branch_samples`` gives them) with b0 >= 0, g2 >= 0, m2 >= 0: every one of the 8 sets of these
    constraints held active (at 0) is solved unconstrained on the rest, and the feasible solution with the
    least squared error wins. That is the exact optimum: the optimum is the unconstrained fit on its own free
    set, and it is feasible. Then the order of the pieces is enforced as for the through-origin branches
    (``_uncross`` on the samples less b0: with a shared b0, q_mot - q_gen = T D(T) as there). Torques scaled
    per row (T / max|T|). Rows without samples off T = 0 give zeros."""
    t_gen, p_gen, t_mot, p_mot = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (t_gen, p_gen, t_mot, p_mot))
    n = t_gen.shape[0]
    tg, pg = t_gen[:, :-1], p_gen[:, :-1]  # without the T = 0 sample (last of the generating side)
    tm, pm = t_mot[:, 1:], p_mot[:, 1:]  # (first of the motoring side)
    scale = np.maximum(np.max(np.abs(tg), axis=1), np.max(np.abs(tm), axis=1))
    ok = scale > 0.0
    scale = np.where(ok, scale, 1.0)
    ug, um = tg / scale[:, None], tm / scale[:, None]
    zg, zm = np.zeros_like(ug), np.zeros_like(um)
    # columns: b0, g1, g2, m1, m2 over the rows of both branches
    basis = np.concatenate([np.stack([np.ones_like(ug), ug, ug * ug, zg, zg], axis=-1),
                            np.stack([np.ones_like(um), zm, zm, um, um * um], axis=-1)], axis=1)
    y = np.concatenate([pg, pm], axis=1)
    best = np.zeros((n, 5))
    best_err = np.full(n, np.inf)
    nonneg = (0, 2, 4)  # b0, g2, m2
    for mask in range(8):
        fixed = [nonneg[b] for b in range(3) if mask >> b & 1]
        free = [c for c in range(5) if c not in fixed]
        c = np.zeros((n, 5))
        c[:, free] = _lstsq_batched(basis[:, :, free], y)
        feasible = np.all(c[:, list(nonneg)] >= 0.0, axis=1)
        err = np.sum((np.einsum("nmk,nk->nm", basis, c) - y) ** 2, axis=1)
        better = feasible & (err < best_err)
        best[better], best_err[better] = c[better], err[better]
    best[~ok] = 0.0
    b0 = best[:, 0]
    gen = np.stack([np.zeros(n), best[:, 1] / scale, best[:, 2] / scale**2], axis=1)
    mot = np.stack([np.zeros(n), best[:, 3] / scale, best[:, 4] / scale**2], axis=1)
    gen, mot = _uncross(gen, mot, t_gen, p_gen - b0[:, None], t_mot, p_mot - b0[:, None])
    gen[:, 0], mot[:, 0] = b0, b0
    return np.stack([gen, mot]) + 0.0


def _uncross(gen: np.ndarray, mot: np.ndarray, t_gen: np.ndarray, p_gen: np.ndarray, t_mot: np.ndarray,
              p_mot: np.ndarray, iterations: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Make max(q_gen, q_mot) equal q_gen on [T_min, 0] and q_mot on [0, T_max] (no wrong crossing).

    With both pieces through the origin, q_mot - q_gen = T D(T), D(T) = (c1m - c1g) + (c2m - c2g) T,
    linear: the pieces are in the right order on the whole range iff D(T_min) >= 0 and D(T_max) >= 0.
    A violated end lowers the curvature of the offending piece to the bound and refits its slope
    (least squares with c2 fixed); rows still violated after a few rounds (none on the bundled
    vehicles) get one piece for both sides, the origin fit over the whole range.
    """
    gen, mot = gen.copy(), mot.copy()
    t_lo, t_hi = t_gen[:, 0], t_mot[:, -1]

    def refit_slope(c, x, y, rows):
        xx, yy = x[rows], y[rows]
        den = np.sum(xx * xx, axis=1)
        num = np.sum(xx * (yy - c[rows, 2:3] * xx * xx), axis=1)
        c[rows, 1] = np.where(den > 0.0, num / np.where(den > 0, den, 1), 0.0)

    def bad():
        d_lo = (mot[:, 1] - gen[:, 1]) + (mot[:, 2] - gen[:, 2]) * t_lo
        d_hi = (mot[:, 1] - gen[:, 1]) + (mot[:, 2] - gen[:, 2]) * t_hi
        return d_lo < -1e-9 * np.abs(mot[:, 1]), d_hi < -1e-9 * np.abs(mot[:, 1])

    for _ in range(iterations):
        lo_bad, hi_bad = bad()
        if not (lo_bad.any() or hi_bad.any()):
            return gen, mot
        with np.errstate(divide="ignore", invalid="ignore"):
            # T_min < 0: mot too curved -> c2m <= c2g + (c1m - c1g) / |T_min|
            r = lo_bad & (t_lo < 0.0)
            mot[r, 2] = np.maximum(gen[r, 2] + (mot[r, 1] - gen[r, 1]) / -t_lo[r], 0.0)
            refit_slope(mot, t_mot, p_mot, r)
            # T_max > 0: gen too curved -> c2g <= c2m + (c1m - c1g) / T_max
            r = hi_bad & (t_hi > 0.0)
            gen[r, 2] = np.maximum(mot[r, 2] + (mot[r, 1] - gen[r, 1]) / t_hi[r], 0.0)
            refit_slope(gen, t_gen, p_gen, r)
    lo_bad, hi_bad = bad()
    rows = lo_bad | hi_bad
    if rows.any():
        one = fit_quadratic_origin_nonneg(np.concatenate([t_gen, t_mot], axis=1)[rows],
                                          np.concatenate([p_gen, p_mot], axis=1)[rows])
        gen[rows], mot[rows] = one, one
    return gen, mot


def fit_max_of_two_quadratics(x: np.ndarray, y: np.ndarray, min_samples: int = 4) -> np.ndarray:
    """Per row, two convex quadratics whose MAX fits y in least squares; (2, n, 3).

    The split sample j is searched over the row: piece 1 is the constrained fit of samples [0, j],
    piece 2 of samples [j, m-1]; the candidate whose max has the smallest squared error over the whole
    row wins, the single quadratic (both pieces equal) included, so the result is never worse than
    ``fit_quadratic_nonneg`` in least squares. ``x`` rows ascending.
    """
    x = np.atleast_2d(np.asarray(x, dtype=float))
    y = np.atleast_2d(np.asarray(y, dtype=float))
    n, m = x.shape
    single = fit_quadratic_nonneg(x, y)
    best = np.stack([single, single])
    err = np.sum((_quad(single, x) - y) ** 2, axis=1)
    for j in range(min_samples - 1, m - min_samples + 1):
        c1 = fit_quadratic_nonneg(x[:, : j + 1], y[:, : j + 1])
        c2 = fit_quadratic_nonneg(x[:, j:], y[:, j:])
        e = np.sum((np.maximum(_quad(c1, x), _quad(c2, x)) - y) ** 2, axis=1)
        better = e < err * (1.0 - 1e-12)
        if np.any(better):
            err = np.where(better, e, err)
            best[0, better], best[1, better] = c1[better], c2[better]
    return best


def _quad(c: np.ndarray, x: np.ndarray) -> np.ndarray:
    return c[:, 0:1] + x * (c[:, 1:2] + c[:, 2:3] * x)


def _lstsq_batched(basis: np.ndarray, y: np.ndarray) -> np.ndarray:
    q, r = np.linalg.qr(basis)  # reduced: q (n, m, k), r (n, k, k)
    rhs = np.einsum("nmk,nm->nk", q, y)
    return np.linalg.solve(r, rhs[..., None])[..., 0]


def speed_grid(vehicle: Vehicle, n_speeds: int = 100) -> np.ndarray:
    """Shaft speeds 0 .. max(engine max, machine max / k_em), plus the idle and max-speed nodes."""
    eng, mach = vehicle.engine, vehicle.machine
    k = mach.speed_ratio_to_engine
    w_top = max(eng.max_speed_radps, mach.max_speed_radps / k)
    nodes = np.concatenate([np.linspace(0.0, w_top, n_speeds),
                            [eng.idle_speed_radps, eng.max_speed_radps, mach.max_speed_radps / k]])
    nodes = np.unique(nodes[(nodes >= 0.0) & (nodes <= w_top)])
    # drop near-duplicates (a uniform node within 1e-6 rad/s of an inserted one)
    keep = np.concatenate([[True], np.diff(nodes) > 1e-6])
    return nodes[keep]


def _torque_samples(lo: np.ndarray, hi: np.ndarray, n: int) -> np.ndarray:
    frac = np.linspace(0.0, 1.0, n)
    return lo[:, None] + (hi - lo)[:, None] * frac[None, :]


def _engine_range(vehicle: Vehicle, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(engine speed at shaft speeds w, clipped to idle..max; its torque limit T_max >= 0): what the fuel fits cover."""
    eng = vehicle.engine
    w_eng = np.clip(w, eng.idle_speed_radps, eng.max_speed_radps)
    return w_eng, np.maximum(eng.max_torque_nm(w_eng), 0.0)


def _engine_samples(vehicle: Vehicle, w: np.ndarray, n_torques: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(clipped engine speed, torque samples (n, m), true fuel power (n, m))."""
    eng = vehicle.engine
    w_eng, t_max = _engine_range(vehicle, w)
    torques = _torque_samples(np.zeros_like(t_max), t_max, n_torques)
    power = eng.fuel_lhv_j_per_g * eng.fuel_rate_gps(np.broadcast_to(w_eng[:, None], torques.shape), torques)
    return w_eng, torques, power


def _machine_samples(vehicle: Vehicle, w: np.ndarray, n_torques: int) -> tuple[np.ndarray, np.ndarray]:
    """(torque samples (n, m), true electric power (n, m)) at shaft speeds w (machine speed clipped)."""
    mach = vehicle.machine
    w_m = np.minimum(mach.speed_ratio_to_engine * w, mach.max_speed_radps)
    t_lo = np.minimum(mach.min_torque_nm(w_m), 0.0)
    t_hi = np.maximum(mach.max_torque_nm(w_m), 0.0)
    torques = _torque_samples(t_lo, t_hi, n_torques)
    power = mach.electric_power_w(np.broadcast_to(w_m[:, None], torques.shape), torques)
    return torques, power


FITS = ("quadratic", "two_branch", "two_branch_offset", "envelope")  # the fits of the commands (``--fit``)
# electric-only fits: with one of them as a command's ``--fit`` the fuel fit is the two-branch one (``fit_pair``)
OFFSET_FITS = ("two_branch_offset",)
# fuel-only fits: as a command's ``--fit`` it goes with the offset electric fit (``fit_pair``, module docstring)
FUEL_ONLY_FITS = ("envelope",)
# "maxK": max of K convex quadratics by least squares (piecewise_fit.py); electric: K pieces in all, the two
# next to T_e = 0 through the origin. Measured, not adopted (docs/CONVEX_MODEL_GAP.md, "K pieces";
# tools/convex_pieces_gap.py); ``fit_convex_model`` takes them, the commands do not.
K_PIECE_FITS = ("max3", "max4")
ALL_FITS = FITS + K_PIECE_FITS
FUEL_FITS = tuple(f for f in ALL_FITS if f not in OFFSET_FITS)
ELECTRIC_FITS = tuple(f for f in ALL_FITS if f not in FUEL_ONLY_FITS)
PIECES_OF_FIT = {"quadratic": 1, "two_branch": 2, "two_branch_offset": 2, "max3": 3, "max4": 4}
DEFAULT_FUEL_FIT = "two_branch"  # better than the paper's "quadratic" on every case measured: docs/CONVEX_MODEL_GAP.md
DEFAULT_ELECTRIC_FIT = "two_branch"


def fit_pair(fit: str) -> tuple[str, str]:
    """(fuel_fit, electric_fit) of one fit name as the commands take it (``--fit``): the name for both, except an
    electric-only fit (``OFFSET_FITS``), which goes with the two-branch fuel fit, and the fuel envelope
    (``FUEL_ONLY_FITS``), which goes with the offset electric fit."""
    if fit not in ALL_FITS:
        raise UserError(f"fit must be one of {', '.join(ALL_FITS)}, got {fit!r}")
    if fit in OFFSET_FITS:
        return "two_branch", fit
    if fit in FUEL_ONLY_FITS:
        return fit, OFFSET_FITS[0]
    return fit, fit


def fit_named(vehicle: Vehicle, fit: str | None = None, soe_ref: float = 0.5) -> ConvexModel:
    """``fit_convex_model`` for a command's ``--fit`` name (``fit_pair``); None: the default fits."""
    if fit is None:
        return fit_convex_model(vehicle, soe_ref=soe_ref)
    fuel_fit, electric_fit = fit_pair(fit)
    return fit_convex_model(vehicle, soe_ref=soe_ref, fuel_fit=fuel_fit, electric_fit=electric_fit)


def _branch_samples(vehicle: Vehicle, w: np.ndarray, n_torques: int) -> tuple[np.ndarray, ...]:
    """Generating [T_min, 0] and motoring [0, T_max] samples (ascending), their true P_e."""
    mach = vehicle.machine
    w_m = np.minimum(mach.speed_ratio_to_engine * w, mach.max_speed_radps)
    t_lo = np.minimum(mach.min_torque_nm(w_m), 0.0)
    t_hi = np.maximum(mach.max_torque_nm(w_m), 0.0)
    zero = np.zeros_like(t_lo)
    t_gen, t_mot = _torque_samples(t_lo, zero, n_torques), _torque_samples(zero, t_hi, n_torques)
    ww = np.broadcast_to(w_m[:, None], t_gen.shape)
    return t_gen, mach.electric_power_w(ww, t_gen), t_mot, mach.electric_power_w(ww, t_mot)


def lower_envelope_at(x: np.ndarray, y: np.ndarray, x_query: np.ndarray) -> np.ndarray:
    """The lower convex envelope of the points (``x`` ascending, ``y``) at ``x_query``: the largest convex function
    below every point, linear between its vertices and extended linearly beyond the end points (monotone chain)."""
    hx: list[float] = []
    hy: list[float] = []
    for xi, yi in zip(x.tolist(), y.tolist()):
        # drop the last vertex while it is not strictly below the chord from the one before it to this point
        while len(hx) >= 2 and (hx[-1] - hx[-2]) * (yi - hy[-2]) <= (hy[-1] - hy[-2]) * (xi - hx[-2]):
            hx.pop()
            hy.pop()
        hx.append(xi)
        hy.append(yi)
    if len(hx) == 1:
        return np.full(np.shape(x_query), hy[0])
    vx, vy = np.asarray(hx), np.asarray(hy)
    q = np.asarray(x_query, dtype=float)
    out = np.interp(q, vx, vy)
    lo, hi = q < vx[0], q > vx[-1]
    out[lo] = vy[0] + (q[lo] - vx[0]) * (vy[1] - vy[0]) / (vx[1] - vx[0])
    out[hi] = vy[-1] + (q[hi] - vx[-1]) * (vy[-1] - vy[-2]) / (vx[-1] - vx[-2])
    return out


def fuel_envelope_pieces(vehicle: Vehicle, w: np.ndarray) -> np.ndarray:
    """``fuel_fit="envelope"`` (module docstring): per speed node ``w`` the lower convex envelope of the true fuel
    power over [0, T_max(w)], evaluated at the knots 0 and the fuel map's torque nodes (beyond T_max(w) the last
    segment extended), as one linear piece per interval between knots: pieces (knots - 1, nodes, 3), c2 = 0."""
    eng = vehicle.engine
    nodes = np.asarray(eng.fuel_map.y, dtype=float)
    knots = np.unique(np.concatenate([[0.0], nodes[nodes > 0.0]]))
    w_eng, t_max = _engine_range(vehicle, w)
    values = np.empty((w.size, knots.size))
    for i in range(w.size):
        t = np.unique(np.concatenate([knots[knots < t_max[i]], [t_max[i]]]))
        p = eng.fuel_lhv_j_per_g * eng.fuel_rate_gps(np.full(t.shape, w_eng[i]), t)
        values[i] = lower_envelope_at(t, p, knots)
    slope = np.diff(values, axis=1) / np.diff(knots)[None, :]
    c0 = values[:, :-1] - slope * knots[None, :-1]
    return np.ascontiguousarray(np.stack([c0.T, slope.T, np.zeros_like(c0.T)], axis=-1))


def fit_convex_model(vehicle: Vehicle, soe_ref: float = 0.5, n_speeds: int = 100, n_torques: int = 50,
                     fuel_fit: str = DEFAULT_FUEL_FIT, electric_fit: str = DEFAULT_ELECTRIC_FIT) -> ConvexModel:
    """Fit Eq. 25-26 on the vehicle's maps and freeze the battery at ``soe_ref`` (Eq. 22-23).

    ``fuel_fit`` / ``electric_fit``: "two_branch" (default) or "quadratic" (the paper's); see the
    module docstring. ``a0..b2`` are the paper's single quadratics whatever the choice.
    """
    if not (isinstance(soe_ref, (int, float)) and 0.0 <= soe_ref <= 1.0):
        raise UserError(f"soe_ref must be a number in [0, 1], got {soe_ref!r}")
    if int(n_speeds) < 2 or int(n_torques) < 3:
        raise UserError(f"need n_speeds >= 2 and n_torques >= 3, got {n_speeds} and {n_torques}")
    for name, value, allowed in (("fuel_fit", fuel_fit, FUEL_FITS), ("electric_fit", electric_fit, ELECTRIC_FITS)):
        if value not in allowed:
            raise UserError(f"{name} must be one of {', '.join(allowed)}, got {value!r}")
    w = speed_grid(vehicle, int(n_speeds))
    _, t_eng, p_fuel = _engine_samples(vehicle, w, int(n_torques))
    t_mach, p_elec = _machine_samples(vehicle, w, int(n_torques))
    a = fit_quadratic_nonneg(t_eng, p_fuel)
    b = fit_quadratic_nonneg(t_mach, p_elec)
    if fuel_fit == "two_branch":
        fuel_pieces = fit_max_of_two_quadratics(t_eng, p_fuel)
    elif fuel_fit == "quadratic":
        fuel_pieces = a[None]
    elif fuel_fit == "envelope":
        fuel_pieces = fuel_envelope_pieces(vehicle, w)
    else:
        fuel_pieces = fit_max_of_k_quadratics(t_eng, p_fuel, PIECES_OF_FIT[fuel_fit])
    if electric_fit == "two_branch":
        t_gen, p_gen, t_mot, p_mot = _branch_samples(vehicle, w, int(n_torques))
        gen, mot = _uncross(fit_quadratic_origin_nonneg(t_gen, p_gen), fit_quadratic_origin_nonneg(t_mot, p_mot),
                            t_gen, p_gen, t_mot, p_mot)
        electric_pieces = np.stack([gen, mot])
    elif electric_fit == "two_branch_offset":
        electric_pieces = fit_offset_branches(*_branch_samples(vehicle, w, int(n_torques)))
    elif electric_fit == "quadratic":
        electric_pieces = b[None]
    else:
        t_gen, p_gen, t_mot, p_mot = _branch_samples(vehicle, w, int(n_torques))
        electric_pieces = fit_max_of_k_quadratics(np.concatenate([t_gen, t_mot[:, 1:]], axis=1),
                                                  np.concatenate([p_gen, p_mot[:, 1:]], axis=1),
                                                  PIECES_OF_FIT[electric_fit], zero_index=t_gen.shape[1] - 1)
    bat = vehicle.battery
    i_min, i_max = bat.current_limits_a(soe_ref)
    return ConvexModel(
        speeds_radps=w, a0=a[:, 0], a1=a[:, 1], a2=a[:, 2], b0=b[:, 0], b1=b[:, 1], b2=b[:, 2],
        engine_torque_max_nm=t_eng[:, -1].copy(), machine_torque_min_nm=t_mach[:, 0].copy(),
        machine_torque_max_nm=t_mach[:, -1].copy(),
        soe_ref=float(soe_ref), ocv_v=float(bat.ocv_v(soe_ref)),
        r_ohm=float(0.5 * (bat.r_dis_ohm(soe_ref) + bat.r_chg_ohm(soe_ref))), energy_j=float(bat.energy_j),
        i_min_a=float(i_min), i_max_a=float(i_max),
        speed_ratio_to_engine=float(vehicle.machine.speed_ratio_to_engine),
        engine_idle_speed_radps=float(vehicle.engine.idle_speed_radps),
        engine_max_speed_radps=float(vehicle.engine.max_speed_radps),
        machine_max_speed_radps=float(vehicle.machine.max_speed_radps),
        fuel_lhv_j_per_g=float(vehicle.engine.fuel_lhv_j_per_g), accessory_power_w=float(vehicle.accessory_power_w),
        vehicle_name=vehicle.name, fuel_pieces=np.ascontiguousarray(fuel_pieces),
        electric_pieces=np.ascontiguousarray(electric_pieces), fuel_fit=fuel_fit, electric_fit=electric_fit,
    )


# ---------------------------------------------------------------------------------------------
# error report


def _errors(fit: np.ndarray, true: np.ndarray, report: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    diff = fit - true
    scale = np.max(np.abs(true), axis=1)
    max_abs = np.max(np.abs(diff), axis=1)
    rel = np.where(scale > 0.0, max_abs / np.where(scale > 0.0, scale, 1.0), np.where(max_abs > 0.0, np.inf, 0.0))
    rms = np.sqrt(np.mean(diff**2, axis=1))
    rel = np.where(report, rel, np.nan)
    rms_out = np.where(report, rms, np.nan)
    overall_max = float(np.max(rel[report])) if np.any(report) else float("nan")
    overall_rms = float(np.sqrt(np.mean(diff[report] ** 2))) if np.any(report) else float("nan")
    return rel, rms_out, overall_max, overall_rms


def fit_report(model: ConvexModel, vehicle: Vehicle, n_torques: int = 50) -> FitReport:
    """Errors of ``model`` against the vehicle's maps at the nodes and midpoints (see module docstring)."""
    nodes = model.speeds_radps
    mids = 0.5 * (nodes[1:] + nodes[:-1])
    w = np.concatenate([nodes, mids])
    at_node = np.concatenate([np.ones(nodes.size, bool), np.zeros(mids.size, bool)])
    order = np.argsort(w, kind="stable")
    w, at_node = w[order], at_node[order]

    _, t_eng, p_fuel = _engine_samples(vehicle, w, n_torques)
    t_mach, p_elec = _machine_samples(vehicle, w, n_torques)
    ww = w[:, None]
    fuel_fit = model.fuel_power_w(ww, t_eng)
    elec_fit = model.electric_power_w(ww, t_mach)
    tol = 1e-9
    fuel_on = (w >= model.engine_idle_speed_radps - tol) & (w <= model.engine_max_speed_radps + tol)
    elec_on = (w > 0.0) & (w * model.speed_ratio_to_engine <= model.machine_max_speed_radps + tol)
    f_rel, f_rms, f_max, f_rms_all = _errors(fuel_fit, p_fuel, fuel_on)
    e_rel, e_rms, e_max, e_rms_all = _errors(elec_fit, p_elec, elec_on)
    f_nodes = f_rel[at_node & fuel_on]
    e_nodes = e_rel[at_node & elec_on]
    return FitReport(
        speeds_radps=w, at_node=at_node, fuel_max_rel_err=f_rel, fuel_rms_w=f_rms, elec_max_rel_err=e_rel,
        elec_rms_w=e_rms, fuel_max_rel_err_overall=f_max, fuel_rms_w_overall=f_rms_all,
        elec_max_rel_err_overall=e_max, elec_rms_w_overall=e_rms_all,
        fuel_max_rel_err_nodes=float(np.max(f_nodes)) if f_nodes.size else float("nan"),
        elec_max_rel_err_nodes=float(np.max(e_nodes)) if e_nodes.size else float("nan"),
    )


def paper_quadratic_model(model: ConvexModel) -> ConvexModel:
    """The same model with the paper's single quadratics (a0..b2, Eq. 25-26) as its pieces: the reference
    that ``hev-ems fit`` reports next to the model actually used."""
    return replace(model, fuel_pieces=_NO_PIECES.copy(), electric_pieces=_NO_PIECES.copy(), fuel_fit="quadratic",
                   electric_fit="quadratic")


def piece_crossings_nm(pieces: np.ndarray, t_lo: np.ndarray, t_hi: np.ndarray) -> list[list[float] | None]:
    """Per node, the torques strictly inside (t_lo, t_hi) where the max of two pieces changes piece, ascending.

    ``pieces``: (pieces, nodes, 3). None where the node has one piece or both pieces are equal (a single
    quadratic); [] where one piece is the max over the whole range. Only 1 or 2 pieces are supported.
    """
    n = pieces.shape[1]
    if pieces.shape[0] == 1:
        return [None] * n
    if pieces.shape[0] != 2:
        raise ValueError(f"piece_crossings_nm: 1 or 2 pieces, got {pieces.shape[0]}")
    out: list[list[float] | None] = []
    for k in range(n):
        d0, d1, d2 = (pieces[1, k] - pieces[0, k]).tolist()
        lo, hi = float(t_lo[k]), float(t_hi[k])
        scale = max(abs(pieces[0, k, 0]), abs(pieces[0, k, 1]) * max(abs(lo), abs(hi)), 1.0)
        if abs(d0) + abs(d1) * max(abs(lo), abs(hi)) + abs(d2) * max(lo * lo, hi * hi) <= 1e-12 * scale:
            out.append(None)
            continue
        if d2 != 0.0:
            disc = d1 * d1 - 4.0 * d2 * d0
            roots = [] if disc <= 0.0 else [(-d1 - np.sqrt(disc)) / (2 * d2), (-d1 + np.sqrt(disc)) / (2 * d2)]
        else:
            roots = [-d0 / d1] if d1 != 0.0 else []
        span = hi - lo
        out.append(sorted(float(r) for r in roots if lo + 1e-9 * span < r < hi - 1e-9 * span))
    return out


def model_or_fit(vehicle: Vehicle, model: ConvexModel | None) -> tuple[ConvexModel, float]:
    """``model``, or the default fit of ``vehicle`` when it is None; with the seconds the fit took (0 if none)."""
    if model is not None:
        return model, 0.0
    t0 = time.perf_counter()
    model = fit_convex_model(vehicle)
    return model, time.perf_counter() - t0


__all__ = ["ALL_FITS", "COEFFICIENT_NAMES", "DEFAULT_ELECTRIC_FIT", "DEFAULT_FUEL_FIT", "ELECTRIC_FITS", "FITS",
           "FUEL_FITS", "FUEL_ONLY_FITS", "fuel_envelope_pieces", "lower_envelope_at",
           "K_PIECE_FITS", "OFFSET_FITS", "ConvexModel", "FitReport", "model_or_fit", "electric_power_of_pieces",
           "fit_convex_model", "fit_max_of_k_quadratics", "fit_offset_branches", "fit_pair",
           "fit_max_of_two_quadratics", "fit_quadratic_nonneg", "fit_quadratic_origin_nonneg", "fit_report",
           "max_of_pieces", "paper_quadratic_model", "piece_crossings_nm", "speed_grid", "RPM"]
