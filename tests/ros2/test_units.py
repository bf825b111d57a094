"""The node's numpy parts without ROS: pairing by stamp, image conversions, the camera model,
depth, point packing and the parameters."""

from __future__ import annotations

import math
import subprocess
import sys
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from service.client.bag import image_array as bag_image_array
from service.ros2.camera import (
    CameraInfoError,
    StereoCamera,
    adjusted_disparity,
    depth_map,
    disparity_range,
    stereo_camera,
    valid_mask,
)
from service.ros2.cloud import organised_points, pack_rgb, unpack_points
from service.ros2.config import PARAMETERS, config_from_parameters
from service.ros2.conversions import (
    BadImageError,
    UnusableEncodingError,
    compressed_image,
    image_array,
)
from service.ros2.pairing import StereoSynchronizer, SyncConfig
from tests.ros2.support import rclpy_error
from tests.service.helpers import REPO, encode

S = 1_000_000_000  # ns


# ----------------------------------------------------------------------------- pairing


def sync(**kw: Any) -> StereoSynchronizer[str, str]:
    return StereoSynchronizer(SyncConfig(**kw))


def test_exact_pairs_and_counts_the_unpaired() -> None:
    s = sync(camera_info_wait_s=0.0)
    assert s.add_image("left", 1 * S, "L1", 0.0) == []
    assert s.add_image("left", 2 * S, "L2", 0.0) == []
    (pair,) = s.add_image("right", 2 * S, "R2", 0.0)
    assert (pair.stamp_ns, pair.left, pair.right, pair.left_info, pair.info_matched) == (2 * S, "L2", "R2", None, False)
    assert s.unpaired == 1  # L1 can no longer pair: R2 came after R1 would have
    assert s.add_image("right", 3 * S + 1, "R3", 0.0) == []  # 1 ns off: not the same stamp
    assert s.add_image("left", 3 * S, "L3", 0.0) == []


def test_queue_size_bounds_each_side() -> None:
    s = sync(queue_size=3, camera_info_wait_s=0.0)
    for i in range(10):
        s.add_image("left", i * S, f"L{i}", 0.0)
    assert s.unpaired == 7
    (pair,) = s.add_image("right", 9 * S, "R9", 0.0)
    assert pair.left == "L9" and s.unpaired == 9  # L7, L8 are older than the pair


def test_approximate_pairs_nearest_within_slop() -> None:
    s = sync(approximate=True, slop_s=0.005, camera_info_wait_s=0.0)
    s.add_image("left", 10 * S, "L", 0.0)
    assert s.add_image("right", 10 * S + 6_000_000, "far", 0.0) == []  # 6 ms > slop
    s2 = sync(approximate=True, slop_s=0.005, camera_info_wait_s=0.0)
    s2.add_image("right", 10 * S - 4_000_000, "R-4ms", 0.0)
    s2.add_image("right", 10 * S + 1_000_000, "R+1ms", 0.0)
    (pair,) = s2.add_image("left", 10 * S, "L", 0.0)
    assert pair.right == "R+1ms" and pair.right_stamp_ns == 10 * S + 1_000_000
    assert s2.unpaired == 1


def test_a_pair_waits_for_camera_info_sent_after_its_images() -> None:
    s = sync(camera_info_wait_s=1.0)
    s.add_info("left", 1 * S, "infoL1", 0.0)
    s.add_info("right", 1 * S, "infoR1", 0.0)
    s.add_image("left", 2 * S, "L2", 0.0)
    assert s.add_image("right", 2 * S, "R2", 0.0) == [] and s.held == 1  # its infos may still come
    assert s.add_info("left", 2 * S, "infoL2", 0.1) == []
    (pair,) = s.add_info("right", 2 * S, "infoR2", 0.2)
    assert (pair.left_info, pair.right_info, pair.info_matched) == ("infoL2", "infoR2", True)
    # A pair whose infos never come leaves after the wait with the latest ones.
    s.add_image("left", 3 * S, "L3", 1.0)
    s.add_image("right", 3 * S, "R3", 1.0)
    assert s.poll(1.5) == [] and s.next_deadline() == pytest.approx(2.0)
    (late,) = s.poll(2.0)
    assert (late.left_info, late.info_matched, s.info_unmatched) == ("infoL2", False, 1)


def test_a_newer_pair_releases_the_waiting_one_in_order() -> None:
    s = sync(camera_info_wait_s=10.0)
    s.add_info("left", 1 * S, "iL", 0.0)
    s.add_info("right", 1 * S, "iR", 0.0)
    s.add_image("left", 2 * S, "L2", 0.0)
    s.add_image("right", 2 * S, "R2", 0.0)
    s.add_image("left", 3 * S, "L3", 0.1)
    assert s.add_image("right", 3 * S, "R3", 0.1)[0].left == "L2"  # L3's pair still waits
    assert s.held == 1


