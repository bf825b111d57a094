"""The ROS 2 node: a stereo camera's topics in, disparity, uncertainty, depth and points2 out.

Topics (relative: remap or push into a namespace, like image_pipeline's ``disparity_node``):

* in, sensor-data QoS (best effort, depth ``queue_size``): ``left/image_rect``,
  ``right/image_rect`` (``sensor_msgs/Image``; with ``image_transport:=compressed``
  ``left/image_rect/compressed``, ``right/image_rect/compressed`` as ``CompressedImage``),
  ``left/camera_info``, ``right/camera_info``;
* out, reliable, depth 2, only built when someone subscribes: ``disparity``
  (``stereo_msgs/DisparityImage``), ``uncertainty``, ``depth`` (32FC1), ``points2``
  (``PointCloud2``); ``/diagnostics`` every ``diagnostics_period``.

Executor callbacks convert and pair (:mod:`cfnet_recordings`: the robot's one rule for pairs,
their camera_info and the camera, which the bag reader shares), then hand the pair to the
:class:`~service.ros2.bridge.ServiceBridge`; the answers are published from the bridge's
worker thread, into messages reused from frame to frame
(:class:`~service.ros2.outputs.MessageBuffers`). Nothing a camera or the service does ends the
node: bad frames are dropped and counted (:mod:`service.ros2.diagnostics`), a lost service is
reconnected.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.event_handler import PublisherEventCallbacks, QoSMessageLostInfo, SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from cfnet_recordings.camera import CameraInfoError, StereoCamera
from cfnet_recordings.images import BadImageError, CameraImage, UnusableEncodingError, compressed_image, raw_image
from cfnet_recordings.pairing import SIDES, MatchedPair, Side, StereoSynchronizer, pair_camera
from service.client import Frame, StereoResult
from service.ros2.bridge import ConnectionState, Job, ServiceBridge
from service.ros2.camera import adjusted_disparity, depth_map, valid_mask
from service.ros2.cloud import organised_points
from service.ros2.config import NodeConfig
from service.ros2.diagnostics import CameraState, NodeStats, diagnostic_array, status_values
from service.ros2.outputs import MessageBuffers, disparity_image


@dataclass(frozen=True)
class Received:
    """An input image as it waits for its partner: header, pixels, seconds spent converting it."""

    header: Any
    image: CameraImage
    convert_s: float


@dataclass(frozen=True)
class PairContext:
    """What publishing a pair's answer needs: the left header, the camera (None: unknown)."""

    header: Any
    left: CameraImage
    camera: StereoCamera | None


def stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


