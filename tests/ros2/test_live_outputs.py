"""The node in a live ROS 2 graph against the real CPU service: what it publishes.

A player in the test process publishes a stereo camera's topics (synthetic pairs in every raw
encoding, and the Middlebury motorcycle pair at 1/16 of its area with its real calibration and
principal-point offset), the node under test runs as ``python -m service.ros2``, and recorders
check its outputs against the service's direct answer for the same pair and against the camera
model; then the same messages, recorded as a bag, go through ``python -m service.client --bag``.
"""

from __future__ import annotations

import subprocess
import sys
from typing import Any

import numpy as np
import pytest

from service.client import StereoResult
from service.ros2.cloud import unpack_points
from tests.ros2.graph import CX, CY, FX, T0, B, H, Live, W
from tests.ros2.support import (
    OUTPUTS,
    Camera,
    camera_infos,
    counts,
    disparity_of,
    float_map,
    image_message,
    wait_for,
)
from tests.service.helpers import REPO, random_pair

# ----------------------------------------------------------------------------- checks


def check_outputs(
    cam: Camera, stamp_ns: int, left: np.ndarray, right: np.ndarray, direct: StereoResult, *,
    fx: float, cx: float, cy: float, baseline: float, doffs: float, max_uncertainty: float,
) -> dict[str, Any]:  # fmt: skip
    """Everything the node published for one pair, checked; returns the messages."""
    msgs = {name: cam.wait(name, stamp_ns) for name in OUTPUTS}
    disparity = msgs["disparity"]
    assert disparity.header.frame_id == "stereo_left_optical" and disparity.image.header.stamp == disparity.header.stamp
    d = float_map(disparity.image)
    assert direct.disparity is not None and direct.uncertainty is not None
    shifted = direct.disparity if doffs == 0 else (direct.disparity - np.float32(doffs)).astype(np.float32)
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        z = np.float32(fx * baseline) / shifted  # Z = f·T / d
    # A measurement: d > 0 before and after the shift, and a finite depth (a denormal disparity of
    # random weights overflows). The DisparityImage marks the rest just below min_disparity.
    measured = (direct.disparity > 0) & (shifted > 0) & np.isfinite(z)
    assert np.array_equal(d, np.where(measured, shifted, np.float32(-doffs - 1)))  # the service's answer, shifted
    assert np.array_equal(d, disparity_of(direct.disparity, doffs, fx * baseline))
    assert (disparity.f, disparity.t) == (np.float32(fx), np.float32(baseline))
    assert disparity.min_disparity == np.float32(-doffs) and disparity.max_disparity == np.float32(64 - doffs)
    assert disparity.delta_d == np.float32(1 / 16)
    roi = disparity.valid_window
    assert (roi.x_offset, roi.y_offset, roi.height, roi.width) == (0, 0, *d.shape)
    uncertainty = float_map(msgs["uncertainty"])
    assert np.array_equal(uncertainty, direct.uncertainty)
    valid = measured & (direct.uncertainty <= np.float32(max_uncertainty))
    assert valid.any() and not valid.all()  # the uncertainty limit cuts somewhere inside the image
    depth = float_map(msgs["depth"])
    assert np.isnan(depth[~valid]).all() and np.array_equal(depth[valid], z[valid])
    cloud = msgs["points2"]
    assert (cloud.height, cloud.width, cloud.point_step, cloud.row_step, cloud.is_dense) == (
        *d.shape,
        16,
        16 * d.shape[1],
        False,
    )
    assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == [
        ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("rgb", 12, 7, 1)
    ]  # fmt: skip
    points = unpack_points(bytes(cloud.data), *d.shape)
    assert np.array_equal(points["z"], depth, equal_nan=True)
    v, u = np.mgrid[0 : d.shape[0], 0 : d.shape[1]]
    np.testing.assert_allclose(points["x"][valid], ((u - cx) * depth / fx)[valid], rtol=2e-6)
    np.testing.assert_allclose(points["y"][valid], ((v - cy) * depth / fx)[valid], rtol=2e-6)
    assert np.isnan(points["x"][~valid]).all() and np.isnan(points["y"][~valid]).all()
    rgb = left if left.ndim == 3 else np.repeat(left[:, :, None], 3, axis=2)
    for i, c in enumerate("rgb"):
        assert np.array_equal(points[c], rgb[:, :, i])
    return msgs


