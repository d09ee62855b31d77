"""Studies of many vehicles x cycles x methods x parameter sets on Dask (``hev-ems sweep``).

One case = (vehicle, cycle, method, parameter set); ``run_case`` solves it on a worker and returns one
flat row with the figures ``solve`` and ``check`` print (fuel g and L/100 km, charge-corrected, final /
min / max SoE, engine-on share, CPU time, feasibility, s_ref, ...); the gap to DP is joined afterwards
from the DP row of the same vehicle, cycle and parameters (one DP per case group, not one per case).

Parameters (``--param NAME=V1,V2``; the sweep runs the Cartesian product):
- ``section.key`` (a dot): a vehicle-file field, e.g. ``battery.modules_in_series=16,20`` or
  ``electric_machine.max_power_kw=10,15`` (parametric components are resized, map files stay);
- ``ems.NAME``: an online-EMS parameter (``online`` method; docs/ONLINE_EMS.md);
- ``soe0``, ``engine_onoff``, ``dp_soe_points``, ``fit`` (a ``--fit`` name), ``battery_losses`` (the PMP's
  Hamiltonian with them, ``solve --battery-losses``; with ``fit=envelope`` the PMP and cvx come within ~0.1 % of the
  DP, docs/CONVEX_MODEL_GAP.md), ``duration_s`` (only the cycle's first seconds): solve options.

Execution: a ``dask.distributed`` client (a LocalCluster on 127.0.0.1 by default, or an existing
scheduler). Each finished case is appended to ``DIR/cases.jsonl`` at once, so an interrupted sweep
resumes where it stopped (cases already ``ok`` are skipped). At most one case per worker thread is
submitted at a time, so a worker holds only the case it runs. A case whose worker dies is run once more,
alone on the cluster, then reported as failed if it kills its worker again; it takes no other case with it.
Results: ``results.csv``, ``results.parquet``, ``summary.png``.
"""
from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from .convex_model import FITS  # the commands' --fit names (fit_pair)
from .errors import UserError

ONLINE = "online"
OPTIONS = {"soe0": float, "engine_onoff": bool, "dp_soe_points": int, "fit": str, "battery_losses": bool,
           "duration_s": float}
ALLOWED_FAILURES = 0  # LocalCluster: no scheduler-side retry; run_sweep retries a killed case alone
FIRST_COLUMNS = ("case_id", "vehicle", "cycle", "method", "params", "status", "error", "attempts")
FIGURES = ("fuel_g", "fuel_l_per_100km", "fuel_corrected_g", "fuel_corrected_l_per_100km", "gap_to_dp_pct",
           "soe_final", "soe_min", "soe_max", "engine_on_fraction", "cpu_s", "feasible", "unmet_steps",
           "saturated_time_s", "s_ref", "distance_km", "wall_s", "worker")


def methods_available() -> tuple[str, ...]:
    """The offline methods of ``core.offline.METHODS`` (ecms when present) plus ``online``."""
    from .offline import METHODS

    return tuple(METHODS) + (ONLINE,)


@dataclass(frozen=True)
class Case:
    vehicle: str
    cycle: str
    method: str
    params: tuple[tuple[str, Any], ...] = ()

    @property
    def case_id(self) -> str:
        text = json.dumps([self.vehicle, self.cycle, self.method, list(self.params)], default=str)
        return hashlib.sha1(text.encode()).hexdigest()[:16]

    def params_dict(self) -> dict[str, Any]:
        return dict(self.params)


def parse_value(text: str) -> Any:
    t = text.strip()
    if t.lower() in ("true", "false"):
        return t.lower() == "true"
    try:
        v = int(t)
        return v
    except ValueError:
        pass
    try:
        return float(t)
    except ValueError:
        return t


