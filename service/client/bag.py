"""ROS 2 bags (rosbag2 SQLite or MCAP) through ``rosbags``, no ROS install needed.

:func:`read_stereo_pairs` pairs the left and right images of a bag by header timestamp and
gives each pair the camera parameters of its own stamp: ``f = P[0]`` of the left CameraInfo
nearest the left image's stamp, ``B = -P[3] / P[0]`` of the right CameraInfo nearest the right
image's (the rectified-projection convention), each within ``max_dt_s``. A pair waits for its
CameraInfo, which a camera driver may write after the images.
:class:`DisparityBagWriter` writes each result as a ``stereo_msgs/msg/DisparityImage`` (32FC1,
with ``f``, ``T``, the valid window and min/max disparity) and the uncertainty as a 32FC1
``sensor_msgs/msg/Image``, stamped like the left image, following the same conventions as the
ROS 2 node (:mod:`service.client.disparity_image`): the disparity and its range minus
``cx_l - cx_r`` of the pair's CameraInfos (``P[2]``), ``delta_d`` the float32 step over the
range. Unknown ``f`` or ``T`` (no CameraInfo for the pair) are written as NaN, never as 0.

A rosbag2 recording is a folder (``metadata.yaml`` beside its ``.db3`` or ``.mcap`` files),
whatever its name; a ROS 1 bag is a ``.bag`` file. Bags that cannot be read raise
:class:`BagError` (a ValueError) naming the path and why.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from service.client.disparity_image import adjusted_disparity, disparity_range
from service.client.types import StereoResult

logger = logging.getLogger(__name__)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
DISPARITY = "stereo_msgs/msg/DisparityImage"
_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1, "8UC3": 3, "mono16": 1, "16UC1": 1}


def typestore() -> Any:
    return get_typestore(Stores.ROS2_HUMBLE)


#: Pairs whose CameraInfo did not come that are each named in a warning (then only counted).
_WARN_PAIRS = 5


@dataclass
class BagPair:
    """A left and right image with equal (or nearest) timestamps, and their camera parameters
    (None: unknown, no CameraInfo within the pairing window)."""

    stamp_ns: int
    header: Any  # the left image's std_msgs/Header
    left: bytes | np.ndarray
    right: bytes | np.ndarray
    focal_px: float | None
    baseline_m: float | None
    #: ``cx_l - cx_r`` (px) of the pair's CameraInfos, 0 when either is unknown (as the node's)
    doffs: float = 0.0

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


@dataclass
class _InfoTrack:
    """The CameraInfo messages of one topic seen so far: (header stamp ns, value) in bag order."""

    topic: str
    max_dt_ns: int
    #: (stamp ns, f or T (None: unusable), the principal point's x ``P[2]`` px)
    infos: deque[tuple[int, float | None, float]] = field(default_factory=deque)
    latest_ns: int | None = None

    def add(self, stamp_ns: int, value: float | None, cx: float) -> None:
        self.infos.append((stamp_ns, value, cx))
        self.latest_ns = stamp_ns if self.latest_ns is None else max(self.latest_ns, stamp_ns)

    def settled(self, stamp_ns: int) -> bool:
        """No later message can be nearer to ``stamp_ns`` than one already seen (stamps of a
        topic grow): an exact match was seen, or the topic has reached the stamp."""
        return self.latest_ns is not None and self.latest_ns >= stamp_ns

    def nearest(self, stamp_ns: int) -> tuple[int, float | None, float] | None:
        best = min(self.infos, key=lambda info: abs(info[0] - stamp_ns), default=None)
        return best if best is not None and abs(best[0] - stamp_ns) <= self.max_dt_ns else None

    def forget_before(self, stamp_ns: int) -> None:
        while self.infos and self.infos[0][0] < stamp_ns:
            self.infos.popleft()


@dataclass
class _Held:
    """A matched pair waiting for its CameraInfo."""

    left: tuple[int, Any, Any]  # (stamp ns, header, image)
    right: tuple[int, Any, Any]


def _camera_value(
    track: _InfoTrack | None, stamp_ns: int, what: str, missing: list[str]
) -> float | None:
    if track is None:
        return None
    info = track.nearest(stamp_ns)
    if info is None:
        missing.append(f"no {track.topic} within {track.max_dt_ns / 1e6:g} ms")
        return None
    if info[1] is None:
        missing.append(f"{track.topic} at {info[0]} has no {what}")
    return info[1]


def _doffs(left: _InfoTrack | None, right: _InfoTrack | None, pair: _Held) -> float:
    """``cx_l - cx_r`` of a pair's own CameraInfos (both found: the caller checked)."""
    assert left is not None and right is not None
    left_info, right_info = left.nearest(pair.left[0]), right.nearest(pair.right[0])
    assert left_info is not None and right_info is not None
    return left_info[2] - right_info[2]


