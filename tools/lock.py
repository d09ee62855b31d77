#!/usr/bin/env python3
"""Write constraints.txt (pip -c) from the venv this runs in: `make lock`.

Only distributions pip installed from an index (a ``.dist-info`` with INSTALLER ``pip`` and no
``direct_url.json``): the editable hev-ems, the locally built hev-ems-msgs and the ``.egg-info``
records that some ROS wheels carry inside them are left out, so every line can be resolved on a
fresh machine from PyPI alone. Sorted, one ``name==version`` per line.
"""
from __future__ import annotations

import importlib.metadata as md
import platform
import sys
from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "constraints.txt"


def pinned() -> list[str]:
    lines = {}
    for dist in md.distributions():
        path = Path(str(getattr(dist, "_path", "")))
        if path.suffix != ".dist-info":
            continue
        if (dist.read_text("INSTALLER") or "").strip() != "pip" or dist.read_text("direct_url.json"):
            continue
        name = dist.metadata["Name"]
        if name.lower().replace("_", "-").startswith("hev-ems"):
            continue
        lines[name.lower()] = f"{name}=={dist.version}"
    return [lines[k] for k in sorted(lines)]


def main() -> int:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else OUT
    text = (f"# pip constraints for the environment `make` builds; written by `make lock` (tools/lock.py) with "
            f"Python {platform.python_version()}; do not edit\n" + "\n".join(pinned()) + "\n")
    out.write_text(text)
    print(f"wrote {out} ({text.count(chr(10)) - 1} packages)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