def parse_params(items: list[str]) -> dict[str, list[Any]]:
    """``["NAME=V1,V2", ...]`` -> {NAME: [V1, V2]}; errors name the item."""
    out: dict[str, list[Any]] = {}
    for item in items:
        name, sep, values = item.partition("=")
        name = name.strip()
        if not sep or not name or not values.strip():
            raise UserError(f"--param {item!r}: expected NAME=V1[,V2...]")
        if "." not in name and name not in OPTIONS:
            raise UserError(f"--param {name}: unknown; give a vehicle field (section.key), ems.NAME or one of "
                            f"{', '.join(OPTIONS)}")
        vals = [parse_value(v) for v in values.split(",") if v.strip()]
        if name == "fit" and any(v not in FITS for v in vals):
            raise UserError(f"--param fit: choose from {', '.join(FITS)}")
        if name in OPTIONS and OPTIONS[name] in (int, float) and any(
                isinstance(v, bool) or not isinstance(v, (int, float)) for v in vals):
            raise UserError(f"--param {name}: expected numbers, got {values!r}")
        if name in OPTIONS and OPTIONS[name] is bool and any(not isinstance(v, bool) for v in vals):
            raise UserError(f"--param {name}: expected true or false, got {values!r}")
        if name.startswith("ems."):
            from .strategies.adaptive import validate_params

            for v in vals:
                problems = validate_params({name[4:]: v})
                if problems:
                    raise UserError(f"--param {name}: {problems[0]}")
        out[name] = vals
    return out


def build_cases(vehicles: list[str], cycles: list[str], methods: list[str],
                params: dict[str, list[Any]] | None = None) -> list[Case]:
    known = methods_available()
    bad = [m for m in methods if m not in known]
    if bad or not methods:
        raise UserError(f"--methods: unknown {', '.join(bad) or 'empty'}; choose from {', '.join(known)}")
    if not vehicles or not cycles:
        raise UserError("--vehicles and --cycles need at least one name each")
    params = params or {}
    names = sorted(params)
    combos = [tuple(zip(names, values)) for values in itertools.product(*(params[n] for n in names))] or [()]
    return [Case(v, c, m, p) for v in vehicles for c in cycles for p in combos for m in methods]


# ---------------------------------------------------------------------------------------------
# one case (runs on a worker)


def _set_field(definition: dict, dotted: str, value: Any) -> None:
    section, _, key = dotted.partition(".")
    if section not in definition or not isinstance(definition[section], dict):
        raise UserError(f"--param {dotted}: the vehicle has no section {section!r}")
    sec = definition[section]
    if "model" not in sec and key not in sec and section in ("engine", "electric_machine", "battery"):
        raise UserError(f"--param {dotted}: {section} is given by map files and has no field {key!r} "
                        "(setting it would change nothing)")
    sec[key] = value


def case_vehicle(spec: str, params: dict[str, Any]):
    """The vehicle of a case: ``spec`` loaded, with the dotted parameters set in its definition."""
    from .vehicle import load_vehicle, vehicle_from_dict
    from .vehicle.loader import vehicle_yaml_path

    vehicle = load_vehicle(spec)
    fields = {k: v for k, v in params.items() if "." in k and not k.startswith("ems.")}
    if not fields:
        return vehicle
    definition = copy.deepcopy(vehicle.definition)
    for k, v in fields.items():
        _set_field(definition, k, v)
    changed = vehicle_from_dict(definition, vehicle_yaml_path(vehicle))
    return replace(changed, source=vehicle.source)


def case_cycle(spec: str, duration_s: float | None):
    from .cycles import load_cycle

    cycle = load_cycle(spec)
    if duration_s:
        k = int((cycle.time_s <= cycle.time_s[0] + duration_s).sum())
        if k < 2:
            raise UserError(f"duration_s {duration_s:g}: shorter than the first step of {spec}")
        cycle = replace(cycle, time_s=cycle.time_s[:k], speed_mps=cycle.speed_mps[:k],
                        gear=None if cycle.gear is None else cycle.gear[:k])
    return cycle


def _scalars(d: dict) -> dict[str, Any]:
    return {k: v for k, v in d.items() if isinstance(v, (int, float, bool, str)) or v is None}


