"""The core (model, fits, strategies, evaluation, bag I/O, check) imports no rclpy (DESIGN.md)."""
from __future__ import annotations

import subprocess
import sys

CORE_MODULES = [
    "hev_ems_ros.cli", "hev_ems_ros.vehicle", "hev_ems_ros.cycles", "hev_ems_ros.plant", "hev_ems_ros.convex_model",
    "hev_ems_ros.evaluate", "hev_ems_ros.offline", "hev_ems_ros.strategies.pmp", "hev_ems_ros.strategies.convex",
    "hev_ems_ros.strategies.dp", "hev_ems_ros.strategies.adaptive", "hev_ems_ros.bag", "hev_ems_ros.check",
    "hev_ems_ros.replay", "hev_ems_ros.online_eval", "hev_ems_ros.ros_env", "hev_ems_ros.reproduce",
]


def test_core_imports_no_rclpy():
    code = ("import sys\n" + "".join(f"import {m}\n" for m in CORE_MODULES)
            + "from hev_ems_ros.cli import build_parser\nbuild_parser()\n"
            + "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'hev_ems_msgs', 'rosidl_runtime_py'))\n"
            + "print(','.join(bad))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"core modules imported ROS modules: {out.stdout.strip()}"
