"""The output messages without a graph (needs the ROS message packages): DisparityImage fields
and its invalid marking, 32FC1 images, the PointCloud2 layout, and that a message takes its
buffer as it is (no copy of megabytes per frame)."""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np
import pytest

from tests.fakes import REQUIRE_SYSTEM
from tests.ros2.support import rclpy_error

if (_why := rclpy_error()) is not None:
    if REQUIRE_SYSTEM:  # CI (tests/fakes.py): rclpy is in the dev lock, so it must load
        raise ImportError(_why)
    pytest.skip(_why, allow_module_level=True)

from service.ros2.camera import StereoCamera
from service.ros2.cloud import organised_points, unpack_points
from service.ros2.outputs import MessageBuffers, disparity_image, float_image, point_cloud
from tests.ros2.support import float_map, header

CAM = StereoCamera(fx=200.0, fy=200.0, cx=80.0, cy=48.0, cx_right=90.0, baseline_m=0.1)


def test_disparity_image_fields_and_invalid_marking() -> None:
    d = np.array([[1.0, 2.0], [3.0, 4.0]], dtype=np.float32)
    invalid = np.array([[False, True], [False, False]])
    buffers = MessageBuffers()
    msg: Any = disparity_image(header(5), d, CAM, 64.0, invalid, buffers)
    assert (msg.f, msg.t) == (np.float32(200.0), np.float32(0.1))
    assert (msg.min_disparity, msg.max_disparity, msg.delta_d) == (10.0, 74.0, np.spacing(np.float32(74.0)))
    image = float_map(msg.image)
    assert image.tolist() == [[1.0, 9.0], [3.0, 4.0]]  # below min_disparity: invalid
    assert msg.image.data is buffers.get("disparity", (2, 2))[0]  # the buffer itself, not a copy
    assert d.tolist() == [[1.0, 2.0], [3.0, 4.0]]  # the service's map is left alone
    unknown: Any = disparity_image(header(5), d, None, 64.0)
    assert math.isnan(unknown.f) and math.isnan(unknown.t) and unknown.min_disparity == 0.0
    assert np.array_equal(float_map(unknown.image), d)


def test_float_image_and_point_cloud_layout() -> None:
    values = np.arange(12, dtype=np.float32).reshape(3, 4)
    msg: Any = float_image(header(1), values)
    assert (msg.encoding, msg.height, msg.width, msg.step, msg.is_bigendian) == (
        "32FC1",
        3,
        4,
        16,
        sys.byteorder == "big",
    )
    assert np.array_equal(float_map(msg), values)
    depth = np.full((3, 4), 2.0, dtype=np.float32)
    depth[1, 2] = np.nan
    rgb = np.random.default_rng(0).integers(0, 256, (3, 4, 3), dtype=np.uint8)
    buffers = MessageBuffers()
    data, view = buffers.get("points2", (3, 4, 4))
    cloud: Any = point_cloud(header(1), organised_points(depth, CAM, rgb, out=view), data)
    assert cloud.data is data and (cloud.height, cloud.width, cloud.point_step, cloud.row_step) == (3, 4, 16, 64)
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "rgb"] and cloud.is_dense is False
    fields = unpack_points(bytes(cloud.data), 3, 4)
    assert np.isnan(fields["x"][1, 2]) and fields["z"][0, 0] == 2.0 and fields["x"][0, 0] == np.float32(2.0 * -80 / 200)
    assert np.array_equal(fields["r"], rgb[:, :, 0]) and np.array_equal(fields["b"], rgb[:, :, 2])


def test_reused_messages_are_published_before_they_are_rewritten(ros_env: dict[str, str]) -> None:
    """MessageBuffers hands out the same message and bytes every frame: what a subscriber got for
    one frame must not change when the next frame is written into them, because
    ``Publisher.publish`` copies the message before it returns (the premise of the reuse)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("reuse_check", context=context)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        received: list[np.ndarray] = []
        pub = node.create_publisher(Image, "/reuse_check/uncertainty", qos)
        node.create_subscription(Image, "/reuse_check/uncertainty", lambda m: received.append(float_map(m).copy()), qos)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        buffers = MessageBuffers()
        frames = [np.full((4, 6), float(i), dtype=np.float32) for i in range(3)]
        messages = []
        for i, values in enumerate(frames):
            msg, view = buffers.image("uncertainty", (4, 6))
            messages.append(msg)
            np.copyto(view, values)
            msg.header = header(i)
            pub.publish(msg)
            view[:] = -1.0  # the next frame's writes, before anyone read this one
        assert all(m is messages[0] for m in messages)  # one message, reused
        for _ in range(200):
            if len(received) == 3:
                break
            executor.spin_once(timeout_sec=0.05)
        assert [r.tolist() for r in received] == [f.tolist() for f in frames]
        msg, _ = buffers.image("uncertainty", (5, 6))  # another size: a new message
        assert msg is not messages[0] and (msg.height, msg.width, len(msg.data)) == (5, 6, 120)
        executor.shutdown()
        node.destroy_node()
    finally:
        context.try_shutdown()


def test_a_timer_publishing_as_the_context_shuts_down_is_not_a_crash(ros_env: dict[str, str]) -> None:
    """SIGINT shuts rclpy's context down while the executor may be inside a timer: the
    diagnostics timer's publish then raises RCLError ("publisher's context is invalid"), which
    used to escape ``executor.spin`` and end the node with a traceback and a non-zero code. The
    node's callback wrapper treats a failure after shutdown as shutdown, and only then."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray

    from service.ros2.diagnostics import NodeStats
    from service.ros2.node import StereoDepthNode

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("shutdown_check", context=context)
    pub = node.create_publisher(DiagnosticArray, "/shutdown_check/diagnostics", 1)
    stereo = object.__new__(StereoDepthNode)  # only what _timed and _shutting_down use
    stereo.node, stereo.stats = node, NodeStats()
    publish = stereo._timed(lambda: pub.publish(DiagnosticArray()))
    try:
        publish()  # a live context: published
        boom = stereo._timed(lambda: (_ for _ in ()).throw(RuntimeError("a real fault")))
        with pytest.raises(RuntimeError, match="a real fault"):
            boom()  # while running, a fault is raised as it is
        context.shutdown()
        with pytest.raises(Exception, match="context is invalid"):
            pub.publish(DiagnosticArray())  # the failure the wrapper has to absorb
        publish()  # absorbed: no exception
    finally:
        node.destroy_node()
        context.try_shutdown()
