"""The one PMP decision rule (paper Eq. 7, 27, 28, 30, 31), compiled with numba, for one step.

Every path takes its decisions here: the offline PMP (``pmp.py``) loops ``decide_step`` over the steps
of a cycle for each equivalence factor it tries, the online EMS (``adaptive.py``, through
``pmp.ScalarPmpRule``) calls ``decide_one`` once per message. docs/EQUATIONS.md maps each paper
equation to its function.

Per step the rule has an s-independent part, ``prepare_step`` (machine torque window from the machine
and battery limits, the engine-off option, the braking / standstill decision and the engine-on
intervals of the piecewise H), and the s-dependent part, ``decide_step``. The convex model's P_fuel
and P_e are each the max of convex quadratic pieces (one piece each: the paper's single quadratic), so
H_on(T_e) is a convex piecewise quadratic; [lo, hi] is cut at the breakpoints (ends, T_e = 0, piece
crossings) into intervals in which one (fuel, electric) pair is active:

    H_on(T_e) = alpha + s beta + (gamma + s delta) T_e + (eps + s zeta) T_e^2      (Eq. 27 on an interval)

whose minimiser is Eq. 28 (``eq28_machine_torque``) clipped to the interval; the interval with the
smallest H wins (the first on ties). Battery-loss variant: H = P_fuel + s OCV i(P_batt) with i from
Eq. 7 (``eq7_battery_current``), projected Newton steps per interval from its lossless point.

Offset electric fits (``ConvexModel.electric_zero_at_idle``, e.g. ``two_branch_offset``): the pieces meet at
T_e = 0 at P = b0 > 0, but the model's P_e(0) is 0 exactly (machine idle). Every evaluation of the model's
P_e goes through ``electric_power_at`` (0 at T_e == 0 with that flag, else the max of the pieces, so
through-origin fits and the paper's quadratic are unchanged bit for bit), and the engine-on search has one
more candidate, T_e = 0 (T_i = T_dem, P_batt = P_aux; ``PREP_IDLE_OK`` where the engine alone meets the
demand and P_aux is inside the battery window), taken only when its H is strictly below the intervals' best
(the way engine off is a candidate beside them). H_on is then convex on each side of 0 with a dip at 0.

Per-step records are rows of float arrays; the ``PREP_*`` and ``IV_*`` constants name the columns.
Numba compiles without fast-math, so every operation rounds as numpy's elementwise operation does.
"""
from __future__ import annotations

import numba
import numpy as np

from ..vehicle.map_kernels import interp1 as interp_curve  # maps.interp_scalar (Curve.scalar), compiled

NEWTON_STEPS = 6  # projected Newton steps of the battery-loss variant

# columns of a prepared step (``prepare_step``)
PREP_TRACTION = 0  # 1.0: the shaft turns and T_dem >= 0 (the engine-on search applies)
PREP_STANDSTILL = 1  # 1.0: w <= 0 or neutral
PREP_TE_LO = 2  # engine-on interval of T_e (a point where the demand is beyond all limits)
PREP_TE_HI = 3
PREP_ON_OK = 4  # 1.0: the demand can be met with the engine on
PREP_TE_OFF = 5  # T_e with the engine off (Eq. 30, clipped where infeasible)
PREP_OFF_OK = 6  # 1.0: pure electric is feasible
PREP_TE_BRAKE = 7  # T_e when braking / at standstill
PREP_P_OFF = 8  # modelled P_batt with the engine off (P_e fit + P_aux)
PREP_P_BRAKE = 9  # modelled P_batt when braking / at standstill
PREP_A0 = 10  # engine-on fuel power at T_i = 0 (idle's where the engine cannot drive)
PREP_IDLE_OK = 11  # 1.0: offset model and the engine-on candidate T_e = 0 (machine idle, P_e = 0) is feasible
PREP_ZERO_AT_IDLE = 12  # 1.0: the model's P_e(0) is 0 below its pieces (``electric_power_at``)
PREP_COLUMNS = 13

# columns of one engine-on interval (``prepare_step``): H_on = alpha + s beta + (gamma + s delta) T_e
# + (eps + s zeta) T_e^2 on [x_lo, x_hi]
IV_X_LO, IV_X_HI, IV_ALPHA, IV_GAMMA, IV_EPS, IV_BETA, IV_DELTA, IV_ZETA = range(8)
IV_COLUMNS = 8

