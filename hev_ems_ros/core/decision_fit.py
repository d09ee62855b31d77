"""A per-speed choice of the convex model's pieces by DECISION quality on the true maps ("per_speed" fit).

Least squares on the maps does not track the quality of the decisions taken on the fit
(docs/CONVEX_MODEL_GAP.md): a fit with the smaller error can give the worse splits. Here every speed
node takes, among candidate fits (fuel x electric: ``CANDIDATES``), the one whose DECISIONS cost the
least on the TRUE maps:

- at node speed w, demands T_dem = f (T_i,max(w) + k T_e,max(k w)) for f in ``DEMAND_FRACTIONS`` (gear 1:
  coupled, or slipping below idle) and equivalence factors ``S_VALUES`` (W of fuel per W of battery
  power; the range of the charge-sustaining s of parallel hybrids, 1 / (engine x electric path
  efficiency), not taken from any cycle);
- the candidate model's PMP decision (``pmp_decide``, engine on/off, the frozen battery's window) is
  scored by the Hamiltonian of the TRUE maps, H = H_f m_f(w, T_i) + s (P_e(k w, T_e) + P_aux) (0 fuel
  with the engine off), against the true maps' own minimum over a dense grid of T_e in the same limits
  (engine off included);
- regret of a node = mean over the samples of H(decision) - H(best); the node takes the candidate with
  the least regret (the default fit, two branches, on ties and where the engine cannot couple).

Pieces: the chosen candidate's at each node, padded to the largest count by repeating its last piece
(the max is unchanged); coefficients interpolate linearly in speed between nodes, as for every fit.
The result is a ``ConvexModel`` with ``fuel_fit = electric_fit = "per_speed"`` and ``info`` in
``per_speed_choice``: the candidate index per node.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .vehicle.model import Vehicle

CANDIDATES = tuple((f, e) for f in ("quadratic", "two_branch", "max3", "max4") for e in ("quadratic", "two_branch",
                                                                                          "max3"))
DEFAULT_CANDIDATE = ("two_branch", "two_branch")
DEMAND_FRACTIONS = tuple(np.linspace(0.02, 0.9, 23))
S_VALUES = (2.0, 2.5, 3.0, 3.5)
GRID_POINTS = 301


def _true_h(vehicle: Vehicle, w, t_dem, on, ti, te, s, p_aux):
    eng, mach = vehicle.engine, vehicle.machine
    w_eng = np.clip(w, eng.idle_speed_radps, eng.max_speed_radps)
    fuel = np.where(on, eng.fuel_lhv_j_per_g * eng.fuel_rate_gps(w_eng, np.maximum(ti, 0.0)), 0.0)
    return fuel + s * (mach.electric_power_w(mach.speed_ratio_to_engine * w, te) + p_aux)


def _best_true_h(vehicle: Vehicle, model, w, t_dem, s):
    """Min over a dense T_e grid (engine on) and the engine-off point of the true-map H, in the limits
    the rule sees (machine, engine, the frozen battery window on the TRUE P_e)."""
    from .strategies.pmp import battery_power_limits_w

    eng, mach = vehicle.engine, vehicle.machine
    k = mach.speed_ratio_to_engine
    w_e = k * w
    m_lo, m_hi = np.minimum(mach.min_torque_nm(w_e), 0.0), np.maximum(mach.max_torque_nm(w_e), 0.0)
    w_eng = np.clip(w, eng.idle_speed_radps, eng.max_speed_radps)
    ti_max = np.maximum(eng.max_torque_nm(w_eng), 0.0)
    lo = np.maximum(m_lo, (t_dem - ti_max) / k)
    hi = np.minimum(m_hi, t_dem / k)
    frac = np.linspace(0.0, 1.0, GRID_POINTS)
    te = lo[:, None] + (hi - lo)[:, None] * frac[None, :]
    te = np.concatenate([te, np.zeros((te.shape[0], 1))], axis=1)  # the engine-only point
    ti = t_dem[:, None] - k * te
    p_lo, p_hi = battery_power_limits_w(model)
    pa = model.accessory_power_w
    p = mach.electric_power_w(w_e[:, None], te) + pa
    ok = (ti >= -1e-9) & (ti <= ti_max[:, None] + 1e-9) & (te >= m_lo[:, None] - 1e-9) & (te <= m_hi[:, None] + 1e-9) \
        & (p >= p_lo) & (p <= p_hi)
    h_on = eng.fuel_lhv_j_per_g * eng.fuel_rate_gps(w_eng[:, None], np.maximum(ti, 0.0)) + s * p
    best = np.min(np.where(ok, h_on, np.inf), axis=1)
    te_off = t_dem / k
    p_off = mach.electric_power_w(w_e, te_off) + pa
    off_ok = (te_off <= m_hi) & (p_off <= p_hi) & (p_off >= p_lo)
    return np.minimum(best, np.where(off_ok, s * p_off, np.inf))


def node_regret(vehicle: Vehicle, model, nodes_w: np.ndarray) -> np.ndarray:
    """Mean true-map Hamiltonian regret (W) of ``model``'s decisions at each speed of ``nodes_w``."""
    from .strategies.pmp import pmp_decide

    eng, mach = vehicle.engine, vehicle.machine
    k = mach.speed_ratio_to_engine
    w_eng = np.clip(nodes_w, eng.idle_speed_radps, eng.max_speed_radps)
    t_top = np.maximum(eng.max_torque_nm(w_eng), 0.0) + k * np.maximum(mach.max_torque_nm(k * nodes_w), 0.0)
    frac = np.asarray(DEMAND_FRACTIONS)
    w = np.repeat(nodes_w, frac.size)
    t = (t_top[:, None] * frac[None, :]).ravel()
    gear = np.ones(w.size, dtype=int)
    regret = np.zeros(nodes_w.size)
    for s in S_VALUES:
        on, ti, te, _ = pmp_decide(model, w, t, gear, s, engine_onoff=True, vehicle=vehicle)
        h = _true_h(vehicle, w, t, on, ti, te, s, model.accessory_power_w)
        best = _best_true_h(vehicle, model, w, t, s)
        r = np.where(np.isfinite(best) & np.isfinite(h), np.maximum(h - best, 0.0), 0.0)
        regret += r.reshape(nodes_w.size, frac.size).mean(axis=1)
    return regret / len(S_VALUES)


