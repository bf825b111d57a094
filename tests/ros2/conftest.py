"""Fixtures of the ROS 2 node's tests.

The unit tests (numpy, the gRPC bridge against the fake front-end) need no ROS. The live tests
need rclpy (``pip install 'cfnet-service[ros]'``, in the dev lock) and are skipped without it,
except in CI (``CFNET_TEST_REQUIRE_SYSTEM=1``, tests/fakes.py), where a missing or unloadable
rclpy fails them.

The live graph is confined: its own ROS domain, discovery on localhost, Fast DDS on a
loopback-only UDP transport (``fastdds_loopback.xml``), logs in the test's temporary folder
(:func:`tests.ros2.support.ros_environment`).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.fakes import require_system
from tests.ros2.graph import Live, live_graph
from tests.ros2.support import UNSET, Harness, rclpy_error, ros_environment


@pytest.fixture(scope="session")
def ros_env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """The ROS environment, set in this process (for the harness) and given to the nodes."""
    error = rclpy_error()
    require_system(error is None, error or "")
    env = ros_environment(Path(tmp_path_factory.mktemp("ros-log")))
    saved = {k: os.environ.get(k) for k in (*env, *UNSET)}
    for key in UNSET:
        os.environ.pop(key, None)
    os.environ.update(env)
    yield env
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value


@pytest.fixture(scope="session")
def harness(ros_env: dict[str, str]) -> Iterator[Harness]:
    h = Harness()
    try:
        yield h
    finally:
        h.close()


@pytest.fixture(scope="session")
def live(ros_env: dict[str, str], harness: Harness, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    """The real CPU service behind a proxy, shared by the live tests (the restart test replaces
    it with a new one, of the same settings and weights)."""
    yield from live_graph(Path(tmp_path_factory.mktemp("ros2-live")), ros_env, harness)
