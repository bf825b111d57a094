"""ROS 2 bags (rosbag2 SQLite or MCAP) through ``rosbags``, no ROS install needed.

:func:`read_stereo_pairs` pairs the left and right images of a bag by header timestamp and
takes the focal length and baseline from the CameraInfo topics (``f = P[0]`` of the left
camera, ``B = -P[3] / P[0]`` of the right one, the rectified-projection convention).
:class:`DisparityBagWriter` writes each result as a ``stereo_msgs/msg/DisparityImage`` (32FC1,
with ``f``, ``T``, the valid window and min/max disparity) and the uncertainty as a 32FC1
``sensor_msgs/msg/Image``, stamped like the left image.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from service.client.types import StereoResult

logger = logging.getLogger(__name__)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
DISPARITY = "stereo_msgs/msg/DisparityImage"
#: Disparity resolution reported in DisparityImage.delta_d: the KITTI PNG step (the map is float).
DELTA_D = 1.0 / 256.0

_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1, "8UC3": 3, "mono16": 1, "16UC1": 1}


def typestore() -> Any:
    return get_typestore(Stores.ROS2_HUMBLE)


@dataclass
class BagPair:
    """A left and right image with equal (or nearest) timestamps."""

    stamp_ns: int
    header: Any  # the left image's std_msgs/Header
    left: bytes | np.ndarray
    right: bytes | np.ndarray
    focal_px: float | None
    baseline_m: float | None

    @property
    def name(self) -> str:
        return f"{self.stamp_ns:019d}"


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def image_array(msg: Any) -> np.ndarray:
    """uint8 (H, W, 3) RGB (or (H, W) gray) of a ``sensor_msgs/Image``."""
    encoding = str(msg.encoding)
    if encoding not in _CHANNELS:
        raise ValueError(f"unsupported image encoding {encoding!r} (use rgb8, bgr8, rgba8, bgra8, mono8, mono16)")
    channels = _CHANNELS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(height, step)
    if encoding in ("mono16", "16UC1"):
        dtype = np.dtype(">u2" if msg.is_bigendian else "<u2")
        wide = data[:, : width * 2].copy().view(dtype).reshape(height, width)
        return (wide >> 8).astype(np.uint8)
    pixels = data[:, : width * channels].reshape(height, width, channels)
    if encoding.startswith("bgr"):
        pixels = pixels[:, :, [2, 1, 0]]
    if channels == 1:
        return np.ascontiguousarray(pixels[:, :, 0])
    return np.ascontiguousarray(pixels[:, :, :3])


def read_stereo_pairs(
    path: Path,
    left_topic: str,
    right_topic: str,
    left_info_topic: str | None = None,
    right_info_topic: str | None = None,
    max_dt_s: float = 0.005,
) -> Iterator[BagPair]:
    """Pairs of ``left_topic`` and ``right_topic`` whose stamps differ by at most ``max_dt_s``,
    in bag order; unmatched images are logged and skipped."""
    store = typestore()
    max_dt = int(max_dt_s * 1e9)
    focal: float | None = None
    baseline: float | None = None
    lefts: deque[tuple[int, Any, Any]] = deque()
    rights: deque[tuple[int, Any, Any]] = deque()
    unmatched = 0
    with AnyReader([Path(path)], default_typestore=store) as reader:
        topics = {left_topic, right_topic} | {t for t in (left_info_topic, right_info_topic) if t}
        missing = topics - {c.topic for c in reader.connections}
        if missing:
            present = sorted(c.topic for c in reader.connections)
            raise ValueError(f"{path}: no topic(s) {sorted(missing)}; it has {present}")
        connections = [c for c in reader.connections if c.topic in topics]
        for connection, _, raw in reader.messages(connections=connections):
            msg: Any = reader.deserialize(raw, connection.msgtype)
            if connection.topic == left_info_topic:
                focal = float(msg.p[0] or msg.k[0])
                continue
            if connection.topic == right_info_topic:
                fx = float(msg.p[0] or msg.k[0])
                baseline = -float(msg.p[3]) / fx if fx and msg.p[3] else None
                continue
            if connection.msgtype not in (IMAGE, COMPRESSED):
                raise ValueError(f"{connection.topic} is a {connection.msgtype}, not an image")
            image = bytes(msg.data) if connection.msgtype == COMPRESSED else image_array(msg)
            entry = (_stamp_ns(msg.header), msg.header, image)
            mine, other = (lefts, rights) if connection.topic == left_topic else (rights, lefts)
            best = min(other, key=lambda e: abs(e[0] - entry[0]), default=None)
            if best is not None and abs(best[0] - entry[0]) <= max_dt:
                other.remove(best)
                left, right = (entry, best) if mine is lefts else (best, entry)
                yield BagPair(left[0], left[1], left[2], right[2], focal, baseline)
            else:
                mine.append(entry)
            for queue in (lefts, rights):  # forget images far older than the newest one
                while queue and entry[0] - queue[0][0] > max(max_dt, 1_000_000_000):
                    queue.popleft()
                    unmatched += 1
    unmatched += len(lefts) + len(rights)
    if unmatched:
        logger.warning("%s: %d image(s) had no partner within %.1f ms", path, unmatched, max_dt_s * 1e3)


class DisparityBagWriter:
    """A new bag with a DisparityImage and an uncertainty Image per result."""

    def __init__(
        self, path: Path, topic_prefix: str = "/cfnet", storage: str = "mcap", max_disparity: float = 0.0
    ) -> None:
        self.store = typestore()
        self.types = self.store.types
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self.writer = Writer(Path(path), version=9, storage_plugin=plugin)
        self.writer.open()
        prefix = topic_prefix.rstrip("/")
        self.disparity_topic = f"{prefix}/disparity"
        self.uncertainty_topic = f"{prefix}/uncertainty"
        self._disparity = self.writer.add_connection(self.disparity_topic, DISPARITY, typestore=self.store)
        self._uncertainty = self.writer.add_connection(self.uncertainty_topic, IMAGE, typestore=self.store)
        self.max_disparity = float(max_disparity)
        self.count = 0

    def __enter__(self) -> DisparityBagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.writer.close()

    def _image(self, header: Any, array: np.ndarray) -> Any:
        data = np.ascontiguousarray(array, dtype="<f4")
        height, width = (int(x) for x in data.shape)
        return self.types[IMAGE](
            header=header,
            height=height,
            width=width,
            encoding="32FC1",
            is_bigendian=0,
            step=width * 4,
            data=np.frombuffer(data.tobytes(), dtype=np.uint8),
        )

    def write(self, pair: BagPair, result: StereoResult) -> None:
        assert result.disparity is not None and result.uncertainty is not None
        height, width = (int(x) for x in result.disparity.shape)
        roi = self.types["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=height, width=width, do_rectify=False
        )
        message = self.types[DISPARITY](
            header=pair.header,
            image=self._image(pair.header, result.disparity),
            f=float(pair.focal_px or 0.0),
            t=float(pair.baseline_m or 0.0),
            valid_window=roi,
            min_disparity=0.0,
            max_disparity=self.max_disparity,
            delta_d=DELTA_D,
        )
        self.writer.write(self._disparity, pair.stamp_ns, self.store.serialize_cdr(message, DISPARITY))
        uncertainty = self._image(pair.header, result.uncertainty)
        self.writer.write(self._uncertainty, pair.stamp_ns, self.store.serialize_cdr(uncertainty, IMAGE))
        self.count += 1
