"""The node behaves as ROS users expect (issue 25), on the live graph against the real CPU service:
live parameters and refusals with a reason, the shipped params file, a remap that carries
camera_info, QoS overrides, depth/camera_info and depth_uncertainty beside depth, one rule for
invalid pixels across the outputs, lazy input subscription, and 8UC3 as BGR."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.ros2.cloud import unpack_points
from tests.ros2.graph import CX, CY, FX, T0, B, H, Live, W
from tests.ros2.support import ALL_OUTPUTS, Camera, camera_infos, disparity_of, float_map, image_message, wait_for
from tests.service.helpers import REPO, random_pair

PARAMS_FILE = REPO / "service" / "ros2" / "cfnet_stereo.yaml"


def send(cam: Camera, stamp_ns: int, seed: int, encoding: str = "rgb8") -> tuple[np.ndarray, np.ndarray]:
    """A calibrated pair (rgb8 unless ``encoding``; 8UC3 is sent in BGR order); its RGB images."""
    left, right = random_pair(H, W, seed)
    order = (lambda a: a[..., ::-1]) if encoding == "8UC3" else (lambda a: a)
    infos = camera_infos(stamp_ns, (H, W), FX, CX, CY, B)
    cam.publish_pair(image_message(order(left), encoding, stamp_ns), image_message(order(right), encoding, stamp_ns),
                     infos)  # fmt: skip
    return left, right


def test_parameters_apply_live_or_are_refused_with_a_reason(live: Live) -> None:
    """``ros2 param set`` on the running node: max_uncertainty takes effect from the next frame;
    a value of another type, out of range, an unknown transport or TLS files for a plaintext link
    are refused with the reason (and nothing changes); a new target reconnects."""
    node = live.node("/live/params")
    cam = live.harness.camera("/live/params", outputs=("depth",))
    live.ready(node, cam)
    harness, fqn = live.harness, node.fqn
    left, right = send(cam, T0, 90)
    before = float_map(cam.wait("depth", T0))
    direct = live.direct(left, right)
    assert direct.uncertainty is not None
    limit = float(np.median(direct.uncertainty))
    (result,) = harness.set_parameters(fqn, max_uncertainty=limit)
    assert result.successful, result.reason
    assert harness.get_parameters(fqn, "max_uncertainty") == {"max_uncertainty": limit}
    send(cam, T0 + 100_000_000, 90)
    after = float_map(cam.wait("depth", T0 + 100_000_000))
    # the same images: depth is now NaN exactly where the uncertainty is above the new limit
    assert np.array_equal(np.isnan(after), np.isnan(before) | (direct.uncertainty > np.float32(limit)))
    assert np.isnan(after).sum() > np.isnan(before).sum()

    refused = {
        "timeout": (5, "expected"),  # an int for a double: rclpy's own check of the typed descriptor
        "max_in_flight": (100, "range"),
        "image_transport": ("theora", "image_transport must be one of raw, compressed"),
        "ca_file": ("/nonexistent/ca.crt", "plaintext"),
        "autostart": (False, "read-only"),
    }
    for name, (value, reason) in refused.items():
        (result,) = harness.set_parameters(fqn, **{name: value})
        assert not result.successful and reason in result.reason, (name, result.reason)
    values = harness.get_parameters(fqn, *refused)
    assert values == {"timeout": 0.0, "max_in_flight": 2, "image_transport": "raw", "ca_file": "", "autostart": True}

    # A new target reconnects: to nothing (the link goes), then back to the service.
    (result,) = harness.set_parameters(fqn, target="127.0.0.1:1")
    assert result.successful, result.reason
    wait_for(lambda: live.status(node).get("connection") in ("connecting", "reconnecting"), 60,
             lambda: f"{live.status(node)}")  # fmt: skip
    (result,) = harness.set_parameters(fqn, target=live.proxy.target)
    assert result.successful, result.reason
    wait_for(lambda: live.status(node).get("connection") == "connected", 120, lambda: f"{live.status(node)}")
    send(cam, T0 + 200_000_000, 91)
    cam.wait("depth", T0 + 200_000_000)
    assert "new service settings: reconnecting to 127.0.0.1:1" in node.log()


def test_the_shipped_params_file_loads(live: Live, tmp_path: Path) -> None:
    """``--ros-args --params-file cfnet_stereo.yaml`` (the shipped example, a few values
    changed as a user would): the node takes every value of it, and later ``-p`` win."""
    yaml = pytest.importorskip("yaml")
    document = yaml.safe_load(PARAMS_FILE.read_text())
    values = document["/**"]["ros__parameters"]
    values.update(queue_size=7, max_uncertainty=2.5, camera_info_wait=0.3, slop=0.02)
    edited = tmp_path / "cfnet_stereo.yaml"
    edited.write_text(yaml.safe_dump(document))
    node = live.node("/live/file", extra=("--params-file", str(edited)))  # target, plaintext: -p, after it
    cam = live.harness.camera("/live/file", outputs=("disparity",))
    live.ready(node, cam)
    got = live.harness.get_parameters(node.fqn, *values)
    overridden = {"target": live.proxy.target, "plaintext": True, "diagnostics_period": 0.2}
    assert got == {**values, **overridden}
    send(cam, T0, 92)
    cam.wait("disparity", T0)
    assert "queue_size=7" in node.log() and "max_uncertainty=2.5" in node.log()


def test_a_remap_of_the_images_moves_their_camera_info(live: Live) -> None:
    """docs/ros2.md's worked example: ``-r left/image_rect:=/live/cam/left/image_rect_color``
    (and the right one) and nothing else: the node reads ``/live/cam/left/camera_info`` beside
    the remapped image, as image_transport does, so the pair has its camera (f, T, depth)."""
    images = {side: f"/live/cam/{side}/image_rect_color" for side in ("left", "right")}
    node = live.node("/live/remap", remaps={f"{side}/image_rect": topic for side, topic in images.items()})
    cam = live.harness.camera("/live/remap", outputs=("disparity", "depth"), image_topics=images)
    live.ready(node, cam)
    status = live.status(node)
    assert status["topic_left_image_rect"] == "/live/cam/left/image_rect_color"
    assert status["topic_left_camera_info"] == "/live/cam/left/camera_info"
    assert status["topic_right_camera_info"] == "/live/cam/right/camera_info"
    send(cam, T0, 93)
    disparity = cam.wait("disparity", T0)
    assert (disparity.f, disparity.t) == (np.float32(FX), np.float32(B))
    assert np.isfinite(float_map(cam.wait("depth", T0))).any()


def test_qos_overrides_reach_every_topic(live: Live) -> None:
    """``-p qos_overrides./live/qos/points2.publisher.reliability:=best_effort`` makes points2
    best effort (a reliable reader no longer matches it, a best-effort one gets the cloud), and
    every publisher and subscription of the node has its overrides declared."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    overrides = {"qos_overrides./live/qos/points2.publisher.reliability": "best_effort",
                 "qos_overrides./live/qos/left/image_rect.subscription.reliability": "reliable",
                 "qos_overrides./live/qos/left/image_rect.subscription.depth": 3}  # fmt: skip
    node = live.node("/live/qos", **overrides)
    cam = live.harness.camera("/live/qos", outputs=("disparity",))
    cam.record("points2", qos=QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT))
    live.ready(node, cam)
    harness = live.harness
    (writer,) = harness.node.get_publishers_info_by_topic("/live/qos/points2")
    assert writer.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
    (reader,) = harness.node.get_subscriptions_info_by_topic("/live/qos/left/image_rect")
    assert reader.qos_profile.reliability == ReliabilityPolicy.RELIABLE
    (right,) = harness.node.get_subscriptions_info_by_topic("/live/qos/right/image_rect")
    assert right.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT  # sensor data: no override
    # (a reader's depth is not in the graph's QoS: the node's parameter says it)
    depths = harness.get_parameters(node.fqn, *(f"qos_overrides./live/qos/{s}/image_rect.subscription.depth"
                                                for s in ("left", "right")))  # fmt: skip
    assert list(depths.values()) == [3, 5]  # overridden; queue_size
    clouds = 0
    for i in range(10):  # best effort over UDP: a cloud may be lost now and then
        stamp_ns = T0 + i * 100_000_000
        send(cam, stamp_ns, 94)
        cam.wait("disparity", stamp_ns)
        try:
            cam.wait("points2", stamp_ns, timeout=5)
        except AssertionError:
            continue
        clouds += 1
        break
    assert clouds == 1, "no best-effort points2 in 10 frames"
    reliable = harness.node.create_subscription(
        PointCloud2, "/live/qos/points2", lambda msg: None, QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
    )
    try:
        assert writer.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
        assert reliable.get_publisher_count() == 0  # incompatible: the override took
    finally:
        harness.node.destroy_subscription(reliable)
    names = harness.list_parameters(node.fqn)
    topics = [f"/live/qos/{t}" for t in ALL_OUTPUTS] + ["/live/qos/depth_status", "/diagnostics"]
    for topic in topics:
        assert f"qos_overrides.{topic}.publisher.reliability" in names, topic
    for topic in ("left/image_rect", "left/camera_info", "right/image_rect", "right/camera_info"):
        assert f"qos_overrides./live/qos/{topic}.subscription.depth" in names, topic


