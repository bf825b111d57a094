"""The node's output messages, made from the service's maps (numpy) and the pair's camera.

* ``disparity``: ``stereo_msgs/DisparityImage``: 32FC1 px, adjusted for the principal points'
  offset (:func:`service.ros2.camera.adjusted_disparity`), ``f`` and ``T`` from the camera_info
  P matrices (NaN when unknown), ``min/max_disparity`` the network's search range shifted the
  same way, ``delta_d`` the float32 step over it, ``valid_window`` the whole image (the network
  answers every pixel; ``uncertainty`` says how well);
* ``uncertainty``: 32FC1 px; ``depth``: 32FC1 m (REP 118), NaN where invalid;
* ``points2``: organised ``PointCloud2`` (:mod:`service.ros2.cloud`).

All are stamped and framed with the left image's header. Large arrays go into the messages as
``array.array('B')`` (rclpy checks every element of anything else: slow for MBs), written in
place through :class:`MessageBuffers`.
"""

from __future__ import annotations

import array
import math
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
from sensor_msgs.msg import Image, PointCloud2, PointField, RegionOfInterest
from stereo_msgs.msg import DisparityImage

from service.ros2.camera import StereoCamera, disparity_range
from service.ros2.cloud import FIELDS, POINT_STEP

M = TypeVar("M")


class MessageBuffers:
    """One reusable ``array.array('B')`` per output, with a numpy view to compute into.

    ``Publisher.publish`` copies a message into the middleware before it returns, so the next
    frame may write into the same bytes: no allocation (and first-touch page faults) of the
    ~8 MB a 640x480 frame's outputs take. One thread (the node's publisher) uses them."""

    def __init__(self) -> None:
        self._buffers: dict[str, array.array[int]] = {}

    def get(self, name: str, shape: tuple[int, ...]) -> tuple[array.array[int], np.ndarray]:
        """The bytes of output ``name`` and a float32 view of them of ``shape``."""
        nbytes = 4 * int(np.prod(shape))
        data = self._buffers.get(name)
        if data is None or len(data) != nbytes:
            data = self._buffers[name] = array.array("B", bytes(nbytes))
        return data, np.frombuffer(data, dtype=np.float32).reshape(shape)


def _copy(values: np.ndarray) -> array.array[int]:
    out = array.array("B")
    out.frombytes(np.ascontiguousarray(values, dtype=np.float32).data.cast("B"))
    return out


_KEEPS_ARRAYS: dict[Callable[..., Any], bool] = {}


def _new(cls: Callable[..., M]) -> M:
    """An empty message whose ``data`` setter keeps an ``array.array`` as it is.

    Jazzy's generated classes copy an array given to the constructor, and one given to the
    setter unless the message checks its fields (``check_fields=True``, then an array.array is
    taken as it is); older ones (Humble) always take it as it is and know no ``check_fields``."""
    if cls not in _KEEPS_ARRAYS:
        try:
            cls(check_fields=True)
            _KEEPS_ARRAYS[cls] = True
        except (AssertionError, TypeError):
            _KEEPS_ARRAYS[cls] = False
    return cls(check_fields=True) if _KEEPS_ARRAYS[cls] else cls()


def float_image(header: Any, values: np.ndarray, data: array.array[int] | None = None) -> Image:
    """32FC1 ``sensor_msgs/Image`` of a float32 (H, W) map (native byte order, flagged).

    ``data``: the message's bytes when ``values`` is a view of them (:class:`MessageBuffers`),
    else ``values`` is copied."""
    height, width = (int(x) for x in values.shape)
    msg = _new(Image)
    msg.header, msg.height, msg.width, msg.encoding = header, height, width, "32FC1"
    msg.is_bigendian, msg.step = int(sys.byteorder == "big"), width * 4
    msg.data = _copy(values) if data is None else data
    return msg


def disparity_image(
    header: Any,
    disparity: np.ndarray,
    camera: StereoCamera | None,
    max_disparity: float,
    invalid: np.ndarray | None = None,
    buffers: MessageBuffers | None = None,
) -> DisparityImage:
    """``stereo_msgs/DisparityImage`` of the adjusted disparity (float32 (H, W) px).

    ``invalid`` (bool (H, W)): pixels to mark invalid, set just below ``min_disparity`` (the
    message's convention: "any disparity less than min_disparity is invalid")."""
    low, high, step = disparity_range(max_disparity, camera)
    height, width = (int(x) for x in disparity.shape)
    data, values = (None, disparity.copy()) if buffers is None else buffers.get("disparity", (height, width))
    if data is not None:
        np.copyto(values, disparity)
    if invalid is not None:
        np.copyto(values, np.float32(low - 1.0), where=invalid)
    return DisparityImage(
        header=header,
        image=float_image(header, values, data),
        f=camera.fx if camera is not None else math.nan,
        t=camera.baseline_m if camera is not None else math.nan,
        valid_window=RegionOfInterest(x_offset=0, y_offset=0, height=height, width=width, do_rectify=False),
        min_disparity=low,
        max_disparity=high,
        delta_d=step,
    )


def point_cloud(header: Any, points: np.ndarray, data: array.array[int] | None = None) -> PointCloud2:
    """Organised ``sensor_msgs/PointCloud2`` of float32 (H, W, 4) ``x, y, z, rgb`` points
    (``data``: their bytes when ``points`` is a :class:`MessageBuffers` view)."""
    height, width = (int(x) for x in points.shape[:2])
    msg = _new(PointCloud2)
    msg.header, msg.height, msg.width = header, height, width
    msg.fields = [PointField(name=name, offset=offset, datatype=PointField.FLOAT32, count=1) for name, offset in FIELDS]
    msg.is_bigendian, msg.point_step, msg.row_step = sys.byteorder == "big", POINT_STEP, POINT_STEP * width
    msg.data = _copy(points) if data is None else data
    msg.is_dense = False
    return msg