_njit = numba.njit(cache=True, nogil=True)


@_njit
def max_intervals(n_fuel_pieces, n_electric_pieces):
    """Most engine-on intervals of one step: breakpoints lo, hi, 0 and two per pair of pieces, less one."""
    pairs = n_fuel_pieces * (n_fuel_pieces - 1) // 2 + n_electric_pieces * (n_electric_pieces - 1) // 2
    return 3 + 2 * pairs - 1


# ---------------------------------------------------------------------------------------------
# the paper's equations


@_njit
def eq7_battery_current(p_batt_w, ocv_v, r_ohm):
    """Eq. 7 with the frozen battery (Eq. 22-23): the root of P = OCV i - R i^2 with the smaller |i|, A."""
    disc = np.maximum(ocv_v * ocv_v - 4.0 * r_ohm * p_batt_w, 0.0)
    return 2.0 * p_batt_w / (ocv_v + np.sqrt(disc))


@_njit
def eq28_machine_torque(lin_fuel, quad_fuel, lin_elec, quad_elec, s):
    """Eq. 28: the minimiser of H_on(T_e) with linear and quadratic coefficients (lin_fuel + s lin_elec)
    and (quad_fuel + s quad_elec); for the paper's single quadratic lin_fuel = -k (a1 + 2 a2 T_dem),
    quad_fuel = k^2 a2, lin_elec = b1, quad_elec = b2, i.e. T_e* = (2 k a2 T_dem + k a1 - s b1) /
    (2 (k^2 a2 + s b2)). +-inf where H_on is not strictly convex (the clipping then picks an end)."""
    lin = lin_fuel + s * lin_elec
    quad = quad_fuel + s * quad_elec
    if quad > 0.0:
        return -lin / (2.0 * quad)
    return np.inf if lin <= 0.0 else -np.inf


@_njit
def eq27_hamiltonian(p_fuel_w, p_batt_w, s, ocv_v, r_ohm, battery_losses):
    """Eq. 27: H = P_fuel + s P_batt (battery losses neglected), or with ``battery_losses`` the
    electric term s OCV i(P_batt) (Eq. 7)."""
    if battery_losses:
        return p_fuel_w + s * ocv_v * eq7_battery_current(p_batt_w, ocv_v, r_ohm)
    return p_fuel_w + s * p_batt_w


@_njit
def eq31_engine_off(h_on, h_off, off_ok):
    """Eq. 31: the engine is off iff pure electric is feasible and H_off < H_on."""
    return off_ok and h_on > h_off


# ---------------------------------------------------------------------------------------------
# helpers of the rule


@_njit
def max_of_pieces_at(pieces, x):
    """max_p (c0_p + c1_p x + c2_p x^2) for one step's pieces (P, 3) (``convex_model.max_of_pieces``)."""
    out = pieces[0, 0] + x * (pieces[0, 1] + pieces[0, 2] * x)
    for p in range(1, pieces.shape[0]):
        out = np.maximum(out, pieces[p, 0] + x * (pieces[p, 1] + pieces[p, 2] * x))
    return out


@_njit
def electric_power_at(elec, x, zero_at_idle):
    """The model's P_e at machine torque x for one step's electric pieces (P, 3): 0 at x == 0 when
    ``zero_at_idle`` (offset fits: machine idle), else ``max_of_pieces_at``
    (``convex_model.electric_power_of_pieces``)."""
    if zero_at_idle and x == 0.0:
        return 0.0
    return max_of_pieces_at(elec, x)


@_njit
def clip(x, lo, hi):
    """min(max(x, lo), hi) as numpy's np.minimum(np.maximum(...)) evaluates it."""
    return np.minimum(np.maximum(x, lo), hi)


@_njit
def larger_root(c0, c1, c2, p):
    """(larger T with c0 + c1 T + c2 T^2 = p in the stable form, whether it exists)."""
    x = p - c0
    disc = c1 * c1 + 4.0 * c2 * x
    denom = c1 + np.sqrt(np.maximum(disc, 0.0))
    ok = disc >= 0.0 and denom != 0.0 and not (c2 == 0.0 and c1 <= 0.0)
    root = 2.0 * x / denom if denom != 0.0 else 2.0 * x
    return root, ok


