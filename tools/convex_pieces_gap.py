"""K convex pieces per speed node: fit error and the offline analytical PMP's gap to DP, per K.

    .venv/bin/python tools/convex_pieces_gap.py [--vehicles default,PATH] [--cycles nedc,...]
        [--fits quadratic,two_branch,max3,max4] [--always-on] [--no-start-cost] [--dp-soe-points N] [--json]

For every vehicle: the convex model with each fit (one name for fuel and electric, or FUEL/ELECTRIC;
"quadratic" is K = 1, the paper's, "two_branch" K = 2, the default, "two_branch_offset" the two-branch fuel fit
with the offset electric fit (P_e(0) = 0 below the pieces), "maxK" K pieces, convex_model.py / piecewise_fit.py;
"per_speed" the candidate fit with the least decision regret on the true maps at each speed node, decision_fit.py)
and its fit errors (``fit_report``: max relative error, RMS in W, nodes and midpoints); for every cycle
the DP (engine on/off unless ``--always-on``, default grid or ``--dp-soe-points``) once, then the PMP of each model
scored on the ORIGINAL plant. All models of a cycle share ONE charge correction, s_ref = the on/off PMP factor of the
DEFAULT model (so that only the decisions differ between the columns; docs/PLANT.md, Scoring).
Gap = 100 (corrected PMP fuel - corrected DP fuel) / corrected DP fuel.

Default vehicles: the built-in one and ../shared/vehicles/vehicle_insight.yaml when present.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hev_ems_ros.core.convex_model import ALL_FITS, fit_convex_model, fit_pair, fit_report  # noqa: E402
from hev_ems_ros.core.cycles import bundled_cycle_names, compute_demand, load_cycle  # noqa: E402
from hev_ems_ros.core.decision_fit import per_speed_model  # noqa: E402
from hev_ems_ros.core.errors import UserError  # noqa: E402
from hev_ems_ros.core.evaluate import evaluate  # noqa: E402
from hev_ems_ros.core.offline import reference_factor  # noqa: E402
from hev_ems_ros.core.strategies.dp import solve_dp  # noqa: E402
from hev_ems_ros.core.strategies.pmp import solve_pmp  # noqa: E402
from hev_ems_ros.core.vehicle import load_vehicle  # noqa: E402

INSIGHT = ROOT / ".." / "shared" / "vehicles" / "vehicle_insight.yaml"
DEFAULT_FITS = ("quadratic", "two_branch", "max3", "max4")
PER_SPEED = "per_speed"  # pieces chosen per speed node by decision regret on the true maps (decision_fit.py)
TARGET_PCT = 0.5


def fit_errors(vehicle, fits) -> dict[str, dict]:
    out = {}
    for fit in fits:
        t0 = time.perf_counter()
        fuel, _, elec = fit.partition("/")
        if fit == PER_SPEED:
            model = per_speed_model(vehicle)[0]
        else:  # one name: ``fit_pair`` (an electric-only fit such as two_branch_offset goes with two_branch fuel)
            fuel, elec = (fuel, elec) if elec else fit_pair(fuel)
            model = fit_convex_model(vehicle, fuel_fit=fuel, electric_fit=elec)
        fit_s = time.perf_counter() - t0
        rep = fit_report(model, vehicle)
        out[fit] = {"model": model, "fit_s": fit_s, "pieces": [int(model.fuel_pieces.shape[0]),
                                                                  int(model.electric_pieces.shape[0])],
                    "fuel_max_rel_err": rep.fuel_max_rel_err_overall, "fuel_rms_w": rep.fuel_rms_w_overall,
                    "elec_max_rel_err": rep.elec_max_rel_err_overall, "elec_rms_w": rep.elec_rms_w_overall}
    return out


def gaps(vehicle, cycle: str, models: dict[str, dict], engine_onoff: bool, dp_soe_points: int | None = None,
         plant_soe: bool = False) -> dict:
    demand = compute_demand(load_cycle(cycle), vehicle)
    default = fit_convex_model(vehicle)
    s_ref = reference_factor(solve_pmp(vehicle, demand, engine_onoff=True, model=default))
    dp = solve_dp(vehicle, demand, engine_onoff=engine_onoff, **({"n_soe": dp_soe_points} if dp_soe_points else {}))
    dp_score = evaluate(vehicle, demand, dp.controls, 0.5, s_ref)[0]
    row = {"vehicle": vehicle.name, "cycle": cycle, "engine_onoff": engine_onoff, "s_ref": s_ref,
           "dp_fuel_corrected_g": dp_score.fuel_corrected_g, "dp_feasible": dp_score.feasible,
           "dp_soe_points": dp_soe_points, "pmp": {}}
    runs = [(fit, m, False) for fit, m in models.items()]
    if plant_soe:  # the same models, the PMP meeting the final SoE on the PLANT (no charge correction needed)
        runs += [(f"{fit}@plant", m, True) for fit, m in models.items()]
    for fit, m, on_plant in runs:
        try:
            res = solve_pmp(vehicle, demand, engine_onoff=engine_onoff, model=m["model"], plant_soe_target=on_plant)
        except UserError as exc:
            row["pmp"][fit] = {"error": str(exc)}
            continue
        sc = evaluate(vehicle, demand, res.controls, 0.5, s_ref)[0]
        row["pmp"][fit] = {"gap_pct": 100.0 * (sc.fuel_corrected_g - dp_score.fuel_corrected_g)
                           / dp_score.fuel_corrected_g, "fuel_corrected_g": sc.fuel_corrected_g,
                           "soe_final": sc.soe_final, "unmet_steps": sc.unmet_steps, "cpu_s": res.cpu_s,
                           "fuel_g": sc.fuel_g}
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", default=None, help="comma-separated vehicle names or YAML paths")
    ap.add_argument("--cycles", default=None, help="comma-separated cycles (default: every bundled cycle)")
    ap.add_argument("--fits", default=",".join(DEFAULT_FITS),
                    help=f"comma-separated, each FIT (fuel and electric) or FUEL/ELECTRIC, of {', '.join(ALL_FITS)}; "
                    f"or {PER_SPEED} (decision_fit.py)")
    ap.add_argument("--always-on", action="store_true", help="engine always on (default: on/off)")
    ap.add_argument("--no-start-cost", action="store_true",
                    help="the vehicles without engine start cost and min on/off times (the paper's setting)")
    ap.add_argument("--plant-soe", action="store_true",
                    help="also each fit's PMP meeting the final SoE on the plant (solve_pmp(plant_soe_target=True)), "
                    "as FIT@plant")
    ap.add_argument("--dp-soe-points", type=int, default=None, metavar="N",
                    help="DP SoE grid size (default: the DP's own; all fits of a cycle share the one DP)")
    ap.add_argument("--json", action="store_true", help="print JSON")
    ap.add_argument("--progress", action="store_true", help="one line per cycle on stderr (also with --json)")
    args = ap.parse_args(argv)
    try:
        fits = [f for f in args.fits.split(",") if f]
        bad = [f for f in fits if f != PER_SPEED and any(p not in ALL_FITS for p in f.split("/", 1))]
        if bad:
            raise UserError(f"--fits: unknown fit(s) {', '.join(bad)}; choose from {', '.join(ALL_FITS)}, {PER_SPEED}")
        if args.vehicles:
            vehicles = [load_vehicle(v) for v in args.vehicles.split(",") if v]
        else:
            vehicles = [load_vehicle()] + ([load_vehicle(INSIGHT)] if INSIGHT.is_file() else [])
        if args.no_start_cost:
            vehicles = [v.without_start_cost() for v in vehicles]
        cycles = [c for c in args.cycles.split(",") if c] if args.cycles else list(bundled_cycle_names())
        out = {"fits": fits, "engine_onoff": not args.always_on, "start_cost": not args.no_start_cost,
               "plant_soe": args.plant_soe, "target_pct": TARGET_PCT, "vehicles": []}
        for v in vehicles:
            models = fit_errors(v, fits)
            rows = []
            for c in cycles:
                rows.append(gaps(v, c, models, not args.always_on, args.dp_soe_points, args.plant_soe))
                if args.progress or not args.json:
                    r = rows[-1]
                    print(f"  {v.name} {c}: " + "  ".join(
                        f"{f} {p.get('gap_pct', float('nan')):+.2f}" for f, p in r["pmp"].items()), file=sys.stderr)
            out["vehicles"].append({
                "vehicle": v.name, "source": v.source,
                "fit": {f: {k: val for k, val in m.items() if k != "model"} for f, m in models.items()},
                "cycles": rows})
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(render(out))
    return 0


def render(out: dict) -> str:
    fits = out["fits"] + ([f"{f}@plant" for f in out["fits"]] if out.get("plant_soe") else [])
    lines = []
    for v in out["vehicles"]:
        lines.append(f"\n{v['vehicle']}: fit errors (max relative % / RMS W; nodes and midpoints)\n")
        lines.append("| fit | pieces fuel/elec | fuel max % | fuel RMS W | elec max % | elec RMS W | fit s |")
        lines.append("|---|---|---|---|---|---|---|")
        for f in out["fits"]:
            m = v["fit"][f]
            lines.append(f"| {f} | {m['pieces'][0]}/{m['pieces'][1]} | {100 * m['fuel_max_rel_err']:.2f} | "
                         f"{m['fuel_rms_w']:.0f} | {100 * m['elec_max_rel_err']:.2f} | {m['elec_rms_w']:.0f} | "
                         f"{m['fit_s']:.2f} |")
        mode = "on/off" if out["engine_onoff"] else "always on"
        lines.append(f"\n{v['vehicle']}: offline PMP gap to DP % ({mode}, charge-corrected, one s_ref per cycle)\n")
        lines.append("| cycle | " + " | ".join(fits) + " |")
        lines.append("|---|" + "---|" * len(fits))
        worst = {f: -1e9 for f in fits}
        for r in v["cycles"]:
            cells = []
            for f in fits:
                p = r["pmp"][f]
                if "error" in p:
                    cells.append("error")
                    continue
                worst[f] = max(worst[f], p["gap_pct"])
                cells.append(f"{p['gap_pct']:+.2f}" + (f" ({p['unmet_steps']} unmet)" if p["unmet_steps"] else ""))
            lines.append(f"| {r['cycle']} | " + " | ".join(cells) + " |")
        lines.append("| **worst** | " + " | ".join(f"{worst[f]:+.2f}" for f in fits) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
