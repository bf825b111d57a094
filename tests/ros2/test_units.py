"""The node's numpy parts without ROS: disparity, validity and depth, point packing, the
parameters. (Pairing, images and the camera model are cfnet_recordings', tested in tests/recordings.)"""

from __future__ import annotations

import math
import subprocess
import sys
from typing import Any

import numpy as np
import pytest

from cfnet_recordings.camera import StereoCamera, stereo_camera
from service.ros2.camera import adjusted_disparity, depth_map, disparity_range, valid_mask
from service.ros2.cloud import organised_points, pack_rgb, unpack_points
from service.ros2.config import PARAMETERS, config_from_parameters
from tests.recordings.support import rig
from tests.ros2.support import rclpy_error
from tests.service.helpers import REPO

# ----------------------------------------------------------------------------- disparity and depth


def test_disparity_depth_and_validity_follow_the_camera() -> None:
    cam = stereo_camera(*rig(cx_r=90.0))  # cx_l - cx_r = -10 px (Middlebury's doffs = 10)
    d = np.array([[0.0, 5.0, 10.0], [30.0, -1.0, np.nan], [1e-45, 1e-45, 1e-45]], dtype=np.float32)
    u = np.array([[0.1, 0.1, 3.0], [0.1, 0.1, 0.1], [0.1, 0.1, 0.1]], dtype=np.float32)
    adj = adjusted_disparity(d, cam)
    assert np.array_equal(adj, (d + np.float32(10.0)).astype(np.float32), equal_nan=True)
    valid = valid_mask(d, adj, u, max_uncertainty=1.0)
    assert valid.tolist() == [[False, True, False], [True, False, False], [True, True, True]]
    depth = depth_map(adj, cam, valid)
    assert depth[0, 1] == np.float32(20.0) / np.float32(15.0) and depth[1, 0] == np.float32(20.0) / np.float32(40.0)
    assert np.isnan(depth[~valid]).all()
    # Without the principal-point offset a denormal disparity would overflow: NaN, never +Inf.
    plain = stereo_camera(*rig())
    tiny = depth_map(d[2:], plain, valid_mask(d[2:], d[2:], u[2:], None))
    assert np.isnan(tiny).all()
    low, high, step = disparity_range(64, cam)
    assert (low, high) == (10.0, 74.0) and step == np.spacing(np.float32(74.0))
    assert adjusted_disparity(d, None) is d and adjusted_disparity(d, stereo_camera(*rig())) is d


# ----------------------------------------------------------------------------- points


def test_organised_points_follow_the_pinhole_model() -> None:
    cam = StereoCamera(fx=100.0, fy=120.0, cx=3.5, cy=2.0, cx_right=3.5, baseline_m=0.2)
    h, w = 5, 8
    depth = np.linspace(1, 4, h * w, dtype=np.float32).reshape(h, w)
    depth[2, 3] = np.nan
    rgb = np.random.default_rng(1).integers(0, 256, (h, w, 3), dtype=np.uint8)
    points = organised_points(depth, cam, rgb)
    fields = unpack_points(points.tobytes(), h, w)
    v, u = np.mgrid[0:h, 0:w]
    np.testing.assert_allclose(fields["x"], (u - 3.5) * depth / 100.0, rtol=1e-6)
    np.testing.assert_allclose(fields["y"], (v - 2.0) * depth / 120.0, rtol=1e-6)
    assert np.array_equal(fields["z"], depth, equal_nan=True) and np.isnan(fields["x"][2, 3])
    for i, c in enumerate("rgb"):
        assert np.array_equal(fields[c], rgb[:, :, i])
    gray = rgb[:, :, 1]
    assert (pack_rgb(gray).view(np.uint32) == (gray.astype(np.uint32) * 0x010101)).all()