@_njit
def battery_torque_bounds(c0, c1, c2, p_lo_w, p_hi_w, p_aux_w):
    """(T_lo, T_hi) where one electric piece's P_batt = piece + P_aux is inside [p_lo, p_hi], on its
    increasing branch (the vertex where p_hi is beyond the piece's reach, -inf without a lower root)."""
    hi, hi_ok = larger_root(c0, c1, c2, p_hi_w - p_aux_w)
    if not hi_ok:
        if c2 == 0.0 and c1 <= 0.0:
            hi = np.inf
        else:
            hi = -c1 / (2.0 * c2) if c2 > 0.0 else np.inf
    lo, lo_ok = larger_root(c0, c1, c2, p_lo_w - p_aux_w)
    if not lo_ok:
        lo = -np.inf
    return lo, hi


@_njit
def machine_torque_window(elec, m_lo, m_hi, p_lo_w, p_hi_w, p_aux_w):
    """The machine torque window of one step: machine limits and the battery power window on every
    electric piece (P <= p iff every piece is, P >= p iff one is: the min of the pieces' bounds)."""
    bat_lo, bat_hi = battery_torque_bounds(elec[0, 0], elec[0, 1], elec[0, 2], p_lo_w, p_hi_w, p_aux_w)
    for j in range(1, elec.shape[0]):
        lo_j, hi_j = battery_torque_bounds(elec[j, 0], elec[j, 1], elec[j, 2], p_lo_w, p_hi_w, p_aux_w)
        bat_lo, bat_hi = np.minimum(bat_lo, lo_j), np.minimum(bat_hi, hi_j)
    return np.maximum(m_lo, bat_lo), np.minimum(m_hi, bat_hi)


@_njit
def quadratic_roots(a, b, c):
    """Both real roots of a x^2 + b x + c = 0 (NaN where none; the linear root twice when a = 0)."""
    disc = b * b - 4.0 * a * c
    if a != 0.0:
        sq = np.sqrt(disc) if disc >= 0.0 else np.nan
        q = -0.5 * (b + (1.0 if b >= 0.0 else -1.0) * sq)
        return q / a, (c / q if q != 0.0 else 0.0)
    r = -c / b if b != 0.0 else np.nan
    return r, r


@_njit
def _active_piece(pieces, x):
    """Index of the (first) largest piece at x."""
    best = pieces[0, 0] + x * (pieces[0, 1] + pieces[0, 2] * x)
    idx = 0
    for i in range(1, pieces.shape[0]):
        v = pieces[i, 0] + x * (pieces[i, 1] + pieces[i, 2] * x)
        if v > best:
            best, idx = v, i
    return idx


# ---------------------------------------------------------------------------------------------
# the rule