class StereoDepthNode:
    """The node's behaviour on a ``rclpy`` :class:`~rclpy.node.Node` (see the module)."""

    def __init__(self, node: Node, config: NodeConfig) -> None:
        self.node, self.config = node, config
        self.log = node.get_logger()
        self.stats = NodeStats()
        self.sync: StereoSynchronizer[Received, CameraInfo] = StereoSynchronizer(config.sync)
        self._camera_state = CameraState()
        self._logged: set[str] = set()
        self._ids = itertools.count()
        self._connected_once = False
        compressed = config.image_transport == "compressed"
        image_type: Any = CompressedImage if compressed else Image
        suffix = "/compressed" if compressed else ""
        # Sensor-data QoS (rclpy's qos_profile_sensor_data) with queue_size as its depth.
        qos_in = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=config.sync.queue_size,
            reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE,
        )  # fmt: skip
        qos_out = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=2,
            reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
        )  # fmt: skip
        # No rclpy default QoS-event handlers (a log line on an incompatible QoS or type, which
        # the other side logs too): each is a waitable the executor checks on every wake, and
        # the 20 of them took 0.1 ms a wake, ~4 wakes a frame. Only message_lost is kept.
        quiet = PublisherEventCallbacks(use_default_callbacks=False)
        self.inputs: dict[str, Any] = {}
        for side in SIDES:
            topic = f"{side}/image_rect{suffix}"
            events = SubscriptionEventCallbacks(message_lost=self._on_message_lost, use_default_callbacks=False)
            self.inputs[topic] = node.create_subscription(
                image_type, topic, self._timed(partial(self._on_image, side, topic)), qos_in, event_callbacks=events
            )
            info_topic = f"{side}/camera_info"
            self.inputs[info_topic] = node.create_subscription(
                CameraInfo, info_topic, self._timed(partial(self._on_info, side)), qos_in,
                event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False),
            )  # fmt: skip
        self.pub_disparity = node.create_publisher(DisparityImage, "disparity", qos_out, event_callbacks=quiet)
        self.pub_uncertainty = node.create_publisher(Image, "uncertainty", qos_out, event_callbacks=quiet)
        self.pub_depth = node.create_publisher(Image, "depth", qos_out, event_callbacks=quiet)
        self.pub_points = node.create_publisher(PointCloud2, "points2", qos_out, event_callbacks=quiet)
        self.outputs = {
            "disparity": self.pub_disparity, "uncertainty": self.pub_uncertainty,
            "depth": self.pub_depth, "points2": self.pub_points,
        }  # fmt: skip
        self.pub_diagnostics = node.create_publisher(DiagnosticArray, "/diagnostics", 10, event_callbacks=quiet)
        self.bridge = ServiceBridge(config.service, self._on_result, self._on_skipped, self._on_lost, self._on_state)
        self._buffers = MessageBuffers()  # used by the bridge's one publisher thread only
        wait = config.sync.camera_info_wait_s
        self._hold_timer = node.create_timer(max(wait / 4, 0.005), self._timed(self._on_hold_timer))
        self._hold_timer.cancel()  # runs only while a pair waits for its camera_info
        self._diagnostics_timer = node.create_timer(config.diagnostics_period_s, self._timed(self.publish_diagnostics))

    def start(self) -> None:
        self.bridge.start()

    def close(self) -> None:
        self.bridge.stop()

    def _shutting_down(self) -> bool:
        """True once rclpy's context is shut down (by a signal or ``rclpy.shutdown``)."""
        return not self.node.context.ok()

    # ------------------------------------------------------------------ executor callbacks

    def _timed(self, callback: Callable[..., None]) -> Callable[..., None]:
        """``callback`` with its duration recorded (the longest shows in diagnostics)."""

        def run(*args: Any) -> None:
            t0, c0 = time.perf_counter(), time.thread_time()
            try:
                callback(*args)
            except Exception:
                # SIGINT/SIGTERM invalidate the context while a timer may be running: its
                # publish then fails, and that is shutdown, not a fault to crash the exit code on.
                if self._shutting_down():
                    return
                raise
            finally:
                self.stats.callback(time.perf_counter() - t0)
                self.stats.cpu("executor", time.thread_time() - c0)

        return run

    def _once(self, key: str, message: str) -> None:
        if key not in self._logged:
            self._logged.add(key)
            self.log.warning(message)

    def _on_image(self, side: Side, topic: str, msg: Any) -> None:
        t0 = time.perf_counter()
        self.stats.add("images_in")
        try:
            image = compressed_image(msg) if isinstance(msg, CompressedImage) else raw_image(msg)
        except UnusableEncodingError as exc:
            self.stats.add("dropped_encoding")
            key = str(getattr(msg, "encoding", getattr(msg, "format", "")))
            self._once(f"encoding:{topic}:{key}", f"{topic}: {exc}; its frames are dropped")
            return
        except BadImageError as exc:
            self.stats.add("dropped_bad_image")
            self.log.warning(f"{topic}: {exc}; frame dropped", throttle_duration_sec=10.0)
            return
        received = Received(msg.header, image, time.perf_counter() - t0)
        self._dispatch(self.sync.add_image(side, stamp_ns(msg.header), received, time.monotonic_ns()))

    def _on_info(self, side: Side, msg: CameraInfo) -> None:
        self.stats.add("infos_in")
        self._dispatch(self.sync.add_info(side, stamp_ns(msg.header), msg, time.monotonic_ns()))

    def _on_hold_timer(self) -> None:
        self._dispatch(self.sync.poll(time.monotonic_ns()))

    def _on_message_lost(self, info: QoSMessageLostInfo) -> None:
        self.stats.add("lost_in_transport", int(info.total_count_change))

    def _dispatch(self, pairs: list[MatchedPair[Received, CameraInfo]]) -> None:
        for pair in pairs:
            self._send(pair)
        if self.sync.held and self._hold_timer.is_canceled():
            self._hold_timer.reset()
        elif not self.sync.held and not self._hold_timer.is_canceled():
            self._hold_timer.cancel()

    def _camera(self, pair: MatchedPair[Received, CameraInfo]) -> StereoCamera | None:
        try:
            camera = pair_camera(pair, pair.left.image.height, pair.left.image.width)
        except CameraInfoError as exc:
            self._camera_state = CameraState(False, exc.reason)
            self._once(f"camera:{exc.kind}", f"{exc.reason}: DisparityImage f and T are NaN, no depth or points2")
            return None
        self._camera_state = CameraState(True, "ok")
        return camera

    def _send(self, pair: MatchedPair[Received, CameraInfo]) -> None:
        self.stats.add("pairs")
        left, right = pair.left.image, pair.right.image
        if (left.height, left.width) != (right.height, right.width):
            self.stats.add("dropped_size_mismatch")
            self.log.warning(
                f"left image is {left.width}x{left.height} but right is {right.width}x{right.height}: pair dropped",
                throttle_duration_sec=10.0,
            )
            return
        camera = self._camera(pair)
        if not any(pub.get_subscription_count() for pub in self.outputs.values()):
            self.stats.add("idle")  # nobody listens: spare the service
            return
        self.stats.time("convert", pair.left.convert_s + pair.right.convert_s)
        frame = Frame(
            left=left.payload, right=right.payload, frame_id=str(next(self._ids)),
            timeout_s=self.config.service.timeout_s, skip_stale=True,
        )  # fmt: skip
        self.bridge.submit(Job(frame, PairContext(pair.left.header, left, camera)))

    def publish_diagnostics(self) -> None:
        self.stats.counts["images_unpaired"] = self.sync.unpaired
        graph = {f"subscribers_{name}": pub.get_subscription_count() for name, pub in self.outputs.items()}
        for topic, sub in self.inputs.items():
            graph[f"publishers_{topic.replace('/', '_')}"] = sub.get_publisher_count()
        level, message, values = status_values(self.stats, self.bridge.status(), self._camera_state, graph)
        name = f"{self.node.get_fully_qualified_name()}: stereo depth"
        stamp = self.node.get_clock().now().to_msg()
        self.pub_diagnostics.publish(diagnostic_array(stamp, name, self.config.service.target, level, message, values))

    # ------------------------------------------------------------------ bridge callbacks

    def _on_state(self, state: ConnectionState, message: str) -> None:
        if state == ConnectionState.CONNECTED:
            self.log.info(f"{message}{' (reconnected)' if self._connected_once else ''}")
            self._connected_once = True
        elif state == ConnectionState.RECONNECTING:
            self.log.warning(f"service unavailable: {message}", throttle_duration_sec=30.0)
        elif state == ConnectionState.FAILED:
            self.log.error(f"cannot reach the service: {message}")

    def _on_skipped(self, job: Job) -> None:
        self.stats.add("skipped_local")

    def _on_lost(self, jobs: list[Job], why: str) -> None:
        self.stats.add("failed", len(jobs))

    def _on_result(self, job: Job, result: StereoResult) -> None:
        """Publish one answer (runs in the bridge's worker thread, never in the executor)."""
        c0 = time.thread_time()
        try:
            self._publish(job, result)
        except Exception:
            if self._shutting_down():  # an answer arriving as the context goes (see _timed)
                return
            raise
        finally:
            self.stats.cpu("publisher", time.thread_time() - c0)

    def _publish(self, job: Job, result: StereoResult) -> None:
        self.stats.add("answered")
        self.stats.time("round_trip", job.answered - job.sent)
        if result.status == "skipped":
            self.stats.add("skipped_service")
            return
        if not result.ok or result.disparity is None or result.uncertainty is None:
            self.stats.add("failed")
            self.log.warning(
                f"frame {result.frame_id}: {result.error_code} {result.error_reason}: {result.error_message}",
                throttle_duration_sec=10.0,
            )
            return
        t0 = time.perf_counter()
        c0 = time.thread_time()
        ctx: PairContext = job.context
        want = {name: pub.get_subscription_count() > 0 for name, pub in self.outputs.items()}
        camera, out = ctx.camera, self.config.output
        disparity, uncertainty = result.disparity, result.uncertainty
        buffers, shape, header = self._buffers, disparity.shape, ctx.header
        # The adjusted disparity goes straight into the DisparityImage's bytes when it is published.
        target = buffers.view("disparity", shape) if want["disparity"] else None
        adjusted = adjusted_disparity(disparity, camera, out=target)
        shifted = camera is not None and camera.doffs != 0
        geometry = camera is not None and (want["depth"] or want["points2"])
        valid = None
        if geometry or out.mask_disparity:
            valid = valid_mask(disparity, adjusted if shifted else disparity, uncertainty, out.max_uncertainty)
        messages: list[tuple[Any, Any]] = []
        if geometry and camera is not None and valid is not None:
            # The points need the depth even when depth is not published.
            depth_msg, view = buffers.image("depth", shape)
            depth = depth_map(adjusted, camera, valid, out=view)
            if want["depth"]:
                depth_msg.header = header
                messages.append((self.pub_depth, depth_msg))
            if want["points2"]:
                cloud, points = buffers.cloud(shape)
                organised_points(depth, camera, ctx.left.array(), out=points)
                cloud.header = header
                messages.append((self.pub_points, cloud))
        if want["disparity"]:  # after depth: masking writes into the adjusted map
            invalid = ~valid if out.mask_disparity and valid is not None else None
            max_disparity = self.bridge.status().max_disparity
            message = disparity_image(header, adjusted, camera, max_disparity, invalid, buffers)
            messages.insert(0, (self.pub_disparity, message))
        if want["uncertainty"]:
            image, view = buffers.image("uncertainty", shape)
            np.copyto(view, uncertainty)
            image.header = header
            messages.insert(1 if want["disparity"] else 0, (self.pub_uncertainty, image))
        t1, c1 = time.perf_counter(), time.thread_time()
        for publisher, message in messages:
            publisher.publish(message)
        c2 = time.thread_time()
        self.stats.cpu("outputs", c1 - c0)
        self.stats.cpu("publish", c2 - c1)
        self.stats.time("outputs", t1 - t0)
        self.stats.time("publish", time.perf_counter() - t1)
        self.stats.add("out")
