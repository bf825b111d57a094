"""rosbag2 recordings (SQLite or MCAP; ROS 1 bags too) of a stereo camera, read as typed
:class:`StereoPair` values through ``rosbags`` (no ROS install needed).

    from cfnet_recordings import read_stereo_pairs
    for pair in read_stereo_pairs("run/", "/stereo/left/image_rect", "/stereo/right/image_rect"):
        pair.left.array(), pair.right.array()   # uint8 (H, W, 3) RGB or (H, W) gray
        pair.camera                             # StereoCamera (f, T, cx_l - cx_r), or None and
        pair.camera_problem                     # ... why not

The recording is replayed through the robot's one rule (:mod:`cfnet_recordings.pairing`): its
messages in log-time order, the log time as the clock, so the pairs, their camera_info and the
unpaired images are what the ROS 2 node makes of the same messages with the same options. Each
pair's camera follows :mod:`cfnet_recordings.camera`'s rule (P only, a positive baseline).

camera_info topics default to image_transport's (``/stereo/left/camera_info`` beside
``/stereo/left/image_rect``, :mod:`cfnet_recordings.topics`). A rosbag2 recording is a folder
(``metadata.yaml`` beside its ``.db3`` or ``.mcap`` files), whatever its name; a ROS 1 bag is a
``.bag`` file. What cannot be read raises a :class:`RecordingError` (a ValueError) naming the path
and why: :class:`MissingCameraInfoError` for a recording without the camera_info asked for,
:class:`ImageSizeMismatchError` for a pair whose two images differ in size.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import Stores, get_typestore

from cfnet_recordings.camera import CameraInfoError, StereoCamera
from cfnet_recordings.images import BadImageError, CameraImage, UnusableEncodingError, compressed_image, raw_image
from cfnet_recordings.pairing import MatchedPair, Side, StereoSynchronizer, SyncConfig, pair_camera
from cfnet_recordings.topics import camera_info_topic

logger = logging.getLogger(__name__)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"

#: How a recording pairs by default: nearest stamps within 5 ms (recorded rigs are rarely
#: hardware-synchronised), up to 30 unmatched images a side (a second at 30 Hz), and a pair
#: waits up to 2 s of log time for camera_info written after its images.
BAG_SYNC = SyncConfig(approximate=True, slop_s=0.005, queue_size=30, camera_info_wait_s=2.0)

#: ``StereoPair.camera_problem`` of a read without camera_info (``camera_info=False``).
NOT_READ = "read without camera_info"
#: Pairs without a camera that are each named in a warning (then only counted).
_WARN_PAIRS = 5


def typestore() -> Any:
    """The message definitions used for recordings that carry none (SQLite bags)."""
    return get_typestore(Stores.ROS2_HUMBLE)


class RecordingError(ValueError):
    """A recording that cannot be read as stereo pairs; ``path`` and ``reason`` say which and why."""

    def __init__(self, path: Path | str, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = Path(path)
        self.reason = reason


class MissingCameraInfoError(RecordingError):
    """The recording has no camera_info on the topics asked for (absent, or without a message)."""


class ImageSizeMismatchError(RecordingError):
    """A pair's left and right images differ in size."""


@dataclass(frozen=True)
class StereoPair:
    """One stereo frame of a recording.

    ``stamp_ns``/``right_stamp_ns``: the images' header stamps (ns); ``frame_id``: the left
    image's; ``left``/``right``: the images (:meth:`CameraImage.array` gives uint8 pixels);
    ``camera``: the pair's rectified camera, None when unknown (``camera_problem`` says why)."""

    stamp_ns: int
    right_stamp_ns: int
    frame_id: str
    left: CameraImage
    right: CameraImage
    camera: StereoCamera | None
    camera_problem: str = ""

    @property
    def name(self) -> str:
        """The left stamp, zero-padded: a file name that sorts in time order."""
        return f"{self.stamp_ns:019d}"


@dataclass
class PairCounts:
    """What a read made of the recording so far."""

    pairs: int = 0
    #: images dropped without a partner (the pairing rule's, and those left at the end)
    unpaired: int = 0
    #: pairs without a usable camera (``StereoPair.camera`` None)
    without_camera: int = 0
    problems: list[str] = field(default_factory=list)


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