@_njit
def prepare_step(k, w, gear, t_dem, fuel, elec, ti_max, m_lo, m_hi, p_lo_w, p_hi_w, p_aux_w, prep, iv, bps,
                 zero_at_idle):
    """The s-independent part of one step into ``prep`` (PREP_COLUMNS) and ``iv`` (intervals x
    IV_COLUMNS); returns the number of engine-on intervals (0 off traction).

    ``fuel``/``elec``: fuel (c0 at idle where the engine cannot drive) and electric pieces (P, 3) at this
    step's speed, ``ti_max`` the engine torque limit (0 where it cannot drive), ``m_lo``/``m_hi`` the
    machine's, [p_lo, p_hi] the battery power window of P_batt; ``bps`` scratch for the breakpoints
    (``max_intervals + 1`` floats); ``zero_at_idle``: the model's P_e(0) is 0 below its pieces (module docstring)."""
    a0 = fuel[0, 0]
    for p in range(1, fuel.shape[0]):
        a0 = np.maximum(a0, fuel[p, 0])
    e_lo, e_hi = machine_torque_window(elec, m_lo, m_hi, p_lo_w, p_hi_w, p_aux_w)
    standstill = w <= 0.0 or gear <= 0
    traction = not standstill and not t_dem < 0.0
    te_full = t_dem / k  # Eq. 30: the whole demand electric
    tol = 1e-9 * np.maximum(1.0, np.abs(te_full))
    off_ok = te_full >= e_lo - tol and te_full <= e_hi + tol
    te_off = clip(te_full, e_lo, e_hi)
    # machine idle with an offset model: T_e = 0 draws P_aux only, inside the window or not (pieces aside)
    aux_ok = p_aux_w >= p_lo_w and p_aux_w <= p_hi_w
    if zero_at_idle and te_full == 0.0 and aux_ok:
        off_ok, te_off = True, 0.0
    lo = np.maximum(e_lo, (t_dem - ti_max) / k)
    hi = np.minimum(e_hi, te_full)
    on_ok = lo <= hi + tol
    lo = np.minimum(lo, hi) if on_ok else hi  # beyond engine + machine + battery: most assist within T_dem
    te_brake = 0.0 if standstill else np.minimum(np.maximum(te_full, e_lo), 0.0)
    prep[PREP_TRACTION] = 1.0 if traction else 0.0
    prep[PREP_STANDSTILL] = 1.0 if standstill else 0.0
    prep[PREP_TE_LO] = lo
    prep[PREP_TE_HI] = hi
    prep[PREP_ON_OK] = 1.0 if on_ok else 0.0
    prep[PREP_TE_OFF] = te_off
    prep[PREP_OFF_OK] = 1.0 if off_ok else 0.0
    prep[PREP_TE_BRAKE] = te_brake
    prep[PREP_P_OFF] = electric_power_at(elec, te_off, zero_at_idle) + p_aux_w
    prep[PREP_P_BRAKE] = electric_power_at(elec, te_brake, zero_at_idle) + p_aux_w
    prep[PREP_A0] = a0
    idle_ok = zero_at_idle and traction and aux_ok and t_dem <= ti_max + tol
    prep[PREP_IDLE_OK] = 1.0 if idle_ok else 0.0
    prep[PREP_ZERO_AT_IDLE] = 1.0 if zero_at_idle else 0.0
    if not traction:
        return 0
    # breakpoints: ends, T_e = 0, crossings of two fuel pieces (as T_e) or two electric pieces; clipped
    bps[0], bps[1], bps[2] = lo, hi, 0.0
    n = 3
    for is_fuel in (True, False):
        pieces = fuel if is_fuel else elec
        for i in range(pieces.shape[0]):
            for j in range(i + 1, pieces.shape[0]):
                r1, r2 = quadratic_roots(pieces[i, 2] - pieces[j, 2], pieces[i, 1] - pieces[j, 1],
                                         pieces[i, 0] - pieces[j, 0])
                for r in (r1, r2):
                    if not np.isfinite(r):
                        bps[n] = lo
                    else:
                        bps[n] = (t_dem - r) / k if is_fuel else r
                    n += 1
    for i in range(n):  # clipped, then sorted (insertion sort: a handful of values)
        x = clip(bps[i], lo, hi)
        j = i
        while j > 0 and bps[j - 1] > x:
            bps[j] = bps[j - 1]
            j -= 1
        bps[j] = x
    # the non-empty intervals in order (a step with lo == hi keeps its first, empty, one), neighbours with the same
    # active piece pair merged (many pieces, e.g. the envelope fit's, cross outside the ranges where they are active)
    m = 0
    active = -1  # the piece pair (``_active_pair``) of the last interval written
    for i in range(n - 1):
        if bps[i + 1] > bps[i]:
            pair = _active_pair(fuel, elec, t_dem, k, ti_max, 0.5 * (bps[i] + bps[i + 1]))
            if m > 0 and pair == active:
                iv[m - 1, IV_X_HI] = bps[i + 1]
            else:
                _write_interval(iv, m, bps[i], bps[i + 1], fuel, elec, pair, t_dem, k, p_aux_w)
                active = pair
                m += 1
    if m == 0:
        pair = _active_pair(fuel, elec, t_dem, k, ti_max, 0.5 * (bps[0] + bps[1]))
        _write_interval(iv, 0, bps[0], bps[1], fuel, elec, pair, t_dem, k, p_aux_w)
        m = 1
    return m


@_njit
def _active_pair(fuel, elec, t_dem, k, ti_max, te):
    """The active fuel and electric pieces at machine torque te, as one index: fuel x electric pieces + electric."""
    return _active_piece(fuel, np.minimum(t_dem - k * te, ti_max)) * elec.shape[0] + _active_piece(elec, te)


