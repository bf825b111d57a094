"""Cameras and recordings for the tests: CameraInfo-like namespaces of a rectified rig, and a
rosbag2 written as a camera driver writes one (rosbags, no ROS)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from tests.service.fakes import pair

LEFT, RIGHT = "/stereo/left/image_rect", "/stereo/right/image_rect"
LEFT_INFO, RIGHT_INFO = "/stereo/left/camera_info", "/stereo/right/camera_info"
STAMP0 = 1_700_000_000_000_000_000
#: The recorded images' size (H, W) and the left principal point (px).
H, W = 64, 128
CX, CY = 64.0, 32.0


def info(p: list[float], width: int = 160, height: int = 96, k: list[float] | None = None) -> SimpleNamespace:
    """A CameraInfo's fields the camera model reads (P, the size; K, which it must not read)."""
    return SimpleNamespace(p=np.asarray(p, dtype=np.float64), width=width, height=height, k=k)


def rig(
    fx: float = 200.0, cx: float = 80.0, cy: float = 48.0, b: float = 0.1, cx_r: float | None = None
) -> tuple[SimpleNamespace, SimpleNamespace]:
    """Left and right infos of a rectified 160x96 rig: focal px, principal point px, baseline m."""
    cxr = cx if cx_r is None else cx_r
    return (
        info([fx, 0, cx, 0, 0, fx, cy, 0, 0, 0, 1, 0]),
        info([fx, 0, cxr, -fx * b, 0, fx, cy, 0, 0, 0, 1, 0]),
    )


def write_stereo_bag(
    path: Path,
    storage: StoragePlugin,
    stamps: list[int],
    focal: float | list[float],
    baseline: float,
    infos: str | None = "after",
    without_info: frozenset[int] = frozenset(),
    info_offset_ns: int = 0,
    cx_right: float = CX,
    right_size: tuple[int, int] = (H, W),
    zero_p: bool = False,
    frames: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
) -> None:
    """A stereo bag as a camera driver writes one: per frame the left and right image (rgb8 and
    bgr8 of :func:`tests.service.fakes.pair` ``(300 + i)``, the right stamped up to 1 µs·i later)
    and, unless ``infos`` is None, each camera's CameraInfo at its image's stamp
    (+ ``info_offset_ns``), ``"before"`` or ``"after"`` the images; no info for frames in
    ``without_info``. ``focal`` may change per frame (a zoom), to show each pair gets the info of
    its own stamp; the left principal point is at x = 64 px, the right one at ``cx_right``.
    ``right_size``: the right images' (H, W) (a crop of the pair's right image); ``zero_p``: the
    infos' P all zeros (an uncalibrated driver's, K still set). ``frames``: each frame's (left,
    right) uint8 (H, W, 3) RGB images instead of ``pair(300 + i)`` (a scene with a disparity)."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    t = store.types
    focals = focal if isinstance(focal, list) else [focal] * len(stamps)
    topics = [(LEFT, "sensor_msgs/msg/Image"), (RIGHT, "sensor_msgs/msg/Image")]
    if infos is not None:
        topics += [(LEFT_INFO, "sensor_msgs/msg/CameraInfo"), (RIGHT_INFO, "sensor_msgs/msg/CameraInfo")]
    with Writer(path, version=9, storage_plugin=storage) as writer:
        conns = {topic: writer.add_connection(topic, msgtype, typestore=store) for topic, msgtype in topics}

        def header(ns: int, frame: str) -> Any:
            stamp = t["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
            return t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

        def info(side: str, ns: int, f: float) -> tuple[str, int, bytes]:
            tx = 0.0 if side == "left" else -f * baseline
            cx = CX if side == "left" else cx_right
            message = t["sensor_msgs/msg/CameraInfo"](
                header=header(ns, f"{side}_optical"), height=H, width=W,
                distortion_model="plumb_bob", d=np.zeros(5), k=np.array([f, 0, cx, 0, f, CY, 0, 0, 1.0]),
                r=np.eye(3).ravel(), p=np.zeros(12) if zero_p else np.array([f, 0, cx, tx, 0, f, CY, 0, 0, 0, 1.0, 0]),
                binning_x=0, binning_y=0,
                roi=t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
            )  # fmt: skip
            return f"/stereo/{side}/camera_info", ns, store.serialize_cdr(message, "sensor_msgs/msg/CameraInfo")

        for i, ns in enumerate(stamps):
            left, right = pair(300 + i) if frames is None else frames[i]
            right = right[: right_size[0], : right_size[1]]
            messages = []
            for side, image, offset in (("left", left, 0), ("right", right[:, :, ::-1], 1000 * i)):
                h, w = image.shape[:2]
                msg = t["sensor_msgs/msg/Image"](
                    header=header(ns + offset, f"{side}_optical"), height=h, width=w,
                    encoding="rgb8" if side == "left" else "bgr8", is_bigendian=0, step=w * 3,
                    data=np.ascontiguousarray(image).ravel(),
                )  # fmt: skip
                messages.append((f"/stereo/{side}/image_rect", ns + offset, store.serialize_cdr(msg, msg.__msgtype__)))
            if infos is not None and i not in without_info:
                side_infos = [
                    info("left", ns + info_offset_ns, focals[i]),
                    info("right", ns + 1000 * i + info_offset_ns, focals[i]),
                ]
                messages = side_infos + messages if infos == "before" else messages + side_infos
            for k, (topic, _, data) in enumerate(messages):
                # the recorder's log time: when the message arrived (infos "after": later)
                writer.write(conns[topic], ns + 100 * k, data)
