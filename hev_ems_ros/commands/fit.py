"""``hev-ems fit [--vehicle NAME|YAML] [--soe-ref 0.5] [--json] [--plot PNG]``: the convex model and its errors."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..convex_model import ConvexModel, FitReport, fit_convex_model, fit_report
from ..errors import UserError
from ..vehicle import load_vehicle
from ..vehicle.model import RPM, Vehicle

TABLE_ROWS = 10


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "fit",
        help="fit the convex model (quadratic fuel and electric power, PAPER Eq. 25-26) and report its errors",
        description="Fit P_fuel ~ a0 + a1 T_i + a2 T_i^2 and P_e ~ b0 + b1 T_e + b2 T_e^2 per shaft speed "
        "(constrained least squares, a2, b2 >= 0) on the feasible part of the vehicle's maps, freeze the "
        "battery at --soe-ref, and print the coefficients and the fit errors. The max relative error at "
        "a speed is max|fit - true| / max|true| over the fitted torque range, with the coefficients "
        "interpolated in speed (evaluated at grid nodes and midpoints).",
    )
    p.add_argument("--vehicle", default=None, metavar="NAME|YAML",
                   help="built-in vehicle name or vehicle YAML file (default: the built-in default vehicle)")
    p.add_argument("--soe-ref", type=float, default=0.5, metavar="SOE",
                   help="state of energy at which OCV, R and the current limits are frozen (default 0.5)")
    p.add_argument("--json", action="store_true",
                   help="print JSON {vehicle, model: {speeds_radps, a0..b2, battery values, ...}, report: "
                   "{per-speed and overall errors}}")
    p.add_argument("--plot", type=Path, default=None, metavar="PNG",
                   help="write a PNG: original vs fitted power at a few speeds, and the errors by speed")
    p.set_defaults(func=run)


def _fmt_pct(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{100.0 * x:.2f}"


def format_table(model: ConvexModel, report: FitReport, rows: int = TABLE_ROWS) -> str:
    idx = np.unique(np.round(np.linspace(0, model.speeds_radps.size - 1, rows)).astype(int))
    nodes = report.speeds_radps[report.at_node]
    f_err = report.fuel_max_rel_err[report.at_node]
    e_err = report.elec_max_rel_err[report.at_node]
    header = ["speed rpm", "a0 W", "a1 W/Nm", "a2 W/Nm2", "fuel err %", "b0 W", "b1 W/Nm", "b2 W/Nm2", "elec err %"]
    table = [header]
    for i in idx:
        assert abs(nodes[i] - model.speeds_radps[i]) < 1e-9
        table.append([f"{model.speeds_radps[i] / RPM:.0f}", f"{model.a0[i]:.1f}", f"{model.a1[i]:.2f}",
                      f"{model.a2[i]:.4f}", _fmt_pct(f_err[i]), f"{model.b0[i]:.1f}", f"{model.b1[i]:.2f}",
                      f"{model.b2[i]:.4f}", _fmt_pct(e_err[i])])
    widths = [max(len(r[c]) for r in table) for c in range(len(header))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in table)


def format_summary(model: ConvexModel, report: FitReport) -> str:
    return "\n".join([
        f"fuel power fit:     max rel err {_fmt_pct(report.fuel_max_rel_err_overall)} %  "
        f"(at nodes {_fmt_pct(report.fuel_max_rel_err_nodes)} %), RMS {report.fuel_rms_w_overall:.1f} W",
        f"electric power fit: max rel err {_fmt_pct(report.elec_max_rel_err_overall)} %  "
        f"(at nodes {_fmt_pct(report.elec_max_rel_err_nodes)} %), RMS {report.elec_rms_w_overall:.1f} W",
        f"frozen battery at SoE {model.soe_ref:g}: OCV {model.ocv_v:.2f} V, R {model.r_ohm:.4f} ohm, "
        f"E_max {model.energy_j / 3.6e6:.4f} kWh, i in [{model.i_min_a:.1f}, {model.i_max_a:.1f}] A",
        "fuel errors: engine speeds idle..max only (below idle the fit is the idle speed's); relative to the "
        "max |power| at each speed",
    ])


def write_plot(path: Path, vehicle: Vehicle, model: ConvexModel, report: FitReport) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    eng, mach = vehicle.engine, vehicle.machine
    k = mach.speed_ratio_to_engine
    fig, ax = plt.subplots(2, 2, figsize=(12, 8.5))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]

    w_f = np.linspace(eng.idle_speed_radps, eng.max_speed_radps, 4)
    for c, w in zip(colors, w_f):
        t = np.linspace(0.0, float(eng.max_torque_nm(w)), 80)
        ax[0, 0].plot(t, eng.fuel_lhv_j_per_g * eng.fuel_rate_gps(w, t) / 1e3, color=c, label=f"{w / RPM:.0f} rpm map")
        ax[0, 0].plot(t, model.fuel_power_w(w, t) / 1e3, color=c, ls="--", label=f"{w / RPM:.0f} rpm fit")
    ax[0, 0].set(title="Fuel power P_fuel = H_f m_f (solid: map, dashed: fit)", xlabel="engine torque [N m]",
                 ylabel="fuel power [kW]")
    ax[0, 0].legend(fontsize=8, ncol=2)

    w_top = mach.max_speed_radps / k
    w_e = np.linspace(w_top / 8.0, w_top, 4)
    for c, w in zip(colors, w_e):
        wm = k * w
        t = np.linspace(float(mach.min_torque_nm(wm)), float(mach.max_torque_nm(wm)), 120)
        ax[0, 1].plot(t, mach.electric_power_w(wm, t) / 1e3, color=c, label=f"{w / RPM:.0f} rpm map")
        ax[0, 1].plot(t, model.electric_power_w(w, t) / 1e3, color=c, ls="--", label=f"{w / RPM:.0f} rpm fit")
    ax[0, 1].axhline(0.0, color="0.7", lw=0.8)
    ax[0, 1].set(title="Electric power P_e (solid: map, dashed: fit)", xlabel="machine torque [N m]",
                 ylabel="electric power [kW]")
    ax[0, 1].legend(fontsize=8, ncol=2)

    rpm = report.speeds_radps / RPM
    ax[1, 0].plot(rpm, 100.0 * report.fuel_max_rel_err, label="fuel power")
    ax[1, 0].plot(rpm, 100.0 * report.elec_max_rel_err, label="electric power")
    ax[1, 0].set(title="Max relative error by shaft speed (max|fit-true| / max|true|)", xlabel="shaft speed [rpm]",
                 ylabel="max relative error [%]")
    ax[1, 0].legend()
    ax[1, 1].plot(rpm, report.fuel_rms_w, label="fuel power")
    ax[1, 1].plot(rpm, report.elec_rms_w, label="electric power")
    ax[1, 1].set(title="RMS error by shaft speed", xlabel="shaft speed [rpm]", ylabel="RMS error [W]")
    ax[1, 1].legend()
    for a in ax.flat:
        a.grid(True, alpha=0.3)
    fig.suptitle(f"Convex model fit: {vehicle.name}")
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
    model = fit_convex_model(vehicle, soe_ref=args.soe_ref)
    report = fit_report(model, vehicle)
    if args.plot is not None:
        write_plot(args.plot, vehicle, model, report)
    if args.json:
        out = {"vehicle": vehicle.name, "source": vehicle.source, "model": model.to_dict(), "report": report.to_dict()}
        if args.plot is not None:
            out["plot"] = str(args.plot)
        print(json.dumps(out, indent=2))
    else:
        print(f"convex model of {vehicle.name} ({model.speeds_radps.size} speeds)")
        print(format_table(model, report))
        print(format_summary(model, report))
        if args.plot is not None:
            print(f"plot written to {args.plot}")
    return 0