@_njit
def _write_interval(iv, m, x_lo, x_hi, fuel, elec, pair, t_dem, k, p_aux_w):
    """Interval m on [x_lo, x_hi] with the piece pair ``pair`` (``_active_pair``): H_on's coefficients there."""
    f, e = pair // elec.shape[0], pair % elec.shape[0]
    c0, c1, c2 = fuel[f, 0], fuel[f, 1], fuel[f, 2]
    iv[m, IV_X_LO], iv[m, IV_X_HI] = x_lo, x_hi
    iv[m, IV_ALPHA] = c0 + t_dem * (c1 + c2 * t_dem)
    iv[m, IV_GAMMA] = -k * (c1 + 2.0 * c2 * t_dem)
    iv[m, IV_EPS] = k * k * c2
    iv[m, IV_BETA] = elec[e, 0] + p_aux_w
    iv[m, IV_DELTA] = elec[e, 1]
    iv[m, IV_ZETA] = elec[e, 2]


@_njit
def _interval_point(iv, i, s):
    """Eq. 28 of interval i's piece pair, clipped to the interval."""
    te = eq28_machine_torque(iv[i, IV_GAMMA], iv[i, IV_EPS], iv[i, IV_DELTA], iv[i, IV_ZETA], s)
    return clip(te, iv[i, IV_X_LO], iv[i, IV_X_HI])


@_njit
def best_engine_on_torque(iv, n_iv, s, ocv_v, r_ohm, battery_losses):
    """argmin of H_on over the engine-on intervals: per interval Eq. 28 clipped to it (lossless) or
    projected Newton from there (battery losses), the smallest H (the first of equal values)."""
    best_t, best_h = 0.0, np.inf
    for i in range(n_iv):
        te = _interval_point(iv, i, s)
        alpha, gamma, eps = iv[i, IV_ALPHA], iv[i, IV_GAMMA], iv[i, IV_EPS]
        beta, delta, zeta = iv[i, IV_BETA], iv[i, IV_DELTA], iv[i, IV_ZETA]
        if battery_losses:
            for _ in range(NEWTON_STEPS):
                p = beta + te * (delta + zeta * te)
                root = np.sqrt(np.maximum(ocv_v * ocv_v - 4.0 * r_ohm * p, 1e-12))
                dp = delta + 2.0 * zeta * te
                grad = gamma + 2.0 * eps * te + s * ocv_v * dp / root
                hess = 2.0 * eps + s * ocv_v * (2.0 * r_ohm / root ** 3.0 * dp * dp + 2.0 * zeta / root)
                step = grad / hess if hess > 0.0 else 0.0
                te = clip(te - step, iv[i, IV_X_LO], iv[i, IV_X_HI])
            p = beta + te * (delta + zeta * te)
            h = alpha + te * (gamma + eps * te) + s * ocv_v * eq7_battery_current(p, ocv_v, r_ohm)
        else:
            lin, quad = gamma + s * delta, eps + s * zeta
            h = alpha + s * beta + te * (lin + quad * te)
        if i == 0 or h < best_h:
            best_t, best_h = te, h
    return best_t


@_njit
def decide_step(k, t_dem, ti_max, fuel, elec, p_aux_w, ocv_v, r_ohm, prep, iv, n_iv, s, engine_onoff,
                battery_losses):
    """(engine_on, T_i, T_e, T_brake, modelled P_batt) of one prepared step at equivalence factor s."""
    if prep[PREP_TRACTION] == 0.0:  # braking or standstill: s-independent, on costs a0
        te = prep[PREP_TE_BRAKE]
        on = (not engine_onoff) or prep[PREP_A0] <= 0.0
        return on, 0.0, te, np.minimum(t_dem - k * te, 0.0), prep[PREP_P_BRAKE]
    te_on = best_engine_on_torque(iv, n_iv, s, ocv_v, r_ohm, battery_losses)
    ti_on = np.minimum(t_dem - k * te_on, ti_max)
    p_on = electric_power_at(elec, te_on, prep[PREP_ZERO_AT_IDLE] != 0.0) + p_aux_w
    if prep[PREP_IDLE_OK] != 0.0:  # offset model: machine idle (T_e = 0, P_e = 0), taken only if strictly better
        h_best = eq27_hamiltonian(max_of_pieces_at(fuel, ti_on), p_on, s, ocv_v, r_ohm, battery_losses)
        ti_idle = np.minimum(t_dem, ti_max)
        h_idle = eq27_hamiltonian(max_of_pieces_at(fuel, ti_idle), p_aux_w, s, ocv_v, r_ohm, battery_losses)
        if h_idle < h_best:
            te_on, ti_on, p_on = 0.0, ti_idle, p_aux_w
    if engine_onoff:
        off_ok = prep[PREP_OFF_OK] != 0.0
        h_on = eq27_hamiltonian(max_of_pieces_at(fuel, ti_on), p_on, s, ocv_v, r_ohm, battery_losses)
        h_off = eq27_hamiltonian(0.0, prep[PREP_P_OFF], s, ocv_v, r_ohm, battery_losses)
        if eq31_engine_off(h_on, h_off, off_ok):
            return False, 0.0, prep[PREP_TE_OFF], 0.0, prep[PREP_P_OFF]
    return True, ti_on, te_on, 0.0, p_on


