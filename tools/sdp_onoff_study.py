"""Research prototype, NOT the product: a stochastic-DP (SDP) engine on/off policy for the online EMS.

docs/ONLINE_EMS.md, "A stochastic-DP on/off policy (measured 25 Dec 2026, third session, not adopted)",
gives the method and the figures this script measured. It is kept so that the study can be repeated and
carried on; nothing in the package uses it.

    PYTHONPATH=. .venv/bin/python tools/sdp_onoff_study.py --vehicles honda_insight_2000 \
        --cycles nedc,wltc_class3b,udds --cache /tmp/refs.json [--variants both,starts,stops@50] [--json]

How it works (``rule: map`` only):
- **Demand model**: a Markov chain over (vehicle speed, acceleration) bins, counted from NEDC, WLTC 3b (issue
  11's tuning cycles) and seeded random micro-trip cycles (``random_cycles``, seeds 1..8; the report uses
  101-104). The same chain for every vehicle.
- **Costs**: the EMS with its defaults is run on those trips; at every step the map rule's engine-on split at
  each of ten s nodes (s0 x 0.6 .. 1.8) and the pure-electric split are recorded (fuel power and battery
  chemical power), averaged per bin. Braking and standstill: the engine on costs its idle fuel. Known flaw
  (``build_policy``): the recording also takes in the synthetic-trip twins that each EMS runs when it is built,
  97 % of the rows, all in the zero-acceleration bins.
- **Value iteration** (discount ``--gamma``) over (bin, engine state with the time since the last switch up
  to the min times), start cost C = ``--start-cost-mult`` x (H_f fuel_g + s electric_energy_j), one value
  function per s node.
- **Online**: where the min times leave the choice free, the engine state minimises the present step's own
  Hamiltonian (the EMS's, at its adapted s) + the start cost + gamma x the expected value of the next state
  (interpolated between s nodes). The SoE loop, the map split and everything else are the EMS's own.

It works by replacing, in this process only, ``StartGovernor.decide`` / ``decide_switch`` and wrapping
``OnlineEms.decide`` / ``_map_switch`` (to see the vehicle speed and the map rule's candidates). That is a
measuring device, not a design: a product version would be a policy object behind ``start_governor.switch``.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hev_ems_ros.core import ems_family as fam  # noqa: E402
from hev_ems_ros.core.cycles import compute_demand, load_cycle  # noqa: E402
from hev_ems_ros.core.online_eval import simulate_online  # noqa: E402
from hev_ems_ros.core.random_cycles import random_cycle  # noqa: E402
from hev_ems_ros.core.strategies import adaptive  # noqa: E402
from hev_ems_ros.core.strategies.pmp import OneStepDecision  # noqa: E402
from hev_ems_ros.core.strategies.start_governor import ST_ACC_J, ST_ON, ST_RUN_S, ST_STARTS, StartGovernor  # noqa: E402

V_EDGES = np.array([0.1] + [x / 3.6 for x in range(5, 145, 5)])  # m/s; bin 0: standstill
A_EDGES = np.array([-1.25, -0.75, -0.35, -0.1, 0.1, 0.35, 0.75, 1.25])  # m/s^2
NA = A_EDGES.size + 1
NX = (V_EDGES.size + 1) * NA
S_REL = np.array([0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.35, 1.5, 1.8])  # s nodes, relative to the EMS's s0
LEARN_SEEDS = tuple(range(1, 9))

CFG: dict[str, Any] = {"gamma": 0.98, "active": False, "vmax_mps": math.inf, "starts": True, "stops": True}
CTX: dict[str, Any] = {"v": 0.0, "a": 0.0, "rec": None, "pol": None}


def xbin(v: float, a: float) -> int:
    return int(np.searchsorted(V_EDGES, v, side="right")) * NA + int(np.searchsorted(A_EDGES, a, side="right"))


# -- the hooks (this process only) --------------------------------------------------------------------------

_orig_decide = adaptive.OnlineEms.decide
_orig_map_switch = adaptive.OnlineEms._map_switch
_orig_gov_decide = StartGovernor.decide
_orig_decide_switch = StartGovernor.decide_switch


def _decide(self, step, dt_s, w, t, gear, soe, v=0.0, a=0.0):
    CTX["v"], CTX["a"] = float(v), float(a)
    return _orig_decide(self, step, dt_s, w, t, gear, soe, v, a)


def _map_switch(self, governor, d, w, t, gear, s, window, dt_s, soe, on):
    lhv = self._lhv
    fs, ps = [], []
    if CTX["rec"] is not None:  # the engine-on split at every s node
        for sj in self.s0 * S_REL:
            oj = self.map_rule.step(w, t, gear, dt_s, soe, sj, False)
            if not math.isfinite(oj.hamiltonian_g):
                oj = on
                sj = s
            fs.append(oj.fuel_g * lhv / dt_s)
            ps.append((oj.hamiltonian_g - oj.fuel_g) * lhv / dt_s / sj)
    CTX["FS"], CTX["PS"] = fs, ps
    return _orig_map_switch(self, governor, d, w, t, gear, s, window, dt_s, soe, on)


def _free(self) -> bool:
    """The SDP decides this step (else the start governor): the engine's state says whether it is a start or a
    stop decision, ``CFG`` which of them the SDP makes and up to which speed."""
    if CTX["pol"] is None or not CFG["active"] or CTX["v"] > CFG["vmax_mps"]:
        return False
    return bool(CFG["stops"] if self.engine_on else CFG["starts"])


def _decide_switch(self, h_on, h_off, off_ok, s, dt, braking=False, standstill=False, ev_max_nm=math.inf,
                   reserve_nm=0.0):
    x = xbin(CTX["v"], CTX["a"])
    if CTX["rec"] is not None:
        p_off = h_off / s if off_ok else math.nan
        CTX["rec"].append((x, p_off, float(off_ok), *CTX["FS"], *CTX["PS"]))
    if not _free(self):
        return _orig_decide_switch(self, h_on, h_off, off_ok, s, dt, braking, standstill, ev_max_nm, reserve_nm)
    return _policy_switch(self, CTX["pol"], x, h_on, h_off, off_ok, s, dt)


def _gov_decide(self, w, t, gear, s, window, dt):
    d = _orig_gov_decide(self, w, t, gear, s, window, dt)
    if t > 0.0 and w > 0.0 and gear > 0:  # traction steps: through _map_switch, or the analytical fallback
        return d
    x = xbin(CTX["v"], CTX["a"])
    f_idle = float(self.vehicle.engine.fuel_rate_gps(max(w, self.vehicle.engine.idle_speed_radps), 0.0)) * self.lhv
    if CTX["rec"] is not None:
        CTX["rec"].append((x, 0.0, 1.0, *([f_idle] * S_REL.size), *([0.0] * S_REL.size)))
    if not _free(self):
        return d
    on = _policy_switch(self, CTX["pol"], x, f_idle, 0.0, True, s, dt)
    if on == d.engine_on:
        return d
    return OneStepDecision(on, 0.0, d.motor_torque_nm, d.brake_torque_nm, d.battery_power_fit_w,
                           d.machine_min_torque_nm, d.machine_max_torque_nm, d.engine_max_torque_nm)


adaptive.OnlineEms.decide = _decide  # type: ignore[method-assign]
adaptive.OnlineEms._map_switch = _map_switch  # type: ignore[method-assign]
StartGovernor.decide = _gov_decide  # type: ignore[method-assign]
StartGovernor.decide_switch = _decide_switch  # type: ignore[method-assign]


def _e_index(pol: dict, on: bool, run: int) -> int:
    """Engine-state index: off runs 1..m_off -> 0..m_off-1, on runs 1..m_on -> m_off..m_off+m_on-1."""
    return (pol["m_off"] + run - 1) if on else (run - 1)


def _expected_values(pol: dict, s: float) -> np.ndarray:
    nodes = pol["s_nodes"]
    i = int(np.clip(np.searchsorted(nodes, s) - 1, 0, nodes.size - 2))
    f = float(np.clip((s - nodes[i]) / (nodes[i + 1] - nodes[i]), 0.0, 1.0))
    return (1 - f) * pol["EV"][i] + f * pol["EV"][i + 1]


def _policy_switch(gov: StartGovernor, pol: dict, x: int, h_on: float, h_off: float, off_ok: bool, s: float,
                   dt: float) -> bool:
    st, out = gov._state, gov._out
    out[:] = st
    was_on = st[ST_ON] != 0.0
    run_s = st[ST_RUN_S]
    m_on, m_off = pol["m_on"], pol["m_off"]
    run = m_off if not math.isfinite(run_s) else min(int(round(run_s / dt)), m_on if was_on else m_off)
    if (was_on and run < m_on) or not off_ok:
        want = True
    elif not was_on and run < m_off:
        want = False
    else:
        ev = _expected_values(pol, s)
        g = CFG["gamma"]
        if was_on:
            q_on = h_on * dt + g * ev[x, _e_index(pol, True, min(run + 1, m_on))]
            q_off = h_off * dt + g * ev[x, _e_index(pol, False, 1)]
        else:
            q_on = h_on * dt + pol["c_mult"] * gov.start_cost_j(s) + g * ev[x, _e_index(pol, True, 1)]
            q_off = h_off * dt + g * ev[x, _e_index(pol, False, min(run + 1, m_off))]
        want = q_on < q_off
    if want != was_on:
        if want:
            out[ST_STARTS] += 1.0
        out[ST_ON] = 1.0 if want else 0.0
        run_s = 0.0
    out[ST_RUN_S] = (run_s if math.isfinite(run_s) else 1e9) + dt
    out[ST_ACC_J] = 0.0
    return want


# -- learning ---------------------------------------------------------------------------------------------


def learning_demands(vehicle) -> list:
    cycles = [load_cycle("nedc"), load_cycle("wltc_class3b")] + [random_cycle(s) for s in LEARN_SEEDS]
    return [compute_demand(c, vehicle) for c in cycles]


def transition_counts(demands: list) -> np.ndarray:
    cnt = np.zeros((NX, NX))
    for d in demands:
        xs = np.array([xbin(v, a) for v, a in zip(np.asarray(d.speed_mps), np.asarray(d.accel_mps2))])
        np.add.at(cnt, (xs[:-1], xs[1:]), 1.0)
    return cnt


def build_policy(vehicle, demands: list, params: dict, gamma: float, c_mult: float, dt: float = 1.0) -> dict:
    CTX["pol"] = None
    s0 = adaptive.OnlineEms(vehicle, params=dict(params)).s0  # (this one's tuning runs are not recorded)
    rec: list = []
    CTX["rec"] = rec
    for d in demands:
        # KNOWN FLAW, kept so that the figures in docs/ONLINE_EMS.md reproduce: each EMS built here runs its own
        # governed_sensitivity twin (about 48000 steps of the synthetic trips, vehicle speed only, so all in the
        # zero-acceleration bins) while recording, so 97 % of the cost rows are the twin's (family_11_5: 482080
        # of 495628). Building one EMS before recording and reusing it (simulate_online resets it) records the
        # trips alone; that changes the policy and has not been measured.
        simulate_online(vehicle, d, adaptive.OnlineEms(vehicle, params=dict(params)), 0.5)
    CTX["rec"] = None
    r = np.array(rec)
    ns = S_REL.size
    xb = r[:, 0].astype(int)
    n = np.bincount(xb, minlength=NX).astype(float)
    fs = np.stack([np.bincount(xb, r[:, 3 + j], NX) for j in range(ns)], 1) / np.maximum(n, 1)[:, None]
    ps = np.stack([np.bincount(xb, r[:, 3 + ns + j], NX) for j in range(ns)], 1) / np.maximum(n, 1)[:, None]
    ok = r[:, 2] > 0
    n_ok = np.bincount(xb[ok], minlength=NX).astype(float)
    p_off = np.bincount(xb[ok], np.nan_to_num(r[ok, 1]), NX) / np.maximum(n_ok, 1)
    off_frac = n_ok / np.maximum(n, 1)
    for xi in np.flatnonzero(n == 0):  # empty bins: the nearest bin by speed with data, same acceleration bin
        iv, ia = divmod(int(xi), NA)
        cands = [jv * NA + ia for dv in range(1, NX // NA) for jv in (iv - dv, iv + dv)
                 if 0 <= jv < NX // NA and n[jv * NA + ia] > 0]
        best = cands[0] if cands else int(np.argmax(n))
        fs[xi], ps[xi], p_off[xi], off_frac[xi] = fs[best], ps[best], p_off[best], off_frac[best]
    off_allowed = off_frac >= 0.5
    cnt = transition_counts(demands)
    for xi in np.flatnonzero(cnt.sum(1) == 0):
        cnt[xi, xi] = 1.0
    trans = cnt / cnt.sum(1, keepdims=True)
    start = vehicle.engine.start
    m_on, m_off = int(round(start.min_on_s / dt)), int(round(start.min_off_s / dt))
    ne = m_off + m_on
    evs = []
    for jn, s in enumerate(s0 * S_REL):
        c_on = (fs[:, jn] + s * ps[:, jn]) * dt
        c_off = np.where(off_allowed, s * p_off * dt, np.inf)
        cost = c_mult * (start.fuel_g * vehicle.engine.fuel_lhv_j_per_g + s * start.electric_energy_j)
        val = np.zeros((NX, ne))
        for _ in range(2000):
            ev = trans @ val
            new = np.empty_like(val)
            for e in range(ne):
                if e >= m_off:  # on, run e - m_off + 1
                    run = e - m_off + 1
                    stay = c_on + gamma * ev[:, m_off + min(run + 1, m_on) - 1]
                    stop = np.minimum(stay, c_off + gamma * ev[:, 0])
                    new[:, e] = stay if run < m_on else np.where(off_allowed, stop, stay)
                else:  # off, run e + 1
                    run = e + 1
                    stay = c_off + gamma * ev[:, min(run + 1, m_off) - 1]
                    go = c_on + cost + gamma * ev[:, m_off]
                    new[:, e] = np.where(off_allowed, stay, go) if run < m_off else np.minimum(stay, go)
            new -= new.min()
            delta = float(np.max(np.abs(new - val)))
            val = new
            if delta < 1e-3:
                break
        evs.append(trans @ val)
    return {"c_mult": c_mult, "m_on": m_on, "m_off": m_off, "s_nodes": s0 * S_REL, "EV": np.array(evs)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicles", required=True, help="comma list of family vehicle names (ems_family)")
    ap.add_argument("--cycles", default=",".join(fam.TUNING_CYCLES))
    ap.add_argument("--cache", type=Path, default=None, help="DP reference cache (ems_family.ReferenceCache)")
    ap.add_argument("--gamma", type=float, default=0.98)
    ap.add_argument("--start-cost-mult", type=float, default=1.0)
    ap.add_argument("--variants", default="both",
                    help="comma list of what the SDP decides, each starts|stops|both with an optional @SPEED (km/h:"
                         " the SDP only at or below it, the start governor above); the start governor decides the"
                         " rest. Default: both")
    ap.add_argument("--own-s0", action="store_true",
                    help="give each SDP variant's EMS the charge-sustaining s of its own twin on the synthetic trips "
                         "(adaptive.governed_sensitivity with the SDP deciding) as s0, instead of the derived s0")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    params = {"rule": "map"}
    CFG["gamma"] = args.gamma
    variants = []
    for item in args.variants.split(","):
        what, _, speed = item.partition("@")
        try:
            vmax = float(speed) / 3.6 if speed else math.inf
        except ValueError:
            vmax = math.nan
        if what not in ("starts", "stops", "both") or not vmax > 0.0:
            ap.error(f"--variants: {item!r}: starts, stops or both, with an optional @SPEED in km/h (> 0)")
        variants.append((item, what != "stops", what != "starts", vmax))
    cache = fam.ReferenceCache(args.cache)
    by_name = {v.name: v for v in fam.training_vehicles() + fam.test_vehicles()}
    unknown = [n for n in args.vehicles.split(",") if n not in by_name]
    if unknown:
        ap.error(f"--vehicles: unknown {', '.join(unknown)}; the family has {', '.join(by_name)}")
    rows: dict[str, list] = {"governor": [], **{v[0]: [] for v in variants}}
    own_s0: dict[tuple[str, str], float] = {}
    for name in args.vehicles.split(","):
        veh = by_name[name]
        t0 = time.perf_counter()
        pol = build_policy(veh, learning_demands(veh), params, args.gamma, args.start_cost_mult)
        if not args.json:
            print(f"# {name}: policy built in {time.perf_counter() - t0:.1f} s", flush=True)
        for c in args.cycles.split(","):
            CTX["pol"], CFG["active"] = None, False
            r0 = fam.row(veh, c, params, cache)
            rows["governor"].append(r0)
            line = (f"{name:20s} {c:22s} governor {r0['gap_pct']:6.2f} % SoE {r0['soe_final']:.3f} starts "
                    f"{r0['starts']}/{r0['dp_starts']} {','.join(r0['missed'])}")
            for label, starts, stops, vmax in variants:
                CTX["pol"], CFG["active"] = pol, True
                CFG["starts"], CFG["stops"], CFG["vmax_mps"] = starts, stops, vmax
                p1 = dict(params)
                if args.own_s0:
                    key = (name, label)
                    if key not in own_s0:
                        own_s0[key] = adaptive.governed_sensitivity(adaptive.OnlineEms(veh, params=p1), p1)[0]
                    p1["s0"] = own_s0[key]
                r1 = fam.row(veh, c, p1, cache)
                r1["s0_used"] = p1.get("s0", r1.get("s0"))
                CTX["pol"], CFG["active"] = None, False
                rows[label].append(r1)
                line += (f" | {label} {r1['gap_pct']:6.2f} % SoE {r1['soe_final']:.3f} starts {r1['starts']} "
                         f"{','.join(r1['missed'])}")
            if not args.json:
                print(line, flush=True)
    scores = {k: fam.score(v) for k, v in rows.items()}
    if args.json:
        print(json.dumps({"rows": rows, "scores": scores}, indent=1))
    else:
        for k, sc in scores.items():
            print(k, sc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
