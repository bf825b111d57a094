"""The robot's install: a fresh venv with only ``pip install '<repo>/robot'`` (the cfnet-robot
distribution, a real non-editable wheel build of this tree, from its files) ships the robot's room
and the wire and nothing else of ours, has neither torch nor FastAPI nor grpcio-tools, imports the
committed gRPC stubs (from outside the checkout and from inside it, where the checkout's own
``service/`` comes first), and its ``python -m service.client`` gets the same maps from the real
server (random weights, 64×128) over gRPC (unary and streaming) and HTTP. Prints the venv's size
(README, "Robot client").

Needs the package index pip is configured with (as ``make install`` does); every version is
requirements/dev.lock's."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.service.helpers import REPO, ServiceProcess, encode, random_pair

pytestmark = pytest.mark.slow

#: What the robot must not get: the server, the model's framework, the stub generator.
SERVER_ONLY = ("torch", "fastapi", "uvicorn", "starlette", "pydantic", "prometheus-client", "grpcio-tools")
#: The only files of ours a robot gets: the package's __init__ and the robot's room and the wire
#: (the import contracts of pyproject.toml: the client imports only itself and the wire).
ROBOT_FILES = ("service/__init__.py", "service/__pycache__/__init__.", "service/py.typed", "service/client/",
               "service/wire/", "service/ros2/", "cfnet_recordings/", "../../../bin/cfnet-ros2")  # fmt: skip


def _export(dest: Path) -> Path:
    """This tree's files (tracked and new, not ignored), as a clean clone would have them, so no
    build output of the checkout (build/, *.egg-info, generated stubs' stamp) leaks into the wheel."""
    listed = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO, capture_output=True, check=True
    ).stdout
    for name in filter(None, listed.decode().split("\0")):
        source = REPO / name
        if source.is_file() and not source.is_symlink():
            target = dest / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
    return dest


def _size_mib(path: Path) -> float:
    total = sum(f.lstat().st_size for f in path.rglob("*") if f.is_file() or f.is_symlink())
    return total / 2**20


@pytest.fixture(scope="module")
def client_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("client-install")
    source = _export(root / "src")
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, capture_output=True, timeout=300)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PIP_REQUIRE_VIRTUALENV")}
    # the versions come from the lock, for the client's dependencies and the wheel's build step
    # alike (PIP_CONSTRAINT reaches pip's isolated build environment; a wheel built from source
    # cannot be hash-checked, so this is a constraint, not --require-hashes)
    constraints = root / "constraints.txt"
    constraints.write_text(
        subprocess.run(
            [sys.executable, str(REPO / "requirements" / "check_lock.py"), "constraints", "requirements/dev.lock"],
            cwd=REPO, capture_output=True, text=True, check=True,
        ).stdout
    )  # fmt: skip
    env["PIP_CONSTRAINT"] = str(constraints)
    done = subprocess.run(
        [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet", str(source / "robot")],
        cwd=root, env=env, capture_output=True, text=True, timeout=1500,
    )  # fmt: skip
    assert done.returncode == 0, f"pip install ./robot failed:\n{done.stdout}\n{done.stderr}"
    return venv


def test_the_robot_distribution_has_the_client_dependencies() -> None:
    """robot/pyproject.toml lists exactly the root's base dependencies plus its [client] extra."""
    import tomllib

    root = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    robot = tomllib.loads((REPO / "robot" / "pyproject.toml").read_text())["project"]
    assert sorted(robot["dependencies"]) == sorted(root["dependencies"] + root["optional-dependencies"]["client"])
    assert robot["version"] == root["version"] and robot["requires-python"] == root["requires-python"]
    # the ROS 2 node's extra: the root's [ros] without its [client] self-reference, and the same script
    ros = [r for r in root["optional-dependencies"]["ros"] if not r.startswith("cfnet-service")]
    assert sorted(robot["optional-dependencies"]["ros"]) == sorted(ros) and ros
    assert robot["scripts"] == {"cfnet-ros2": "service.ros2.__main__:main"} == root["scripts"]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    """The real service from the development venv (CFNet, random weights, max disparity 64)."""
    proc = ServiceProcess(tmp_path_factory.mktemp("client-install-server") / "service.log", max_wait_ms="10")
    try:
        proc.wait_ready(timeout=300)
        yield proc
    finally:
        assert proc.stop() == 0, proc.log()


def _venv_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k != "PYTHONPATH" and not k.startswith("CFNET_")}