@pytest.mark.parametrize("shape", [(1, 1), (3, 7), (48, 64)])
@pytest.mark.parametrize("colour", ["rgb", "rgba_view", "gray", "none"])
def test_points_written_in_place_have_the_bits_of_the_plain_formulas(shape: tuple[int, int], colour: str) -> None:
    """The one-pass x + i·y product and the shifted big-endian colour read give exactly the
    float32 products and pack_rgb's bits, into a reused (dirty) buffer, for any size (the last
    pixel's colour is done by hand) and for gray, RGBA views and no image."""
    rng = np.random.default_rng(sum(shape))
    h, w = shape
    cam = StereoCamera(fx=410.0, fy=395.0, cx=w / 2 - 0.3, cy=h / 2 + 0.7, cx_right=w / 2, baseline_m=0.1)
    depth = rng.uniform(0.5, 9.0, shape).astype(np.float32)
    depth.flat[:: max(1, depth.size // 3)] = np.nan
    rgba = rng.integers(0, 256, (h, w, 4), dtype=np.uint8)
    image = {"rgb": rgba[:, :, :3].copy(), "rgba_view": rgba, "gray": rgba[:, :, 1].copy(), "none": None}[colour]
    out = np.full((h, w, 4), 7.0, dtype=np.float32)  # a previous frame's points
    points = organised_points(depth, cam, image, out=out)
    assert points is out
    u = ((np.arange(w) - cam.cx) / cam.fx).astype(np.float32)
    v = ((np.arange(h) - cam.cy) / cam.fy).astype(np.float32)
    assert np.array_equal(points[:, :, 0], depth * u[None, :], equal_nan=True)
    assert np.array_equal(points[:, :, 1], depth * v[:, None], equal_nan=True)
    assert np.array_equal(points[:, :, 2], depth, equal_nan=True)
    bits = points[:, :, 3].copy().view(np.uint32)
    expected = np.zeros(shape, np.uint32) if image is None else pack_rgb(image).view(np.uint32)
    assert np.array_equal(bits, expected)
    with pytest.raises(ValueError, match="C-contiguous"):
        organised_points(depth, cam, image, out=np.zeros((h, w, 8), np.float32)[:, :, ::2])


def test_the_adjusted_disparity_is_written_into_a_buffer() -> None:
    d = np.array([[1.0, 2.5], [-3.0, np.nan]], dtype=np.float32)
    out = np.full((2, 2), 9.0, dtype=np.float32)
    shifted = stereo_camera(*rig(cx_r=90.0))  # cx_l - cx_r = -10
    assert adjusted_disparity(d, shifted, out=out) is out
    assert np.array_equal(out, d + np.float32(10.0), equal_nan=True)
    assert adjusted_disparity(d, None, out=out) is out and np.array_equal(out, d, equal_nan=True)


# ----------------------------------------------------------------------------- the process


def test_freed_blocks_are_kept_for_the_next_frame() -> None:
    """keep_freed_memory: allocating and freeing the blocks of a frame (a few MB, in a thread as
    gRPC's are) no longer faults their pages in again each time."""
    code = """
import sys, threading, resource
from service.ros2.environment import keep_freed_memory
if sys.argv[1] == "kept":
    assert keep_freed_memory()
def frames():
    for _ in range(40):
        blocks = [bytearray(n) for n in (1_843_200, 2_457_600, 1_228_800)]
        del blocks
t = threading.Thread(target=frames); t.start(); t.join()  # warm up: the arena exists
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
t = threading.Thread(target=frames); t.start(); t.join()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""
    faults = {}
    for mode in ("default", "kept"):
        done = subprocess.run([sys.executable, "-c", code, mode], cwd=REPO, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        faults[mode] = int(done.stdout)
    # 40 frames of 5.5 MB: ~54 000 page faults when each block is mapped afresh, none when kept.
    assert faults["default"] > 20_000 and faults["kept"] < 2_000, faults


def test_timing_summaries_are_numpy_percentiles() -> None:
    from service.ros2.diagnostics import NodeStats

    stats = NodeStats(window=50)
    samples = np.random.default_rng(5).exponential(0.004, 80)
    for x in samples:
        stats.time("publish", float(x))
    _, timings, _ = stats.snapshot()
    window = samples[-50:]
    assert timings["publish"] == (
        float(np.percentile(window, 50)) * 1e3, float(np.percentile(window, 90)) * 1e3, float(window.max()) * 1e3
    )  # fmt: skip
    assert all(math.isnan(x) for x in timings["round_trip"])


# ----------------------------------------------------------------------------- parameters


def test_parameters_build_the_configuration() -> None:
    config = config_from_parameters({})
    assert config.service.target == PARAMETERS["target"] and config.service.timeout_s is None
    assert config.output.max_uncertainty is None and config.sync.approximate is False
    config = config_from_parameters(
        {"target": "ipv4:10.0.0.1:50051,10.0.0.2:50051", "ca_file": "/ca.crt", "timeout": 2, "max_uncertainty": 1.5,
         "approximate_sync": True, "slop": 0.02, "queue_size": 9, "image_transport": "compressed"}
    )  # fmt: skip
    assert config.service.ca_file == "/ca.crt" and config.service.cert_file is None and config.service.timeout_s == 2.0
    assert (config.sync.approximate, config.sync.slop_s, config.sync.queue_size) == (True, 0.02, 9)
    assert config.output.max_uncertainty == 1.5 and config.image_transport == "compressed"


@pytest.mark.parametrize(
    "values, match",
    [
        ({"image_transport": "theora"}, "image_transport must be one of"),
        ({"queue_size": 0}, "queue_size must be >= 1"),
        ({"max_in_flight": 0}, "max_in_flight must be >= 1"),
        ({"target": ""}, "target must name the service"),
        ({"queue_size": "5"}, "queue_size must be a int"),
        ({"plaintext": 1}, "plaintext must be a bool"),
        ({"reconnect_max_backoff": 0.0}, "reconnect backoff"),
        ({"bogus": 1}, "unknown parameter"),
    ],
)
def test_bad_parameters_are_named(values: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        config_from_parameters(values)


# ----------------------------------------------------------------------------- the node's room


def test_the_node_imports_only_the_client_and_ros() -> None:
    """The robot's side, at run time as the import contract says it statically ([tool.importlinter]):
    every module of ours the node loads is the robot's room (service.ros2, service.client), the
    wire or cfnet_recordings, and none of the server's third-party stack (torch, FastAPI, pydantic) comes along. The ROS
    modules are checked where rclpy is installed."""
    modules = ["service.ros2", "service.ros2.bridge", "service.ros2.camera", "service.ros2.cloud",
               "service.ros2.config", "service.ros2.diagnostics", "service.ros2.environment",
               "service.ros2.__main__"]  # fmt: skip
    if rclpy_error() is None:
        modules += ["service.ros2.node", "service.ros2.outputs"]
    rooms = ("service.ros2", "service.client", "service.wire", "cfnet_recordings")
    packages = ("service", "model", "cfnet_geometry", "cfnet_recordings")
    server_stack = ("torch", "fastapi", "uvicorn", "starlette", "pydantic", "prometheus_client")
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        f"ours = [m for m in sys.modules if m.split('.')[0] in {packages!r}]\n"
        f"bad = sorted(m for m in ours if m != 'service' and not m.startswith({rooms!r}))\n"
        f"bad += sorted(m for m in sys.modules if m.split('.')[0] in {server_stack!r})\n"
        "print(bad)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", done.stdout
