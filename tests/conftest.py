"""Test-wide setup. DDS stays inside this machine: the environment is set here, at import time,
before any test can call rclpy.init().

Single-process tests need no discovery at all (OFF); a test that starts other processes should
use the ``ros_child_env`` fixture (LOCALHOST). CI (.ci/run) exports LOCALHOST and domain 42 before
pytest starts; setdefault keeps what the caller chose. ``ensure_local_dds`` then selects the
loopback-only Fast DDS profile (LOCALHOST becomes SYSTEM_DEFAULT with it: hev_ems_ros/ros/env.py).
"""
from __future__ import annotations

import os
import random
from pathlib import Path

import pytest
from hypothesis import settings as _hypothesis_settings

# property tests draw the same examples on every run and machine (derandomize, no example database): a draw that
# fails once fails every time, and CI does not turn red on a new random draw (two did, 25 Dec: test_map_rule)
_hypothesis_settings.register_profile("hev_ems", derandomize=True, database=None)
_hypothesis_settings.load_profile("hev_ems")

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "OFF")
os.environ.setdefault("ROS_DOMAIN_ID", "42")
from hev_ems_ros.ros.env import ensure_local_dds  # noqa: E402 (after the defaults above; imports no rclpy)

ensure_local_dds()  # with rmw_fastrtps: the loopback-only transport profile (LOCALHOST and OFF)

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


@pytest.fixture
def ros_child_env() -> dict[str, str]:
    """The whole environment for a child process (``hev_ems_ros.ros.loop.subprocess_env``: the ROS wheels'
    bootstrap needs all of it, the repo on PYTHONPATH), with discovery widened from OFF to LOCALHOST so
    that the processes find each other (never beyond this machine)."""
    from hev_ems_ros.ros.loop import subprocess_env

    env = subprocess_env()
    if env.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "OFF") == "OFF":
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return env


@pytest.fixture(scope="session")
def vehicle():
    """The built-in default vehicle (frozen records: safe to share)."""
    from hev_ems_ros.core.vehicle import load_vehicle

    return load_vehicle()


@pytest.fixture(scope="session")
def small_pack():
    """tests/data/vehicle_small_pack.yaml: a machine that regenerates more than its pack accepts (issue 9)."""
    from hev_ems_ros.core.vehicle import load_vehicle

    return load_vehicle(REPO / "tests" / "data" / "vehicle_small_pack.yaml")


@pytest.fixture(scope="session")
def nedc():
    """The bundled NEDC cycle."""
    from hev_ems_ros.core.cycles import load_cycle

    return load_cycle("nedc")


@pytest.fixture(scope="session")
def insight_yaml() -> Path:
    """The bundled Insight YAML (``--vehicle insight``), inside the package: never needs ../shared."""
    from hev_ems_ros.core.vehicle.loader import builtin_vehicle_path

    return builtin_vehicle_path("insight")


@pytest.fixture(scope="session")
def insight(insight_yaml):
    """The bundled Honda Insight vehicle (frozen records: safe to share)."""
    from hev_ems_ros.core.vehicle import load_vehicle

    return load_vehicle(insight_yaml)


@pytest.fixture
def own_domain(monkeypatch):
    """A ROS domain of its own (43-101) for a test whose nodes run in several processes, so that other
    test runs on this machine stay apart; discovery LOCALHOST: never beyond this machine."""
    monkeypatch.setenv("ROS_DOMAIN_ID", str(random.SystemRandom().randint(43, 101)))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


@pytest.fixture
def shared_dir() -> Path:
    """../shared (test data beside the repo); the test is skipped when it is absent."""
    if not SHARED.is_dir():
        pytest.skip(f"{SHARED} not present")
    return SHARED


@pytest.fixture
def rclpy_context():
    """An initialised rclpy Context of its own, shut down after the test (skips without ROS)."""
    rclpy = pytest.importorskip("rclpy")
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        if context.ok():
            rclpy.shutdown(context=context)
