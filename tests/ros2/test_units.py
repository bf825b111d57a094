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
from service.client.disparity_image import mark_invalid
from service.ros2.camera import (
    adjusted_disparity,
    depth_map,
    depth_uncertainty,
    disparity_range,
    validity,
)
from service.ros2.cloud import organised_points, pack_rgb, unpack_points
from service.ros2.config import DEFAULTS, PARAMETERS, config_from_parameters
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
    valid = validity(d, adj, u, cam, max_uncertainty=1.0, mask_disparity=False)
    assert valid.depth is not None
    assert valid.depth.tolist() == [[False, True, False], [True, False, False], [True, True, True]]
    assert valid.disparity.tolist() == [[False, True, True], [True, False, False], [True, True, True]]
    masked = validity(d, adj, u, cam, max_uncertainty=1.0, mask_disparity=True)
    assert np.array_equal(masked.disparity, valid.depth)  # the same pixels, in every output
    depth = depth_map(adj, cam, valid.depth)
    assert depth[0, 1] == np.float32(20.0) / np.float32(15.0) and depth[1, 0] == np.float32(20.0) / np.float32(40.0)
    assert np.isnan(depth[~valid.depth]).all()
    # Without the principal-point offset a denormal disparity would overflow: invalid everywhere.
    plain = stereo_camera(*rig())
    tiny = validity(d[2:], d[2:], u[2:], plain, None, False)
    assert tiny.depth is not None and not tiny.depth.any() and not tiny.disparity.any()
    assert np.isnan(depth_map(d[2:], plain, tiny.depth)).all()
    # No camera: no depth, and the disparity's rule is d > 0.
    unknown = validity(d, d, u, None, None, False)
    assert unknown.depth is None
    assert unknown.disparity.tolist() == [[False, True, True], [True, False, False], [True, True, True]]
    low, high, step = disparity_range(64, cam)
    assert (low, high, step) == (10.0, 74.0, 1 / 16)
    assert adjusted_disparity(d, None) is d and adjusted_disparity(d, stereo_camera(*rig())) is d


def test_the_depth_uncertainty_is_z_squared_sigma_over_f_t() -> None:
    cam = stereo_camera(*rig())  # f·T = 200 px · 0.1 m = 20 px·m
    rng = np.random.default_rng(4)
    d = rng.uniform(1, 60, (6, 9)).astype(np.float32)
    u = rng.uniform(0, 3, (6, 9)).astype(np.float32)
    valid = validity(d, d, u, cam, 2.0, False).depth
    assert valid is not None and valid.any() and not valid.all()
    depth = depth_map(d, cam, valid)
    sigma = depth_uncertainty(depth, u, cam)
    expected = depth.astype(np.float64) ** 2 * u / 20.0
    np.testing.assert_allclose(sigma[valid], expected[valid], rtol=2e-6)
    assert np.isnan(sigma[~valid]).all()
    # the same as dZ/dd·σ_d of Z = f·T/d: f·T/d²·σ_d
    np.testing.assert_allclose(sigma[valid], (20.0 / d.astype(np.float64) ** 2 * u)[valid], rtol=1e-5)


def test_invalid_pixels_are_marked_in_place_below_min_disparity() -> None:
    values = np.array([[1.5, -2.0], [np.nan, 7.0]], dtype=np.float32)
    valid = np.array([[True, False], [False, True]])
    mark_invalid(values, valid, -11.0)
    assert values.tolist() == [[1.5, -11.0], [-11.0, 7.0]]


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
    assert config.service.target == DEFAULTS["target"] and config.service.timeout_s is None
    assert config.output.max_uncertainty is None and config.sync.approximate is False
    config = config_from_parameters(
        {"target": "ipv4:10.0.0.1:50051,10.0.0.2:50051", "ca_file": "/ca.crt", "timeout": 2, "max_uncertainty": 1.5,
         "approximate_sync": True, "slop": 0.02, "queue_size": 9, "image_transport": "compressed"}
    )  # fmt: skip
    assert config.service.ca_file == "/ca.crt" and config.service.cert_file is None and config.service.timeout_s == 2.0
    assert (config.sync.approximate, config.sync.slop_s, config.sync.queue_size) == (True, 0.02, 9)
    assert config.output.max_uncertainty == 1.5 and config.image_transport == "compressed"
    assert (config.output.max_age_s, config.unavailable_after_s, config.autostart) == (None, 1.0, True)
    config = config_from_parameters({"max_age": 0.25, "unavailable_after": 3.0, "autostart": False})
    assert (config.output.max_age_s, config.unavailable_after_s, config.autostart) == (0.25, 3.0, False)


