"""The node's counters and timings, and the ``diagnostic_msgs/DiagnosticArray`` that shows them.

Frames are counted where they end, so that (once nothing is in flight)
``pairs = out + skipped + failed + dropped_size_mismatch + dropped_stale + idle``:

* ``images_in``: images received (both sides), ``infos_in``: camera_infos received;
  ``images_unpaired``: dropped without a partner;
  ``dropped_bad_image`` / ``dropped_encoding``: images that could not be read;
* ``pairs`` (*frames in*): stereo pairs made; ``dropped_size_mismatch``: pairs whose left and
  right sizes differ; ``idle``: pairs nobody subscribed to (not sent);
* ``answered``: pairs the service answered; ``out``: answered and published; ``skipped``: stale
  (``skipped_local``: replaced in the mailbox by a newer pair before being sent,
  ``skipped_service``: skipped by the service); ``failed``: answered with an error, or lost in
  flight when the stream broke; ``dropped_stale``: answered after ``max_age`` (not published);
* ``dropped_waiting``: pairs made but still waiting for their camera_info (not yet counted in
  ``pairs``) when the node was deactivated or its pairing options changed;
* ``lost_in_transport``: images the middleware reports lost before they reached the node.

Timings (ms, p50/p90/max over the last 200): the service's round trip (sent to answered), and
what the node itself spends per frame: converting the two images, making the outputs (disparity,
depth, cloud) and publishing them; the hand-overs between the node's threads (``to_link``: a pair
made to its request on the stream, ``to_publisher``: an answer read to its publishing starting);
``stamp_age``: the node clock at publishing minus the image
stamp (what a consumer's view is behind the camera, the sensor-to-output latency when the clocks
agree); ``callback_*`` are the executor's callbacks, which stay short because none waits for the
service (``callback_max_ever_ms``: since start, first calls included). Rates (Hz, over the last
diagnostics period of the node clock): ``rate_images_hz`` (images in, both sides),
``rate_in_hz`` (pairs), ``rate_out_hz`` (frames published).
``cpu_executor_s``, ``cpu_link_s`` and ``cpu_publisher_s``: CPU seconds since start of the
executor's callbacks, the gRPC loop thread and the publishing thread, which splits into
``cpu_outputs_s`` (making the messages: numpy) and ``cpu_publish_s`` (``Publisher.publish``:
rclpy's conversion and Fast DDS's serialisation and transport); wall times on a busy machine
include waiting for a core, these do not.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.ros2.availability import DepthStatus
from service.ros2.bridge import BridgeStatus

COUNTERS = (
    "images_in",
    "infos_in",
    "images_unpaired",
    "dropped_bad_image",
    "dropped_encoding",
    "pairs",
    "dropped_size_mismatch",
    "idle",
    "answered",
    "out",
    "skipped_local",
    "skipped_service",
    "failed",
    "dropped_stale",
    "dropped_waiting",
    "lost_in_transport",
)
TIMINGS = ("round_trip", "to_link", "to_publisher", "convert", "outputs", "publish", "stamp_age", "callback")
#: The counters that rates are given for: value name -> counter.
RATES = {"rate_images_hz": "images_in", "rate_in_hz": "pairs", "rate_out_hz": "out"}


@dataclass
class NodeStats:
    """Thread-safe counters (:data:`COUNTERS`) and timing windows (:data:`TIMINGS`, seconds)."""

    window: int = 200
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(COUNTERS, 0))
    timings: dict[str, deque[float]] = field(default_factory=dict)
    callback_max_s: float = 0.0
    #: CPU seconds by role, from ``time.thread_time``: ``executor`` callbacks, the ``publisher``
    #: thread, and of the latter ``outputs`` (making the messages) and ``publish`` (rclpy, Fast DDS)
    cpu_s: dict[str, float] = field(
        default_factory=lambda: {"executor": 0.0, "publisher": 0.0, "outputs": 0.0, "publish": 0.0}
    )
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def __post_init__(self) -> None:
        self.timings = {name: deque(maxlen=self.window) for name in TIMINGS}

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counts[name] += n

    def time(self, name: str, seconds: float) -> None:
        with self._lock:
            self.timings[name].append(seconds)

    def callback(self, seconds: float) -> None:
        with self._lock:
            self.timings["callback"].append(seconds)
            self.callback_max_s = max(self.callback_max_s, seconds)

    def cpu(self, role: str, seconds: float) -> None:
        with self._lock:
            self.cpu_s[role] += seconds

    def cpu_snapshot(self) -> dict[str, float]:
        with self._lock:
            return dict(self.cpu_s)

    def snapshot(self) -> tuple[dict[str, int], dict[str, tuple[float, float, float]], float]:
        """Counts, timings as (p50, p90, max) ms (NaN before the first), the longest callback ms."""
        with self._lock:
            counts = dict(self.counts)
            samples = {name: np.asarray(values, dtype=np.float64) for name, values in self.timings.items()}
            callback = self.callback_max_s
        return counts, {name: _summary_ms(v) for name, v in samples.items()}, callback * 1e3


def _summary_ms(seconds: np.ndarray) -> tuple[float, float, float]:
    """(p50, p90, max) in ms of a timing window (one percentile call: they are the costly part
    of a diagnostics message), NaN before the first sample."""
    if not seconds.size:
        return (float("nan"),) * 3
    p50, p90 = np.percentile(seconds, (50, 90))
    return float(p50) * 1e3, float(p90) * 1e3, float(seconds.max()) * 1e3


@dataclass(frozen=True)
class CameraState:
    """Whether the last pair had a usable camera model, and why not (``docs/ros2.md``)."""

    ok: bool = False
    reason: str = "no pair yet"


@dataclass
class Rates:
    """Rates of :data:`RATES`' counters between two diagnostics messages (node clock)."""

    _last: tuple[int, dict[str, int]] | None = None
    hz: dict[str, float] = field(default_factory=lambda: dict.fromkeys(RATES, float("nan")))

    def update(self, now_ns: int, counts: dict[str, int]) -> dict[str, float]:
        """The rates since the previous call (kept when the clock has not moved: a paused
        ``/clock``), NaN before two calls."""
        if self._last is not None and now_ns > self._last[0]:
            seconds = (now_ns - self._last[0]) / 1e9
            self.hz = {k: (counts[c] - self._last[1][c]) / seconds for k, c in RATES.items()}
        if self._last is None or now_ns > self._last[0]:
            self._last = (now_ns, {c: counts[c] for c in RATES.values()})
        return dict(self.hz)