class BagError(ValueError):
    """A bag that cannot be read (missing, not a bag, unreadable): the message says which and why."""


class _Rosbag2Folder(type(Path())):  # type: ignore[misc]
    """A rosbag2 folder's path whose name hides a ``.bag`` suffix from rosbags' ``AnyReader``,
    which takes every path ending in ``.bag`` for a ROS 1 bag file. The paths of its files are
    plain paths again."""

    @property
    def suffix(self) -> str:
        return ""

    def __truediv__(self, key: Any) -> Path:
        return Path(str(self)) / key

    def joinpath(self, *parts: Any) -> Path:
        return Path(str(self)).joinpath(*parts)


def _bag_path(path: Path) -> Path:
    """The path to give ``AnyReader``: a rosbag2 folder is told by its content, not its name."""
    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such bag (a rosbag2 folder or a ROS 1 .bag file)")
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return _Rosbag2Folder(path)
        storage = sorted(p.name for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
        if storage:
            raise BagError(
                f"{path}: a rosbag2 folder without metadata.yaml (it has {', '.join(storage)}): "
                f"`ros2 bag reindex {path}` writes it"
            )
        raise BagError(f"{path}: a folder without metadata.yaml, not a rosbag2 recording")
    if path.suffix in (".db3", ".mcap"):
        where = "its folder" + (f" ({path.parent})" if (path.parent / "metadata.yaml").is_file() else "")
        raise BagError(f"{path}: one file of a rosbag2 recording: give {where}, with its metadata.yaml")
    return path


def read_stereo_pairs(
    path: Path,
    left_topic: str,
    right_topic: str,
    left_info_topic: str | None = None,
    right_info_topic: str | None = None,
    max_dt_s: float = 0.005,
    info_wait_s: float = 2.0,
) -> Iterator[BagPair]:
    """Pairs of ``left_topic`` and ``right_topic`` whose stamps differ by at most ``max_dt_s``,
    in bag order; unmatched images are logged and skipped.

    With the info topics, each pair takes the focal length of the left CameraInfo whose stamp
    is nearest the left image's and the baseline of the right CameraInfo nearest the right
    image's, each within ``max_dt_s``. A pair is held until both are settled: the info topic
    reached the image's stamp, or images ``info_wait_s`` (by stamp) newer arrived, or the bag
    ended; pairs come out in order. A pair without its CameraInfo gets a warning and None
    (unknown) for the missing value, never 0.
    """
    store = typestore()
    max_dt = int(max_dt_s * 1e9)
    wait = int(info_wait_s * 1e9)
    left_info = _InfoTrack(left_info_topic, max_dt) if left_info_topic else None
    right_info = _InfoTrack(right_info_topic, max_dt) if right_info_topic else None
    lefts: deque[tuple[int, Any, Any]] = deque()
    rights: deque[tuple[int, Any, Any]] = deque()
    held: deque[_Held] = deque()
    newest = 0  # the newest image stamp so far
    unmatched = pairs = incomplete = 0

    def release(final: bool) -> Iterator[BagPair]:
        nonlocal pairs, incomplete
        while held:
            pair = held[0]
            expired = final or newest - min(pair.left[0], pair.right[0]) > wait
            for track, entry in ((left_info, pair.left), (right_info, pair.right)):
                if track is not None and not expired and not track.settled(entry[0]):
                    return
            held.popleft()
            missing: list[str] = []
            focal = _camera_value(left_info, pair.left[0], "focal length (P[0] = K[0] = 0)", missing)
            baseline = _camera_value(right_info, pair.right[0], "baseline (P[3] = 0)", missing)
            doffs = _doffs(left_info, right_info, pair) if focal is not None and baseline is not None else 0.0
            pairs += 1
            if missing:
                incomplete += 1
                if incomplete <= _WARN_PAIRS:
                    logger.warning(
                        "%s: pair %019d has %s: its f/T stay unknown (NaN in an output bag, no depth)%s",
                        path, pair.left[0], "; ".join(missing),
                        "; further such pairs are only counted" if incomplete == _WARN_PAIRS else "",
                    )  # fmt: skip
            yield BagPair(pair.left[0], pair.left[1], pair.left[2], pair.right[2], focal, baseline, doffs)
        # CameraInfo older than every pair still to come (within the windows) cannot match any more.
        horizon = newest - wait - max_dt
        for track in (left_info, right_info):
            if track is not None:
                track.forget_before(horizon)

    try:
        with AnyReader([_bag_path(path)], default_typestore=store) as reader:
            topics = {left_topic, right_topic} | {t for t in (left_info_topic, right_info_topic) if t}
            missing_topics = topics - {c.topic for c in reader.connections}
            if missing_topics:
                present = sorted(c.topic for c in reader.connections)
                raise ValueError(f"{path}: no topic(s) {sorted(missing_topics)}; it has {present}")
            connections = [c for c in reader.connections if c.topic in topics]
            for connection, _, raw in reader.messages(connections=connections):
                msg: Any = reader.deserialize(raw, connection.msgtype)
                if connection.topic in (left_info_topic, right_info_topic):
                    if connection.msgtype != CAMERA_INFO:
                        raise ValueError(f"{connection.topic} is a {connection.msgtype}, not a {CAMERA_INFO}")
                    fx = float(msg.p[0] or msg.k[0])
                    cx = float(msg.p[2] if msg.p[0] else msg.k[2])  # the rectified principal point
                    if connection.topic == left_info_topic and left_info is not None:
                        left_info.add(_stamp_ns(msg.header), fx or None, cx)
                    if connection.topic == right_info_topic and right_info is not None:
                        baseline = -float(msg.p[3]) / fx if fx and msg.p[3] else None
                        right_info.add(_stamp_ns(msg.header), baseline, cx)
                    yield from release(final=False)
                    continue
                if connection.msgtype not in (IMAGE, COMPRESSED):
                    raise ValueError(f"{connection.topic} is a {connection.msgtype}, not an image")
                image = bytes(msg.data) if connection.msgtype == COMPRESSED else image_array(msg)
                entry = (_stamp_ns(msg.header), msg.header, image)
                newest = max(newest, entry[0])
                mine, other = (lefts, rights) if connection.topic == left_topic else (rights, lefts)
                best = min(other, key=lambda e: abs(e[0] - entry[0]), default=None)
                if best is not None and abs(best[0] - entry[0]) <= max_dt:
                    other.remove(best)
                    held.append(_Held(entry, best) if mine is lefts else _Held(best, entry))
                else:
                    mine.append(entry)
                for queue in (lefts, rights):  # forget images far older than the newest one
                    while queue and entry[0] - queue[0][0] > max(max_dt, 1_000_000_000):
                        queue.popleft()
                        unmatched += 1
                yield from release(final=False)
            yield from release(final=True)
    except AnyReaderError as exc:  # a corrupt or unreadable recording
        raise BagError(f"{path}: not a readable bag: {exc}") from exc
    unmatched += len(lefts) + len(rights)
    if unmatched:
        logger.warning("%s: %d image(s) had no partner within %.1f ms", path, unmatched, max_dt_s * 1e3)
    if incomplete:
        logger.warning(
            "%s: %d of %d pair(s) had no CameraInfo within %.1f ms of their stamps: f/T unknown (NaN) for them",
            path, incomplete, pairs, max_dt_s * 1e3,
        )  # fmt: skip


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
        """The pair's DisparityImage and uncertainty Image, as the ROS 2 node publishes them:
        the disparity and its range minus ``pair.doffs`` (``cx_l - cx_r``), ``delta_d`` the
        float32 step over the range (:mod:`service.client.disparity_image`)."""
        assert result.disparity is not None and result.uncertainty is not None
        height, width = (int(x) for x in result.disparity.shape)
        roi = self.types["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=height, width=width, do_rectify=False
        )
        low, high, step = disparity_range(self.max_disparity, pair.doffs)
        message = self.types[DISPARITY](
            header=pair.header,
            image=self._image(pair.header, adjusted_disparity(result.disparity, pair.doffs)),
            # Unknown camera parameters are NaN: a 0 would read as a value (and f·T/d = 0 m).
            f=float(pair.focal_px) if pair.focal_px is not None else math.nan,
            t=float(pair.baseline_m) if pair.baseline_m is not None else math.nan,
            valid_window=roi,
            min_disparity=low,
            max_disparity=high,
            delta_d=step,
        )
        self.writer.write(self._disparity, pair.stamp_ns, self.store.serialize_cdr(message, DISPARITY))
        uncertainty = self._image(pair.header, result.uncertainty)
        self.writer.write(self._uncertainty, pair.stamp_ns, self.store.serialize_cdr(uncertainty, IMAGE))
        self.count += 1
