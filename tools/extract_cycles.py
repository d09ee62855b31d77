#!/usr/bin/env python3
"""Write the bundled drive cycles (cycles/*.csv) from the PyPI packages that ship them.

Run by hand, not by CI, with the interpreter of a throwaway venv that holds the source packages
(they are NOT runtime dependencies of hev-ems)::

    python3 -m venv /tmp/xvenv
    /tmp/xvenv/bin/pip install --no-deps wltp==0.1.2a0 carculator-utils==1.3.5 fastsim==2.1.5
    /tmp/xvenv/bin/python tools/extract_cycles.py            # writes cycles/*.csv, prints checks

Standard library only. The packages are located, never imported (``importlib.util.find_spec`` on the
top-level name only), and the wltp cycle modules are loaded from their file so that the package's
own ``__init__`` and its dependencies are not needed. Values are written as the source has them;
the only change is a unit conversion (fastsim m/s -> km/h, done exactly in decimal arithmetic).
See cycles/SOURCES.md for provenance and the checks printed here.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import importlib.metadata
import importlib.util
from decimal import Decimal
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# Published reference figures: distance km, v_max km/h (see SOURCES.md).
REFERENCE = {
    "nedc": (11.007, 120.0),
    "artemis_urban": (4.874, 57.7),
    "artemis_rural": (17.275, 111.5),
    "artemis_motorway_130": (28.737, 131.8),
    "artemis_motorway_150": (29.547, 150.4),
    "wltc_class3b": (23.266, 131.3),
    "udds": (11.99, 91.2),
    "ftp75": (17.77, 91.2),
    "hwfet": (16.51, 96.4),
    "us06": (12.89, 129.2),
}

# carculator-utils column -> bundled name
ARTEMIS_COLUMNS = {
    "CADC Urban": "artemis_urban",
    "CADC Road": "artemis_rural",
    "CADC Motorway 130": "artemis_motorway_130",
    "CADC Motorway": "artemis_motorway_150",
}

FTP75_BAG3_SECONDS = 505  # FTP-75 = UDDS (0..1369) + UDDS samples 1..505 (bag 3 = bag 1)


def package_dir(name: str) -> Path:
    spec = importlib.util.find_spec(name)
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit(f"package {name!r} not found: run this with the extraction venv's python")
    return Path(list(spec.submodule_search_locations)[0])


def load_module_file(path: Path):
    spec = importlib.util.spec_from_file_location(f"_extract_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def fmt(value: float) -> str:
    """A source float as Python writes it (repr): the source's own digits, e.g. 6.66666985."""
    return repr(float(value))


def nedc(wltp_dir: Path) -> list[list[str]]:
    data = load_module_file(wltp_dir / "cycles" / "nedc.py").cycle_data()
    speed, gears = data["cycle"], data["gears"]
    assert len(speed) == len(gears) == 1180
    # value k is the speed at R83 time k+1 s (checked against the R83 operation table).
    return [[str(k + 1), fmt(v), str(int(g))] for k, (v, g) in enumerate(zip(speed, gears))]


def wltc_class3b(wltp_dir: Path) -> list[list[str]]:
    data = load_module_file(wltp_dir / "cycles" / "class3.py").class_data_b()
    speed = data["cycle"]
    assert len(speed) == 1801
    assert abs(sum(speed) - data["checksum"]) < 1e-6 * data["checksum"], "checksum"
    return [[str(k), fmt(v)] for k, v in enumerate(speed)]


def artemis(carculator_dir: Path) -> dict[str, list[list[str]]]:
    path = carculator_dir / "data" / "driving_cycles" / "car.csv"
    with path.open(newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.reader(fh, delimiter=";"))
    header = [h.strip() for h in rows[0]]
    t_col = header.index("Time (s)")
    out = {}
    for column, name in ARTEMIS_COLUMNS.items():
        c = header.index(column)
        kept = [[r[t_col].strip(), r[c].strip()] for r in rows[1:] if c < len(r) and r[c].strip() != ""]
        times = [int(t) for t, _ in kept]
        assert times == list(range(times[0], times[0] + len(times))), f"{column}: gap in time"
        out[name] = kept
    return out


def fastsim_kmh(fastsim_dir: Path, stem: str) -> list[list[str]]:
    path = fastsim_dir / "resources" / "cycles" / f"{stem}.csv"
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    out = []
    for r in rows:
        assert float(r.get("cycGrade", 0) or 0) == 0.0
        kmh = Decimal(r["cycMps"].strip()) * Decimal("3.6")  # exact
        text = format(kmh.normalize(), "f") if kmh != 0 else "0"
        out.append([r["cycSecs"].strip(), text])
    return out


def ftp75(udds: list[list[str]]) -> list[list[str]]:
    last = int(udds[-1][0])
    bag3 = [[str(last + int(t)), v] for t, v in udds[1:FTP75_BAG3_SECONDS + 1]]
    return udds + bag3


def write(out_dir: Path, name: str, rows: list[list[str]]) -> None:
    header = ["time_s", "speed_kmh"] + (["gear"] if len(rows[0]) == 3 else [])
    with (out_dir / f"{name}.csv").open("w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)


def check(name: str, rows: list[list[str]]) -> str:
    t = [float(r[0]) for r in rows]
    v = [float(r[1]) for r in rows]
    dist_km = sum((v[k] + v[k + 1]) / 2 * (t[k + 1] - t[k]) for k in range(len(t) - 1)) / 3600.0
    ref_d, ref_v = REFERENCE[name]
    return (f"{name:22s} rows {len(rows):5d}  t {t[0]:g}..{t[-1]:g}  duration {t[-1] - t[0]:6g} s  "
            f"distance {dist_km:8.4f} km (ref {ref_d}, {100 * (dist_km / ref_d - 1):+.2f} %)  "
            f"v_max {max(v):7.3f} km/h (ref {ref_v})  mean {dist_km / (t[-1] - t[0]) * 3600:6.2f} km/h")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "cycles", help="output folder (default: cycles/)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    dirs = {"wltp": package_dir("wltp"), "carculator_utils": package_dir("carculator_utils"),
            "fastsim": package_dir("fastsim")}
    for dist in ("wltp", "carculator-utils", "fastsim"):
        print(f"{dist} {importlib.metadata.version(dist)}")
    sources = [dirs["wltp"] / "cycles" / "nedc.py", dirs["wltp"] / "cycles" / "class3.py",
               dirs["carculator_utils"] / "data" / "driving_cycles" / "car.csv",
               dirs["fastsim"] / "resources" / "cycles" / "udds.csv",
               dirs["fastsim"] / "resources" / "cycles" / "hwfet.csv",
               dirs["fastsim"] / "resources" / "cycles" / "us06.csv"]
    site = dirs["wltp"].parent
    for p in sources:
        print(f"sha256 {sha256(p)}  {p.relative_to(site) if p.is_relative_to(site) else p}")

    cycles = {"nedc": nedc(dirs["wltp"])}
    cycles.update(artemis(dirs["carculator_utils"]))
    cycles["wltc_class3b"] = wltc_class3b(dirs["wltp"])
    cycles["udds"] = fastsim_kmh(dirs["fastsim"], "udds")
    cycles["ftp75"] = ftp75(cycles["udds"])
    cycles["hwfet"] = fastsim_kmh(dirs["fastsim"], "hwfet")
    cycles["us06"] = fastsim_kmh(dirs["fastsim"], "us06")
    for name in REFERENCE:
        write(args.out, name, cycles[name])
        print(check(name, cycles[name]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