def test_depth_has_its_camera_info_its_uncertainty_and_every_output_the_same_invalid_pixels(live: Live) -> None:
    """REP 118: depth/camera_info beside depth, with its header, the rectified left camera;
    depth_uncertainty = Z²·σ_d/(f·T); and with mask_disparity the DisparityImage marks invalid
    (below min_disparity) exactly the pixels that are NaN in depth, depth_uncertainty and
    points2; without it, the pixels that are no measurement at all."""
    left, right = random_pair(H, W, 95)
    direct = live.direct(left, right)
    assert direct.uncertainty is not None and direct.disparity is not None
    limit = float(np.median(direct.uncertainty))
    node = live.node("/live/rep118", max_uncertainty=limit, mask_disparity=True)
    cam = live.harness.camera("/live/rep118", outputs=ALL_OUTPUTS)
    live.ready(node, cam)
    send(cam, T0, 95)
    msgs = {name: cam.wait(name, T0) for name in ALL_OUTPUTS}
    info, depth_msg = msgs["depth/camera_info"], msgs["depth"]
    assert info.header == depth_msg.header and (info.height, info.width) == (H, W)
    assert list(info.k) == [FX, 0.0, CX, 0.0, FX, CY, 0.0, 0.0, 1.0] and list(info.p)[:4] == [FX, 0.0, CX, 0.0]
    depth, sigma = float_map(depth_msg), float_map(msgs["depth_uncertainty"])
    uncertainty = float_map(msgs["uncertainty"])
    finite = np.isfinite(depth)
    assert finite.any() and not finite.all()
    baseline = -camera_infos(T0, (H, W), FX, CX, CY, B)[1].p[3] / FX  # T as the node reads it from P
    expected = depth.astype(np.float64) ** 2 * uncertainty / (FX * baseline)
    fits = finite & (expected < np.finfo(np.float32).max)
    np.testing.assert_allclose(sigma[fits], expected[fits], rtol=3e-6)  # σ_Z = Z²·σ_d/(f·T), metres
    assert fits.sum() > finite.sum() // 2 and (sigma[finite & ~fits] == np.inf).all()  # Z²·σ_d overflows: +Inf
    disparity = msgs["disparity"]
    invalid_disparity = float_map(disparity.image) < disparity.min_disparity
    points = unpack_points(bytes(msgs["points2"].data), H, W)
    assert np.array_equal(invalid_disparity, ~finite)
    assert np.array_equal(np.isnan(sigma), ~finite) and np.array_equal(np.isnan(points["z"]), ~finite)
    # Without mask_disparity (set live), the DisparityImage keeps the uncertain pixels.
    (result,) = live.harness.set_parameters(node.fqn, mask_disparity=False)
    assert result.successful, result.reason
    send(cam, T0 + 100_000_000, 95)
    disparity = cam.wait("disparity", T0 + 100_000_000)
    invalid_now = float_map(disparity.image) < disparity.min_disparity
    with np.errstate(divide="ignore", over="ignore"):
        measured = (direct.disparity > 0) & np.isfinite(np.float32(FX * B) / direct.disparity)
    assert np.array_equal(invalid_now, ~measured) and invalid_now.sum() < invalid_disparity.sum()