def run_case(case: Case) -> dict[str, Any]:
    """Solve one case and return its row (``status`` ok, or failed with the error: a bad parameter or an
    infeasible problem is this case's result, not a crash of the sweep)."""
    t0 = time.perf_counter()
    row: dict[str, Any] = {"case_id": case.case_id, "vehicle": case.vehicle, "cycle": case.cycle,
                           "method": case.method, "params": json.dumps(case.params_dict(), sort_keys=True),
                           "worker": f"{socket.gethostname()}:{os.getpid()}"}
    row.update({f"param.{k}": v for k, v in case.params})
    try:
        row.update(_solve(case))
        row["status"], row["error"] = "ok", None
    except Exception as exc:  # reported per case; the sweep goes on
        row["status"], row["error"] = "failed", f"{type(exc).__name__}: {exc}"
    row["wall_s"] = time.perf_counter() - t0
    return row


def _solve(case: Case) -> dict[str, Any]:
    import numpy as np

    from .convex_model import fit_named
    from .cycles import compute_demand
    from .offline import solve_offline

    p = case.params_dict()
    vehicle = case_vehicle(case.vehicle, p)
    cycle = case_cycle(case.cycle, p.get("duration_s"))
    demand = compute_demand(cycle, vehicle)
    fit = p.get("fit", "two_branch")
    model = fit_named(vehicle, fit)
    soe0 = float(p.get("soe0", 0.5))
    onoff = bool(p.get("engine_onoff", True))
    base = {"vehicle_name": vehicle.name, "distance_km": demand.distance_m / 1000.0}
    if case.method == ONLINE:
        from .online_eval import simulate_online
        from .strategies.adaptive import OnlineEms

        ref = solve_offline(vehicle, demand, ("pmp",), engine_onoff=True, soe0=soe0, model=model, progress=False)
        ems = OnlineEms(vehicle, "adaptive", {k[4:]: v for k, v in p.items() if k.startswith("ems.")}, model=model)
        score, _, log = simulate_online(vehicle, demand, ems, soe0, s_ref=ref.s_ref)
        out = dict(base, **_scalars(score.to_dict()))
        out["s_ref"] = ref.s_ref
        out.update(saturated_steps=log.count("SATURATED"), fallback_steps=log.count("FALLBACK"),
                   s_min=float(min(log.equivalence_factor)), s_max=float(max(log.equivalence_factor)),
                   decide_p50_us=float(np.percentile(log.decide_s, 50) * 1e6),
                   decide_p99_us=float(np.percentile(log.decide_s, 99) * 1e6))
        return out
    dp_options = {"n_soe": int(p["dp_soe_points"])} if "dp_soe_points" in p else None
    run = solve_offline(vehicle, demand, (case.method,), engine_onoff=onoff, soe0=soe0, dp_options=dp_options,
                        model=model, progress=False, pmp_battery_losses=bool(p.get("battery_losses", False)))
    summary = run.runs[case.method].summary()
    out = dict(base, **_scalars(summary))
    out["s_ref"] = run.s_ref
    return out


# ---------------------------------------------------------------------------------------------
# the sweep (client side)


def local_cluster(workers: int | None = None):
    """A LocalCluster of ``workers`` single-threaded processes (default: one per core), scheduler and
    workers (and their HTTP endpoints) on 127.0.0.1 only, no dashboard: nothing leaves the machine."""
    import dask
    from distributed import LocalCluster

    # a worker death fails the case at once (KilledWorker); run_sweep runs it once more, alone
    dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES})
    n = workers or os.cpu_count() or 1
    env = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")}
    # dashboard off; the scheduler's small HTTP server (health / metrics routes) on 127.0.0.1, any free port
    return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                        dashboard_address=None, worker_dashboard_address=None, env=env, silence_logs=50,
                        scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"})


def read_done(path: Path) -> dict[str, dict]:
    """Rows of ``cases.jsonl`` by case id (the last line of a case wins; a torn last line is ignored)."""
    done: dict[str, dict] = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            done[row["case_id"]] = row
    return done


