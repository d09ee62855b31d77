"""Load and validate vehicle definitions (YAML ``format: hev-ems/vehicle-1`` + CSV long tables).

A component is given either by map files (CSV next to the YAML, units in the column names, extra
columns ignored) or by a parametric model (``model: willans`` etc., see ``parametric.py`` and
docs/VEHICLE.md), which is turned into the same tables. Every problem raises ``InputFileError``
naming the file, the field or row, and the reason.

Map handling (docs/PLANT.md is the reference):
- Engine fuel map: the grid may extend above the full-load curve; those nodes are kept as
  interpolation neighbours only (the plant never operates above T_max(w)). Torque below the grid is
  extrapolated linearly, floored at 0 g/s.
- Machine efficiency map: the 0 rpm row and the T = 0 column are dropped (not physical in most data
  sets); motoring and generating use their own sub-grids on |T|. A map with only one torque sign
  serves both. Values must lie in (0, 1] on the points kept; the plant floors eta at 0.5.
- Gearbox efficiency map: optional, used only with ``use_efficiency_map: true``; values in [0, 1],
  floored at 0.5 when used (spin-loss points near T = 0 are 0 in ADVISOR data).
"""
from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..errors import InputFileError, UserError
from .maps import Curve, Grid
from .model import RPM, Battery, Body, ElectricMachine, Engine, EngineStart, Transmission, Vehicle

FORMAT = "hev-ems/vehicle-1"
DATA_DIR = Path(__file__).parent / "data"
DEFAULT_VEHICLE = "default"
ETA_FLOOR = 0.5
# No number in a vehicle file (SI or rpm, W, V, ohm, g/s) comes near this; beyond it the demand and
# the plant overflow to inf/NaN (e.g. mass x acceleration, torque x speed).
MAX_MAGNITUDE = 1e9

Tables = dict[str, np.ndarray]

# The default start model (docs/VEHICLE.md, "Engine starts", has the sources and the reasoning), used
# when a vehicle file's engine has no ``start`` section:
START_IDLE_FUEL_S = 3.0  # start fuel = this many seconds of the engine's idle fuel m_f(w_idle, 0)
START_INERTIA_KGM2 = 0.1  # engine rotating inertia (ADVISOR's fc_inertia placeholder)
START_RAMP_S = 0.3  # cranking time from 0 to idle speed with a crankshaft machine
START_FRICTION_EFFICIENCY = 0.4  # Willans e: friction power at idle = e x the idle fuel power
START_CRANK_EFFICIENCY = 0.85  # machine + inverter efficiency while cranking
START_MIN_ON_S = 3.0
START_MIN_OFF_S = 3.0
START_KEYS = ("fuel_g", "electric_energy_j", "min_on_s", "min_off_s")


# ---------------------------------------------------------------------------------------------
# small readers with precise errors


def read_text(path: Path) -> str:
    """A text file's content, or an InputFileError naming the file and why it cannot be read."""
    try:
        return Path(path).read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputFileError(path, "file not found") from None
    except IsADirectoryError:
        raise InputFileError(path, "is a directory, not a file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(path, f"cannot read: {exc}") from None


def read_table(path: Path, columns: tuple[str, ...], optional: tuple[str, ...] = ()) -> Tables:
    """Read a CSV long table; return the named columns as float arrays (extra columns ignored)."""
    return parse_table(read_text(path), path, columns, optional)


def parse_table(text: str, path: Path | str, columns: tuple[str, ...], optional: tuple[str, ...] = ()) -> Tables:
    try:
        rows = list(csv.reader(io.StringIO(text)))
    except csv.Error as exc:  # e.g. a field longer than the csv module's limit
        raise InputFileError(path, f"not a readable CSV table: {exc}") from None
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise InputFileError(path, "empty file (expected a header with " + ",".join(columns) + ")")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in columns if c not in header]
    if missing:
        raise InputFileError(path, f"missing column(s) {', '.join(missing)}; the header has {', '.join(header)}")
    wanted = list(columns) + [c for c in optional if c in header]
    idx = {c: header.index(c) for c in wanted}
    if len(rows) < 2:
        raise InputFileError(path, "no data rows")
    out = {c: np.empty(len(rows) - 1) for c in wanted}
    for r, row in enumerate(rows[1:], start=2):
        for c in wanted:
            cell = row[idx[c]].strip() if idx[c] < len(row) else ""
            try:
                value = float(cell)
            except ValueError:
                raise InputFileError(path, f"not a number: {cell!r}", field=f"row {r}, column {c}") from None
            if not math.isfinite(value):
                raise InputFileError(path, f"{cell!r} is not a finite number", field=f"row {r}, column {c}")
            if abs(value) > MAX_MAGNITUDE:
                raise InputFileError(path, f"{cell!r} is implausibly large (|value| > {MAX_MAGNITUDE:g})",
                                     field=f"row {r}, column {c}")
            out[c][r - 2] = value
    return out