def test_inputs_are_subscribed_only_while_an_output_is_and_8uc3_is_bgr(live: Live) -> None:
    """No subscriber to any output: the node subscribes to no input (nothing received, decoded
    or held). A subscriber comes: the inputs are subscribed, and an 8UC3 pair (OpenCV's BGR)
    gives the service's answer for the RGB images. It goes: the inputs are unsubscribed."""
    node = live.node("/live/lazy")
    cam = live.harness.camera("/live/lazy", outputs=())
    wait_for(lambda: live.status(node).get("connection") == "connected", 120, lambda: f"{node.log()}")
    status = live.status(node)
    assert cam.inputs_unread() and status["publishers_left_image_rect"] == "0", status
    cam.record("disparity")
    wait_for(cam.inputs_read, 60, "the node did not subscribe to its inputs")
    live.ready(node, cam)
    left, right = send(cam, T0, 96, encoding="8UC3")
    disparity = cam.wait("disparity", T0)
    network = live.direct(left, right).disparity  # of the RGB images: the BGR order was undone
    assert network is not None
    assert np.array_equal(float_map(disparity.image), disparity_of(network, 0.0, FX * B))
    cam.stop_recording("disparity")
    wait_for(cam.inputs_unread, 60, "the node kept its inputs without a subscriber")
    wait_for(lambda: live.status(node).get("publishers_left_image_rect") == "0", 30, lambda: f"{live.status(node)}")