def add_gaps(rows: list[dict]) -> None:
    """gap_to_dp_pct of every ok row whose DP row (same vehicle, cycle, params) is ok."""
    dp = {(r["vehicle"], r["cycle"], r["params"]): r for r in rows if r["method"] == "dp" and r["status"] == "ok"}
    for r in rows:
        ref = dp.get((r["vehicle"], r["cycle"], r["params"]))
        r["gap_to_dp_pct"] = None
        if ref is not None and r["status"] == "ok" and r["method"] != "dp":
            r["gap_to_dp_pct"] = 100.0 * (r["fuel_corrected_g"] - ref["fuel_corrected_g"]) / ref["fuel_corrected_g"]


def pending(cases: list[Case], out_dir: Path) -> list[Case]:
    """The cases of ``cases`` not yet ``ok`` in ``out_dir/cases.jsonl``."""
    done = read_done(Path(out_dir) / "cases.jsonl")
    return [c for c in cases if done.get(c.case_id, {}).get("status") != "ok"]


def _failed_row(case: Case, err: BaseException | None) -> dict[str, Any]:
    row: dict[str, Any] = {"case_id": case.case_id, "vehicle": case.vehicle, "cycle": case.cycle,
                           "method": case.method, "params": json.dumps(case.params_dict(), sort_keys=True),
                           "status": "failed", "error": f"{type(err).__name__}: {err}"}
    row.update({f"param.{k}": v for k, v in case.params})
    return row


def _killed(err: BaseException | None) -> bool:
    return type(err).__name__ == "KilledWorker"


def _run_all(client, cases: list[Case], case_fn, in_flight: int, on_done: Callable) -> None:
    """Submit ``cases`` keeping at most ``in_flight`` running or queued (one per worker thread: a worker
    holds only the case it runs); ``on_done(case, row or None, error)`` as each one ends."""
    from distributed import as_completed

    pending_cases = list(reversed(cases))
    futures: dict = {}

    def submit() -> None:
        case = pending_cases.pop()
        fut = client.submit(case_fn, case, key=f"hev-ems-case-{case.case_id}-{time.time_ns()}", pure=False)
        futures[fut] = case
        queue.add(fut)

    queue = as_completed()
    for _ in range(min(in_flight, len(pending_cases))):
        submit()
    for fut in queue:
        case = futures.pop(fut)
        if fut.status == "finished":
            on_done(case, fut.result(), None)
        else:
            on_done(case, None, fut.exception())
        fut.release()
        if pending_cases:
            submit()


def run_sweep(cases: list[Case], out_dir: Path, client, progress: bool = False,
              case_fn: Callable[[Case], dict] = run_case, echo: Callable[[str], None] | None = None) -> list[dict]:
    """Run the cases not yet ``ok`` in ``out_dir/cases.jsonl`` on ``client``; return every case's row
    (in ``cases`` order) with the gap to DP and ``attempts`` (runs of the case over all sweeps into this
    folder, the retry after a worker death included).

    A case whose worker died (``KilledWorker``) is run once more at the end, alone on the cluster: a case
    that was only next to the culprit then succeeds, the culprit kills its worker again and is reported.
    """
    from tqdm import tqdm

    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot write to {out_dir}: {exc.strerror or exc}") from None
    log_path = out_dir / "cases.jsonl"
    done = read_done(log_path)
    todo = [c for c in cases if done.get(c.case_id, {}).get("status") != "ok"]
    if todo and client is None:
        raise UserError("sweep: cases to run but no dask client")
    bar = tqdm(total=len(cases), initial=len(cases) - len(todo), desc="sweep", unit="case", disable=not progress,
               dynamic_ncols=True)
    threads = max(1, sum(client.nthreads().values())) if todo else 1
    runs = {c.case_id: int(done.get(c.case_id, {}).get("attempts", 0)) for c in todo}
    killed: list[Case] = []

    with log_path.open("a") as log:
        def record(case: Case, row: dict | None, err: BaseException | None, retry_allowed: bool) -> None:
            runs[case.case_id] += 1
            if row is None and _killed(err) and retry_allowed:
                killed.append(case)  # decided after the others: this case or a neighbour killed the worker
                return
            row = row if row is not None else _failed_row(case, err)
            row["attempts"] = runs[case.case_id]
            done[case.case_id] = row
            log.write(json.dumps(row, default=float) + "\n")
            log.flush()
            bar.update(1)
            if echo and row["status"] != "ok":
                echo(f"failed: {case.vehicle} {case.cycle} {case.method} {row['params']}: {row['error']}")

        _run_all(client, todo, case_fn, threads, lambda c, r, e: record(c, r, e, True))
        for case in killed:  # one at a time: a worker death now is this case's own
            _run_all(client, [case], case_fn, 1, lambda c, r, e: record(c, r, e, False))
    bar.close()
    rows = [dict(done[c.case_id]) for c in cases]
    add_gaps(rows)
    return rows