def test_the_shipped_params_file_lists_every_parameter_at_its_default() -> None:
    """service/ros2/cfnet_stereo.yaml (docs/ros2.md's example): ROS 2's params-file layout,
    for any node name and namespace, every parameter at its default, nothing unknown."""
    yaml = pytest.importorskip("yaml")
    document = yaml.safe_load((REPO / "service" / "ros2" / "cfnet_stereo.yaml").read_text())
    assert list(document) == ["/**"] and list(document["/**"]) == ["ros__parameters"]
    values = document["/**"]["ros__parameters"]
    assert values == {p.name: p.default for p in PARAMETERS}
    assert all(type(values[p.name]) is type(p.default) for p in PARAMETERS)  # 0.0 stays a double
    config_from_parameters(values)


def test_depth_is_unavailable_when_the_service_is_not_there_or_not_answering() -> None:
    from service.ros2.availability import depth_status
    from service.ros2.bridge import BridgeStatus, ConnectionState

    def link(state: ConnectionState, connections: int = 1, waiting_s: float = 0.0, first: bool = False) -> BridgeStatus:
        return BridgeStatus(state, "UNAVAILABLE: gone", "w", False, 64.0, 0, 0, connections, waiting_s=waiting_s,
                            first_connecting=first)  # fmt: skip

    def cause(*args: Any) -> tuple[int, str]:
        status = depth_status(*args)
        return status.level, status.cause

    assert cause(False, None, "t", "", 1.0) == (1, "inactive")
    assert cause(True, link(ConnectionState.CONNECTING, connections=0, first=True), "t", "", 1.0) == (1, "connecting")
    # refused at the start (a service started with the node): still connecting, until the grace ends
    starting = depth_status(True, link(ConnectionState.RECONNECTING, connections=0, first=True), "t", "", 1.0)
    assert (starting.level, starting.cause) == (1, "connecting")
    assert starting.message == "depth unavailable: connecting to t (not yet: UNAVAILABLE: gone)"
    assert cause(True, link(ConnectionState.RECONNECTING, connections=0), "t", "", 1.0) == (2, "lost")
    assert cause(True, link(ConnectionState.CONNECTING, connections=1), "t", "", 1.0) == (2, "lost")
    assert cause(True, link(ConnectionState.RECONNECTING), "t", "", 1.0) == (2, "lost")
    assert cause(True, link(ConnectionState.FAILED, connections=0), "t", "", 1.0) == (2, "failed")
    assert cause(True, link(ConnectionState.CONNECTED, waiting_s=1.5), "t", "", 1.0) == (2, "stalled")
    assert cause(True, link(ConnectionState.CONNECTED, waiting_s=1.0), "t", "", 1.0) == (2, "stalled")
    assert cause(True, link(ConnectionState.CONNECTED, waiting_s=0.5), "t", "", 1.0) == (0, "ok")
    assert cause(True, link(ConnectionState.CONNECTED), "t", "INTERNAL worker_failed", 1.0) == (2, "failing")
    ok = depth_status(True, link(ConnectionState.CONNECTED), "t", "", 1.0)
    assert ok.available and ok.message == "depth available"
    lost = depth_status(True, link(ConnectionState.RECONNECTING), "t", "", 1.0)
    assert not lost.available and lost.message == "depth unavailable: service reconnecting: UNAVAILABLE: gone"


def test_rates_follow_the_node_clock() -> None:
    from service.ros2.diagnostics import RATES, Rates

    rates = Rates()
    counts = dict.fromkeys(RATES.values(), 0)
    assert all(math.isnan(v) for v in rates.update(10**9, counts).values())
    counts.update(images_in=60, pairs=30, out=20)
    assert rates.update(3 * 10**9, counts) == {"rate_images_hz": 30.0, "rate_in_hz": 15.0, "rate_out_hz": 10.0}
    # a paused clock (use_sim_time, a paused bag): the last rates stay, nothing divides by 0
    counts.update(pairs=31)
    assert rates.update(3 * 10**9, counts)["rate_in_hz"] == 15.0


@pytest.mark.parametrize(
    "values, match",
    [
        ({"image_transport": "theora"}, "image_transport must be one of"),
        ({"queue_size": 0}, r"queue_size must be in \[1, 100\], got 0"),
        ({"max_in_flight": 17}, r"max_in_flight must be in \[1, 16\]"),
        ({"max_uncertainty": -1.0}, r"max_uncertainty must be in \[0, 1000\], got -1.0"),
        ({"target": ""}, "target must name the service"),
        ({"queue_size": "5"}, "queue_size must be a int"),
        ({"plaintext": 1}, "plaintext must be a bool"),
        ({"reconnect_max_backoff": 0.0}, r"reconnect_max_backoff must be in \[0.1, 600\]"),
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
    modules = ["service.ros2", "service.ros2.availability", "service.ros2.bridge", "service.ros2.camera",
               "service.ros2.cloud", "service.ros2.config", "service.ros2.diagnostics", "service.ros2.environment",
               "service.ros2.__main__"]  # fmt: skip
    if rclpy_error() is None:
        modules += ["service.ros2.node", "service.ros2.outputs", "service.ros2.inputs", "service.ros2.publishing"]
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
