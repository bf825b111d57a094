"""The node's inputs: a stereo camera's four topics, subscribed only while someone listens.

**Topic names** follow image_transport (what ``stereo_image_proc``'s ``disparity_node`` does):
the image topics ``left/image_rect`` and ``right/image_rect`` are resolved first (namespace and
remapping applied), the camera_info topic is ``camera_info`` in the resolved image topic's
namespace (:func:`cfnet_recordings.topics.camera_info_topic`, then resolved again, so it can be
remapped on its own), and a transport's topic is ``<image>/<transport>``. Remapping
``left/image_rect:=/cam/left/image_rect_color`` therefore moves ``left/camera_info`` to
``/cam/left/camera_info`` and the compressed images to ``/cam/left/image_rect_color/compressed``.

**Lazily**: :class:`Inputs` subscribes only when the node asks it to (the node does so while an
output has a subscriber), so nothing is received, decoded or held for nobody.

Sensor-data QoS (best effort, keep last ``queue_size``), overridable per topic
(``qos_overrides.<topic>.subscription.{history,depth,reliability}``). Images are converted and
paired by :mod:`cfnet_recordings` on the node's clock; the pairs go to ``on_pairs``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

from rclpy.event_handler import QoSMessageLostInfo, SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from cfnet_recordings.images import BadImageError, CameraImage, UnusableEncodingError, compressed_image, raw_image
from cfnet_recordings.pairing import SIDES, MatchedPair, Side, StereoSynchronizer, SyncConfig
from cfnet_recordings.topics import camera_info_topic, transport_topic
from service.ros2.diagnostics import NodeStats


@dataclass(frozen=True)
class Received:
    """An input image as it waits for its partner: header, pixels, seconds spent converting it."""

    header: Any
    image: CameraImage
    convert_s: float


Pair = MatchedPair[Received, CameraInfo]


def stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def input_topics(node: Node, transport: str) -> dict[str, str]:
    """The fully qualified input topics, by their default names (``left/image_rect``,
    ``left/camera_info``, ...; the image ones with a transport suffix), per the module's rule."""
    topics = {}
    for side in SIDES:
        image = node.resolve_topic_name(f"{side}/image_rect")
        suffix = "" if transport == "raw" else f"/{transport}"
        topics[f"{side}/image_rect{suffix}"] = transport_topic(image, transport)
        topics[f"{side}/camera_info"] = node.resolve_topic_name(camera_info_topic(image))
    return topics


