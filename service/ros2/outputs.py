"""The node's output messages, made from the service's maps (numpy) and the pair's camera.

* ``disparity``: ``stereo_msgs/DisparityImage``: 32FC1 px, adjusted for the principal points'
  offset (:func:`service.ros2.camera.adjusted_disparity`), ``f`` and ``T`` from the camera_info
  P matrices (NaN when unknown), ``min/max_disparity`` the network's search range shifted the
  same way, ``delta_d`` 1/16 px, invalid pixels (:func:`service.ros2.camera.validity`) just
  below ``min_disparity``, ``valid_window`` the whole image (the network answers every pixel;
  ``uncertainty`` says how well);
* ``uncertainty``: 32FC1 px; ``depth``: 32FC1 m (REP 118), NaN where invalid, with
  ``depth/camera_info`` beside it (the rectified left camera, :func:`depth_camera_info`);
  ``depth_uncertainty``: 32FC1 m, ``σ_Z = Z²·σ_d/(f·T)``;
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
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField, RegionOfInterest
from stereo_msgs.msg import DisparityImage

from cfnet_recordings.camera import StereoCamera
from service.client.disparity_image import mark_invalid
from service.ros2.camera import disparity_range
from service.ros2.cloud import FIELDS, POINT_STEP

M = TypeVar("M")


class MessageBuffers:
    """One reusable message per output, whose ``data`` is an ``array.array('B')`` with a numpy
    view to compute into (:meth:`get`, :meth:`image`, :meth:`disparity`, :meth:`cloud`).

    ``Publisher.publish`` copies a message before it returns (rclpy's C conversion copies the
    buffer into a C message, which Fast DDS serialises), so the next frame may write into the
    same message and bytes: no allocation (and first-touch page faults) of the ~8.5 MB a 640x480
    frame's outputs take, and no message construction (50 to 250 µs a message whose fields
    are checked). A message is made again only when the image size changes. One thread (the
    node's publisher) uses them, and publishes a frame's messages before it makes the next."""

    def __init__(self) -> None:
        self._buffers: dict[str, tuple[array.array[int], np.ndarray]] = {}
        self._messages: dict[str, tuple[tuple[int, ...], Any]] = {}

    def get(self, name: str, shape: tuple[int, ...]) -> tuple[array.array[int], np.ndarray]:
        """The bytes of output ``name`` and a float32 view of them of ``shape``."""
        slot = self._buffers.get(name)
        if slot is None or slot[1].shape != shape:
            data = array.array("B", bytes(4 * math.prod(shape)))
            slot = self._buffers[name] = (data, np.frombuffer(data, dtype=np.float32).reshape(shape))
        return slot

    def view(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """The float32 view of output ``name``'s bytes (:meth:`get`)."""
        return self.get(name, shape)[1]

    def _message(self, name: str, shape: tuple[int, ...], make: Callable[[array.array[int]], Any]) -> Any:
        data, _ = self.get(name, shape)
        kept = self._messages.get(name)
        if kept is None or kept[0] != shape:
            kept = self._messages[name] = (shape, make(data))
        return kept[1]

    def image(self, name: str, shape: tuple[int, int]) -> tuple[Image, np.ndarray]:
        """Output ``name``'s reusable 32FC1 Image of ``shape`` (H, W) and the view of its data."""
        message = self._message(name, shape, lambda data: _image_message(shape, data))
        return message, self.view(name, shape)

    def disparity(self, shape: tuple[int, int]) -> tuple[DisparityImage, np.ndarray]:
        """The reusable DisparityImage of ``shape`` (H, W) and the view of its image's data."""

        def make(data: array.array[int]) -> DisparityImage:
            message = _new(DisparityImage)
            message.image = _image_message(shape, data)
            message.valid_window = RegionOfInterest(
                x_offset=0, y_offset=0, height=shape[0], width=shape[1], do_rectify=False
            )
            return message

        return self._message("disparity", shape, make), self.view("disparity", shape)

    def cloud(self, shape: tuple[int, int]) -> tuple[PointCloud2, np.ndarray]:
        """The reusable organised PointCloud2 of ``shape`` (H, W) and the (H, W, 4) view of its data."""
        message = self._message("points2", (*shape, 4), lambda data: _cloud_message(shape, data))
        return message, self.view("points2", (*shape, 4))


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


def _image_message(shape: tuple[int, ...], data: array.array[int]) -> Image:
    """A 32FC1 Image of ``shape`` (H, W) whose ``data`` is ``data`` itself (native byte order, flagged)."""
    height, width = (int(x) for x in shape[:2])
    msg = _new(Image)
    msg.height, msg.width, msg.encoding = height, width, "32FC1"
    msg.is_bigendian, msg.step = int(sys.byteorder == "big"), width * 4
    msg.data = data
    return msg


def _cloud_message(shape: tuple[int, ...], data: array.array[int]) -> PointCloud2:
    """An organised PointCloud2 of ``shape`` (H, W) of ``x, y, z, rgb`` points whose ``data`` is ``data``."""
    height, width = (int(x) for x in shape[:2])
    msg = _new(PointCloud2)
    msg.height, msg.width = height, width
    msg.fields = [PointField(name=name, offset=offset, datatype=PointField.FLOAT32, count=1) for name, offset in FIELDS]
    msg.is_bigendian, msg.point_step, msg.row_step = sys.byteorder == "big", POINT_STEP, POINT_STEP * width
    msg.data = data
    msg.is_dense = False
    return msg


def float_image(header: Any, values: np.ndarray, data: array.array[int] | None = None) -> Image:
    """32FC1 ``sensor_msgs/Image`` of a float32 (H, W) map (native byte order, flagged).

    ``data``: the message's bytes when ``values`` is a view of them (:class:`MessageBuffers`),
    else ``values`` is copied."""
    msg = _image_message(values.shape, _copy(values) if data is None else data)
    msg.header = header
    return msg


def disparity_image(
    header: Any,
    disparity: np.ndarray,
    camera: StereoCamera | None,
    max_disparity: float,
    valid: np.ndarray | None = None,
    buffers: MessageBuffers | None = None,
) -> DisparityImage:
    """``stereo_msgs/DisparityImage`` of the adjusted disparity (float32 (H, W) px).

    ``valid`` (bool (H, W)): where the pixel is a measurement; the others are set just below
    ``min_disparity`` (the message's convention: "any disparity less than min_disparity is
    invalid"). With ``buffers`` the message is the reused one, and ``disparity`` may be its own
    view (then not copied)."""
    low, high, step = disparity_range(max_disparity, camera)
    height, width = (int(x) for x in disparity.shape)
    msg: DisparityImage | None = None
    if buffers is None:
        values = disparity.copy()
    else:
        msg, values = buffers.disparity((height, width))
        if values is not disparity:
            np.copyto(values, disparity)
    if valid is not None:
        mark_invalid(values, valid, low - 1.0)
    if msg is None:
        msg = _new(DisparityImage)
        msg.image = float_image(header, values)
        msg.valid_window = RegionOfInterest(x_offset=0, y_offset=0, height=height, width=width, do_rectify=False)
    msg.header = msg.image.header = header
    msg.f = float(camera.fx) if camera is not None else math.nan
    msg.t = float(camera.baseline_m) if camera is not None else math.nan
    msg.min_disparity, msg.max_disparity, msg.delta_d = low, high, step
    return msg


def depth_camera_info(header: Any, camera: StereoCamera, height: int, width: int) -> CameraInfo:
    """The ``sensor_msgs/CameraInfo`` of the depth image (REP 118's sibling ``camera_info``): the
    rectified left camera, whose frame and pixels the depth shares. ``K`` and ``P`` from its
    rectified projection (consumers that read ``K``, as nvblox does, get the rectified
    intrinsics, not the raw camera's), no distortion, ``R`` the identity."""
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    info = CameraInfo(header=header, height=height, width=width, distortion_model="plumb_bob")
    info.d = [0.0] * 5
    info.k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    info.p = [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return info


def point_cloud(header: Any, points: np.ndarray, data: array.array[int] | None = None) -> PointCloud2:
    """Organised ``sensor_msgs/PointCloud2`` of float32 (H, W, 4) ``x, y, z, rgb`` points
    (``data``: their bytes when ``points`` is a :class:`MessageBuffers` view)."""
    msg = _cloud_message(points.shape, _copy(points) if data is None else data)
    msg.header = header
    return msg