def motorcycle() -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """The Middlebury 2014 motorcycle pair as skimage ships it (500×741), area-averaged by 4
    (124×184) with its calibration scaled the same way: a rig whose principal points differ."""
    data = pytest.importorskip("skimage.data")
    left, right, _ = data.stereo_motorcycle()

    def down(image: np.ndarray) -> np.ndarray:
        crop = image[:496, :736].astype(np.float64)
        return np.rint(crop.reshape(124, 4, 184, 4, 3).mean(axis=(1, 3))).astype(np.uint8)

    def scale(x: float) -> float:
        return (x + 0.5) / 4 - 0.5  # pixel centres

    # skimage's docstring: f 994.978 px, cx 311.193, cy 254.877, cx_r - cx_l 31.086 px, B 193.001 mm
    camera = {"fx": 994.978 / 4, "cx": scale(311.193), "cy": scale(254.877), "baseline": 0.193001}
    camera["cx_right"] = camera["cx"] + 31.086 / 4
    return down(left), down(right), camera


def test_live_frames_match_the_service_the_camera_model_and_a_bag(live: Live) -> None:
    """Every raw encoding and the motorcycle pair: DisparityImage = the service's answer (minus
    cx_l - cx_r), f and T from P, depth = f·T/d, points from the pinhole model with the left
    image's colours, NaN above max_uncertainty. Then the same messages, recorded as a bag,
    through ``python -m service.client --bag`` give the same maps."""
    base_l, base_r = random_pair(H, W, 11)
    first = live.direct(base_l, base_r)
    assert first.uncertainty is not None
    limit = float(np.median(first.uncertainty))  # about half the pixels invalid
    node = live.node("/live/raw", max_uncertainty=limit)
    cam = live.harness.camera("/live/raw")
    live.ready(node, cam)
    left16 = (base_l[..., 0].astype(np.uint16) << 8) | np.uint16(0x5A)
    right16 = (base_r[..., 0].astype(np.uint16) << 8) | np.uint16(0xA5)
    moto_l, moto_r, moto = motorcycle()
    cases = [  # (name, left msg pixels, right msg pixels, encoding, bigendian, left seen, right seen)
        ("rgb8", base_l, base_r, "rgb8", False, base_l, base_r),
        ("bgr8", base_l[..., ::-1], base_r[..., ::-1], "bgr8", False, base_l, base_r),
        ("mono8", base_l[..., 1], base_r[..., 1], "mono8", False, base_l[..., 1], base_r[..., 1]),
        ("mono16", left16, right16, "mono16", True, base_l[..., 0], base_r[..., 0]),
        ("motorcycle", moto_l, moto_r, "rgb8", False, moto_l, moto_r),
    ]
    published: list[tuple[str, int, Any]] = []
    live_maps = {}
    for i, (name, lp, rp, encoding, bigendian, seen_l, seen_r) in enumerate(cases):
        stamp_ns = T0 + i * 100_000_000
        geometry = moto if name == "motorcycle" else {"fx": FX, "cx": CX, "cy": CY, "baseline": B, "cx_right": CX}
        infos = camera_infos(stamp_ns, seen_l.shape[:2], geometry["fx"], geometry["cx"], geometry["cy"],
                             geometry["baseline"], geometry["cx_right"])  # fmt: skip
        images = (image_message(lp, encoding, stamp_ns, bigendian=bigendian),
                  image_message(rp, encoding, stamp_ns, bigendian=bigendian))  # fmt: skip
        cam.publish_pair(*images, infos)
        published += [("left/camera_info", stamp_ns, infos[0]), ("right/camera_info", stamp_ns, infos[1])]
        published += [("left/image_rect", stamp_ns, images[0]), ("right/image_rect", stamp_ns, images[1])]
        direct = first if name == "rgb8" else live.direct(seen_l, seen_r)
        doffs = geometry["cx"] - geometry["cx_right"]
        baseline = -infos[1].p[3] / infos[1].p[0]  # T as the node computes it (B up to rounding)
        msgs = check_outputs(
            cam, stamp_ns, seen_l, seen_r, direct, fx=geometry["fx"], cx=geometry["cx"], cy=geometry["cy"],
            baseline=baseline, doffs=doffs, max_uncertainty=limit,
        )  # fmt: skip
        live_maps[stamp_ns] = (float_map(msgs["disparity"].image), float_map(msgs["uncertainty"]), doffs, msgs)
    # The service's own depth map agrees where the principal points coincide (its invalid is 0).
    served = live.direct(base_l, base_r, focal_px=FX, baseline_m=-(-FX * B) / FX)
    node_depth = float_map(live_maps[T0][3]["depth"])
    finite = np.isfinite(node_depth)
    assert served.depth is not None and np.array_equal(node_depth[finite], served.depth[finite])
    status = wait_for(lambda: (s := live.status(node)).get("frames_out") == "5" and s, 30, "no count")
    assert counts(status, "frames_in", "frames_skipped", "failed", "images_unpaired") == {
        "frames_in": 5, "frames_skipped": 0, "failed": 0, "images_unpaired": 0}  # fmt: skip
    assert status["camera_info"] == "ok" and status["_level"] == "0" and status["weights_id"] == "random-seed0"
    check_bag(live, published, live_maps)