def _finite_float(raw: int | float) -> float | None:
    """float(raw) when finite; None for NaN, inf and integers too large for a float."""
    try:
        value = float(raw)
    except OverflowError:
        return None
    return value if math.isfinite(value) else None


def _short(raw: object, limit: int = 60) -> str:
    """repr(raw) cut to ``limit`` characters (a 400-digit integer stays readable)."""
    text = repr(raw)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class _Section:
    """Typed access to one YAML section with errors naming ``section.field``."""

    def __init__(self, data: Any, name: str, path: Path | str) -> None:
        if not isinstance(data, Mapping):
            raise InputFileError(path, "missing or not a mapping", field=name)
        self.data, self.name, self.path = data, name, path

    def _field(self, key: str) -> str:
        return f"{self.name}.{key}"

    def has(self, key: str) -> bool:
        return key in self.data and self.data[key] is not None

    def number(self, key: str, default: float | None = None, *, positive: bool = False,
               non_negative: bool = False, unit_interval: bool = False) -> float:
        if not self.has(key):
            if default is None:
                raise InputFileError(self.path, "required field is missing", field=self._field(key))
            return float(default)
        raw = self.data[key]
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise InputFileError(self.path, f"expected a number, got {raw!r}", field=self._field(key))
        value = _finite_float(raw)
        if value is None:
            raise InputFileError(self.path, f"{_short(raw)} is not a finite number", field=self._field(key))
        if abs(value) > MAX_MAGNITUDE:
            raise InputFileError(self.path, f"{_short(raw)} is implausibly large (|value| > {MAX_MAGNITUDE:g})",
                                 field=self._field(key))
        if positive and value <= 0:
            raise InputFileError(self.path, f"must be > 0, got {raw}", field=self._field(key))
        if non_negative and value < 0:
            raise InputFileError(self.path, f"must be >= 0, got {raw}", field=self._field(key))
        if unit_interval and not 0 < value <= 1:
            raise InputFileError(self.path, f"must be in (0, 1], got {raw}", field=self._field(key))
        return value

    def numbers(self, key: str, length: int | None = None) -> list[float]:
        raw = self.data.get(key)
        if not isinstance(raw, (list, tuple)) or not raw:
            raise InputFileError(self.path, "expected a non-empty list of numbers", field=self._field(key))
        if length is not None and len(raw) != length:
            raise InputFileError(self.path, f"expected {length} numbers, got {len(raw)}", field=self._field(key))
        out = []
        for v in raw:
            value = None if isinstance(v, bool) or not isinstance(v, (int, float)) else _finite_float(v)
            if value is not None and abs(value) > MAX_MAGNITUDE:
                raise InputFileError(self.path, f"implausibly large: {_short(v)} (|value| > {MAX_MAGNITUDE:g})",
                                     field=self._field(key))
            if value is None:
                raise InputFileError(self.path, f"not a finite number: {_short(v)}", field=self._field(key))
            out.append(value)
        return out

    def file(self, key: str) -> Path:
        raw = self.data.get(key)
        if not isinstance(raw, str) or not raw:
            raise InputFileError(self.path, "expected a CSV file name", field=self._field(key))
        return Path(self.path).parent / raw


