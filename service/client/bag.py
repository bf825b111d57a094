"""Writing the service's answers for a recording as a new ROS 2 bag (rosbag2 MCAP or SQLite,
through ``rosbags``, no ROS install needed).

Reading a recording is :mod:`cfnet_recordings` (:func:`cfnet_recordings.read_stereo_pairs`): the
robot's one rule for pairs and cameras, which the ROS 2 node follows too.
:class:`DisparityBagWriter` writes each result as a ``stereo_msgs/msg/DisparityImage`` (32FC1,
with ``f``, ``T``, the valid window and min/max disparity) and the uncertainty as a 32FC1
``sensor_msgs/msg/Image``, stamped and framed like the left image, following the conventions of
the ROS 2 node (:mod:`service.client.disparity_image`): the disparity and its range minus
``cx_l - cx_r`` of the pair's camera, the pixels that are no measurement just below
``min_disparity``. Unknown ``f`` or ``T`` are written as NaN, never as 0.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer

from cfnet_recordings.bag import IMAGE, StereoPair, typestore
from service.client.disparity_image import adjusted_disparity, disparity_range, mark_invalid, measured
from service.client.types import StereoResult

DISPARITY = "stereo_msgs/msg/DisparityImage"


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

    def _header(self, pair: StereoPair) -> Any:
        seconds, nanoseconds = divmod(pair.stamp_ns, 1_000_000_000)
        stamp = self.types["builtin_interfaces/msg/Time"](sec=seconds, nanosec=nanoseconds)
        return self.types["std_msgs/msg/Header"](stamp=stamp, frame_id=pair.frame_id)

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

    def write(self, pair: StereoPair, result: StereoResult, focal_px: float | None, baseline_m: float | None) -> None:
        """The pair's DisparityImage and uncertainty Image, as the ROS 2 node publishes them:
        the disparity and its range minus the camera's ``cx_l - cx_r`` (0 when the camera is
        unknown). ``focal_px``/``baseline_m``: the ``f`` and ``T`` to write (None: NaN), the
        pair's camera's unless the caller gave its own."""
        assert result.disparity is not None and result.uncertainty is not None
        height, width = (int(x) for x in result.disparity.shape)
        header = self._header(pair)
        roi = self.types["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=height, width=width, do_rectify=False
        )
        doffs = 0.0 if pair.camera is None else pair.camera.doffs
        low, high, step = disparity_range(self.max_disparity, doffs)
        adjusted = adjusted_disparity(result.disparity, doffs, out=np.empty_like(result.disparity))
        focal_baseline = None if focal_px is None or baseline_m is None else focal_px * baseline_m
        mark_invalid(adjusted, measured(result.disparity, adjusted, focal_baseline), low - 1.0)
        message = self.types[DISPARITY](
            header=header,
            image=self._image(header, adjusted),
            # Unknown camera parameters are NaN: a 0 would read as a value (and f·T/d = 0 m).
            f=math.nan if focal_px is None else float(focal_px),
            t=math.nan if baseline_m is None else float(baseline_m),
            valid_window=roi,
            min_disparity=low,
            max_disparity=high,
            delta_d=step,
        )
        self.writer.write(self._disparity, pair.stamp_ns, self.store.serialize_cdr(message, DISPARITY))
        uncertainty = self._image(header, result.uncertainty)
        self.writer.write(self._uncertainty, pair.stamp_ns, self.store.serialize_cdr(uncertainty, IMAGE))
        self.count += 1
