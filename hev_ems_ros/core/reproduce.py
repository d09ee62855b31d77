"""``hev-ems reproduce``: the paper's tables and figures on our vehicles, written to docs/RESULTS.md.

Table 1 (engine always on: CVX, DP, PMP_CO) and Table 2 (engine on/off: PMP/CVX, DP, PMP_CO) for
NEDC and the ARTEMIS urban, rural and motorway (130) cycles, on the built-in vehicle and on the
Insight data; then the optimality check on every bundled cycle (gap to DP of PMP and convex,
charge-corrected, on the original plant), the DP grid convergence, and figures: SoE trajectories of
DP, convex and PMP on ARTEMIS motorway (the paper's Fig. 6 and 7) and final SoE against a constant
equivalence factor (Fig. 5).

All of that is the paper's setting: engine starts free, no min on/off times (each vehicle with
``start: none``, the same as ``--no-start-cost``), so it reproduces the results from before start
models existed. Then the realistic table: the same optimum with the vehicle's start model (start fuel
and cranking energy charged, min on/off times kept: docs/PLANT.md, Engine starts), with the engine
starts per cycle, and the online EMS against that start-aware DP.
"""
from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import numpy as np

from .convex_model import fit_named
from .cycles import bundled_cycle_names, compute_demand, load_cycle
from .errors import UserError
from .offline import OPTIMALITY_TOLERANCE_PCT, OfflineRun, solve_offline
from .vehicle import load_vehicle

PAPER_CYCLES = ("nedc", "artemis_urban", "artemis_rural", "artemis_motorway_130")
LABELS = {True: {"cvx": "PMP/CVX", "dp": "DP", "pmp": "PMP_CO", "ecms": "ECMS (maps)"},
          False: {"cvx": "CVX", "dp": "DP", "pmp": "PMP_CO", "ecms": "ECMS (maps)"}}
DEFAULT_VEHICLES = ("default", "insight")
GAP_TARGET_PCT = 0.5


def _vehicle_label(vehicle) -> str:
    return vehicle.name


def _table(runs: dict[tuple[str, bool], OfflineRun], cycles, onoff: bool) -> list[str]:
    lines = ["| cycle | strategy | CPU s | L/100km | corrected L/100km | gap to DP % | final SoE | engine starts |",
             "|---|---|---|---|---|---|---|---|"]
    for c in cycles:
        run = runs[(c, onoff)]
        for m in ("cvx", "dp", "pmp", "ecms"):
            if m not in run.runs:
                lines.append(f"| {c} | {LABELS[onoff][m]} | failed: {run.errors.get(m, '?')} | | | | |")
                continue
            r = run.runs[m]
            gap = run.gap_to_dp_pct(m)
            gap_s = '-' if m == 'dp' or gap is None else f'{gap:+.3f}'
            lines.append(f"| {c} | {LABELS[onoff][m]} | {r.strategy.cpu_s:.3f} | {r.score.fuel_l_per_100km:.3f} | "
                         f"{r.score.fuel_corrected_l_per_100km:.3f} | {gap_s} | "
                         f"{r.score.soe_final:.4f} | {r.score.engine_starts} |")
    return lines