# ---------------------------------------------------------------------------------------------
# tables -> maps


def _parametric(build, sec: _Section, yaml_path: Path, section: str) -> dict:
    """Tables of a parametric component; parameters that make them overflow or non-finite are an
    InputFileError naming ``<section>.model`` (the model checks its parameters one by one, this
    catches combinations)."""
    try:
        built = build(sec.data, str(yaml_path))
    except ArithmeticError as exc:  # ZeroDivisionError, OverflowError in scalar maths
        raise InputFileError(yaml_path, f"the parameters give no valid tables ({exc})", field=f"{section}.model") \
            from None

    def arrays(obj):
        if isinstance(obj, np.ndarray):
            yield obj
        elif isinstance(obj, Mapping):
            for v in obj.values():
                yield from arrays(v)

    for a in arrays(built):
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise InputFileError(yaml_path, "the parameters give non-finite table values", field=f"{section}.model")
    return built


def _grid(t: Tables, xkey: str, ykey: str, zkey: str, path: Path | str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A long table on a full rectangular grid -> (x axis, y axis, z[x, y])."""
    x_axis, y_axis = np.unique(t[xkey]), np.unique(t[ykey])
    n = t[xkey].size
    if x_axis.size < 2 or y_axis.size < 2:
        raise InputFileError(path, f"a map needs at least 2 values of {xkey} and of {ykey}")
    i = np.searchsorted(x_axis, t[xkey])
    j = np.searchsorted(y_axis, t[ykey])
    # Name the first duplicated point and the first missing one (by value: sub-tables have no file rows).
    cell = i * y_axis.size + j
    counts = np.bincount(cell, minlength=x_axis.size * y_axis.size)
    if np.any(counts != 1):
        problems = []
        if np.any(counts > 1):
            c = int(np.argmax(counts > 1))
            problems.append(f"duplicated point {xkey}={x_axis[c // y_axis.size]:g}, {ykey}={y_axis[c % y_axis.size]:g}")
        if np.any(counts == 0):
            c = int(np.argmax(counts == 0))
            problems.append(f"missing point {xkey}={x_axis[c // y_axis.size]:g}, {ykey}={y_axis[c % y_axis.size]:g}")
        raise InputFileError(
            path, f"not a full grid ({n} rows for {x_axis.size} {xkey} x {y_axis.size} {ykey} values): "
            + "; ".join(problems))
    z = np.empty((x_axis.size, y_axis.size))
    z[i, j] = t[zkey]
    return x_axis, y_axis, z


def _curve(t: Tables, xkey: str, ykey: str, path: Path | str) -> Curve:
    x = t[xkey]
    if x.size < 1:
        raise InputFileError(path, "no rows")
    d = np.diff(x)
    if np.any(d <= 0):
        r = int(np.argmax(d <= 0)) + 3  # data row number of the offending value (header = row 1)
        raise InputFileError(path, "must be strictly increasing (sorted, no duplicates)",
                             field=f"row {r}, column {xkey}")
    return Curve(x * RPM if xkey == "speed_rpm" else x, t[ykey].copy())


def _engine(sec: _Section, yaml_path: Path, tables: dict[str, Tables]) -> Engine:
    if sec.has("model"):
        from . import parametric

        built = _parametric(parametric.engine_tables, sec, yaml_path, "engine")
        fuel, lim = built["fuel_map"], built["torque_limits"]
        fuel_src: str | Path = f"{yaml_path} (engine.model: {sec.data['model']})"
        lim_src: str | Path = fuel_src
    else:
        fuel_src, lim_src = sec.file("fuel_map"), sec.file("torque_limits")
        fuel = read_table(fuel_src, ("speed_rpm", "torque_nm", "fuel_gps"))
        lim = read_table(lim_src, ("speed_rpm", "max_torque_nm"))
    tables["engine.fuel_map"], tables["engine.torque_limits"] = fuel, lim
    if np.any(fuel["fuel_gps"] < 0):
        r = int(np.argmax(fuel["fuel_gps"] < 0)) + 2
        raise InputFileError(fuel_src, "negative fuel flow", field=f"row {r}, column fuel_gps")
    if np.any(fuel["speed_rpm"] < 0):
        raise InputFileError(fuel_src, "negative speed", field="speed_rpm")
    ws, ts, z = _grid(fuel, "speed_rpm", "torque_nm", "fuel_gps", fuel_src)
    max_t = _curve(lim, "speed_rpm", "max_torque_nm", lim_src)
    if np.any(max_t.y <= 0):
        raise InputFileError(lim_src, "full-load torque must be > 0", field="max_torque_nm")
    idle = sec.number("idle_speed_rpm", positive=True) * RPM
    vmax = sec.number("max_speed_rpm", positive=True) * RPM
    if vmax <= idle:
        raise InputFileError(yaml_path, "must be above engine.idle_speed_rpm", field="engine.max_speed_rpm")
    engine = Engine(
        fuel_map=Grid(ws * RPM, ts, z, y_rule="linear", floor=0.0),
        max_torque=max_t,
        idle_speed_radps=idle,
        max_speed_radps=vmax,
        fuel_lhv_j_per_g=sec.number("fuel_lhv_j_per_g", positive=True),
        fuel_density_g_per_l=sec.number("fuel_density_g_per_l", positive=True),
    )
    return replace(engine, start=_engine_start(sec, yaml_path, engine))


def default_engine_start(engine: Engine) -> EngineStart:
    """The start model of an engine whose vehicle file has no ``engine.start`` (docs/VEHICLE.md).

    fuel_g: ``START_IDLE_FUEL_S`` seconds of idle fuel m_f(w_idle, 0). electric_energy_j: the
    kinetic energy of ``START_INERTIA_KGM2`` at idle speed plus the friction work of a linear ramp
    to idle in ``START_RAMP_S`` (friction torque at idle from the engine's own idle fuel power,
    ``START_FRICTION_EFFICIENCY`` x H_f m_f(w_idle, 0) / w_idle), over the cranking efficiency.
    """
    w = engine.idle_speed_radps
    idle_gps = float(engine.fuel_rate_gps(w, 0.0))
    friction_nm = START_FRICTION_EFFICIENCY * engine.fuel_lhv_j_per_g * idle_gps / w
    energy_j = (0.5 * START_INERTIA_KGM2 * w * w + 0.5 * START_RAMP_S * w * friction_nm) / START_CRANK_EFFICIENCY
    return EngineStart(fuel_g=START_IDLE_FUEL_S * idle_gps, electric_energy_j=energy_j, min_on_s=START_MIN_ON_S,
                       min_off_s=START_MIN_OFF_S, source="default")


def _engine_start(sec: _Section, yaml_path: Path, engine: Engine) -> EngineStart | None:
    """``engine.start``: absent -> the default; ``none`` -> no start model; else all four keys."""
    if "start" not in sec.data:
        return default_engine_start(engine)
    raw = sec.data["start"]
    if isinstance(raw, str) and raw.strip().lower() == "none":
        return None
    if not isinstance(raw, Mapping):
        raise InputFileError(yaml_path, f"expected a mapping with {', '.join(START_KEYS)}, or none; got {_short(raw)}",
                             field="engine.start")
    unknown = sorted(str(k) for k in raw if k not in START_KEYS)
    if unknown:
        raise InputFileError(yaml_path, f"unknown key(s) {', '.join(unknown)}; known: {', '.join(START_KEYS)}",
                             field=f"engine.start.{unknown[0]}")
    st = _Section(raw, "engine.start", yaml_path)
    values = {k: st.number(k, non_negative=True) for k in START_KEYS}
    return EngineStart(**values, source="file")


def _machine(sec: _Section, yaml_path: Path, tables: dict[str, Tables]) -> ElectricMachine:
    if sec.has("model"):
        from . import parametric

        built = _parametric(parametric.machine_tables, sec, yaml_path, "electric_machine")
        eff, lim = built.get("efficiency_map"), built["torque_limits"]
        loss = built.get("loss_map")
        map_src: str | Path = f"{yaml_path} (electric_machine.model: {sec.data['model']})"
        lim_src: str | Path = map_src
    else:
        lim_src = sec.file("torque_limits")
        lim = read_table(lim_src, ("speed_rpm", "max_torque_nm", "min_torque_nm"))
        eff = loss = None
        if sec.has("efficiency_map"):
            map_src = sec.file("efficiency_map")
            eff = read_table(map_src, ("speed_rpm", "torque_nm", "efficiency"))
        elif sec.has("loss_map"):
            map_src = sec.file("loss_map")
            loss = read_table(map_src, ("speed_rpm", "torque_nm", "loss_w"))
        else:
            raise InputFileError(yaml_path, "give efficiency_map or loss_map (or a model)", field="electric_machine")
    tables["electric_machine.torque_limits"] = lim
    max_t = _curve(lim, "speed_rpm", "max_torque_nm", lim_src)
    min_t = _curve(lim, "speed_rpm", "min_torque_nm", lim_src)
    if np.any(max_t.y <= 0) or np.any(min_t.y > 0):
        raise InputFileError(lim_src, "need max_torque_nm > 0 and min_torque_nm <= 0 at every speed")
    eta_m = eta_g = loss_grid = None
    if eff is not None:
        tables["electric_machine.efficiency_map"] = eff
        keep = (eff["speed_rpm"] != 0.0) & (eff["torque_nm"] != 0.0)
        bad = keep & ~((eff["efficiency"] > 0) & (eff["efficiency"] <= 1))
        if np.any(bad):
            r = int(np.argmax(bad)) + 2
            raise InputFileError(map_src, f"efficiency {eff['efficiency'][r - 2]} outside (0, 1]",
                                 field=f"row {r}, column efficiency")
        # Check the full table is a grid first (sorted/duplicated axes), then split by sign.
        _grid(eff, "speed_rpm", "torque_nm", "efficiency", map_src)
        grids = {}
        for sign in (1.0, -1.0):
            sel = keep & (np.sign(eff["torque_nm"]) == sign)
            if np.count_nonzero(sel) == 0:
                continue
            sub = {k: v[sel] for k, v in eff.items()}
            sub["torque_nm"] = np.abs(sub["torque_nm"])
            w, t, z = _grid(sub, "speed_rpm", "torque_nm", "efficiency", map_src)
            grids[sign] = Grid(w * RPM, t, z, y_rule="clip", floor=ETA_FLOOR)
        if not grids:
            raise InputFileError(map_src, "no points left after dropping the 0 rpm row and T = 0 column")
        eta_m = grids.get(1.0, grids.get(-1.0))
        eta_g = grids.get(-1.0, grids.get(1.0))
    else:
        assert loss is not None  # the section parser requires one of the two maps
        tables["electric_machine.loss_map"] = loss
        if np.any(loss["loss_w"] < 0):
            raise InputFileError(map_src, "negative loss", field="loss_w")
        w, t, z = _grid(loss, "speed_rpm", "torque_nm", "loss_w", map_src)
        loss_grid = Grid(w * RPM, t, z, y_rule="clip")
    return ElectricMachine(
        speed_ratio_to_engine=sec.number("speed_ratio_to_engine", 1.0, positive=True),
        max_speed_radps=sec.number("max_speed_rpm", positive=True) * RPM,
        max_torque=max_t,
        min_torque=min_t,
        eta_motoring=eta_m,
        eta_generating=eta_g,
        loss_map=loss_grid,
    )


def _battery(sec: _Section, yaml_path: Path, tables: dict[str, Tables]) -> Battery:
    cols = ("soc", "ocv_v", "r_dis_ohm", "r_chg_ohm")
    built: dict = {}
    if sec.has("model"):
        from . import parametric

        built = _parametric(parametric.battery_tables, sec, yaml_path, "battery")
        t = built["table"]
        src: str | Path = f"{yaml_path} (battery.model: {sec.data['model']})"
    else:
        src = sec.file("table")
        t = read_table(src, cols)
    tables["battery.table"] = t
    soc = t["soc"]
    if np.any(np.diff(soc) <= 0):
        raise InputFileError(src, "must be strictly increasing (sorted, no duplicates)", field="soc")
    if soc[0] < 0 or soc[-1] > 1:
        raise InputFileError(src, "soc values must lie in [0, 1]", field="soc")
    for c in cols[1:]:
        if np.any(t[c] <= 0):
            raise InputFileError(src, "must be > 0", field=c)
    # A parametric battery supplies defaults for these; a table-based one must give them.
    defaults = _Section({k: built[k] for k in ("module_voltage_limits_v", "soe_limits", "modules_in_series",
                                               "capacity_ah") if k in built}, "battery", yaml_path)

    def pick(key: str) -> _Section:
        return sec if sec.has(key) or not defaults.has(key) else defaults

    lo_v, hi_v = pick("module_voltage_limits_v").numbers("module_voltage_limits_v", 2)
    lo_s, hi_s = pick("soe_limits").numbers("soe_limits", 2)
    if not 0 < lo_v < hi_v:
        raise InputFileError(yaml_path, "need 0 < min < max", field="battery.module_voltage_limits_v")
    if not 0 <= lo_s < hi_s <= 1:
        raise InputFileError(yaml_path, "need 0 <= min < max <= 1", field="battery.soe_limits")
    n = pick("modules_in_series").number("modules_in_series", positive=True)
    if n != int(n):
        raise InputFileError(yaml_path, "must be a whole number", field="battery.modules_in_series")
    return Battery(
        module_soc=soc.copy(), module_ocv_v=t["ocv_v"].copy(), module_r_dis_ohm=t["r_dis_ohm"].copy(),
        module_r_chg_ohm=t["r_chg_ohm"].copy(), modules_in_series=int(n),
        capacity_ah=pick("capacity_ah").number("capacity_ah", positive=True),
        module_voltage_limits_v=(lo_v, hi_v), soe_limits=(lo_s, hi_s),
    )


def _transmission(sec: _Section, yaml_path: Path, tables: dict[str, Tables]) -> Transmission:
    ratios = sec.numbers("gear_ratios")
    if any(r <= 0 for r in ratios):
        raise InputFileError(yaml_path, "ratios must be > 0", field="transmission.gear_ratios")
    eta = sec.number("nominal_efficiency", unit_interval=True)
    use_map = bool(sec.data.get("use_efficiency_map", False))
    maps = None
    if sec.has("efficiency_map") and use_map:
        src = sec.file("efficiency_map")
        t = read_table(src, ("gear", "output_speed_rad_s", "output_torque_nm", "efficiency"))
        tables["transmission.efficiency_map"] = t
        if np.any((t["efficiency"] < 0) | (t["efficiency"] > 1)):
            raise InputFileError(src, "efficiency outside [0, 1]", field="efficiency")
        grids = []
        for g in range(1, len(ratios) + 1):
            sel = t["gear"] == g
            if not np.any(sel):
                raise InputFileError(src, f"no rows for gear {g}", field="gear")
            sub = {k: v[sel] for k, v in t.items()}
            w, tq, z = _grid(sub, "output_speed_rad_s", "output_torque_nm", "efficiency", src)
            grids.append(Grid(w, tq, z, y_rule="clip", floor=ETA_FLOOR))
        maps = tuple(grids)
    rule = sec.data.get("shift_rule", "default")
    if rule != "default":
        raise InputFileError(yaml_path, f"unknown shift rule {rule!r}; known: default", field="transmission.shift_rule")
    return Transmission(tuple(ratios), eta, maps, use_map and maps is not None, rule)


# ---------------------------------------------------------------------------------------------
# public


def vehicle_from_dict(data: Any, path: Path | str) -> Vehicle:
    """Build a validated Vehicle from parsed YAML; CSV names are relative to ``path``'s folder."""
    return _build_vehicle(data, path)[0]


def vehicle_tables(vehicle: Vehicle) -> dict[str, Tables]:
    """The tables the vehicle was built from (CSV files read or parametric models evaluated), keyed
    ``"engine.fuel_map"``, ``"engine.torque_limits"``, ``"electric_machine.efficiency_map"`` (or
    ``loss_map``), ``"electric_machine.torque_limits"``, ``"battery.table"`` and, when the gearbox map
    is in use, ``"transmission.efficiency_map"``; columns as in the CSV files."""
    return _build_vehicle(vehicle.definition, vehicle_yaml_path(vehicle))[1]


def vehicle_yaml_path(vehicle: Vehicle) -> Path:
    """The YAML file the vehicle was loaded from (a built-in's file inside the package)."""
    if vehicle.source.startswith("builtin:"):
        name = vehicle.source.split(":", 1)[1]
        path = builtin_vehicle_path(name)
        if path is None:
            raise UserError(f"built-in vehicle {name!r} not found in {DATA_DIR}")
        return path
    return Path(vehicle.source)


def _build_vehicle(data: Any, path: Path | str) -> tuple[Vehicle, dict[str, Tables]]:
    path = Path(path)
    if not isinstance(data, Mapping):
        raise InputFileError(path, "not a YAML mapping (expected format: hev-ems/vehicle-1 and sections)")
    fmt = data.get("format")
    if fmt != FORMAT:
        raise InputFileError(path, f"expected {FORMAT!r}, got {fmt!r}", field="format")
    body_s = _Section(data.get("body"), "body", path)
    body = Body(
        mass_kg=body_s.number("mass_kg", positive=True),
        wheel_radius_m=body_s.number("wheel_radius_m", positive=True),
        drag_coefficient=body_s.number("drag_coefficient", non_negative=True),
        frontal_area_m2=body_s.number("frontal_area_m2", non_negative=True),
        air_density_kg_m3=body_s.number("air_density_kg_m3", 1.2, positive=True),
        rolling_resistance_coeff=body_s.number("rolling_resistance_coeff", 0.009, non_negative=True),
        gravity_mps2=body_s.number("gravity_mps2", 9.81, positive=True),
    )
    tables: dict[str, Tables] = {}
    transmission = _transmission(_Section(data.get("transmission"), "transmission", path), path, tables)
    engine = _engine(_Section(data.get("engine"), "engine", path), path, tables)
    machine = _machine(_Section(data.get("electric_machine"), "electric_machine", path), path, tables)
    battery = _battery(_Section(data.get("battery"), "battery", path), path, tables)
    acc = data.get("accessories") or {}
    accessory_w = _Section(acc, "accessories", path).number("electrical_load_w", 0.0, non_negative=True)
    name = data.get("name") or path.stem
    return Vehicle(str(name), str(data.get("description", "")), body, transmission, engine, machine, battery,
                   accessory_w, str(path), dict(data)), tables


def builtin_vehicle_path(name: str) -> Path | None:
    """The YAML of built-in vehicle ``name``: ``data/<name>.yaml`` (no map files) or
    ``data/<name>/vehicle_<name>.yaml`` (a folder with its CSV maps, licence and sources); None if unknown."""
    for path in (DATA_DIR / f"{name}.yaml", DATA_DIR / name / f"vehicle_{name}.yaml"):
        if path.is_file():
            return path
    return None


def builtin_vehicle_names() -> list[str]:
    flat = [p.stem for p in DATA_DIR.glob("*.yaml")]
    folders = [p.name for p in DATA_DIR.iterdir() if p.is_dir() and (p / f"vehicle_{p.name}.yaml").is_file()]
    return sorted(flat + folders)


VEHICLE_SPEC_HELP = "built-in name (default, insight), family:SEED:INDEX (the seeded parametric family) or vehicle YAML"


def load_vehicle(spec: str | Path | None = None) -> Vehicle:
    """Load a vehicle: None or a built-in name (``default``), ``family:SEED:INDEX`` (vehicle INDEX of the seeded
    parametric family, ``vehicle/family.py``: the vehicles of docs/ONLINE_EMS.md) or a path to a YAML file."""
    spec = DEFAULT_VEHICLE if spec is None else spec
    if isinstance(spec, str) and spec.startswith("family:"):
        return _family_vehicle(spec)
    path = Path(spec)
    if path.suffix.lower() not in (".yaml", ".yml"):
        builtin = builtin_vehicle_path(str(spec))
        if builtin is None:
            raise UserError(f"unknown vehicle {str(spec)!r}: give a YAML file, family:SEED:INDEX or one of "
                            f"{', '.join(builtin_vehicle_names())}")
        path = builtin
    text = read_text(path)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise InputFileError(path, f"invalid YAML: {exc}".replace("\n", " ")) from None
    except (ValueError, RecursionError) as exc:  # an integer of > 4300 digits, nesting too deep
        raise InputFileError(path, f"invalid YAML: {type(exc).__name__}: {str(exc)[:120]}") from None
    vehicle = vehicle_from_dict(data, path)
    if path.parent == DATA_DIR:
        object.__setattr__(vehicle, "source", f"builtin:{path.stem}")
    elif path.parent.parent == DATA_DIR and path.name == f"vehicle_{path.parent.name}.yaml":
        object.__setattr__(vehicle, "source", f"builtin:{path.parent.name}")
    return vehicle


def _family_vehicle(spec: str) -> Vehicle:
    parts = spec.split(":")
    try:
        seed, index = (int(x) for x in parts[1:])
    except ValueError:
        raise UserError(f"vehicle {spec!r}: a family vehicle is family:SEED:INDEX with two integers, "
                        "e.g. family:11:14") from None
    if seed < 0 or index < 0:
        raise UserError(f"vehicle {spec!r}: SEED and INDEX must be >= 0")
    from .family import family_vehicle

    return family_vehicle(seed, index)


def default_vehicle() -> Vehicle:
    return load_vehicle(DEFAULT_VEHICLE)


_FILE_FIELDS = (("transmission", "efficiency_map"), ("engine", "fuel_map"), ("engine", "torque_limits"),
                ("electric_machine", "efficiency_map"), ("electric_machine", "loss_map"),
                ("electric_machine", "torque_limits"), ("battery", "table"))


def vehicle_files(vehicle: Vehicle) -> dict[str, bytes]:
    """The vehicle's YAML and every CSV it names, as bytes keyed by file name (for self-contained bags).
    A vehicle that has no file (``family:SEED:INDEX``) is exported first (``export.export_vehicle``)."""
    if vehicle.source.startswith("family:"):
        import tempfile

        from .export import export_vehicle

        with tempfile.TemporaryDirectory(prefix="hev_ems_vehicle_") as tmp:
            return {p.name: p.read_bytes() for p in export_vehicle(vehicle, Path(tmp))}
    yaml_path = vehicle_yaml_path(vehicle)
    files = {yaml_path.name: yaml_path.read_bytes()}
    for section, key in _FILE_FIELDS:
        name = (vehicle.definition.get(section) or {}).get(key)
        if isinstance(name, str) and (yaml_path.parent / name).is_file():
            files[name] = (yaml_path.parent / name).read_bytes()
    return files


def load_vehicle_from_files(files: Mapping[str, bytes], yaml_name: str, directory: Path) -> Vehicle:
    """Write ``files`` (from ``vehicle_files``) into ``directory`` and load ``yaml_name`` from there."""
    directory.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        target = directory / Path(name).name
        target.write_bytes(data)
    return load_vehicle(directory / Path(yaml_name).name)
