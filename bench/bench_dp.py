"""DP timings, memory and SoE-grid convergence (prints a table; ``--json`` for machines).

    PYTHONPATH=. .venv/bin/python bench/bench_dp.py [--cold] [--grid] [--cycles nedc,artemis_rural] [--json]

* compile: numba JIT of the kernels. ``--cold`` measures it in a subprocess with an empty
  ``NUMBA_CACHE_DIR`` (a fresh machine); otherwise the cache load of this process is shown.
* backward / forward: wall time of the two passes, best of ``--repeat`` runs (the machine is shared).
* memory: the peak of numpy allocations during one solve (tracemalloc) and the process's peak RSS
  (which includes numba / LLVM themselves).
* ``--grid``: fuel at n_soe = 1000, 2000, 4000 and its relative change.
* setting: ``start`` (the vehicle's start model: with on/off the engine state is in the DP state,
  ``dp_engine.py``) and ``paper`` (``start: none``, the paper's setting); engine always on with the start
  model pays its one start.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hev_ems_ros.core.cycles import compute_demand, load_cycle
from hev_ems_ros.core.strategies import dp
from hev_ems_ros.core.vehicle import load_vehicle
from hev_ems_ros.core.vehicle.loader import builtin_vehicle_path

INSIGHT = builtin_vehicle_path("insight")  # the bundled copy


def cold_compile_s() -> float:
    code = ("import time; t = time.perf_counter(); from hev_ems_ros.core.strategies import dp; "
            "print(dp.warm_up() + 0 * (time.perf_counter() - t))")
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=str(ROOT))
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def vehicles() -> list:
    out = [load_vehicle()]
    if INSIGHT.is_file():
        out.insert(0, load_vehicle(INSIGHT))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", default="nedc", help="comma list of cycles (default: nedc)")
    ap.add_argument("--n-soe", type=int, default=dp.DEFAULT_N_SOE)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cold", action="store_true", help="measure the JIT compile on an empty numba cache")
    ap.add_argument("--grid", action="store_true", help="SoE grid convergence 1000/2000/4000")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    report: dict = {"n_soe": args.n_soe, "n_torque": dp.DEFAULT_N_TORQUE, "n_brake": dp.DEFAULT_N_BRAKE,
                    "cpu_count": os.cpu_count()}
    if args.cold:
        report["compile_cold_s"] = cold_compile_s()
    t0 = time.perf_counter()
    report["compile_cached_s"] = dp.warm_up()
    report["import_and_load_s"] = time.perf_counter() - t0
    runs = []
    for veh in vehicles():
        for name in args.cycles.split(","):
            demand = compute_demand(load_cycle(name), veh)
            variants = [("start", veh, True), ("paper", veh.without_start_cost(), True), ("start", veh, False)]
            for setting, v, onoff in variants:
                best = None
                for _ in range(args.repeat):
                    r = dp.solve_dp(v, demand, engine_onoff=onoff, n_soe=args.n_soe, progress=False)
                    if best is None or r.cpu_s < best.cpu_s:
                        best = r
                tracemalloc.start()
                dp.solve_dp(v, demand, engine_onoff=onoff, n_soe=args.n_soe, progress=False)
                peak = tracemalloc.get_traced_memory()[1]
                tracemalloc.stop()
                i = best.info
                runs.append({"vehicle": veh.name, "cycle": name, "setting": setting if v.start or onoff else "paper",
                             "engine_onoff": onoff, "engine_states": i.get("engine_states", 1),
                             "starts": i.get("dp_starts", None), "steps": demand.steps,
                             "controls_per_step": round(i["controls_per_step_mean"], 1),
                             "backward_s": i["backward_s"], "forward_s": i["forward_s"], "total_s": best.cpu_s,
                             "numpy_peak_mb": peak / 1e6, "fuel_g": i["fuel_g"],
                             "fuel_l_per_100km": i["fuel_l_per_100km"], "soe_final": i["soe_final"]})
    report["runs"] = runs
    report["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    if args.grid:
        grid = []
        for veh in vehicles():
            for name in args.cycles.split(","):
                demand = compute_demand(load_cycle(name), veh)
                for row in dp.grid_study(veh, demand, grids=(1000, 2000, 4000)):
                    grid.append({"vehicle": veh.name, "cycle": name, **row})
        report["grid"] = grid

    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    cold = f"{report['compile_cold_s']:.2f} s cold (empty cache), " if "compile_cold_s" in report else ""
    print(f"DP bench: n_soe {args.n_soe}, n_torque {report['n_torque']} (+ map knots), n_brake {report['n_brake']}, "
          f"{report['cpu_count']} cores")
    print(f"compile: {cold}{report['compile_cached_s']:.2f} s from the cache")
    print(f"{'vehicle':20s} {'cycle':14s} {'setting':7s} {'on/off':6s} {'eng.st':>6s} {'ctrl':>5s} {'backward':>9s} "
          f"{'forward':>8s} {'total':>7s} {'numpy MB':>8s} {'fuel g':>8s} {'L/100km':>8s} {'SoE end':>8s}")
    for r in runs:
        print(f"{r['vehicle']:20s} {r['cycle']:14s} {r['setting']:7s} {r['engine_onoff']!s:6s} {r['engine_states']:6d} "
              f"{r['controls_per_step']:5.1f} "
              f"{r['backward_s']:9.3f} {r['forward_s']:8.4f} {r['total_s']:7.3f} {r['numpy_peak_mb']:8.1f} "
              f"{r['fuel_g']:8.2f} {r['fuel_l_per_100km']:8.4f} {r['soe_final']:8.5f}")
    print(f"peak RSS of this process: {report['peak_rss_mb']:.0f} MB")
    if args.grid:
        print("SoE grid convergence (engine on/off):")
        for g in report["grid"]:
            ch = "" if g["change_pct"] is None else f"{g['change_pct']:+.4f} %"
            print(f"  {g['vehicle']:20s} {g['cycle']:22s} n_soe {g['n_soe']:5d} fuel {g['fuel_g']:9.4f} g "
                  f"SoE end {g['soe_final']:.6f} {ch}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