def test_no_wait_for_a_camera_that_never_sends_camera_info() -> None:
    s = sync(camera_info_wait_s=0.5)
    s.add_image("left", 1 * S, "L1", 0.0)
    assert s.add_image("right", 1 * S, "R1", 0.0) == []  # the first pair waits: infos may come
    (first,) = s.poll(0.5)
    assert first.left_info is None and first.right_info is None
    s.add_image("left", 2 * S, "L2", 1.0)
    (second,) = s.add_image("right", 2 * S, "R2", 1.0)  # no more waiting
    assert second.left_info is None
    s.add_info("left", 3 * S, "iL3", 2.0)  # a camera_info arrives: waiting resumes for that side
    s.add_image("left", 4 * S, "L4", 2.0)
    assert s.add_image("right", 4 * S, "R4", 2.0) == []
    # Its left info came: the right one may come too (a camera that starts sending camera_info).
    assert s.add_info("left", 4 * S, "iL4", 2.1) == []
    (fourth,) = s.add_info("right", 4 * S, "iR4", 2.2)
    assert fourth.info_matched


# ----------------------------------------------------------------------------- images


def image_msg(pixels: np.ndarray, encoding: str, bigendian: bool = False, **override: Any) -> SimpleNamespace:
    data = pixels.astype(">u2" if bigendian else "<u2") if pixels.dtype == np.uint16 else pixels
    h, w = pixels.shape[:2]
    fields = dict(height=h, width=w, encoding=encoding, is_bigendian=int(bigendian), step=data.nbytes // h,
                  data=np.ascontiguousarray(data).tobytes())  # fmt: skip
    fields.update(override)
    return SimpleNamespace(**fields)


@pytest.mark.parametrize(
    "encoding, make",
    [
        ("rgb8", lambda rng: rng.integers(0, 256, (6, 7, 3), dtype=np.uint8)),
        ("bgr8", lambda rng: rng.integers(0, 256, (6, 7, 3), dtype=np.uint8)),
        ("rgba8", lambda rng: rng.integers(0, 256, (6, 7, 4), dtype=np.uint8)),
        ("bgra8", lambda rng: rng.integers(0, 256, (6, 7, 4), dtype=np.uint8)),
        ("mono8", lambda rng: rng.integers(0, 256, (6, 7), dtype=np.uint8)),
        ("mono16", lambda rng: rng.integers(0, 65536, (6, 7), dtype=np.uint16)),
    ],
)
@pytest.mark.parametrize("bigendian", [False, True])
def test_images_convert_like_the_bag_reader(encoding: str, make: Any, bigendian: bool) -> None:
    pixels = make(np.random.default_rng(3))
    msg = image_msg(pixels, encoding, bigendian)
    got = image_array(msg)
    assert got.dtype == np.uint8 and got.flags.c_contiguous
    assert np.array_equal(got, bag_image_array(msg))  # a bag and a live topic send the same pixels
    if encoding == "mono16":
        expected = (pixels >> 8).astype(np.uint8)
    elif encoding.startswith("bgr"):
        expected = pixels[:, :, [2, 1, 0]]
    else:
        expected = pixels[..., :3] if pixels.ndim == 3 else pixels
    assert np.array_equal(got, expected)


def test_padded_rows_are_cropped() -> None:
    pixels = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    padded = np.zeros((4, 20), dtype=np.uint8)
    padded[:, :15] = pixels.reshape(4, 15)
    msg = SimpleNamespace(height=4, width=5, encoding="rgb8", is_bigendian=0, step=20, data=padded.tobytes())
    assert np.array_equal(image_array(msg), pixels)


@pytest.mark.parametrize(
    "override, match",
    [
        ({"step": 20}, "step 20 is less than"),
        ({"data": b"\x00" * 100}, "data has 100 bytes"),
        ({"data": b"\x00" * 127}, "data has 127 bytes"),
        ({"height": 0}, "empty image"),
    ],
)
def test_bad_images_are_refused(override: dict[str, Any], match: str) -> None:
    msg = image_msg(np.zeros((4, 8, 3), dtype=np.uint8), "rgb8", **override)
    with pytest.raises(BadImageError, match=match):
        image_array(msg)


@pytest.mark.parametrize("encoding", ["yuv422", "bayer_rggb8", "32FC1", "16SC1", ""])
def test_unusable_encodings_are_named(encoding: str) -> None:
    with pytest.raises(UnusableEncodingError, match=repr(encoding)):
        image_array(image_msg(np.zeros((4, 4, 2), dtype=np.uint8), encoding))