def columns(rows: list[dict]) -> list[str]:
    extra = sorted({k for r in rows for k in r} - set(FIRST_COLUMNS) - set(FIGURES))
    params = [k for k in extra if k.startswith("param.")]
    return list(FIRST_COLUMNS) + params + list(FIGURES) + [k for k in extra if not k.startswith("param.")]


def write_results(rows: list[dict], out_dir: Path) -> list[Path]:
    """results.csv, results.parquet and summary.png in ``out_dir``."""
    import csv

    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = columns(rows)
    csv_path, pq_path = Path(out_dir) / "results.csv", Path(out_dir) / "results.parquet"
    with csv_path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        w.writerows([{k: ("" if r.get(k) is None else r.get(k)) for k in cols} for r in rows])
    data = {}
    for k in cols:
        vals = [r.get(k) for r in rows]
        kinds = {type(v) for v in vals if v is not None}
        if kinds <= {int, float} and kinds:
            vals = [None if v is None else float(v) for v in vals] if float in kinds else vals
        elif kinds - {bool} and len(kinds) > 1 or kinds == {str} or not kinds:
            vals = [None if v is None else str(v) for v in vals]
        data[k] = vals
    pq.write_table(pa.table(data), pq_path)
    png = summary_plot(rows, Path(out_dir) / "summary.png")
    return [csv_path, pq_path] + ([png] if png else [])


def summary_plot(rows: list[dict], path: Path) -> Path | None:
    """Corrected fuel (L/100 km) of every ok case: one panel per vehicle, groups of cycle x params,
    one bar per method."""
    ok = [r for r in rows if r["status"] == "ok"]
    if not ok:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    vehicles = list(dict.fromkeys(r["vehicle"] for r in ok))
    methods = list(dict.fromkeys(r["method"] for r in ok))
    fig, axes = plt.subplots(len(vehicles), 1, figsize=(max(6.0, 1.2 * len(ok) / len(vehicles)), 3.2 * len(vehicles)),
                             squeeze=False)
    width = 0.8 / len(methods)
    for ax, v in zip(axes[:, 0], vehicles):
        groups = list(dict.fromkeys((r["cycle"], r["params"]) for r in ok if r["vehicle"] == v))
        for j, m in enumerate(methods):
            vals = [next((r["fuel_corrected_l_per_100km"] for r in ok if r["vehicle"] == v and r["method"] == m
                          and (r["cycle"], r["params"]) == g), math.nan) for g in groups]
            ax.bar(np.arange(len(groups)) + (j - (len(methods) - 1) / 2) * width, vals, width, label=m)
        labels = [c if p == "{}" else f"{c}\n{_short_params(p)}" for c, p in groups]
        ax.set_xticks(np.arange(len(groups)), labels, fontsize=7)
        ax.set_ylabel("corrected L/100 km")
        ax.set_title(v)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7, ncol=len(methods))
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _short_params(text: str) -> str:
    return ", ".join(f"{k.split('.')[-1]}={v}" for k, v in json.loads(text).items())