# ---------------------------------------------------------------------------------------------
# loops over the steps of a cycle (offline PMP)


@_njit
def prepare_steps_loop(k, w, gear, t_dem, fuel, elec, ti_max, m_lo, m_hi, p_lo_w, p_hi_w, p_aux_w, max_iv,
                       zero_at_idle):
    """``prepare_step`` for every step; fuel, elec (N, P, 3), p_lo/p_hi per step; ``zero_at_idle`` the model's
    flag (``ConvexModel.electric_zero_at_idle``). Returns (prep (N, PREP_COLUMNS),
    intervals (N, max_iv, IV_COLUMNS), interval counts (N,))."""
    n = w.size
    prep = np.empty((n, PREP_COLUMNS))
    iv = np.zeros((n, max_iv, IV_COLUMNS))
    n_iv = np.zeros(n, np.int64)
    bps = np.empty(max_iv + 1)
    for j in range(n):
        n_iv[j] = prepare_step(k, w[j], gear[j], t_dem[j], fuel[j], elec[j], ti_max[j], m_lo[j], m_hi[j], p_lo_w[j],
                               p_hi_w[j], p_aux_w, prep[j], iv[j], bps, zero_at_idle)
    return prep, iv, n_iv


@_njit
def decide_steps_loop(k, t_dem, ti_max, fuel, elec, p_aux_w, ocv_v, r_ohm, prep, iv, n_iv, s, engine_onoff,
                      battery_losses):
    """``decide_step`` for every step (fuel, elec (N, P, 3)): (engine_on, T_i, T_e, T_brake, P_batt) arrays."""
    n = t_dem.size
    on = np.empty(n, np.bool_)
    ti = np.empty(n)
    te = np.empty(n)
    tb = np.empty(n)
    p = np.empty(n)
    for j in range(n):
        on[j], ti[j], te[j], tb[j], p[j] = decide_step(k, t_dem[j], ti_max[j], fuel[j], elec[j], p_aux_w, ocv_v, r_ohm,
                                                       prep[j], iv[j], n_iv[j], s, engine_onoff, battery_losses)
    return on, ti, te, tb, p


# ---------------------------------------------------------------------------------------------
# one step from the model's node tables (online EMS)


@_njit
def interp_nodes(xs, ys, x):
    """np.interp for one float (its formula: slope (x - x_i) + y_i), clipped at the ends."""
    n = xs.size
    if x <= xs[0]:
        return ys[0]
    if x >= xs[n - 1]:
        return ys[n - 1]
    i = np.searchsorted(xs, x, side="right") - 1
    return (ys[i + 1] - ys[i]) / (xs[i + 1] - xs[i]) * (x - xs[i]) + ys[i]


