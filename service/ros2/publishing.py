"""One answer of the service, made into the node's output messages and published.

Runs in the bridge's publisher thread, one answer at a time (the executor never waits for it).
Only the outputs someone subscribes to are made; every output marks invalid the same pixels
(:func:`service.ros2.camera.validity`); messages and their buffers are reused from frame to
frame (:class:`~service.ros2.outputs.MessageBuffers`). An answer whose image stamp is older than
``max_age`` on the node's clock when it comes back is dropped and counted, not published late.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from cfnet_recordings.camera import StereoCamera
from cfnet_recordings.images import CameraImage
from service.ros2.camera import adjusted_disparity, depth_map, depth_uncertainty, validity
from service.ros2.cloud import organised_points
from service.ros2.config import OutputConfig
from service.ros2.diagnostics import NodeStats
from service.ros2.outputs import MessageBuffers, depth_camera_info, disparity_image

#: The outputs, by topic (relative to the node's namespace), in publishing order.
OUTPUT_TYPES: dict[str, Any] = {
    "disparity": DisparityImage,
    "uncertainty": Image,
    "depth": Image,
    "depth/camera_info": CameraInfo,
    "depth_uncertainty": Image,
    "points2": PointCloud2,
}
#: The outputs that need the camera model (none without a usable camera_info).
GEOMETRY = ("depth", "depth/camera_info", "depth_uncertainty", "points2")


@dataclass(frozen=True)
class PairContext:
    """What publishing a pair's answer needs: the left header and its stamp (ns), the left
    image (the cloud's colours), the camera (None: unknown)."""

    header: Any
    stamp_ns: int
    left: CameraImage
    camera: StereoCamera | None


class AnswerPublisher:
    """Makes and publishes the outputs of one answer (see the module). ``publishers``: by
    :data:`OUTPUT_TYPES` name; ``now_ns``: the node's clock."""

    def __init__(self, publishers: Mapping[str, Any], stats: NodeStats, now_ns: Callable[[], int]) -> None:
        self.publishers, self.stats, self._now_ns = publishers, stats, now_ns
        self._buffers = MessageBuffers()
        self._depth_info: tuple[StereoCamera, tuple[int, int], CameraInfo] | None = None

    def publish(
        self, ctx: PairContext, disparity: np.ndarray, uncertainty: np.ndarray, output: OutputConfig,
        max_disparity: float,
    ) -> None:  # fmt: skip
        """Publish the outputs of one answer (float32 (H, W) disparity and uncertainty, px)."""
        if output.max_age_s is not None and self._now_ns() - ctx.stamp_ns > output.max_age_s * 1e9:
            self.stats.add("dropped_stale")
            return
        t0, c0 = time.perf_counter(), time.thread_time()
        want = {name: pub.get_subscription_count() > 0 for name, pub in self.publishers.items()}
        camera, buffers, shape, header = ctx.camera, self._buffers, disparity.shape, ctx.header
        # The adjusted disparity goes straight into the DisparityImage's bytes when it is published.
        target = buffers.view("disparity", shape) if want["disparity"] else None
        adjusted = adjusted_disparity(disparity, camera, out=target)
        shifted = camera is not None and camera.doffs != 0
        geometry = camera is not None and any(want[name] for name in GEOMETRY)
        valid = validity(
            disparity, adjusted if shifted else disparity, uncertainty, camera, output.max_uncertainty,
            output.mask_disparity,
        )  # fmt: skip
        messages: list[tuple[str, Any]] = []
        if want["disparity"]:
            messages.append(("disparity", None))  # made after the depth: its invalid marking writes into adjusted
        if want["uncertainty"]:
            image, view = buffers.image("uncertainty", shape)
            np.copyto(view, uncertainty)
            image.header = header
            messages.append(("uncertainty", image))
        if geometry and camera is not None and valid.depth is not None:
            messages += self._geometry(ctx, camera, adjusted, uncertainty, valid.depth, want)
        if want["disparity"]:
            message = disparity_image(header, adjusted, camera, max_disparity, valid.disparity, buffers)
            messages[0] = ("disparity", message)
        t1, c1 = time.perf_counter(), time.thread_time()
        for name, message in messages:
            self.publishers[name].publish(message)
        c2 = time.thread_time()
        self.stats.cpu("outputs", c1 - c0)
        self.stats.cpu("publish", c2 - c1)
        self.stats.time("outputs", t1 - t0)
        self.stats.time("publish", time.perf_counter() - t1)
        self.stats.time("stamp_age", (self._now_ns() - ctx.stamp_ns) / 1e9)
        self.stats.add("out")

    def _geometry(
        self, ctx: PairContext, camera: StereoCamera, adjusted: np.ndarray, uncertainty: np.ndarray,
        valid: np.ndarray, want: dict[str, bool],
    ) -> list[tuple[str, Any]]:  # fmt: skip
        """depth, depth/camera_info, depth_uncertainty and points2, those wanted (the depth is
        made for each of them: the others are computed from it)."""
        buffers, shape, header = self._buffers, adjusted.shape, ctx.header
        depth_msg, view = buffers.image("depth", shape)
        depth = depth_map(adjusted, camera, valid, out=view)
        out: list[tuple[str, Any]] = []
        if want["depth"]:
            depth_msg.header = header
            out.append(("depth", depth_msg))
        if want["depth/camera_info"]:
            out.append(("depth/camera_info", self._camera_info(header, camera, shape)))
        if want["depth_uncertainty"]:
            sigma_msg, sigma = buffers.image("depth_uncertainty", shape)
            depth_uncertainty(depth, uncertainty, camera, out=sigma)
            sigma_msg.header = header
            out.append(("depth_uncertainty", sigma_msg))
        if want["points2"]:
            cloud, points = buffers.cloud(shape)
            organised_points(depth, camera, ctx.left.array(), out=points)
            cloud.header = header
            out.append(("points2", cloud))
        return out

    def _camera_info(self, header: Any, camera: StereoCamera, shape: tuple[int, ...]) -> CameraInfo:
        """depth/camera_info, made once per camera and size (a rig keeps its calibration)."""
        size = (int(shape[0]), int(shape[1]))
        if self._depth_info is None or self._depth_info[:2] != (camera, size):
            self._depth_info = (camera, size, depth_camera_info(header, camera, *size))
        info = self._depth_info[2]
        info.header = header
        return info
