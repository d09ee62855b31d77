"""Install pyproject's ``[tool.setuptools.data-files]`` into a prefix (an editable install skips them).

    python tools/install_data_files.py [PREFIX]      # default: sys.prefix (the venv)

``pip install -e .`` does not copy data files, but ``ros2 run`` needs the ament index marker and the
``lib/<pkg>/<exe>`` wrappers under the prefix, and the bundled cycles have a share/ fallback. The
table in pyproject.toml stays the one source of truth; this only copies what it lists (modes kept).
"""
from __future__ import annotations

import glob
import shutil
import sys
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    tomllib = None

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str]) -> int:
    prefix = Path(argv[1]) if len(argv) > 1 else Path(sys.prefix)
    if tomllib is None:
        print("install_data_files: Python 3.11+ needed to read pyproject.toml; skipped", file=sys.stderr)
        return 0
    table = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"].get("data-files", {})
    n = 0
    for target, patterns in table.items():
        for pattern in patterns:
            for src in sorted(glob.glob(str(ROOT / pattern))):
                dest = prefix / target / Path(src).name
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, dest)
                n += 1
    print(f"installed {n} data files under {prefix}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
