"""The output messages without a graph (needs the ROS message packages): DisparityImage fields
and its invalid marking, 32FC1 images, the PointCloud2 layout, and that a message takes its
buffer as it is (no copy of megabytes per frame)."""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np
import pytest

from tests.conftest import REQUIRE_SYSTEM
from tests.ros2.support import rclpy_error

if (_why := rclpy_error()) is not None:
    if REQUIRE_SYSTEM:  # CI (tests/conftest.py): rclpy is in the dev lock, so it must load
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
