"""Drive cycles: the bundled ones, CSV loading and validation, gear choice and the per-step demand.

A cycle file is a CSV ``time_s,speed_kmh[,gear]`` with a uniform time step (docs/DESIGN.md, Cycle files).
The demand follows ``docs/PLANT.md`` (Time; Road and wheel, Eq. 1-3; Gear and gearbox, Eq. 4-5) exactly:
step k is the interval [t_k, t_k+1] with the mean speed of its two samples, and every array of a
:class:`Demand` has one entry per step (N = samples - 1).
"""
from __future__ import annotations

import csv
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputFileError, UserError

KMH = 1.0 / 3.6  # m/s per km/h

#: The bundled cycles, in the order ``hev-ems cycles`` lists them.
BUNDLED_CYCLES = (
    "nedc",
    "artemis_urban",
    "artemis_rural",
    "artemis_motorway_130",
    "artemis_motorway_150",
    "wltc_class3b",
    "udds",
    "ftp75",
    "hwfet",
    "us06",
)

REQUIRED_COLUMNS = ("time_s", "speed_kmh")
GEAR_COLUMN = "gear"
MIN_SAMPLES = 2  # one step
TIME_STEP_TOLERANCE_S = 1e-6
# Plausibility bounds: outside them a demand overflows to inf/NaN (v^2, dv/dt) or is meaningless.
MAX_SPEED_KMH = 500.0
TIME_STEP_RANGE_S = (1e-3, 3600.0)
MAX_GEAR = 255  # PowertrainDemand.gear is uint8; a gear above the vehicle's count is capped (docs/PLANT.md)
SHIFT_IDLE_MARGIN = 1.1  # default shift rule: candidate gears keep w_dem >= 1.1 w_idle


@dataclass(frozen=True)
class Cycle:
    """A drive cycle: samples (t_k, v_k[, gear_k]), k = 0..N, SI units.

    ``gear`` is the gear used during the interval that ends at each sample (0 = neutral), or None
    when the cycle leaves the choice to the vehicle's shift rule. ``source`` is the file read.
    """

    name: str
    time_s: np.ndarray
    speed_mps: np.ndarray
    gear: np.ndarray | None
    source: str

    @property
    def samples(self) -> int:
        return int(self.time_s.size)

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1] - self.time_s[0])

    @property
    def distance_m(self) -> float:
        """Sum of vbar_k dt_k (docs/PLANT.md, Time)."""
        return float(np.sum(0.5 * (self.speed_mps[:-1] + self.speed_mps[1:]) * np.diff(self.time_s)))


# ----------------------------------------------------------------------------------------------
# Finding and loading


def bundled_cycles_dir() -> Path:
    """The folder holding the bundled CSVs: the repo's ``cycles/`` next to the package, else the
    installed copy in ``sys.prefix/share/hev-ems/cycles``."""
    here = Path(__file__).resolve().parents[2] / "cycles"
    if (here / f"{BUNDLED_CYCLES[0]}.csv").is_file():
        return here
    return Path(sys.prefix) / "share" / "hev-ems" / "cycles"


def bundled_cycle_names() -> tuple[str, ...]:
    return BUNDLED_CYCLES


def _looks_like_path(text: str) -> bool:
    if text.lower().endswith(".csv") or "/" in text or "\\" in text:
        return True
    return text.strip().lower().replace("-", "_") not in BUNDLED_CYCLES and Path(text).is_file()


def load_cycle(name_or_path: str | Path) -> Cycle:
    """A bundled cycle by name (``"nedc"``, case-insensitive) or a CSV file by path."""
    if isinstance(name_or_path, Path) or _looks_like_path(str(name_or_path)):
        return read_cycle_csv(Path(name_or_path))
    key = str(name_or_path).strip().lower().replace("-", "_")
    if key not in BUNDLED_CYCLES:
        raise UserError(f"unknown cycle {str(name_or_path)!r}: give a CSV path or one of the bundled "
                        f"cycles: {', '.join(BUNDLED_CYCLES)}")
    path = bundled_cycles_dir() / f"{key}.csv"
    if not path.is_file():
        raise UserError(f"bundled cycle {key!r} not found: looked for {path}")
    return read_cycle_csv(path, name=key)