def per_speed_model(vehicle: Vehicle, soe_ref: float = 0.5, n_speeds: int = 100, n_torques: int = 50):
    """The convex model whose pieces are chosen per speed node by decision regret (module docstring)."""
    from .convex_model import fit_convex_model

    models = [fit_convex_model(vehicle, soe_ref, n_speeds, n_torques, fuel_fit=f, electric_fit=e)
              for f, e in CANDIDATES]
    base = models[CANDIDATES.index(DEFAULT_CANDIDATE)]
    w = base.speeds_radps
    can = (w >= base.engine_idle_speed_radps) & (w <= base.engine_max_speed_radps) & (w > 0.0)
    regret = np.array([node_regret(vehicle, m, w) for m in models])  # (candidates, nodes)
    d = CANDIDATES.index(DEFAULT_CANDIDATE)
    choice = np.where(can, np.argmin(regret, axis=0), d)
    # ties (to 1e-9 relative) keep the default
    choice = np.where(regret[d] <= regret[choice, np.arange(w.size)] * (1.0 + 1e-9), d, choice)
    n_f = max(m.fuel_pieces.shape[0] for m in models)
    n_e = max(m.electric_pieces.shape[0] for m in models)
    fp = np.empty((n_f, w.size, 3))
    ep = np.empty((n_e, w.size, 3))
    for j in range(w.size):
        m = models[int(choice[j])]
        f, e = m.fuel_pieces[:, j], m.electric_pieces[:, j]
        fp[:, j] = np.concatenate([f, np.repeat(f[-1:], n_f - f.shape[0], axis=0)])
        ep[:, j] = np.concatenate([e, np.repeat(e[-1:], n_e - e.shape[0], axis=0)])
    model = replace(base, fuel_pieces=np.ascontiguousarray(fp), electric_pieces=np.ascontiguousarray(ep),
                    fuel_fit="per_speed", electric_fit="per_speed")
    return model, {"candidates": [list(c) for c in CANDIDATES], "choice": [int(c) for c in choice],
                   "regret_w": regret[choice, np.arange(w.size)].tolist(), "default_regret_w": regret[d].tolist()}


__all__ = ["CANDIDATES", "node_regret", "per_speed_model"]
