"""Research tool: the stochastic-DP (SDP) engine on/off policy deciding starts, stops or both, in speed ranges.

The product has the stop decision above a speed (EMS parameter ``stop_policy: sdp``, ``stop_policy.py``). This
tool measures the other variants: the SDP deciding starts as well (which the product does not do), or stops in
other speed ranges, with the product's learning and tables (``stop_policy.learn``, ``StopPolicy``). docs/
ONLINE_EMS.md, "A stochastic-DP stop policy", gives the figures it measured.

    PYTHONPATH=. .venv/bin/python tools/sdp_onoff_study.py --vehicles honda_insight_2000 \
        --cycles nedc,wltc_class3b,udds --cache /tmp/refs.json [--variants both,starts,stops@50-] [--json]

Each variant's EMS runs ``rule: map`` with the start governor; where a variant says so, the SDP decides instead:
a start where the engine is off and free to start (the present step's Hamiltonian on + the start cost x
``--start-cost-mult`` + gamma x the expected value of the next state against the same for off), a stop as the
product's ``StopPolicy.keep_on``. The policy is learned with the governor deciding (``--start-cost-mult`` in its
value iteration as well, discount ``--gamma``).

It works by replacing, in this process only, ``StartGovernor.decide`` / ``decide_switch`` and wrapping
``OnlineEms.decide`` (to see the vehicle speed and acceleration): a measuring device, not a design.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hev_ems_ros.core import ems_family as fam  # noqa: E402
from hev_ems_ros.core.strategies import adaptive, stop_policy  # noqa: E402
from hev_ems_ros.core.strategies.pmp import OneStepDecision  # noqa: E402
from hev_ems_ros.core.strategies.start_governor import StartGovernor  # noqa: E402
from hev_ems_ros.core.strategies.stop_policy import StopPolicy, demand_bin  # noqa: E402

CFG: dict[str, Any] = {"active": False, "vmin_mps": 0.0, "vmax_mps": math.inf, "starts": True,
                       "stops": True, "c_mult": 1.0}
CTX: dict[str, Any] = {"v": 0.0, "a": 0.0, "pol": None}


# -- the hooks (this process only) --------------------------------------------------------------------------

_orig_decide = adaptive.OnlineEms.decide
_orig_gov_decide = StartGovernor.decide
_orig_decide_switch = StartGovernor.decide_switch


def _decide(self, step, dt_s, w, t, gear, soe, v=0.0, a=0.0):
    CTX["v"], CTX["a"] = float(v), float(a)
    return _orig_decide(self, step, dt_s, w, t, gear, soe, v, a)


def _free(self) -> bool:
    """The SDP decides this step (else the start governor): the engine's state says whether it is a start or a
    stop decision, ``CFG`` which of them the SDP makes and in which speed range."""
    if CTX["pol"] is None or not CFG["active"] or not CFG["vmin_mps"] < CTX["v"] <= CFG["vmax_mps"]:
        return False
    return bool(CFG["stops"] if self.engine_on else CFG["starts"])


def _decide_switch(self, h_on, h_off, off_ok, s, dt, braking=False, standstill=False, ev_max_nm=math.inf,
                   reserve_nm=0.0):
    if not _free(self):
        return _orig_decide_switch(self, h_on, h_off, off_ok, s, dt, braking, standstill, ev_max_nm, reserve_nm)
    return _policy_switch(self, CTX["pol"], demand_bin(CTX["v"], CTX["a"]), h_on, h_off, off_ok, s, dt)


def _gov_decide(self, w, t, gear, s, window, dt):
    d = _orig_gov_decide(self, w, t, gear, s, window, dt)
    if t > 0.0 and w > 0.0 and gear > 0 or not _free(self):  # traction steps: through _map_switch
        return d
    on = _policy_switch(self, CTX["pol"], demand_bin(CTX["v"], CTX["a"]), self.idle_fuel_w(w), 0.0, True, s, dt)
    if on == d.engine_on:
        return d
    return OneStepDecision(on, 0.0, d.motor_torque_nm, d.brake_torque_nm, d.battery_power_fit_w,
                           d.machine_min_torque_nm, d.machine_max_torque_nm, d.engine_max_torque_nm)


adaptive.OnlineEms.decide = _decide  # type: ignore[method-assign]
StartGovernor.decide = _gov_decide  # type: ignore[method-assign]
StartGovernor.decide_switch = _decide_switch  # type: ignore[method-assign]


def _policy_switch(gov: StartGovernor, pol: StopPolicy, x: int, h_on: float, h_off: float, off_ok: bool, s: float,
                   dt: float) -> bool:
    """Starts and stops by the SDP (the product, ``stop_policy.StopPolicy.keep_on``, makes stops only)."""
    was_on = gov.engine_on
    run_s = gov.run_s
    m_on, m_off = pol.min_on_steps, pol.min_off_steps
    run = m_off if not math.isfinite(run_s) else min(int(round(run_s / dt)), m_on if was_on else m_off)
    if (was_on and run < m_on) or not off_ok:
        want = True
    elif not was_on and run < m_off:
        want = False
    else:
        g = pol.gamma
        if was_on:
            q_on = h_on * dt + g * pol.value(s, x, pol.engine_state(True, min(run + 1, m_on)))
            q_off = h_off * dt + g * pol.value(s, x, pol.engine_state(False, 1))
        else:
            q_on = (h_on * dt + CFG["c_mult"] * gov.start_cost_j(s)
                    + g * pol.value(s, x, pol.engine_state(True, 1)))
            q_off = h_off * dt + g * pol.value(s, x, pol.engine_state(False, min(run + 1, m_off)))
        want = q_on < q_off
    gov.override(want, dt)
    return want


# -- learning ---------------------------------------------------------------------------------------------


def build_policy(vehicle, params: dict, gamma: float, c_mult: float, feasibility: str = "binary") -> StopPolicy:
    """The product's learning (``stop_policy.learn``: the EMS with the start governor on the learning trips), for
    every engine state decision of the variants."""
    CTX["pol"] = None
    return stop_policy.learn(adaptive.OnlineEms(vehicle, params=dict(params)), c_mult, 0.0, gamma, feasibility)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicles", required=True, help="comma list of family vehicle names (ems_family)")
    ap.add_argument("--cycles", default=",".join(fam.TUNING_CYCLES))
    ap.add_argument("--cache", type=Path, default=None, help="DP reference cache (ems_family.ReferenceCache)")
    ap.add_argument("--gamma", type=float, default=0.98)
    ap.add_argument("--start-cost-mult", type=float, default=1.0)
    ap.add_argument("--feasibility", choices=stop_policy.FEASIBILITY, default="binary",
                    help="where the policy's model lets the engine be off (stop_policy.solve)")
    ap.add_argument("--variants", default="both",
                    help="comma list of what the SDP decides, each starts|stops|both with an optional @SPEED (km/h:"
                         " the SDP only at or below it), @LOW-HIGH (above LOW and at or below HIGH) or @LOW- (above"
                         " LOW); the start governor decides the rest. Default: both")
    ap.add_argument("--own-s0", action="store_true",
                    help="give each SDP variant's EMS the charge-sustaining s of its own twin on the synthetic trips "
                         "(adaptive.governed_sensitivity with the SDP deciding) as s0, instead of the derived s0")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    params = {"rule": "map"}
    CFG["c_mult"] = args.start_cost_mult
    variants = []
    for item in args.variants.split(","):
        what, _, speed = item.partition("@")
        try:
            lo, _, hi = speed.partition("-") if "-" in speed else ("", "", speed)
            vmin = float(lo) / 3.6 if lo else -1.0  # -1: standstill included
            vmax = float(hi) / 3.6 if hi else math.inf
        except ValueError:
            vmin = vmax = math.nan
        if what not in ("starts", "stops", "both") or not vmax > max(vmin, 0.0):
            ap.error(f"--variants: {item!r}: starts, stops or both, with an optional @SPEED, @LOW-HIGH or @LOW- in"
                     " km/h (0 <= LOW < HIGH)")
        variants.append((item, what != "stops", what != "starts", vmin, vmax))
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
        pol = build_policy(veh, params, args.gamma, args.start_cost_mult, args.feasibility)
        if not args.json:
            print(f"# {name}: policy built in {time.perf_counter() - t0:.1f} s", flush=True)
        for c in args.cycles.split(","):
            CTX["pol"], CFG["active"] = None, False
            r0 = fam.row(veh, c, params, cache)
            rows["governor"].append(r0)
            line = (f"{name:20s} {c:22s} governor {r0['gap_pct']:6.2f} % SoE {r0['soe_final']:.3f} starts "
                    f"{r0['starts']}/{r0['dp_starts']} {','.join(r0['missed'])}")
            for label, starts, stops, vmin, vmax in variants:
                CTX["pol"], CFG["active"] = pol, True
                CFG["starts"], CFG["stops"], CFG["vmin_mps"], CFG["vmax_mps"] = starts, stops, vmin, vmax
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