def reader_path(path: Path) -> Path:
    """The path to give ``AnyReader``: a rosbag2 folder is told by its content, not its name;
    :class:`RecordingError` for what is no recording."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(path, "no such bag (a rosbag2 folder or a ROS 1 .bag file)")
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return _Rosbag2Folder(path)
        storage = sorted(p.name for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
        if storage:
            raise RecordingError(
                path,
                f"a rosbag2 folder without metadata.yaml (it has {', '.join(storage)}): "
                f"`ros2 bag reindex {path}` writes it",
            )
        raise RecordingError(path, "a folder without metadata.yaml, not a rosbag2 recording")
    if path.suffix in (".db3", ".mcap"):
        where = "its folder" + (f" ({path.parent})" if (path.parent / "metadata.yaml").is_file() else "")
        raise RecordingError(path, f"one file of a rosbag2 recording: give {where}, with its metadata.yaml")
    return path


class StereoBag:
    """A stereo camera's recording, read as :class:`StereoPair` values by :meth:`pairs`.

    ``left_info_topic``/``right_info_topic``: the camera_info topics (default: beside each image
    topic, image_transport's naming); ``camera_info=False`` reads none (every camera None).
    ``sync``: the pairing options (:data:`BAG_SYNC`; the node's own to replay what it did).
    :attr:`counts` fills in as the pairs are read."""

    def __init__(
        self,
        path: Path | str,
        left_topic: str,
        right_topic: str,
        *,
        left_info_topic: str | None = None,
        right_info_topic: str | None = None,
        camera_info: bool = True,
        sync: SyncConfig = BAG_SYNC,
    ) -> None:
        self.path = Path(path)
        self.image_topics: dict[str, Side] = {left_topic: "left", right_topic: "right"}
        self.info_topics: dict[str, Side] = {}
        if camera_info:
            self.info_topics = {
                left_info_topic or camera_info_topic(left_topic): "left",
                right_info_topic or camera_info_topic(right_topic): "right",
            }
        self.sync = sync
        self.counts = PairCounts()

    def pairs(self) -> Iterator[StereoPair]:
        """The pairs in the order the rule completes them (stamp order). Raises
        :class:`RecordingError` for a recording that cannot be read, at the first message that
        shows it (the pairs before it have been given)."""
        self.counts = PairCounts()
        pairing = _Pairing(self.path, self.sync, self.counts, cameras=bool(self.info_topics))
        try:
            with AnyReader([reader_path(self.path)], default_typestore=typestore()) as reader:
                connections = self._connections(reader)
                for connection, log_ns, raw in reader.messages(connections=connections):
                    msg = reader.deserialize(raw, connection.msgtype)
                    yield from pairing.poll(log_ns)
                    if connection.topic in self.info_topics:
                        yield from pairing.info(self.info_topics[connection.topic], msg, log_ns)
                    else:
                        yield from pairing.image(self.image_topics[connection.topic], connection, msg, log_ns)
                yield from pairing.finish()
        except AnyReaderError as exc:  # a corrupt or unreadable recording
            raise RecordingError(self.path, f"not a readable bag: {exc}") from exc
        pairing.summarise()

    def _connections(self, reader: Any) -> list[Any]:
        """The recording's connections of the topics asked for, their types checked."""
        present = {c.topic: c for c in reader.connections}
        missing = sorted(set(self.image_topics) - set(present))
        if missing:
            raise RecordingError(self.path, f"no topic(s) {missing}; it has {sorted(present)}")
        for topic in self.image_topics:
            if present[topic].msgtype not in (IMAGE, COMPRESSED):
                raise RecordingError(self.path, f"{topic} is a {present[topic].msgtype}, not an image")
        no_info = [t for t in self.info_topics if t not in present or not _message_count(reader, t)]
        if no_info:
            raise MissingCameraInfoError(
                self.path,
                f"no camera_info on {no_info} (topics: {sorted(present)}); name the topics "
                "(left_info_topic, right_info_topic) or read without camera_info",
            )
        for topic in self.info_topics:
            if present[topic].msgtype != CAMERA_INFO:
                raise RecordingError(self.path, f"{topic} is a {present[topic].msgtype}, not a {CAMERA_INFO}")
        wanted = set(self.image_topics) | set(self.info_topics)
        return [c for c in reader.connections if c.topic in wanted]


def _message_count(reader: Any, topic: str) -> int:
    return sum(int(c.msgcount) for c in reader.connections if c.topic == topic)


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


@dataclass(frozen=True)
class _Recorded:
    """An image as it waits for its partner."""

    frame_id: str
    image: CameraImage


class _Pairing:
    """One read's pairing: messages in, :class:`StereoPair` values out, counted and warned about."""

    def __init__(self, path: Path, sync: SyncConfig, counts: PairCounts, cameras: bool) -> None:
        self.path = path
        self.sync: StereoSynchronizer[_Recorded, Any] = StereoSynchronizer(sync)
        self.counts = counts
        #: False: read without camera_info (every camera None, nothing to warn about)
        self.cameras = cameras

    def image(self, side: Side, connection: Any, msg: Any, log_ns: int) -> list[StereoPair]:
        stamp_ns = _stamp_ns(msg.header)
        try:
            image = compressed_image(msg) if connection.msgtype == COMPRESSED else raw_image(msg)
        except (UnusableEncodingError, BadImageError) as exc:
            raise RecordingError(self.path, f"{connection.topic} at {stamp_ns}: {exc}") from exc
        return self._pairs(self.sync.add_image(side, stamp_ns, _Recorded(str(msg.header.frame_id), image), log_ns))

    def info(self, side: Side, msg: Any, log_ns: int) -> list[StereoPair]:
        return self._pairs(self.sync.add_info(side, _stamp_ns(msg.header), msg, log_ns))

    def poll(self, log_ns: int) -> list[StereoPair]:
        return self._pairs(self.sync.poll(log_ns))

    def finish(self) -> list[StereoPair]:
        pairs = self._pairs(self.sync.flush())
        self.counts.unpaired = self.sync.unpaired
        return pairs

    def _pairs(self, matched: list[MatchedPair[_Recorded, Any]]) -> list[StereoPair]:
        self.counts.unpaired = self.sync.unpaired
        return [self._pair(m) for m in matched]

    def _pair(self, matched: MatchedPair[_Recorded, Any]) -> StereoPair:
        left, right = matched.left.image, matched.right.image
        if (left.height, left.width) != (right.height, right.width):
            raise ImageSizeMismatchError(
                self.path,
                f"pair {matched.stamp_ns:019d}: the left image is {left.width}x{left.height} "
                f"but the right one {right.width}x{right.height}",
            )
        camera: StereoCamera | None = None
        problem = ""
        if not self.cameras:
            problem = NOT_READ
            self.counts.without_camera += 1
        else:
            try:
                camera = pair_camera(matched, left.height, left.width)
            except CameraInfoError as exc:
                problem = exc.reason
                self._warn(matched.stamp_ns, problem)
        self.counts.pairs += 1
        return StereoPair(matched.stamp_ns, matched.right_stamp_ns, matched.left.frame_id, left, right, camera, problem)

    def _warn(self, stamp_ns: int, problem: str) -> None:
        counts = self.counts
        counts.without_camera += 1
        if problem not in counts.problems:
            counts.problems.append(problem)
        if counts.without_camera <= _WARN_PAIRS:
            logger.warning(
                "%s: pair %019d: %s: its camera is unknown (NaN f and T in an output bag, no depth)%s",
                self.path, stamp_ns, problem,
                "; further such pairs are only counted" if counts.without_camera == _WARN_PAIRS else "",
            )  # fmt: skip

    def summarise(self) -> None:
        counts = self.counts
        if counts.unpaired:
            logger.warning("%s: %d image(s) had no partner", self.path, counts.unpaired)
        if counts.without_camera and self.cameras:
            logger.warning(
                "%s: %d of %d pair(s) had no usable camera_info: their camera is unknown",
                self.path, counts.without_camera, counts.pairs,
            )  # fmt: skip


def read_stereo_pairs(
    path: Path | str,
    left_topic: str,
    right_topic: str,
    *,
    left_info_topic: str | None = None,
    right_info_topic: str | None = None,
    camera_info: bool = True,
    sync: SyncConfig = BAG_SYNC,
) -> Iterator[StereoPair]:
    """The pairs of a recording: ``StereoBag(...).pairs()`` (see :class:`StereoBag`)."""
    bag = StereoBag(
        path, left_topic, right_topic, left_info_topic=left_info_topic, right_info_topic=right_info_topic,
        camera_info=camera_info, sync=sync,
    )  # fmt: skip
    return bag.pairs()