def check_bag(live: Live, published: list[tuple[str, int, Any]], live_maps: dict[int, Any]) -> None:
    """The same messages in a rosbag2 (as recorded: CDR bytes), through the client's --bag."""
    from rclpy.serialization import serialize_message
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    # The client reads a rosbag2 folder whatever its name (rosbags itself takes NAME.bag for ROS 1).
    bag, out = live.tmp / "live.bag", live.tmp / "live_depth_bag"
    types = {"image_rect": "sensor_msgs/msg/Image", "camera_info": "sensor_msgs/msg/CameraInfo"}
    with Writer(bag, version=9) as writer:
        conns = {}
        for topic in ("left/image_rect", "right/image_rect", "left/camera_info", "right/camera_info"):
            conns[topic] = writer.add_connection(f"/live/raw/{topic}", types[topic.split("/")[1]], typestore=store)
        for k, (topic, stamp_ns, msg) in enumerate(published):
            writer.write(conns[topic], stamp_ns + k, serialize_message(msg))
    command = [
        sys.executable, "-m", "service.client", "--bag", str(bag), "--insecure", "--grpc-target", live.proxy.target,
        "--left-topic", "/live/raw/left/image_rect", "--right-topic", "/live/raw/right/image_rect",
        "--left-info-topic", "/live/raw/left/camera_info", "--right-info-topic", "/live/raw/right/camera_info",
        "--max-dt-ms", "1", "--output-bag", str(out), "--quiet",
    ]  # fmt: skip
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    got: dict[str, dict[int, Any]] = {"/cfnet/disparity": {}, "/cfnet/uncertainty": {}}
    with AnyReader([out], default_typestore=store) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            got[conn.topic][msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec] = msg
    assert sorted(got["/cfnet/disparity"]) == sorted(live_maps)
    for stamp_ns, (disparity, uncertainty, doffs, msgs) in live_maps.items():
        bag_msg = got["/cfnet/disparity"][stamp_ns]
        bag_d = np.frombuffer(bytes(bag_msg.image.data), "<f4").reshape(disparity.shape)
        # Both minus cx_l - cx_r (0 but for the motorcycle), with the same range and step.
        assert np.array_equal(disparity, bag_d)
        bag_u = np.frombuffer(bytes(got["/cfnet/uncertainty"][stamp_ns].data), "<f4").reshape(uncertainty.shape)
        assert np.array_equal(uncertainty, bag_u)
        live_msg = msgs["disparity"]
        assert (np.float32(bag_msg.f), np.float32(bag_msg.t)) == (live_msg.f, live_msg.t)
        fields = ("min_disparity", "max_disparity", "delta_d")
        assert [np.float32(getattr(bag_msg, f)) for f in fields] == [getattr(live_msg, f) for f in fields], doffs
