"""``hev-ems fit [--vehicle NAME|YAML] [--fit quadratic|two_branch|two_branch_offset] [--soe-ref 0.5] [--json]
[--plot PNG]``.

The convex model the strategies use, and its errors against the vehicle's maps, next to the errors of the
paper's single quadratics (Eq. 25-26), the reference. With ``--fit two_branch`` (the default) the model is,
per shaft speed, the max of two convex quadratics: for the fuel power two pieces q1 (low torque) and q2
(high torque) that cross at the torque(s) printed; for the electric power a generating and a motoring
branch through the origin (the kink of the machine's P_e at T_e = 0). ``--fit two_branch_offset`` (measured,
not the default): two-branch fuel, and electric branches that share an offset c0 = b0 >= 0 for T_e != 0 with
P_e(0) = 0 exactly (machine idle).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from hev_ems_ros.core.convex_model import (
    DEFAULT_ELECTRIC_FIT,
    DEFAULT_FUEL_FIT,
    FITS,
    ConvexModel,
    FitReport,
    fit_named,
    fit_report,
    paper_quadratic_model,
    piece_crossings_nm,
)
from hev_ems_ros.core.errors import UserError
from hev_ems_ros.core.vehicle import load_vehicle
from hev_ems_ros.core.vehicle.model import RPM, Vehicle

from ..core.vehicle.loader import VEHICLE_SPEC_HELP

TABLE_ROWS = 10
FIT_DESCRIPTIONS = {
    ("fuel", "quadratic"): "one quadratic per speed, P_fuel = a0 + a1 T_i + a2 T_i^2 (the paper's Eq. 25)",
    ("fuel", "two_branch"): "max of two convex quadratics per speed, P_fuel = max(q1, q2), "
                            "q = c0 + c1 T_i + c2 T_i^2 (q1 fitted at low, q2 at high torque)",
    ("fuel", "envelope"): "the true map's lower convex envelope per speed, linear between the map's torque nodes "
                          "(P_fuel = max of lines; exact where the map is convex)",
    ("electric", "quadratic"): "one quadratic per speed, P_e = b0 + b1 T_e + b2 T_e^2 (the paper's Eq. 26)",
    ("electric", "two_branch"): "max of a generating and a motoring quadratic through the origin per speed, "
                                "P_e = max(q_gen, q_mot), q = c1 T_e + c2 T_e^2",
    ("electric", "two_branch_offset"): "max of a generating and a motoring quadratic with one shared offset per "
                                       "speed for T_e != 0, P_e = max(q_gen, q_mot), q = c0 + c1 T_e + c2 T_e^2 "
                                       "(c0 >= 0), and P_e = 0 at T_e = 0 exactly (machine idle)",
}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "fit",
        help="fit the convex model (fuel and electric power vs torque per speed, PAPER Eq. 25-26) and report "
        "its errors next to the paper's single quadratics",
        description="Fit the convex model on the feasible part of the vehicle's maps (constrained least squares, "
        "every piece convex), freeze the battery at --soe-ref, and print the model actually used by the "
        "strategies with its errors, and the errors of the paper's single quadratics (Eq. 25-26) as the "
        "reference. The max relative error at a speed is max|fit - true| / max|true| over the fitted torque "
        "range, with the coefficients interpolated in speed (evaluated at grid nodes and midpoints).",
    )
    p.add_argument("--vehicle", default=None, metavar="NAME|YAML",
                   help=f"{VEHICLE_SPEC_HELP} (default: default)")
    p.add_argument("--fit", choices=FITS, default=None,
                   help="model of both fuel and electric power: two_branch (max of two convex quadratics per "
                   "speed), quadratic (the paper's single quadratic), two_branch_offset (two_branch fuel; electric "
                   "branches with a shared offset and P_e(0) = 0, measured, not the default) or envelope (the fuel "
                   "map's lower convex envelope, with two_branch_offset electric); default: the model's "
                   "default "
                   f"(fuel {DEFAULT_FUEL_FIT}, electric {DEFAULT_ELECTRIC_FIT})")
    p.add_argument("--soe-ref", type=float, default=0.5, metavar="SOE",
                   help="state of energy at which OCV, R and the current limits are frozen (default 0.5)")
    p.add_argument("--json", action="store_true",
                   help="print JSON {vehicle, fit, model: {speeds_radps, fuel_pieces, electric_pieces, a0..b2 (the "
                   "paper's quadratics), battery values, ...}, fuel_crossing_torque_nm, report (errors of the model "
                   "used), report_paper_quadratic}")
    p.add_argument("--plot", type=Path, default=None, metavar="PNG",
                   help="write a PNG: the model used vs the map at a few speeds (with the paper's quadratic), the "
                   "error vs torque, and the errors by speed")
    p.set_defaults(func=run)


def _fmt_pct(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{100.0 * x:.2f}"


def _fmt_cross(c: list[float] | None) -> str:
    if c is None:
        return "single"
    return ", ".join(f"{x:.1f}" for x in c) if c else "-"


def _fit_label(fit: str, equation: int) -> str:
    return f"{fit}, the paper's Eq. {equation}" if fit == "quadratic" else fit


def _render(table: list[list[str]]) -> str:
    widths = [max(len(r[c]) for r in table) for c in range(len(table[0]))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in table)


def _rows(model: ConvexModel, rows: int) -> np.ndarray:
    return np.unique(np.round(np.linspace(0, model.speeds_radps.size - 1, rows)).astype(int))


def _node_errors(report: FitReport, name: str) -> np.ndarray:
    return getattr(report, name)[report.at_node]


def fuel_crossings(model: ConvexModel) -> list[list[float] | None] | None:
    """Per speed node, the engine torques (N m) where the fuel model changes piece (None: one quadratic); None for a
    model of more than two pieces (the envelope: ``envelope_chords_nm`` says where it leaves the map)."""
    if model.fuel_pieces.shape[0] > 2:
        return None
    return piece_crossings_nm(model.fuel_pieces, np.zeros_like(model.engine_torque_max_nm), model.engine_torque_max_nm)


def envelope_chords_nm(model: ConvexModel, node: int) -> list[tuple[float, float]]:
    """The engine-torque spans in [0, T_max] where the envelope fit at speed node ``node`` is a chord over the map
    (two or more neighbouring pieces on one line: the map is not convex there), N m."""
    fp = model.fuel_pieces[:, node, :2]
    t_max = float(model.engine_torque_max_nm[node])
    groups: list[list[int]] = []
    for j in range(fp.shape[0]):
        if groups and np.allclose(fp[j], fp[groups[-1][0]], rtol=1e-9, atol=1e-9):
            groups[-1].append(j)
        else:
            groups.append([j])

    def cross(a: np.ndarray, b: np.ndarray) -> float:
        return float(-(b[0] - a[0]) / (b[1] - a[1])) if b[1] != a[1] else float("nan")

    out = []
    for g, members in enumerate(groups):
        if len(members) < 2:
            continue
        lo = 0.0 if g == 0 else cross(fp[groups[g - 1][0]], fp[members[0]])
        hi = t_max if g == len(groups) - 1 else cross(fp[members[0]], fp[groups[g + 1][0]])
        lo, hi = max(lo, 0.0), min(hi, t_max)
        if hi > lo:
            out.append((lo, hi))
    return out


def format_table(model: ConvexModel, report: FitReport, paper: FitReport | None = None,
                 rows: int = TABLE_ROWS) -> str:
    """The model actually used, per shown speed, with its max relative error; ``paper``: the paper quadratic's
    report, shown as a second error column (omitted when the model is the paper's)."""
    idx = _rows(model, rows)
    nodes = report.speeds_radps[report.at_node]
    assert np.allclose(nodes, model.speeds_radps)
    rpm = [f"{model.speeds_radps[i] / RPM:.0f}" for i in idx]
    f_err, e_err = _node_errors(report, "fuel_max_rel_err"), _node_errors(report, "elec_max_rel_err")
    show_paper = paper is not None and not model.single_quadratic
    if model.single_quadratic:
        header = ["speed rpm", "a0 W", "a1 W/Nm", "a2 W/Nm2", "fuel err %", "b0 W", "b1 W/Nm", "b2 W/Nm2",
                  "elec err %"]
        table = [header] + [[rpm[j], f"{model.a0[i]:.1f}", f"{model.a1[i]:.2f}", f"{model.a2[i]:.4f}",
                             _fmt_pct(f_err[i]), f"{model.b0[i]:.1f}", f"{model.b1[i]:.2f}", f"{model.b2[i]:.4f}",
                             _fmt_pct(e_err[i])] for j, i in enumerate(idx)]
        return ("quadratic model (the paper's Eq. 25-26): P_fuel = a0 + a1 T_i + a2 T_i^2, P_e = b0 + b1 T_e + "
                "b2 T_e^2; T_i engine, T_e machine torque in N m; err: max relative error at the speed\n"
                + _render(table))
    out = []
    fp = model.fuel_pieces
    if model.fuel_fit == "envelope":
        f_head = ["speed rpm", "T_max Nm", "P(0) W", "P(T_max) W", "chords over Nm", "model err %"]
        f_rows = []
        for j, i in enumerate(idx):
            t_max = float(model.engine_torque_max_nm[i])
            p0, p1 = (float(np.max(fp[:, i, 0] + fp[:, i, 1] * x)) for x in (0.0, t_max))
            f_rows.append([rpm[j], f"{t_max:.1f}", f"{p0:.1f}", f"{p1:.1f}",
                           ", ".join(f"{a:.1f}-{b:.1f}" for a, b in envelope_chords_nm(model, i)) or "-",
                           _fmt_pct(f_err[i])])
    elif fp.shape[0] == 1:
        f_head = ["speed rpm", "T_max Nm", "a0 W", "a1 W/Nm", "a2 W/Nm2", "model err %"]
        f_rows = [[rpm[j], f"{model.engine_torque_max_nm[i]:.1f}", f"{fp[0, i, 0]:.1f}", f"{fp[0, i, 1]:.2f}",
                   f"{fp[0, i, 2]:.4f}", _fmt_pct(f_err[i])] for j, i in enumerate(idx)]
    else:
        cross = fuel_crossings(model)
        assert cross is not None  # two pieces here (the commands' fits)
        f_head = ["speed rpm", "T_max Nm", "q1 c0 W", "q1 c1 W/Nm", "q1 c2 W/Nm2", "q2 c0 W", "q2 c1 W/Nm",
                  "q2 c2 W/Nm2", "cross at Nm", "model err %"]
        f_rows = [[rpm[j], f"{model.engine_torque_max_nm[i]:.1f}"]
                  + [f"{fp[p, i, 0]:.1f}" if c == 0 else f"{fp[p, i, c]:.{2 if c == 1 else 4}f}"
                     for p in range(2) for c in range(3)]
                  + [_fmt_cross(cross[i]), _fmt_pct(f_err[i])] for j, i in enumerate(idx)]
    if show_paper and paper is not None:
        pf = _node_errors(paper, "fuel_max_rel_err")
        f_head = f_head + ["paper quadratic err %"]
        f_rows = [r + [_fmt_pct(pf[i])] for r, i in zip(f_rows, idx)]
    cross_note = ("\n  cross at: engine torque(s) where the max changes piece (single: one quadratic at this speed, "
                  "-: one piece over 0..T_max)" if fp.shape[0] == 2 else "")
    if model.fuel_fit == "envelope":
        cross_note = (f"\n  {fp.shape[0]} linear pieces, one per interval between the map's torque nodes; chords over: "
                      "engine torques where the map is not convex and the envelope bridges it (-: the map itself)")
    paper_note = ", paper quadratic err %: the same for the paper's single quadratic (Eq. 25)" if show_paper else ""
    out.append(f"fuel power ({model.fuel_fit}): {FIT_DESCRIPTIONS[('fuel', model.fuel_fit)]}\n"
               f"  T_i engine torque [N m], T_max its limit; c0 [W], c1 [W/(N m)], c2 [W/(N m)^2]{cross_note}\n"
               "  model err %: max relative error of this model at the speed (- where the engine cannot couple)"
               + paper_note)
    out.append(_render([f_head] + f_rows))
    ep = model.electric_pieces
    if ep.shape[0] == 1:
        e_head = ["speed rpm", "T_min Nm", "T_max Nm", "b0 W", "b1 W/Nm", "b2 W/Nm2", "model err %"]
        e_rows = [[rpm[j], f"{model.machine_torque_min_nm[i]:.1f}", f"{model.machine_torque_max_nm[i]:.1f}",
                   f"{ep[0, i, 0]:.1f}", f"{ep[0, i, 1]:.2f}", f"{ep[0, i, 2]:.4f}", _fmt_pct(e_err[i])]
                  for j, i in enumerate(idx)]
    else:
        offset = model.electric_zero_at_idle
        e_head = (["speed rpm", "T_min Nm", "T_max Nm"] + (["c0 W"] if offset else [])
                  + ["gen c1 W/Nm", "gen c2 W/Nm2", "mot c1 W/Nm", "mot c2 W/Nm2", "model err %"])
        e_rows = [[rpm[j], f"{model.machine_torque_min_nm[i]:.1f}", f"{model.machine_torque_max_nm[i]:.1f}"]
                  + ([f"{ep[0, i, 0]:.1f}"] if offset else [])
                  + [f"{ep[0, i, 1]:.2f}", f"{ep[0, i, 2]:.4f}", f"{ep[1, i, 1]:.2f}", f"{ep[1, i, 2]:.4f}",
                     _fmt_pct(e_err[i])] for j, i in enumerate(idx)]
    if show_paper and paper is not None:
        pe = _node_errors(paper, "elec_max_rel_err")
        e_head = e_head + ["paper quadratic err %"]
        e_rows = [r + [_fmt_pct(pe[i])] for r, i in zip(e_rows, idx)]
    branch_note = ("\n  gen: generating branch (T_e <= 0), mot: motoring branch (T_e >= 0), both with c0 = 0 "
                   "(kink at T_e = 0)" if ep.shape[0] == 2 else "")
    if model.electric_zero_at_idle:
        branch_note = ("\n  gen: generating branch (T_e < 0), mot: motoring branch (T_e > 0), both with the offset c0 "
                       "(they meet at T_e = 0 at c0); the model's P_e(0) = 0 exactly (machine idle)")
    coefs = "c1 [W/(N m)], c2 [W/(N m)^2]" if ep.shape[0] == 2 else "b0 [W], b1 [W/(N m)], b2 [W/(N m)^2]"
    if model.electric_zero_at_idle:
        coefs = "c0 [W], c1 [W/(N m)], c2 [W/(N m)^2]"
    out.append(f"electric power ({model.electric_fit}): {FIT_DESCRIPTIONS[('electric', model.electric_fit)]}\n"
               f"  T_e machine torque [N m] (machine speed = {model.speed_ratio_to_engine:g} x shaft speed), "
               f"T_min..T_max its limits; {coefs}{branch_note}\n"
               f"  model err %: max relative error of this model at the speed"
               + (", paper quadratic err %: the same for the paper's single quadratic (Eq. 26)" if show_paper else ""))
    out.append(_render([e_head] + e_rows))
    return "\n".join(out)


def _err_line(report: FitReport, kind: str) -> str:
    pre = "fuel" if kind == "fuel" else "elec"
    overall, nodes = getattr(report, f"{pre}_max_rel_err_overall"), getattr(report, f"{pre}_max_rel_err_nodes")
    rms = getattr(report, f"{pre}_rms_w_overall")
    return f"max rel err {_fmt_pct(overall)} % (at nodes {_fmt_pct(nodes)} %), RMS {rms:.1f} W"


def format_summary(model: ConvexModel, report: FitReport, paper: FitReport | None = None) -> str:
    lines = ["errors over all speeds (max relative error: max of the per-speed values; RMS over all samples):"]
    for kind, label, eq in (("fuel", "fuel power    ", "Eq. 25"), ("electric", "electric power", "Eq. 26")):
        used = model.fuel_fit if kind == "fuel" else model.electric_fit
        lines.append(f"  {label}  model used ({used}): {_err_line(report, kind)}")
        if paper is not None and used != "quadratic":
            lines.append(f"  {' ' * len(label)}  paper quadratic ({eq}): {_err_line(paper, kind)}")
    lines += [
        f"frozen battery at SoE {model.soe_ref:g}: OCV {model.ocv_v:.2f} V, R {model.r_ohm:.4f} ohm, "
        f"E_max {model.energy_j / 3.6e6:.4f} kWh, i in [{model.i_min_a:.1f}, {model.i_max_a:.1f}] A",
        "fuel errors: engine speeds idle..max only (below idle the fit is the idle speed's); relative to the "
        "max |power| at each speed",
    ]
    if not model.single_quadratic:
        lines.append("the strategies (pmp, cvx) use the model above; the paper quadratic is shown for reference "
                     "(a smaller max relative error need not mean better decisions: docs/CONVEX_MODEL_GAP.md)")
    return "\n".join(lines)


def _plot_fit(ax_top, ax_err, t, true, fit, paper, color) -> None:
    """One speed's curves: map (solid), model used (dashed), paper quadratic (dotted, when given), in kW,
    and their errors against the map below."""
    ax_top.plot(t, true / 1e3, color=color)
    ax_top.plot(t, fit / 1e3, color=color, ls="--")
    ax_err.plot(t, (fit - true) / 1e3, color=color, ls="--")
    if paper is not None:
        ax_top.plot(t, paper / 1e3, color=color, ls=":", lw=1.2, alpha=0.8)
        ax_err.plot(t, (paper - true) / 1e3, color=color, ls=":", lw=1.2, alpha=0.8)


def write_plot(path: Path, vehicle: Vehicle, model: ConvexModel, report: FitReport,
               paper: FitReport | None = None) -> None:
    """Model used (dashed, crossing points marked) vs the map (solid) and the paper's quadratic (dotted)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    eng, mach = vehicle.engine, vehicle.machine
    k = mach.speed_ratio_to_engine
    ref = paper_quadratic_model(model)
    show_ref = not model.single_quadratic
    fig, ax = plt.subplots(3, 2, figsize=(13, 12.5))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]

    w_f = np.linspace(eng.idle_speed_radps, eng.max_speed_radps, 4)
    for c, w in zip(colors, w_f):
        t = np.linspace(0.0, float(eng.max_torque_nm(w)), 160)
        true = eng.fuel_lhv_j_per_g * eng.fuel_rate_gps(w, t)
        _plot_fit(ax[0, 0], ax[1, 0], t, true, model.fuel_power_w(w, t),
                  ref.fuel_power_w(w, t) if show_ref else None, c)
        if model.fuel_pieces.shape[0] == 2:
            tc = piece_crossings_nm(model.fuel_pieces_at(w)[:, None, :], np.zeros(1),
                                    np.array([float(eng.max_torque_nm(w))]))[0]
            for x in tc or []:
                p_true = eng.fuel_lhv_j_per_g * float(eng.fuel_rate_gps(w, x))
                ax[0, 0].plot([x], [float(model.fuel_power_w(w, x)) / 1e3], "o", color=c, ms=6, mfc="white")
                ax[1, 0].plot([x], [(float(model.fuel_power_w(w, x)) - p_true) / 1e3], "o", color=c, ms=6,
                              mfc="white")
    style = [Line2D([], [], color="k", label="map"),
             Line2D([], [], color="k", ls="--", label=f"model used ({_fit_label(model.fuel_fit, 25)})")]
    if show_ref:
        style.append(Line2D([], [], color="k", ls=":", label="paper quadratic (Eq. 25)"))
    if model.fuel_pieces.shape[0] == 2:
        style.append(Line2D([], [], color="k", ls="", marker="o", mfc="white", label="pieces cross"))
    speeds_f = [Line2D([], [], color=c, lw=4, label=f"{w / RPM:.0f} rpm") for c, w in zip(colors, w_f)]
    ax[0, 0].legend(handles=style + speeds_f, fontsize=8, ncol=2)
    ax[0, 0].set(title="Fuel power P_fuel = H_f m_f vs engine torque", xlabel="engine torque T_i [N m]",
                 ylabel="fuel power [kW]")
    ax[1, 0].axhline(0.0, color="0.6", lw=0.8)
    ax[1, 0].set(title="Fuel power error (fit - map)", xlabel="engine torque T_i [N m]", ylabel="error [kW]")
    ax[1, 0].legend(handles=style[1:] + speeds_f, fontsize=8, ncol=2)

    w_top = mach.max_speed_radps / k
    w_e = np.linspace(w_top / 8.0, w_top, 4)
    for c, w in zip(colors, w_e):
        wm = k * w
        t = np.linspace(float(mach.min_torque_nm(wm)), float(mach.max_torque_nm(wm)), 241)
        true = mach.electric_power_w(wm, t)
        _plot_fit(ax[0, 1], ax[1, 1], t, true, model.electric_power_w(w, t),
                  ref.electric_power_w(w, t) if show_ref else None, c)
    for a in (ax[0, 1], ax[1, 1]):
        a.axhline(0.0, color="0.6", lw=0.8)
        a.axvline(0.0, color="0.6", lw=0.8)
    e_style = [Line2D([], [], color="k", label="map"),
               Line2D([], [], color="k", ls="--", label=f"model used ({_fit_label(model.electric_fit, 26)})")]
    if show_ref:
        e_style.append(Line2D([], [], color="k", ls=":", label="paper quadratic (Eq. 26)"))
    speeds_e = [Line2D([], [], color=c, lw=4, label=f"{w / RPM:.0f} rpm (shaft)") for c, w in zip(colors, w_e)]
    branch = ", branches meet at T_e = 0" if model.electric_pieces.shape[0] == 2 else ""
    xlabel = "machine torque T_e [N m] (< 0 generating, > 0 motoring)"
    ax[0, 1].legend(handles=e_style + speeds_e, fontsize=8, ncol=2)
    ax[0, 1].set(title="Electric power P_e vs machine torque", xlabel=xlabel, ylabel="electric power [kW]")
    ax[1, 1].set(title=f"Electric power error (fit - map){branch}", xlabel=xlabel, ylabel="error [kW]")
    ax[1, 1].legend(handles=e_style[1:3] + speeds_e, fontsize=8, ncol=2)

    rpm = report.speeds_radps / RPM
    for kind, col in (("fuel", colors[0]), ("elec", colors[1])):
        label = "fuel power" if kind == "fuel" else "electric power"
        ax[2, 0].plot(rpm, 100.0 * getattr(report, f"{kind}_max_rel_err"), color=col, label=f"{label}, model used")
        ax[2, 1].plot(rpm, getattr(report, f"{kind}_rms_w"), color=col, label=f"{label}, model used")
        if show_ref and paper is not None:
            ax[2, 0].plot(rpm, 100.0 * getattr(paper, f"{kind}_max_rel_err"), color=col, ls=":",
                          label=f"{label}, paper quadratic")
            ax[2, 1].plot(rpm, getattr(paper, f"{kind}_rms_w"), color=col, ls=":", label=f"{label}, paper quadratic")
    ax[2, 0].set(title="Max relative error by shaft speed (max|fit - map| / max|map|)", xlabel="shaft speed [rpm]",
                 ylabel="max relative error [%]")
    ax[2, 1].set(title="RMS error by shaft speed", xlabel="shaft speed [rpm]", ylabel="RMS error [W]")
    ax[2, 0].legend(fontsize=8)
    ax[2, 1].legend(fontsize=8)
    for a in ax.flat:
        a.grid(True, alpha=0.3)
    fits = (model.fuel_fit if model.fuel_fit == model.electric_fit
            else f"fuel {model.fuel_fit}, electric {model.electric_fit}")
    fig.suptitle(f"Convex model of {vehicle.name}: {fits} (solid: map, dashed: model used"
                 + (", dotted: paper quadratic)" if show_ref else ")"))
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=100)
    except OSError as exc:
        raise UserError(f"cannot write plot {path}: {exc}") from None
    finally:
        plt.close(fig)


def run(args: argparse.Namespace) -> int:
    if not 0.0 <= args.soe_ref <= 1.0:
        raise UserError(f"--soe-ref must be in [0, 1], got {args.soe_ref}")
    vehicle = load_vehicle(args.vehicle)
    model = fit_named(vehicle, args.fit, soe_ref=args.soe_ref)
    report = fit_report(model, vehicle)
    paper = report if model.single_quadratic else fit_report(paper_quadratic_model(model), vehicle)
    if args.plot is not None:
        write_plot(args.plot, vehicle, model, report, paper)
    if args.json:
        out: dict[str, Any] = {
            "vehicle": vehicle.name, "source": vehicle.source,
            "fit": {"fuel_fit": model.fuel_fit, "electric_fit": model.electric_fit,
                    "fuel": FIT_DESCRIPTIONS[("fuel", model.fuel_fit)],
                    "electric": FIT_DESCRIPTIONS[("electric", model.electric_fit)],
                    "pieces_layout": "fuel_pieces / electric_pieces: [piece][speed node][c0 W, c1 W/(N m), "
                                     "c2 W/(N m)^2]; electric two_branch: piece 0 generating, 1 motoring; "
                                     "fuel envelope: piece q linear on the q-th interval between the fuel map's "
                                     "torque nodes; "
                                     "a0..b2: the paper's single quadratics (reference)"},
            "model": model.to_dict(),
            "fuel_crossing_torque_nm": fuel_crossings(model),
            "fuel_envelope_chords_nm": ([[list(c) for c in envelope_chords_nm(model, i)]
                                         for i in range(model.speeds_radps.size)]
                                        if model.fuel_fit == "envelope" else None),
            "report": report.to_dict(),
            "report_paper_quadratic": paper.to_dict(),
        }
        if args.plot is not None:
            out["plot"] = str(args.plot)
        print(json.dumps(out, indent=2))
    else:
        fit_names = (model.fuel_fit if model.fuel_fit == model.electric_fit
                     else f"fuel {model.fuel_fit}, electric {model.electric_fit}")
        print(f"convex model of {vehicle.name}: fit {fit_names}, {model.speeds_radps.size} speed nodes "
              f"({_rows(model, TABLE_ROWS).size} shown)")
        print(format_table(model, report, paper))
        print(format_summary(model, report, paper))
        if args.plot is not None:
            print(f"plot written to {args.plot}")
    return 0