class Inputs:
    """The input subscriptions and the pairing (executor thread only)."""

    def __init__(
        self,
        node: Node,
        sync: SyncConfig,
        transport: str,
        stats: NodeStats,
        timed: Callable[[Callable[..., None]], Callable[..., None]],
        on_pairs: Callable[[list[Pair]], None],
    ) -> None:
        self.node, self.stats, self.transport = node, stats, transport
        self._timed, self._on_pairs = timed, on_pairs
        self.sync: StereoSynchronizer[Received, CameraInfo] = StereoSynchronizer(sync)
        self._unpaired_before = 0  # of synchronisers replaced by a change of the pairing options
        self._subscriptions: dict[str, Any] = {}
        self._logged: set[str] = set()
        self._hold_timer = self._make_hold_timer()

    # ------------------------------------------------------------------ the node's calls

    @property
    def subscribed(self) -> bool:
        return bool(self._subscriptions)

    def subscribe(self) -> None:
        """Subscribe to the four topics (nothing when subscribed already)."""
        if self._subscriptions:
            return
        image_type: Any = CompressedImage if self.transport == "compressed" else Image
        for name, topic in input_topics(self.node, self.transport).items():
            # Sensor-data QoS (rclpy's qos_profile_sensor_data) with queue_size as its depth; one
            # profile per topic, since rclpy writes a topic's qos_overrides into the profile given.
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=self.sync.config.queue_size,
                reliability=ReliabilityPolicy.BEST_EFFORT, durability=DurabilityPolicy.VOLATILE,
            )  # fmt: skip
            side: Side = "left" if name.startswith("left") else "right"
            if name.endswith("camera_info"):
                callback, msg_type = partial(self._on_info, side), CameraInfo
                events = SubscriptionEventCallbacks(use_default_callbacks=False)
            else:
                callback, msg_type = partial(self._on_image, side, topic), image_type
                events = SubscriptionEventCallbacks(message_lost=self._on_message_lost, use_default_callbacks=False)
            self._subscriptions[name] = self.node.create_subscription(
                msg_type, topic, self._timed(callback), qos, event_callbacks=events,
                qos_overriding_options=QoSOverridingOptions.with_default_policies(),
            )  # fmt: skip

    def unsubscribe(self) -> None:
        for subscription in self._subscriptions.values():
            self.node.destroy_subscription(subscription)
        self._subscriptions = {}

    def set_transport(self, transport: str) -> None:
        """Another image transport: subscribed again when subscribed."""
        was = self.subscribed
        self.unsubscribe()
        self.transport = transport
        if was:
            self.subscribe()

    def set_sync(self, sync: SyncConfig) -> None:
        """New pairing options: a new synchroniser (the pairs waiting for camera_info dropped)."""
        self.drop_waiting()
        self._unpaired_before += self.sync.unpaired
        self.sync = StereoSynchronizer(sync)
        self.node.destroy_timer(self._hold_timer)
        self._hold_timer = self._make_hold_timer()

    def drop_waiting(self) -> None:
        """Forget the pairs waiting for camera_info and the unmatched images (counted)."""
        self.stats.add("dropped_waiting", self.sync.clear())
        self._hold_timer.cancel()

    def close(self) -> None:
        self.unsubscribe()
        self.node.destroy_timer(self._hold_timer)

    @property
    def unpaired(self) -> int:
        """Images dropped without a partner, since the node was configured."""
        return self._unpaired_before + self.sync.unpaired

    def graph(self) -> dict[str, str]:
        """Diagnostics: each input's topic and publisher count (0 while not subscribed)."""
        out = {}
        for name, topic in input_topics(self.node, self.transport).items():
            key = name.replace("/", "_")
            subscription = self._subscriptions.get(name)
            out[f"publishers_{key}"] = str(0 if subscription is None else subscription.get_publisher_count())
            out[f"topic_{key}"] = topic
        return out

    # ------------------------------------------------------------------ executor callbacks

    def _now_ns(self) -> int:
        return self.node.get_clock().now().nanoseconds

    def _make_hold_timer(self) -> Any:
        # On the node's clock, like the pairing deadlines it serves (use_sim_time: /clock's).
        wait = self.sync.config.camera_info_wait_s
        timer = self.node.create_timer(max(wait / 4, 0.005), self._timed(self._on_hold_timer))
        timer.cancel()  # runs only while a pair waits for its camera_info
        return timer

    def _on_image(self, side: Side, topic: str, msg: Any) -> None:
        t0 = time.perf_counter()
        self.stats.add("images_in")
        try:
            image = compressed_image(msg) if isinstance(msg, CompressedImage) else raw_image(msg)
        except UnusableEncodingError as exc:
            self.stats.add("dropped_encoding")
            key = f"encoding:{topic}:{getattr(msg, 'encoding', getattr(msg, 'format', ''))}"
            if key not in self._logged:
                self._logged.add(key)
                self.node.get_logger().warning(f"{topic}: {exc}; its frames are dropped")
            return
        except BadImageError as exc:
            self.stats.add("dropped_bad_image")
            self.node.get_logger().warning(f"{topic}: {exc}; frame dropped", throttle_duration_sec=10.0)
            return
        received = Received(msg.header, image, time.perf_counter() - t0)
        self._dispatch(self.sync.add_image(side, stamp_ns(msg.header), received, self._now_ns()))

    def _on_info(self, side: Side, msg: CameraInfo) -> None:
        self.stats.add("infos_in")
        self._dispatch(self.sync.add_info(side, stamp_ns(msg.header), msg, self._now_ns()))

    def _on_hold_timer(self) -> None:
        self._dispatch(self.sync.poll(self._now_ns()))

    def _on_message_lost(self, info: QoSMessageLostInfo) -> None:
        self.stats.add("lost_in_transport", int(info.total_count_change))

    def _dispatch(self, pairs: list[Pair]) -> None:
        if pairs:
            self._on_pairs(pairs)
        if self.sync.held and self._hold_timer.is_canceled():
            self._hold_timer.reset()
        elif not self.sync.held and not self._hold_timer.is_canceled():
            self._hold_timer.cancel()