@_njit
def torque_limits(k, w, can_drive, wm_max, w_idle, w_max, engine_x, engine_y, machine_min_x, machine_min_y,
                  machine_max_x, machine_max_y, vehicle_curves):
    """(machine min, machine max, engine max as the curves give them, then the same clipped to m_lo <= 0 <=
    m_hi and ti_max >= 0) at shaft speed w (``pmp.step_limits`` for one step). ``vehicle_curves``: the
    vehicle's ``Curve``s (machine curves at machine speed k w, the engine's at w clipped to [w_idle,
    w_max]); else the model's node values (indexed by shaft speed, np.interp's formula). Beyond the
    machine's max speed its limits are 0; where the engine cannot drive its limit is NaN (clipped: 0).
    min/max are spelled out as Python's ``min``/``max`` evaluate them."""
    w_e = k * w
    if w_e > wm_max:
        m_lo_raw = m_hi_raw = 0.0
    elif vehicle_curves:
        m_lo_raw = interp_curve(machine_min_x, machine_min_y, w_e)
        m_hi_raw = interp_curve(machine_max_x, machine_max_y, w_e)
    else:
        m_lo_raw = interp_nodes(machine_min_x, machine_min_y, w_e / k)
        m_hi_raw = interp_nodes(machine_max_x, machine_max_y, w_e / k)
    if can_drive:
        if vehicle_curves:
            x = w_idle if w_idle > w else w
            x = w_max if w_max < x else x
            t_eng_raw = interp_curve(engine_x, engine_y, x)
        else:
            t_eng_raw = interp_nodes(engine_x, engine_y, w)
        ti_max = 0.0 if 0.0 > t_eng_raw else t_eng_raw
    else:
        t_eng_raw, ti_max = np.nan, 0.0
    m_lo = 0.0 if 0.0 < m_lo_raw else m_lo_raw
    m_hi = 0.0 if 0.0 > m_hi_raw else m_hi_raw
    return m_lo_raw, m_hi_raw, t_eng_raw, m_lo, m_hi, ti_max


@_njit
def pieces_at_speed(nodes, pieces, w, out):
    """One speed's pieces (P, 3) from the node table (P, nodes, 3) into ``out``."""
    for p in range(pieces.shape[0]):
        for j in range(3):
            out[p, j] = interp_nodes(nodes, pieces[p, :, j], w)


# ``limits``: the torque limit tables of ``prepare_one`` / ``limits_one`` packed into ONE float64 array (one
# argument that numba dispatches as fast as any array; a tuple of the same 11 items cost ~0.8 us more per call):
# [w_idle, w_max, wm_max, vehicle_curves, zero_at_idle, n_engine, n_machine_min, n_machine_max], then the engine's
# max-torque curve x then y, the machine's min-torque curve x, y, its max-torque curve x, y.
LIM_HEADER = 8


def pack_limits(w_idle: float, w_max: float, wm_max: float, curves_xy, vehicle_curves: bool,
                zero_at_idle: bool) -> np.ndarray:
    """The ``limits`` array (above) of these tables; ``curves_xy``: engine x, y, machine min x, y, machine max x, y."""
    parts = [np.asarray(a, dtype=float).ravel() for a in curves_xy]
    if len(parts) != 6:
        raise ValueError(f"pack_limits: 6 curve arrays expected, got {len(parts)}")
    head = [w_idle, w_max, wm_max, float(vehicle_curves), float(zero_at_idle), parts[0].size, parts[2].size,
            parts[4].size]
    return np.ascontiguousarray(np.concatenate([np.asarray(head, dtype=float), *parts]))


@_njit
def unpack_limits(limits):
    """(w_idle, w_max, wm_max, engine x, y, machine min x, y, machine max x, y, vehicle_curves, zero_at_idle) of a
    ``pack_limits`` array (the curves as views)."""
    n_e, n_lo, n_hi = int(limits[5]), int(limits[6]), int(limits[7])
    a = LIM_HEADER
    b = a + n_e
    c = b + n_e
    d = c + n_lo
    e = d + n_lo
    f = e + n_hi
    return (limits[0], limits[1], limits[2], limits[a:b], limits[b:c], limits[c:d], limits[d:e], limits[e:f],
            limits[f:f + n_hi], limits[3] != 0.0, limits[4] != 0.0)


@_njit
def limits_one(k, w, gear, limits):
    """(machine min, machine max, engine max) at shaft speed ``w`` as ``prepare_one`` reports them (``torque_limits``'
    curve values: 0 beyond the machine's max speed, NaN where the engine cannot drive), without the rest of the
    step (``limits`` as there)."""
    w_idle, w_max, wm_max, engine_x, engine_y, mmin_x, mmin_y, mmax_x, mmax_y, vehicle_curves, _ = unpack_limits(limits)
    can_drive = gear > 0 and 0.0 < w and w <= w_max
    m_lo_raw, m_hi_raw, t_eng_raw, _, _, _ = torque_limits(
        k, w, can_drive, wm_max, w_idle, w_max, engine_x, engine_y, mmin_x, mmin_y, mmax_x, mmax_y, vehicle_curves)
    return m_lo_raw, m_hi_raw, t_eng_raw