def test_client_install_has_no_server_and_reaches_the_server(
    client_venv: Path, server: ServiceProcess, tmp_path: Path
) -> None:
    python = str(client_venv / "bin" / "python")
    listed = subprocess.run(
        [python, "-m", "pip", "list", "--format=freeze"], capture_output=True, text=True, check=True, cwd=tmp_path
    ).stdout
    installed = {line.split("==")[0].lower().replace("_", "-") for line in listed.splitlines() if "==" in line}
    assert "cfnet-robot" in installed and {"grpcio", "protobuf", "httpx", "numpy", "pillow", "rosbags"} <= installed
    assert not installed & set(SERVER_ONLY), sorted(installed & set(SERVER_ONLY))
    # what the distribution ships: the robot's room, the wire and cfnet_recordings, nothing of the
    # server or the model
    shipped = subprocess.run(
        [python, "-c", "from importlib.metadata import files; print('\\n'.join(str(f) for f in files('cfnet-robot')))"],
        capture_output=True,
        text=True,
        check=True,
        cwd=tmp_path,
    ).stdout.split()
    ours = [f for f in shipped if not f.startswith("cfnet_robot-")]
    assert ours and not [f for f in ours if not f.startswith(ROBOT_FILES)], sorted(ours)
    expected = {"service/client/cli.py", "service/wire/stubs.py", "service/wire/pb/cfnet/v1/stereo_depth_pb2.py",
                "cfnet_recordings/bag.py", "cfnet_recordings/py.typed"}  # fmt: skip
    assert expected <= set(ours), sorted(ours)
    # run from outside the checkout: the installed package, its stubs from the wheel, nothing heavy
    probe = (
        "import importlib.util, sys, service, service.client, service.client.cli, service.client.bag\n"
        "import cfnet_recordings\n"
        "from service.wire.pb.cfnet.v1 import stereo_depth_pb2\n"
        "from service.wire.stubs import pb\n"
        "print(service.__file__)\n"
        "print(cfnet_recordings.__file__)\n"
        "print([m for m in ('torch', 'fastapi', 'uvicorn', 'grpc_tools') if importlib.util.find_spec(m)])\n"
    )
    done = subprocess.run([python, "-c", probe], cwd=tmp_path, env=_venv_env(), capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    where, recordings, missing = done.stdout.splitlines()
    assert where.startswith(str(client_venv)) and recordings.startswith(str(client_venv)), done.stdout
    assert missing == "[]", done.stdout
    # and from inside the checkout, whose own service/ comes first on the path: its committed stubs
    # import without grpcio-tools, and the CLI starts
    checkout = client_venv.parent / "src"
    done = subprocess.run([python, "-c", probe], cwd=checkout, env=_venv_env(), capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    where, recordings, missing = done.stdout.splitlines()
    assert where.startswith(str(checkout)) and recordings.startswith(str(checkout)) and missing == "[]", done.stdout
    done = subprocess.run(
        [python, "-m", "service.client", "--help"], cwd=checkout, env=_venv_env(), capture_output=True, text=True
    )
    assert done.returncode == 0 and "--grpc-target" in done.stdout, done.stderr

    left, right = random_pair(64, 128, seed=7)
    (tmp_path / "pairs").mkdir()
    (tmp_path / "pairs" / "p_left.png").write_bytes(encode(left))
    (tmp_path / "pairs" / "p_right.png").write_bytes(encode(right))
    maps = {}
    for transport in ("grpc-unary", "grpc-stream", "http"):
        out = tmp_path / transport
        done = subprocess.run(
            [python, "-m", "service.client", str(tmp_path / "pairs"), "--transport", transport, "--insecure",
             "--grpc-target", server.grpc_target, "--http-url", server.url, "--out", str(out), "--formats", "npz"],
            cwd=tmp_path, env=_venv_env(), capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert done.returncode == 0, done.stdout + done.stderr
        assert f"1 frame(s) over {transport}: 1 ok" in done.stdout, done.stdout
        with np.load(out / "p.npz") as npz:
            maps[transport] = (npz["disparity"], npz["uncertainty"])
    for transport, (disparity, uncertainty) in maps.items():
        assert disparity.shape == uncertainty.shape == (64, 128) and disparity.dtype == np.float32, transport
        assert np.isfinite(disparity).all() and np.isfinite(uncertainty).all(), transport
        # the same pair alone in its batch: bit for bit the same answer on every transport
        assert np.array_equal(disparity, maps["http"][0]) and np.array_equal(uncertainty, maps["http"][1]), transport

    size = _size_mib(client_venv)
    packages = client_venv / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    tooling = sum(_size_mib(p) for p in packages.glob("*") if p.name.split("-")[0] in ("pip", "setuptools"))
    print(
        f"\nclient venv: {size:.0f} MiB ({size - tooling:.0f} MiB without pip/setuptools), "
        f"{len(installed)} distributions: {', '.join(sorted(installed))}"
    )
    # CPU torch alone is ~700 MiB installed (the CUDA build several GiB): the client stays far below
    assert size < 400, f"the client venv is {size:.0f} MiB"


def test_the_robots_ros_extra_resolves_without_the_server(client_venv: Path, tmp_path: Path) -> None:
    """``pip install './robot[ros]'`` as a robot would, resolved (not installed: the ROS wheels are
    250 MB, and the live node runs in tests/ros2 from the dev venv) at the lock's versions: it adds
    ROS 2 Jazzy's rclpy and messages and still nothing of the server's stack."""
    import json

    source = client_venv.parent / "src"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PIP_REQUIRE_VIRTUALENV")}
    env["PIP_CONSTRAINT"] = str(client_venv.parent / "constraints.txt")
    report = tmp_path / "report.json"
    done = subprocess.run(
        [str(client_venv / "bin" / "python"), "-m", "pip", "install", "--quiet", "--dry-run", "--ignore-installed",
         "--report", str(report), f"{source / 'robot'}[ros]"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=1500,
    )  # fmt: skip
    assert done.returncode == 0, f"pip install './robot[ros]' --dry-run failed:\n{done.stdout}\n{done.stderr}"
    names = {item["metadata"]["name"].lower().replace("_", "-") for item in json.loads(report.read_text())["install"]}
    assert {"cfnet-robot", "ros-jazzy-rclpy", "ros-jazzy-sensor-msgs", "ros-jazzy-stereo-msgs",
            "ros-jazzy-diagnostic-msgs", "grpcio"} <= names, sorted(names)  # fmt: skip
    assert not names & set(SERVER_ONLY), sorted(names & set(SERVER_ONLY))