def status_values(
    stats: NodeStats,
    link: BridgeStatus | None,
    camera: CameraState,
    depth: DepthStatus,
    rates: dict[str, float],
    graph: dict[str, str],
) -> tuple[int, str, list[tuple[str, str]]]:
    """``(level, message, [(key, value), ...])`` of the node's DiagnosticStatus.

    The level is the depth status's (WARN while inactive or first connecting, ERROR when the
    service is lost, stalled or failing: :mod:`service.ros2.availability`), and at least WARN
    without a usable camera model. ``graph``: the subscribers of each output and the publishers
    and topic of each input, by name."""
    counts, timings, callback_ms = stats.snapshot()
    level, problems = depth.level, [] if depth.available else [depth.message]
    if not camera.ok:
        level = max(level, 1)
        problems.append(f"no depth or points2: {camera.reason}")
    message = "; ".join(problems) if problems else "ok"
    values: list[tuple[str, str]] = [
        ("depth_status", depth.cause),
        ("connection", "inactive" if link is None else link.state.value),
    ]
    if link is not None:
        values += [
            ("last_error", link.last_error),
            ("weights_id", link.weights_id),
            ("random_weights", str(link.random_weights).lower()),
            ("max_disparity", f"{link.max_disparity:g}"),
            ("connections", str(link.connections)),
            ("in_flight", str(link.in_flight)),
            ("pending", str(link.pending)),
            ("waiting_s", f"{link.waiting_s:.3f}"),
        ]
    values += [
        ("camera_info", "ok" if camera.ok else camera.reason),
        ("frames_in", str(counts["pairs"])),
        ("frames_out", str(counts["out"])),
        ("frames_skipped", str(counts["skipped_local"] + counts["skipped_service"])),
        ("frames_unpaired", str(counts["images_unpaired"])),
    ]
    values += [(name, str(value)) for name, value in counts.items()]
    values += [(name, f"{hz:.2f}") for name, hz in rates.items()]
    for name, (p50, p90, peak) in timings.items():
        values += [(f"{name}_p50_ms", f"{p50:.3f}"), (f"{name}_p90_ms", f"{p90:.3f}")]
        values.append((f"{name}_max_ms", f"{peak:.3f}"))
    values.append(("callback_max_ever_ms", f"{callback_ms:.3f}"))
    # Cumulative CPU by thread: divided by frames_out, what the node spends per frame.
    values += [(f"cpu_{role}_s", f"{seconds:.6f}") for role, seconds in stats.cpu_snapshot().items()]
    values.append(("cpu_link_s", f"{0.0 if link is None else link.loop_cpu_s:.6f}"))
    values += list(graph.items())
    return level, message, values


def diagnostic_array(
    stamp: Any, name: str, hardware_id: str, level: int, message: str, values: list[tuple[str, str]]
) -> Any:
    """The ``diagnostic_msgs/DiagnosticArray`` with one status (imports the ROS message types)."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    status = DiagnosticStatus(
        level=bytes([level]), name=name, message=message, hardware_id=hardware_id,
        values=[KeyValue(key=k, value=v) for k, v in values],
    )  # fmt: skip
    array = DiagnosticArray(status=[status])
    array.header.stamp = stamp
    return array