@_njit
def prepare_one(nodes, fuel_pieces, electric_pieces, fuel_c0_idle, k, w, gear, t_dem, p_lo_w, p_hi_w, p_aux_w, max_iv,
                limits):
    """The s-independent part of one step from the node tables: the limits (``torque_limits`` with ``limits`` =
    ``pack_limits(w_idle, w_max, wm_max, engine x, y, machine min x, y, machine max x, y, vehicle_curves,
    zero_at_idle)``, the last the model's ``electric_zero_at_idle`` for ``prepare_step``), the pieces
    interpolated at w, then ``prepare_step``. Returns (fuel, elec, prep, iv, n_iv, ti_max, m_lo, m_hi, m_lo_raw,
    m_hi_raw, t_eng_raw)."""
    (w_idle, w_max, wm_max, engine_x, engine_y, mmin_x, mmin_y, mmax_x, mmax_y, vehicle_curves,
     zero_at_idle) = unpack_limits(limits)
    can_drive = gear > 0 and 0.0 < w and w <= w_max
    m_lo_raw, m_hi_raw, t_eng_raw, m_lo, m_hi, ti_max = torque_limits(
        k, w, can_drive, wm_max, w_idle, w_max, engine_x, engine_y, mmin_x, mmin_y, mmax_x, mmax_y, vehicle_curves)
    fuel = np.empty((fuel_pieces.shape[0], 3))
    elec = np.empty((electric_pieces.shape[0], 3))
    pieces_at_speed(nodes, fuel_pieces, w, fuel)
    pieces_at_speed(nodes, electric_pieces, w, elec)
    if not can_drive:
        for p in range(fuel.shape[0]):
            fuel[p, 0] = fuel_c0_idle[p]
    prep = np.empty(PREP_COLUMNS)
    iv = np.empty((max_iv, IV_COLUMNS))
    bps = np.empty(max_iv + 1)
    n_iv = prepare_step(k, w, gear, t_dem, fuel, elec, ti_max, m_lo, m_hi, p_lo_w, p_hi_w, p_aux_w, prep, iv, bps,
                        zero_at_idle)
    return fuel, elec, prep, iv, n_iv, ti_max, m_lo, m_hi, m_lo_raw, m_hi_raw, t_eng_raw


@_njit
def decide_one(nodes, fuel_pieces, electric_pieces, fuel_c0_idle, k, w, gear, t_dem, s, engine_onoff, p_lo_w,
               p_hi_w, p_aux_w, ocv_v, r_ohm, battery_losses, max_iv, limits):
    """(engine_on, T_i, T_e, T_brake, P_batt fit, machine min, machine max, engine max torque as the curves
    give them) of one step: ``prepare_one`` then ``decide_step`` (the same rule as the offline loops)."""
    fuel, elec, prep, iv, n_iv, ti_max, _, _, m_lo_raw, m_hi_raw, t_eng_raw = prepare_one(
        nodes, fuel_pieces, electric_pieces, fuel_c0_idle, k, w, gear, t_dem, p_lo_w, p_hi_w, p_aux_w, max_iv, limits)
    on, ti, te, tb, p = decide_step(k, t_dem, ti_max, fuel, elec, p_aux_w, ocv_v, r_ohm, prep, iv, n_iv, s,
                                    engine_onoff, battery_losses)
    return on, ti, te, tb, p, m_lo_raw, m_hi_raw, t_eng_raw


@_njit
def electric_power_fit(nodes, electric_pieces, w, te, zero_at_idle):
    """The model's P_e at machine torque te and shaft speed w (``electric_power_at`` of the pieces at w), W."""
    elec = np.empty((electric_pieces.shape[0], 3))
    pieces_at_speed(nodes, electric_pieces, w, elec)
    return electric_power_at(elec, te, zero_at_idle)


__all__ = ["IV_COLUMNS", "PREP_COLUMNS", "battery_torque_bounds", "best_engine_on_torque", "decide_one",
           "decide_step", "decide_steps_loop", "electric_power_at", "electric_power_fit", "eq27_hamiltonian",
           "eq28_machine_torque",
           "eq31_engine_off", "eq7_battery_current", "interp_curve", "larger_root", "machine_torque_window",
           "max_intervals", "prepare_one", "prepare_step", "prepare_steps_loop", "torque_limits"]