def _soe_figure(runs: dict[tuple[str, bool], OfflineRun], cycle: str, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    for ax, onoff in zip(axes, (False, True)):
        run = runs[(cycle, onoff)]
        t = np.concatenate([[run.demand.time_s[0]], run.demand.time_s + run.demand.dt_s])
        for m, style in (("dp", "-"), ("cvx", "--"), ("pmp", ":")):
            soe = np.concatenate([[run.soe0], run.runs[m].plant.soe])
            ax.plot(t, soe, style, label=LABELS[onoff][m], lw=1.4)
        ax.set_ylabel("SoE")
        ax.set_title(f"{'engine on/off (Fig. 7)' if onoff else 'engine always on (Fig. 6)'}")
        ax.grid(alpha=0.3)
        ax.legend(loc="best")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fig5(run: OfflineRun, path: Path, title: str) -> None:
    """Final SoE (convex model) against a constant s around the PMP factor, on/off and always on."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .strategies.pmp import final_soe_vs_s

    if run.s_ref is None:
        raise UserError(f"{title}: no PMP equivalence factor (the PMP failed: {run.errors.get('pmp')})")
    s_values = np.linspace(0.85 * run.s_ref, 1.15 * run.s_ref, 400)
    fig, ax = plt.subplots(figsize=(7, 4))
    for onoff, label in ((True, "engine on/off"), (False, "engine always on")):
        soe = final_soe_vs_s(run.model, run.demand, s_values, run.soe0, onoff, run.vehicle)
        ax.plot(s_values, soe, ".-" if onoff else "-", ms=2, lw=0.8, label=label)
    ax.axhline(run.soe0, color="k", lw=0.8, ls="--", label="target")
    ax.axvline(run.s_ref, color="grey", lw=0.8, ls=":", label=f"s_ref = {run.s_ref:.3f}")
    ax.set_xlabel("constant equivalence factor s")
    ax.set_ylabel("final SoE (convex model)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _paper_model_section(vehicle, runs: dict[tuple[str, bool], OfflineRun]) -> list[str]:
    """Gap to DP of PMP and convex with the paper's Eq. 25-26 fits next to the default two-branch fits."""
    from .convex_model import fit_convex_model
    from .evaluate import charge_corrected_fuel_g

    paper = fit_convex_model(vehicle, fuel_fit="quadratic", electric_fit="quadratic")
    md = ["### The paper's convex model (one quadratic per speed) vs ours (two branches)", "",
          "Same DP reference and charge correction (s_ref of the default model's PMP). Why the default changed: "
          "docs/CONVEX_MODEL_GAP.md.", "",
          "| cycle | case | PMP gap, paper fit | PMP gap, two-branch | convex gap, paper fit "
          "| convex gap, two-branch |",
          "|---|---|---|---|---|---|"]
    for c in PAPER_CYCLES:
        for onoff in (False, True):
            ours = runs[(c, onoff)]
            alt = solve_offline(vehicle, ours.demand, ("pmp", "cvx"), engine_onoff=onoff, soe0=ours.soe0, model=paper)
            dp = ours.runs["dp"].score.fuel_corrected_g

            def gap_alt(m: str, alt=alt, ours=ours, dp=dp) -> float:  # corrected with the default run's s_ref
                sc = alt.runs[m].score
                g = charge_corrected_fuel_g(sc.fuel_g, sc.soe_initial, sc.soe_final, vehicle, ours.s_ref)
                return 100.0 * (g - dp) / dp

            md.append(f"| {c} | {'on/off' if onoff else 'always on'} | {gap_alt('pmp'):+.3f} | "
                      f"{ours.gap_to_dp_pct('pmp'):+.3f} | {gap_alt('cvx'):+.3f} | {ours.gap_to_dp_pct('cvx'):+.3f} |")
    return md + [""]


def _online_rows(vehicle, runs: dict[tuple[str, bool], OfflineRun], cycles) -> list[dict]:
    from .online_eval import offline_reference, online_row
    from .strategies.adaptive import OnlineEms

    ems = OnlineEms(vehicle, "adaptive", {}, model=runs[(cycles[0], True)].model)
    return [online_row(vehicle, c, runs[(c, True)].demand, ems, offline_reference(runs[(c, True)]),
                       runs[(c, True)].soe0) for c in cycles]


def _runs_table(heading: str, intro: str, columns: list[str], cells, online_rows: dict[str, list[dict]]) -> list[str]:
    """A section of one row per online run: ``cells(row)`` gives the cells of ``columns``, then the targets."""
    md = [heading, "", intro, "", "| " + " | ".join(columns + ["targets"]) + " |",
          "|" + "---|" * (len(columns) + 1)]
    rows = [r for per_vehicle in online_rows.values() for r in per_vehicle]
    for r in rows:
        md.append("| " + " | ".join(list(cells(r)) + ["met" if r["meets_targets"] else "MISSED"]) + " |")
    met = sum(bool(r["meets_targets"]) for r in rows)
    return md + ["", f"Targets met on {met} of {len(rows)} runs.", ""]


def _online_section(online_rows: dict[str, list[dict]]) -> list[str]:
    return _runs_table(
        "## Online EMS (adaptive equivalence factor) vs DP, every cycle and vehicle",
        "The online strategy of `hev_ems_ros/core/strategies/adaptive.py` (docs/ONLINE_EMS.md), default parameters, "
        "engine on/off, SoE 0.5 at the start, run one step at a time on the plant exactly as the simulator "
        "node applies it (`online_eval.simulate_online`: Plant.step + OnlineEms.decide; `hev-ems run` gives "
        "the same figures through ROS 2). Defaults were tuned on NEDC and WLTC only; the other cycles are "
        "unseen. Targets: corrected fuel within 3 % of DP, final SoE within 0.02 of the start, SoE window "
        "never left.",
        ["vehicle", "cycle", "tuned on", "gap to DP %", "offline PMP gap %", "final SoE", "SoE min", "SoE max",
         "decision p99 us"],
        lambda r: [r["vehicle"], r["cycle"], "yes" if r["seen_in_tuning"] else "unseen", f"{r['gap_pct']:+.2f}",
                   f"{r['pmp_offline_gap_pct']:+.2f}", f"{r['soe_final']:.4f}", f"{r['soe_min']:.4f}",
                   f"{r['soe_max']:.4f}", f"{r['decide_p99_us']:.0f}"],
        online_rows)


STAGES_PER_VEHICLE = 3  # the paper's model, the DP grid study, the online EMS (after the cycle solves)


def envelope_run(vehicle, run: OfflineRun, model=None) -> OfflineRun:
    """PMP and PMP/CVX of ``run``'s cycle on the envelope model (``--fit envelope``; ``model``: that model, fitted
    once per vehicle by the caller) with the battery losses in the PMP's Hamiltonian (``--battery-losses``): the
    offline methods that meet issue 10's 0.5 % target."""
    return solve_offline(vehicle, run.demand, ("pmp", "cvx"), engine_onoff=True, soe0=run.soe0,
                         model=model or fit_named(vehicle, "envelope"), progress=False, pmp_battery_losses=True)


def envelope_gap_pct(run: OfflineRun, env: OfflineRun, method: str) -> float | None:
    """Gap to ``run``'s DP of ``env``'s ``method``, charge-corrected with ``run``'s s_ref (one yardstick)."""
    from .evaluate import charge_corrected_fuel_g

    if method not in env.runs or "dp" not in run.runs:
        return None
    sc, dp = env.runs[method].score, run.runs["dp"].score.fuel_corrected_g
    fuel = charge_corrected_fuel_g(sc.fuel_g, run.soe0, sc.soe_final, run.vehicle, run.s_ref)
    return 100.0 * (fuel - dp) / dp


def _realistic_section(vehicle, real: dict[str, OfflineRun], paper: dict[tuple[str, bool], OfflineRun],
                       cycles, envelope: dict[str, OfflineRun]) -> list[str]:
    """The optimum with the vehicle's start model: fuel, starts and gaps per cycle (and the paper's DP)."""
    st = vehicle.start
    md = ["### Realistic: engine start cost and min on/off times (engine on/off)", "",
          f"Start model ({st.source}): {st.fuel_g:.3g} g and {st.electric_energy_j:.0f} J per start, min on "
          f"{st.min_on_s:g} s, min off {st.min_off_s:g} s (docs/VEHICLE.md, docs/PLANT.md \"Engine starts\"). "
          "Start fuel is in the fuel; s_ref is the start-aware PMP's. DP: engine state in the DP state; PMP: "
          "Viterbi over the engine states per s; PMP/CVX: the convex program with that on/off sequence; ECMS: "
          "the same Viterbi on the map-exact Hamiltonians (original maps, no fit; strategies/ecms_starts.py). "
          "'paper DP, starts paid': the paper-setting DP's controls scored with the start model. 'Envelope + "
          "losses': PMP and PMP/CVX on the envelope model (the fuel map's lower convex envelope per speed, the "
          "offset electric fit) with the battery losses in the PMP's Hamiltonian, `hev-ems solve --fit envelope "
          "--battery-losses` (docs/CONVEX_MODEL_GAP.md, \"The convex envelope\"), corrected with the same s_ref.", "",
          "| cycle | DP L/100km | DP starts | PMP/CVX gap % | PMP gap % | PMP starts | ECMS gap % | ECMS starts | "
          "envelope + losses: PMP/CVX gap % | PMP gap % | PMP starts | "
          "min-time breaches | paper DP starts | paper DP, starts paid, gap % |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    from .evaluate import evaluate

    for c in cycles:
        run = real[c]
        dp = run.runs["dp"].score
        breaches = sum(r.score.min_time_violations for r in run.runs.values())
        pdp = paper[(c, True)].runs["dp"]
        paid, _ = evaluate(vehicle, run.demand, pdp.strategy.controls, run.soe0, run.s_ref)
        paid_gap = 100.0 * (paid.fuel_corrected_g - dp.fuel_corrected_g) / dp.fuel_corrected_g
        env = envelope[c]
        breaches += sum(r.score.min_time_violations for r in env.runs.values())

        def fmt(g: float | None) -> str:
            return "failed" if g is None else f"{g:+.3f}"

        def starts(m: str, run: OfflineRun = run) -> str:
            return str(run.runs[m].score.engine_starts) if m in run.runs else "-"

        md.append(f"| {c} | {dp.fuel_corrected_l_per_100km:.3f} | {dp.engine_starts} | "
                  f"{fmt(run.gap_to_dp_pct('cvx'))} | {fmt(run.gap_to_dp_pct('pmp'))} | {starts('pmp')} | "
                  f"{fmt(run.gap_to_dp_pct('ecms'))} | {starts('ecms')} | {fmt(envelope_gap_pct(run, env, 'cvx'))} | "
                  f"{fmt(envelope_gap_pct(run, env, 'pmp'))} | {starts('pmp', env)} | {breaches} | "
                  f"{pdp.score.engine_starts} | {paid_gap:+.2f} |")
    gaps = {m: [envelope_gap_pct(real[c], envelope[c], m) for c in cycles] for m in ("pmp", "cvx")}
    worst = {m: max((abs(g) for g in v if g is not None), default=float("nan")) for m, v in gaps.items()}
    failed = [f"{c}/{m}: {envelope[c].errors[m]}" for c in cycles for m in ("pmp", "cvx") if m in envelope[c].errors]
    md += ["", f"Largest |gap| to the start-aware DP with the envelope model and the battery losses: PMP "
           f"{worst['pmp']:.3f} %, PMP/CVX {worst['cvx']:.3f} % (target 0.5 %"
           + (f"; failed: {'; '.join(failed)}" if failed else "") + ")."]
    return md + [""]


def _online_start_section(online_rows: dict[str, list[dict]]) -> list[str]:
    return _runs_table(
        "## Online EMS with start cost vs the start-aware DP, every cycle and vehicle",
        "The online EMS with its defaults and the vehicle's start model (the start governor of "
        "`hev_ems_ros/core/strategies/start_governor.py`, docs/ONLINE_EMS.md), against the start-aware DP. "
        "Targets (issue 10): engine starts <= 1.5 x DP's + 3, no min-time breach but where the demand forced "
        "it (pure electric could not meet it inside min_off_s: in brackets), corrected fuel within 3 % "
        "of DP, final SoE within 0.02 of the start, SoE window never left.",
        ["vehicle", "cycle", "gap to DP %", "starts", "DP starts", "start fuel g", "min-time breaches (forced)",
         "final SoE"],
        lambda r: [r["vehicle"], r["cycle"], f"{r['gap_pct']:+.2f}", str(r["engine_starts"]),
                   str(r["dp_engine_starts"]), f"{r['start_fuel_g']:.2f}",
                   f"{r['min_time_violations']} ({r.get('forced_min_time_violations', 0)})", f"{r['soe_final']:.4f}"],
        online_rows)


def reproduce(out_dir: Path, vehicles=DEFAULT_VEHICLES, progress=print, cycles: tuple[str, ...] | None = None,
              grid: tuple[int, ...] = (500, 1000, 2000, 4000), bar: bool = False) -> Path:
    """Run everything and write ``out_dir/RESULTS.md`` (+ figures and results.json). Returns the path.

    ``cycles``: the cycles of the optimality and online tables (default: every bundled cycle; the
    paper's four are always included); ``grid``: the DP SoE grids of the convergence study.
    ``bar``: a tqdm progress bar on stderr (one step per solve and stage); the ``progress`` messages
    then become the bar's caption instead of lines.
    """
    n_cycles = len(bundled_cycle_names() if cycles is None else dict.fromkeys((*PAPER_CYCLES, *cycles)))
    if bar:
        import sys

        from tqdm import tqdm

        pbar = tqdm(total=len(vehicles) * (2 * n_cycles + STAGES_PER_VEHICLE), desc="reproduce", unit="run",
                    file=sys.stderr, dynamic_ncols=True)
        started = [False]

        def progress(msg: str) -> None:  # noqa: F811  (each message starts a unit: the previous one is done)
            if started[0]:
                pbar.update(1)
            started[0] = True
            pbar.set_postfix_str(msg.split("] ", 1)[-1], refresh=True)

    try:
        return _reproduce(out_dir, vehicles, progress, cycles, grid)
    finally:
        if bar:
            pbar.update(pbar.total - pbar.n)
            pbar.close()


def _reproduce(out_dir: Path, vehicles, progress, cycles, grid) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(exist_ok=True)
    t_start = time.perf_counter()
    md: list[str] = [
        "# Results: the paper's tables on our vehicles",
        "",
        f"Generated by `hev-ems reproduce` on {platform.machine()} ({platform.python_implementation()} "
        f"{platform.python_version()}), {time.strftime('%Y-%m-%d')}. Do not edit by hand.",
        "",
        "Every strategy's controls are applied to the ORIGINAL plant (docs/PLANT.md); fuel is reported raw and "
        "charge-corrected with s_ref, the equivalence factor of the PMP on/off solution of the same cycle "
        "(`hev_ems_ros/core/evaluate.py`). Gap to DP uses the corrected fuel. CPU time is the strategy's own "
        "(PMP/CVX: the convex solve with PMP's on/off fixed; the PMP that gave it is the PMP_CO row). The first "
        "convex solve in a process also pays cvxpy's one-time setup (about 0.7 s); `bench/RESULTS.md` has "
        "repeated-run timings.",
        "",
    ]
    summary: dict = {"vehicles": {}}
    online_rows: dict[str, list[dict]] = {}
    online_real: dict[str, list[dict]] = {}
    all_cycles = list(bundled_cycle_names() if cycles is None else dict.fromkeys((*PAPER_CYCLES, *cycles)))
    for spec in vehicles:
        try:
            vehicle = load_vehicle(spec)
        except Exception as exc:  # the Insight data may be absent outside CI
            md += [f"## {spec}", "", f"Not run: {exc}", ""]
            continue
        name = _vehicle_label(vehicle)
        realistic_vehicle = vehicle
        vehicle = vehicle.without_start_cost()  # the paper's setting for its tables
        runs: dict[tuple[str, bool], OfflineRun] = {}
        for c in all_cycles:
            demand = compute_demand(load_cycle(c), vehicle)
            for onoff in (False, True):
                case = "on/off" if onoff else "always on"
                progress(f"[{time.perf_counter() - t_start:6.1f} s] {name}: {c}, engine {case}")
                runs[(c, onoff)] = solve_offline(vehicle, demand, engine_onoff=onoff, progress=False)
        md += [f"## Vehicle `{name}` ({vehicle.source})", "",
               "The paper's setting (Tables 1 and 2 down to the figures): engine starts free, no min on/off "
               "times. The realistic table with start cost follows them.", "",
               "### Table 1: engine always on", ""]
        md += _table(runs, PAPER_CYCLES, False)
        md += ["", "### Table 2: engine on/off", ""]
        md += _table(runs, PAPER_CYCLES, True)
        md += ["", "### Optimality on every bundled cycle (corrected fuel, gap to DP in %; target within "
               f"{GAP_TARGET_PCT} %)", "",
               "| cycle | DP always on L/100km | CVX gap | PMP gap | ECMS gap | DP on/off L/100km | PMP/CVX gap | "
               "PMP gap | ECMS gap | PMP+losses gap | on/off saving % | trace-miss steps |",
               "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        worst = 0.0
        ecms_gaps: list[float] = []
        for c in all_cycles:
            a, b = runs[(c, False)], runs[(c, True)]
            gaps = [a.gap_to_dp_pct("cvx"), a.gap_to_dp_pct("pmp"), b.gap_to_dp_pct("cvx"), b.gap_to_dp_pct("pmp")]
            worst = max(worst, *[abs(g) for g in gaps if g is not None])
            eg = [a.gap_to_dp_pct("ecms"), b.gap_to_dp_pct("ecms")]
            ecms_gaps += [g for g in eg if g is not None]
            fmt = lambda g: "failed" if g is None else f"{g:+.3f}"  # noqa: E731
            lossy = solve_offline(vehicle, b.demand, ("pmp",), engine_onoff=True, soe0=b.soe0, model=b.model,
                                  pmp_battery_losses=True).runs["pmp"].score.fuel_corrected_g
            dp_b = b.runs["dp"].score.fuel_corrected_g
            saving = 100 * (1 - dp_b / a.runs["dp"].score.fuel_corrected_g)
            md.append(f"| {c} | {a.runs['dp'].score.fuel_corrected_l_per_100km:.3f} | {fmt(gaps[0])} | "
                      f"{fmt(gaps[1])} | {fmt(eg[0])} | {b.runs['dp'].score.fuel_corrected_l_per_100km:.3f} | "
                      f"{fmt(gaps[2])} | {fmt(gaps[3])} | {fmt(eg[1])} | {100 * (lossy - dp_b) / dp_b:+.3f} | "
                      f"{saving:.1f} | {b.miss.count if b.miss is not None else 0} |")
        md += ["", f"Largest |gap| to DP of the default methods: {worst:.3f} % "
               f"({'within' if worst <= GAP_TARGET_PCT else 'OUTSIDE'} the {GAP_TARGET_PCT} % target). "
               "PMP+losses: `hev-ems solve --battery-losses` (the Hamiltonian with the battery losses, on/off). "
               "ECMS (maps): `hev-ems solve --method ecms`, the Hamiltonian minimised on the original maps "
               "(strategies/ecms.py), a bound for the DP: "
               + (f"gap to DP from {min(ecms_gaps):+.3f} to {max(ecms_gaps):+.3f} %." if ecms_gaps else "no run."),
               ""]
        warnings = [f"{c}/{'on-off' if o else 'always-on'}: {run.optimality_warning}"
                    for (c, o), run in runs.items() if run.optimality_warning]
        md += ([f"Optimality warnings (a method below the DP by more than {OPTIMALITY_TOLERANCE_PCT} %, corrected): "
                + "; ".join(warnings) + "."] if warnings else
               [f"No method beat the DP by more than {OPTIMALITY_TOLERANCE_PCT} % (corrected) in any run."]) + [""]
        unmet = [f"{c}/{'on-off' if o else 'always-on'}/{m} ({r.unmet_steps} unmet steps, "
                 f"{r.score.min_time_violations} min-time breaches)"
                 for (c, o), run in runs.items() for m, r in run.runs.items() if not r.feasible]
        failed = [f"{c}/{'on-off' if o else 'always-on'}/{m}: {e}" for (c, o), run in runs.items()
                  for m, e in run.errors.items()]
        miss = sorted({f"{c} ({run.miss.count} steps)" for (c, o), run in runs.items()
                       if run.miss is not None and run.miss.count})
        md += [f"Every method met the demand on the plant at every step of all {2 * len(all_cycles)} runs"
               + (f", apart from the trace-miss steps (beyond engine + machine + battery; every method gives the "
                  f"most it can there): {', '.join(miss)}." if miss else ".")
               if not unmet else
               f"Runs with unmet demand on the plant beyond the trace-miss steps, or min on/off times breached: "
               f"{', '.join(unmet)}.",
               ""]
        if failed:
            md += ["Methods that failed: " + "; ".join(failed) + ".", ""]
        # the paper's own convex model (one quadratic per speed) on the paper's cycles, against the same DP
        progress(f"[{time.perf_counter() - t_start:6.1f} s] {name}: the paper's single-quadratic model")
        md += _paper_model_section(vehicle, runs)
        # DP grid convergence on NEDC, on/off
        from .strategies.dp import grid_study

        progress(f"[{time.perf_counter() - t_start:6.1f} s] {name}: DP grid study")
        demand = compute_demand(load_cycle("nedc"), vehicle)
        study = grid_study(vehicle, demand, grids=tuple(grid))
        md += ["### DP grid convergence (NEDC, engine on/off)", "", "| " + " | ".join(study[0].keys()) + " |",
               "|" + "---|" * len(study[0])]
        for row in study:
            md.append("| " + " | ".join(f"{v:.6g}" if isinstance(v, float) else str(v) for v in row.values()) + " |")
        md.append("")
        # figures
        slug = name.replace(" ", "_")
        f67 = fig_dir / f"soe_artemis_motorway_{slug}.png"
        _soe_figure(runs, "artemis_motorway_130", f67, f"{name}: SoE on ARTEMIS motorway 130, DP vs convex vs PMP")
        f5 = fig_dir / f"final_soe_vs_s_nedc_{slug}.png"
        _fig5(runs[("nedc", True)], f5, f"{name}: final SoE vs constant s on NEDC (Fig. 5)")
        md += [f"![SoE trajectories]({f67.relative_to(out_dir)})", "",
               f"![final SoE vs s]({f5.relative_to(out_dir)})", ""]
        # the realistic setting: the vehicle's start model
        real: dict[str, OfflineRun] = {}
        envelope: dict[str, OfflineRun] = {}
        if realistic_vehicle.start is not None:
            envelope_model = fit_named(realistic_vehicle, "envelope")
            for c in all_cycles:
                progress(f"[{time.perf_counter() - t_start:6.1f} s] {name}: {c}, with start cost")
                demand = compute_demand(load_cycle(c), realistic_vehicle)
                real[c] = solve_offline(realistic_vehicle, demand, engine_onoff=True, progress=False)
                envelope[c] = envelope_run(realistic_vehicle, real[c], envelope_model)
            md += _realistic_section(realistic_vehicle, real, runs, all_cycles, envelope)
        # the online EMS on every cycle (the closed loop's code path: Plant.step + OnlineEms.decide)
        progress(f"[{time.perf_counter() - t_start:6.1f} s] {name}: online EMS on every cycle")
        online = _online_rows(vehicle, runs, all_cycles)
        online_rows[name] = online
        summary["vehicles"][name] = {f"{c}/{'onoff' if o else 'always_on'}": r.to_dict() for (c, o), r in runs.items()}
        summary["vehicles"][name]["online"] = online
        summary["vehicles"][name]["grid_study"] = study
        if real:
            progress(f"[{time.perf_counter() - t_start:6.1f} s] {name}: online EMS with start cost on every cycle")
            real_runs = {(c, True): r for c, r in real.items()}
            online_real[name] = _online_rows(realistic_vehicle, real_runs, all_cycles)
            summary["vehicles"][name].update({f"{c}/onoff_start_cost": r.to_dict() for c, r in real.items()})
            summary["vehicles"][name].update({f"{c}/onoff_start_cost_envelope_losses": {
                m: envelope_gap_pct(real[c], r, m) for m in ("pmp", "cvx")} for c, r in envelope.items()})
            summary["vehicles"][name]["online_start_cost"] = online_real[name]
    md += _online_section(online_rows)
    if online_real:
        md += _online_start_section(online_real)
    md += [f"Total time: {time.perf_counter() - t_start:.1f} s.", ""]
    (out_dir / "results.json").write_text(json.dumps(summary, indent=1, default=float))
    path = out_dir / "RESULTS.md"
    path.write_text("\n".join(md))
    return path