def test_compressed_images_keep_their_bytes_and_give_their_size() -> None:
    rgb = np.random.default_rng(0).integers(0, 256, (9, 13, 3), dtype=np.uint8)
    png = encode(rgb)
    image = compressed_image(SimpleNamespace(format="rgb8; png compressed bgr8", data=png))
    assert (image.height, image.width, image.encoded) == (9, 13, png)
    assert image.payload == png and np.array_equal(image.rgb(), rgb)
    gray = compressed_image(SimpleNamespace(format="jpeg", data=encode(rgb[:, :, 0], "JPEG")))
    assert gray.rgb().shape == (9, 13, 3)
    with pytest.raises(UnusableEncodingError, match="depth map"):
        compressed_image(SimpleNamespace(format="16UC1; compressedDepth png", data=png))
    with pytest.raises(BadImageError, match="not a readable PNG/JPEG"):
        compressed_image(SimpleNamespace(format="jpeg", data=png[:40]))
    with pytest.raises(UnusableEncodingError, match="is BMP"):
        compressed_image(SimpleNamespace(format="bmp", data=encode(rgb, "BMP")))


# ----------------------------------------------------------------------------- camera model


def info(p: list[float], width: int = 160, height: int = 96) -> SimpleNamespace:
    return SimpleNamespace(p=np.asarray(p, dtype=np.float64), width=width, height=height)


def rig(fx: float = 200.0, cx: float = 80.0, cy: float = 48.0, b: float = 0.1, cx_r: float | None = None) -> tuple:
    cxr = cx if cx_r is None else cx_r
    return (
        info([fx, 0, cx, 0, 0, fx, cy, 0, 0, 0, 1, 0]),
        info([fx, 0, cxr, -fx * b, 0, fx, cy, 0, 0, 0, 1, 0]),
    )


def test_camera_from_the_projection_matrices() -> None:
    cam = stereo_camera(*rig(cx_r=87.5))
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.baseline_m) == (200.0, 200.0, 80.0, 48.0, pytest.approx(0.1))
    assert cam.doffs == -7.5 and cam.focal_baseline == pytest.approx(20.0)
    cam.check_size(96, 160)
    with pytest.raises(CameraInfoError, match="for 160x96 images but the images are 128x64"):
        cam.check_size(64, 128)


@pytest.mark.parametrize(
    "left, right, match",
    [
        (None, rig()[1], "no left camera_info"),
        (None, None, "no left and right camera_info"),
        (info([0.0] * 12), rig()[1], "left camera_info P has no focal length"),
        (info([]), rig()[1], "no 3x4 projection"),
        (rig()[0], rig()[0], r"right camera_info P\[0,3\] is 0"),
        (rig()[0], info([200, 0, 80, 20.0, 0, 200, 48, 0, 0, 0, 1, 0]), "negative baseline"),
        (rig()[0], info([200, 0, 80, -20, 0, 200, 48, 0, 0, 0, 1, 0], width=320), "different image sizes"),
        (info([math.nan] + [0.0] * 11), rig()[1], "non-finite"),
    ],
)
def test_bad_camera_info_says_why(left: Any, right: Any, match: str) -> None:
    with pytest.raises(CameraInfoError, match=match):
        stereo_camera(left, right)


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
    every module of ours the node loads is the robot's room (service.ros2, service.client) or the
    wire, and none of the server's third-party stack (torch, FastAPI, pydantic) comes along. The ROS
    modules are checked where rclpy is installed."""
    modules = ["service.ros2", "service.ros2.bridge", "service.ros2.camera", "service.ros2.cloud",
               "service.ros2.config", "service.ros2.conversions", "service.ros2.diagnostics",
               "service.ros2.environment", "service.ros2.pairing", "service.ros2.__main__"]  # fmt: skip
    if rclpy_error() is None:
        modules += ["service.ros2.node", "service.ros2.outputs"]
    rooms = ("service.ros2", "service.client", "service.wire", "service.pb")
    server_stack = ("torch", "fastapi", "uvicorn", "starlette", "pydantic", "prometheus_client")
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        "ours = [m for m in sys.modules if m.split('.')[0] in ('service', 'model', 'cfnet_geometry')]\n"
        f"bad = sorted(m for m in ours if m != 'service' and not m.startswith({rooms!r}))\n"
        f"bad += sorted(m for m in sys.modules if m.split('.')[0] in {server_stack!r})\n"
        "print(bad)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", done.stdout