def _parse_number(path: Path, text: str | None, line: int, column: str) -> float:
    where = f"line {line}, {column}"
    if text is None or text.strip() == "":
        raise InputFileError(path, "empty cell", where)
    try:
        value = float(text)
    except ValueError:
        raise InputFileError(path, f"not a number: {text.strip()!r}", where) from None
    if not math.isfinite(value):
        raise InputFileError(path, f"not a finite number: {text.strip()!r}", where)
    return value


def read_cycle_csv(path: Path, name: str | None = None) -> Cycle:
    """Read and validate a cycle CSV. Rows are named by their line in the file (header = line 1)."""
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise InputFileError(path, "no such file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputFileError(path, f"cannot read: {exc}") from None
    # keep file line numbers, drop blank lines
    numbered = [(i + 1, r) for i, r in enumerate(rows) if any(c.strip() for c in r)]
    if not numbered:
        raise InputFileError(path, "empty file: expected a header 'time_s,speed_kmh[,gear]'")
    header_line, header = numbered[0]
    columns = [c.strip() for c in header]
    for col in REQUIRED_COLUMNS:
        if col not in columns:
            raise InputFileError(path, f"missing column {col!r} (header has: {', '.join(columns)}; "
                                 "expected time_s,speed_kmh[,gear])", f"line {header_line}")
    index = {c: columns.index(c) for c in (*REQUIRED_COLUMNS, GEAR_COLUMN) if c in columns}
    data = numbered[1:]
    if len(data) < MIN_SAMPLES:
        raise InputFileError(path, f"too few rows: {len(data)} sample(s), at least {MIN_SAMPLES} needed")

    values = {c: np.empty(len(data)) for c in index}
    for k, (line, row) in enumerate(data):
        for col, j in index.items():
            values[col][k] = _parse_number(path, row[j] if j < len(row) else None, line, col)
    lines = [line for line, _ in data]

    time_s, speed_kmh = values["time_s"], values["speed_kmh"]
    neg = np.flatnonzero(speed_kmh < 0.0)
    if neg.size:
        k = int(neg[0])
        raise InputFileError(path, f"negative speed {speed_kmh[k]:g} km/h", f"line {lines[k]}, speed_kmh")
    fast = np.flatnonzero(speed_kmh > MAX_SPEED_KMH)
    if fast.size:
        k = int(fast[0])
        raise InputFileError(path, f"implausible speed {speed_kmh[k]:g} km/h (above {MAX_SPEED_KMH:g} km/h)",
                             f"line {lines[k]}, speed_kmh")
    dt = np.diff(time_s)
    bad = np.flatnonzero(dt <= 0.0)
    if bad.size:
        k = int(bad[0]) + 1
        raise InputFileError(path, f"time does not increase ({time_s[k - 1]:g} s, then {time_s[k]:g} s)",
                             f"line {lines[k]}, time_s")
    bad = np.flatnonzero(np.abs(dt - dt[0]) > TIME_STEP_TOLERANCE_S)
    if bad.size:
        k = int(bad[0]) + 1
        raise InputFileError(path, f"non-uniform time step: {dt[k - 1]:g} s here, {dt[0]:g} s at the start",
                             f"line {lines[k]}, time_s")
    if not TIME_STEP_RANGE_S[0] <= dt[0] <= TIME_STEP_RANGE_S[1]:
        raise InputFileError(path, f"time step {dt[0]:g} s outside [{TIME_STEP_RANGE_S[0]:g}, "
                             f"{TIME_STEP_RANGE_S[1]:g}] s", f"line {lines[1]}, time_s")
    gear = None
    if GEAR_COLUMN in values:
        g = values[GEAR_COLUMN]
        bad = np.flatnonzero((g < 0.0) | (g > MAX_GEAR) | (g != np.round(g)))
        if bad.size:
            k = int(bad[0])
            raise InputFileError(path, f"gear must be a non-negative integer (at most {MAX_GEAR}), got {g[k]:g}",
                                 f"line {lines[k]}, gear")
        gear = g.astype(np.int64)
    return Cycle(name=name or path.stem, time_s=time_s, speed_mps=speed_kmh * KMH, gear=gear, source=str(path))


def describe(cycle: Cycle) -> dict:
    """Summary figures; the mean speed is distance over duration, idle included."""
    distance_km = cycle.distance_m / 1000.0
    return {
        "name": cycle.name,
        "samples": cycle.samples,
        "duration_s": cycle.duration_s,
        "distance_km": distance_km,
        "max_speed_kmh": round(float(np.max(cycle.speed_mps)) * 3.6, 9),  # undo the /3.6 round-off
        "mean_speed_kmh": distance_km / (cycle.duration_s / 3600.0),
        "has_gears": cycle.gear is not None,
        "source": cycle.source,
    }


# ----------------------------------------------------------------------------------------------
# Demand (docs/PLANT.md: Time, Road and wheel, Gear and gearbox)


@dataclass(frozen=True)
class Demand:
    """What the powertrain must deliver at each step k = 0..N-1 (arrays of length N, SI).

    ``time_s`` is the start of the step, ``speed_mps`` the step's mean speed. ``gear`` 0 = neutral:
    shaft disconnected (``shaft_speed_radps`` = ``shaft_torque_nm`` = 0) while ``wheel_torque_nm``
    (<= 0) keeps the braking that the friction brakes take. ``gear_source`` is ``"cycle"`` or the
    name of the shift rule that chose the gears.
    """

    name: str
    time_s: np.ndarray
    dt_s: np.ndarray
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    gear: np.ndarray
    wheel_speed_radps: np.ndarray
    wheel_torque_nm: np.ndarray
    gear_ratio: np.ndarray
    gearbox_efficiency: np.ndarray
    shaft_speed_radps: np.ndarray
    shaft_torque_nm: np.ndarray
    distance_m: float
    gear_source: str = "cycle"

    @property
    def steps(self) -> int:
        return int(self.dt_s.size)


def road_load(cycle: Cycle, body) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(dt, vbar, a, w_0, T_0) per step (Eq. 1-3): F = m a + F_roll + F_aero, T_0 = F R_wheel."""
    dt = np.diff(cycle.time_s)
    vbar = 0.5 * (cycle.speed_mps[:-1] + cycle.speed_mps[1:])
    accel = np.diff(cycle.speed_mps) / dt
    w0, t0 = wheel_load(vbar, accel, body)
    return dt, vbar, accel, w0, t0


def wheel_load(vbar: np.ndarray, accel: np.ndarray, body) -> tuple[np.ndarray, np.ndarray]:
    """(w_0, T_0) per step for mean speeds ``vbar`` and accelerations ``accel`` (Eq. 1-3)."""
    f_roll = np.where(vbar > 0.0, body.mass_kg * body.gravity_mps2 * body.rolling_resistance_coeff, 0.0)
    f_aero = 0.5 * body.air_density_kg_m3 * body.frontal_area_m2 * body.drag_coefficient * vbar**2
    force = body.mass_kg * accel + f_roll + f_aero
    return vbar / body.wheel_radius_m, force * body.wheel_radius_m


def shaft_load(vehicle, vbar: np.ndarray, accel: np.ndarray, gear: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(w_dem, T_dem) of ``vehicle`` for given mean speeds, accelerations and gears (Eq. 1-5)."""
    tr = vehicle.transmission
    w0, t0 = wheel_load(vbar, accel, vehicle.body)
    ratio = tr.ratio(gear).astype(float)
    eta = np.asarray(tr.efficiency(gear, w0, t0), dtype=float)
    return w0 * ratio, eq5_shaft_torque(t0, eta, ratio)


def eq5_shaft_torque(wheel_torque_nm: np.ndarray, eta: np.ndarray, ratio: np.ndarray) -> np.ndarray:
    """Eq. 5: T_0 / (eta r) when T_0 >= 0, T_0 eta / r when T_0 < 0; 0 where r = 0 (neutral)."""
    safe_r = np.where(ratio > 0.0, ratio, 1.0)
    t = np.where(wheel_torque_nm >= 0.0, wheel_torque_nm / (eta * safe_r), wheel_torque_nm * eta / safe_r)
    return np.where(ratio > 0.0, t, 0.0)


def default_shift_rule(vehicle, wheel_speed_radps: np.ndarray, wheel_torque_nm: np.ndarray) -> np.ndarray:
    """docs/PLANT.md's default shift rule, vectorised over steps; returns gears 1..n.

    Candidates: 1.1 w_idle <= w_dem <= engine max speed and k_em w_dem <= machine max speed.
    Take the highest candidate in which the engine alone can give T_dem (0 <= T_dem <= T_max(w_dem):
    the engine has no braking torque), else the highest in which engine + machine can
    (k_em T_e,min(k_em w_dem) <= T_dem <= T_max(w_dem) + k_em T_e,max(k_em w_dem); torque limits
    only, not battery limits), else the lowest candidate; no candidate: first gear.
    """
    tr, eng, em = vehicle.transmission, vehicle.engine, vehicle.machine
    n_steps, n_gears = wheel_speed_radps.size, tr.n_gears
    gears = np.broadcast_to(np.arange(1, n_gears + 1), (n_steps, n_gears))
    w0 = np.broadcast_to(wheel_speed_radps[:, None], gears.shape)
    t0 = np.broadcast_to(wheel_torque_nm[:, None], gears.shape)
    ratio = tr.ratio(gears)
    eta = tr.efficiency(gears, w0, t0)
    w_dem = w0 * ratio
    t_dem = eq5_shaft_torque(t0, eta, ratio)
    k_em = em.speed_ratio_to_engine
    w_em = k_em * w_dem
    cand = ((w_dem >= SHIFT_IDLE_MARGIN * eng.idle_speed_radps) & (w_dem <= eng.max_speed_radps)
            & (w_em <= em.max_speed_radps))
    t_eng_max = eng.max_torque_nm(w_dem)
    engine_alone = cand & (t_dem >= 0.0) & (t_dem <= t_eng_max)
    combined = cand & (t_dem >= k_em * em.min_torque_nm(w_em)) & (t_dem <= t_eng_max + k_em * em.max_torque_nm(w_em))

    def highest(mask: np.ndarray) -> np.ndarray:
        return n_gears - np.argmax(mask[:, ::-1], axis=1)  # 1-based

    gear = np.ones(n_steps, dtype=np.int64)
    any_cand = cand.any(axis=1)
    gear[any_cand] = (np.argmax(cand, axis=1) + 1)[any_cand]  # lowest candidate
    any_comb = combined.any(axis=1)
    gear[any_comb] = highest(combined)[any_comb]
    any_eng = engine_alone.any(axis=1)
    gear[any_eng] = highest(engine_alone)[any_eng]
    return gear


def compute_demand(cycle: Cycle, vehicle) -> Demand:
    """The per-step demand of ``cycle`` on ``vehicle`` (docs/PLANT.md, Time / Road and wheel / Gear)."""
    tr = vehicle.transmission
    dt, vbar, accel, w0, t0 = road_load(cycle, vehicle.body)
    if cycle.gear is not None:
        gear = np.minimum(cycle.gear[1:], tr.n_gears).astype(np.int64)
        gear[(gear == 0) & (t0 > 0.0)] = 1  # neutral under traction: first gear
        gear_source = "cycle"
    else:
        rule = tr.shift_rule
        if rule != "default":
            raise UserError(f"vehicle {vehicle.name!r}: shift rule {rule!r} is not implemented "
                            "(known: default); give a cycle with a gear column")
        gear = default_shift_rule(vehicle, w0, t0)
        gear[vbar <= 0.0] = 1  # standstill: first gear, w_dem = 0
        gear_source = f"shift rule: {rule}"
    ratio = tr.ratio(gear).astype(float)
    eta = np.asarray(tr.efficiency(gear, w0, t0), dtype=float)
    shaft_speed = w0 * ratio  # neutral: r = 0 -> w_dem = 0
    shaft_torque = eq5_shaft_torque(t0, eta, ratio)  # neutral (T_0 <= 0 here): 0, friction brakes take T_0
    return Demand(
        name=cycle.name,
        time_s=cycle.time_s[:-1].copy(),
        dt_s=dt,
        speed_mps=vbar,
        accel_mps2=accel,
        gear=gear,
        wheel_speed_radps=w0,
        wheel_torque_nm=t0,
        gear_ratio=ratio,
        gearbox_efficiency=eta,
        shaft_speed_radps=shaft_speed,
        shaft_torque_nm=shaft_torque,
        distance_m=float(np.sum(vbar * dt)),
        gear_source=gear_source,
    )
