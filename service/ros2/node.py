"""The ROS 2 node: a stereo camera's topics in, disparity, uncertainty, depth and points2 out.

A managed (``rclpy.lifecycle``) node. By default it configures and activates itself at start
(``autostart:=true``), so ``cfnet-ros2`` works as a plain node; with ``autostart:=false`` it
waits unconfigured for a lifecycle manager (nav2's ``lifecycle_manager``, ``ros2 lifecycle
set``), which is how a robot brings its stack up in order. Transitions:

* **configure**: read and validate the parameters (:mod:`service.ros2.config`; a bad value or
  TLS files that cannot work fail the transition with the reason), create the output publishers
  and the diagnostics;
* **activate**: connect to the service and publish; the inputs are subscribed while an output
  has a subscriber (looked at every 0.5 s, and on every pair: :mod:`service.ros2.inputs`, nothing
  is received or decoded for nobody);
* **deactivate**: unsubscribe, drop the pairs waiting for camera_info, close the connection,
  stop publishing; **cleanup** releases the publishers and timers; **shutdown** releases
  everything from any state (the process then exits).

Topics (relative: remap or push into a namespace, like image_pipeline's ``disparity_node``):
inputs by image_transport's naming (:mod:`service.ros2.inputs`); outputs ``disparity``,
``uncertainty``, ``depth`` with ``depth/camera_info``, ``depth_uncertainty``, ``points2``
(:mod:`service.ros2.publishing`), reliable, keep last 2; the latched ``depth_status``
(:mod:`service.ros2.availability`); ``/diagnostics`` every ``diagnostics_period``. Every
publisher and subscription takes ``qos_overrides.<topic>.<publisher|subscription>.*``.

**One clock.** Pairing deadlines, the hold timer, ``max_age``, stamp ages, rates and the
diagnostics run on the node's clock, so ``use_sim_time`` with a paused, slowed or replayed bag
behaves consistently; only what concerns the service (its round trip, reconnection back-off,
``unavailable_after``) is wall time, since the service runs in real time whatever ``/clock`` says.

Parameters are live (:mod:`service.ros2.config`): a set-parameters callback validates each change
and refuses it with the reason, or it applies from the next frame (a new target or TLS setting
reconnects). Executor callbacks convert and pair (:mod:`cfnet_recordings`), then hand the pair to
the :class:`~service.ros2.bridge.ServiceBridge`; answers are published from the bridge's worker
thread. Nothing a camera or the service does ends the node.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter as RosParameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions

from cfnet_recordings.camera import CameraInfoError, StereoCamera
from cfnet_recordings.pairing import pair_camera
from service.client import Frame, StereoResult, TlsConfig
from service.ros2.availability import DepthStatus, depth_status
from service.ros2.bridge import ConnectionState, Job, ServiceBridge
from service.ros2.config import (
    BY_NAME,
    PARAMETERS,
    Apply,
    NodeConfig,
    Parameter,
    ServiceConfig,
    config_from_parameters,
    describe,
)
from service.ros2.diagnostics import CameraState, NodeStats, Rates, diagnostic_array, status_values
from service.ros2.inputs import Inputs, Pair
from service.ros2.publishing import OUTPUT_TYPES, AnswerPublisher, PairContext

NODE_NAME = "cfnet_stereo"
#: How often (s, wall time) the node looks whether its outputs have subscribers (lazy inputs).
LISTENERS_PERIOD_S = 0.5

_TYPES = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}  # fmt: skip


def descriptor(parameter: Parameter) -> ParameterDescriptor:
    """The typed ``ParameterDescriptor`` of a parameter: its description (with when a change
    applies), its range, read-only for those set at start."""
    out = ParameterDescriptor(
        name=parameter.name, type=_TYPES[type(parameter.default)], read_only=parameter.apply == Apply.START,
        description=f"{parameter.description} [{parameter.apply.value}]",
    )  # fmt: skip
    if parameter.low is not None and parameter.high is not None:
        if isinstance(parameter.default, float):
            out.floating_point_range = [FloatingPointRange(from_value=parameter.low, to_value=parameter.high, step=0.0)]
        else:
            out.integer_range = [IntegerRange(from_value=int(parameter.low), to_value=int(parameter.high), step=1)]
    if parameter.choices:
        out.additional_constraints = f"one of: {', '.join(parameter.choices)}"
    return out


def check_tls(service: ServiceConfig) -> None:
    """TlsConfigError when the TLS settings cannot work (files missing, given for plaintext)."""
    TlsConfig.resolve(
        plaintext=service.plaintext, ca_file=service.ca_file, cert_file=service.cert_file, key_file=service.key_file,
        server_name=service.server_name,
    )  # fmt: skip


class StereoDepthNode(LifecycleNode):
    """The node (see the module); ``kwargs`` go to rclpy's ``LifecycleNode``."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.stats = NodeStats()
        # Typed descriptors: rclpy refuses a value of another type or outside its range itself.
        for parameter in PARAMETERS:
            self.declare_parameter(parameter.name, parameter.default, descriptor(parameter))
        self.config: NodeConfig | None = None
        self.inputs: Inputs | None = None
        self.outputs: dict[str, Any] = {}
        self.bridge: ServiceBridge | None = None
        self.answers: AnswerPublisher | None = None
        self.finalized = False
        self._active = False
        self._node_timers: dict[str, Any] = {}
        self._camera_state = CameraState()
        self._logged: set[str] = set()
        self._ids = itertools.count()
        self._connected_once = False
        self._failing = ""  # the last answer's error, '' when it was good
        self._status_lock = threading.Lock()
        self._status: DepthStatus | None = None
        self._rates = Rates()
        # No rclpy default QoS-event handlers (a log line on an incompatible QoS or type, which
        # the other side logs too): each is a waitable the executor checks on every wake.
        quiet = PublisherEventCallbacks(use_default_callbacks=False)
        overridable = QoSOverridingOptions.with_default_policies()
        self.pub_diagnostics = self.create_publisher(
            DiagnosticArray, "/diagnostics", 10, event_callbacks=quiet, qos_overriding_options=overridable
        )
        latched = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )  # fmt: skip
        self.pub_status = self.create_publisher(
            DiagnosticStatus, "depth_status", latched, event_callbacks=quiet, qos_overriding_options=overridable
        )
        # After the declarations: the start values are validated by configure, changes here.
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._update_status()

    @property
    def autostart(self) -> bool:
        return bool(self.get_parameter("autostart").value)

    def _values(self) -> dict[str, Any]:
        return {p.name: self.get_parameter(p.name).value for p in PARAMETERS}

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _shutting_down(self) -> bool:
        """True once rclpy's context is shut down (by a signal or ``rclpy.shutdown``)."""
        return not self.context.ok()

    # ------------------------------------------------------------------ lifecycle

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            config = config_from_parameters(self._values())
            check_tls(config.service)
        except ValueError as exc:  # TlsConfigError is one
            self.get_logger().error(f"bad configuration: {exc}")
            return TransitionCallbackReturn.FAILURE
        self.config = config
        self.get_logger().info(f"configuration: {describe(config)}")
        for name, msg_type in OUTPUT_TYPES.items():
            # One profile per topic: rclpy writes a topic's qos_overrides into the profile given.
            qos_out = QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=2,
                reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE,
            )  # fmt: skip
            self.outputs[name] = self.create_lifecycle_publisher(
                msg_type, name, qos_out, event_callbacks=PublisherEventCallbacks(use_default_callbacks=False),
                qos_overriding_options=QoSOverridingOptions.with_default_policies(),
            )  # fmt: skip
        self.answers = AnswerPublisher(self.outputs, self.stats, self._now_ns)
        self.inputs = Inputs(self, config.sync, config.image_transport, self.stats, self._timed, self._on_pairs)
        self._node_timers["diagnostics"] = self._diagnostics_timer(config.diagnostics_period_s)
        # Whether anyone listens, looked at twice a second on the wall clock (a paused /clock must
        # not keep the inputs away): matched events would do it at once, but each output's handler
        # is one more waitable the executor checks on every wake (~11 µs each, ~5 wakes a frame).
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._node_timers["listeners"] = self.create_timer(LISTENERS_PERIOD_S, self._update_inputs, clock=steady)
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        assert self.config is not None
        self.bridge = self._new_bridge(self.config.service)
        self._active = True
        result = super().on_activate(state)  # enables the output publishers
        self._update_inputs()
        self._update_status()
        return result

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._cleanup()
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.close()
        self.finalized = True
        return super().on_shutdown(state)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.close()
        return super().on_error(state)

    def close(self) -> None:
        """Release everything, from any state (shutdown, error, the process ending)."""
        if self._active:
            self._deactivate()
        if self.config is not None:
            self._cleanup()

    def _deactivate(self) -> None:
        self._active = False
        if self.inputs is not None:
            self.inputs.unsubscribe()
            self.inputs.drop_waiting()
        if self.bridge is not None:
            self.bridge.stop()  # answers still in flight are not published
            self.bridge = None
        self._update_status()

    def _cleanup(self) -> None:
        if self.inputs is not None:
            self.inputs.close()
            self.inputs = None
        for publisher in self.outputs.values():
            self.destroy_lifecycle_publisher(publisher)
        self.outputs = {}
        for timer in self._node_timers.values():
            self.destroy_timer(timer)
        self._node_timers = {}
        self.answers = None
        self.config = None

    def _diagnostics_timer(self, period_s: float) -> Any:
        return self.create_timer(period_s, self._timed(self.publish_diagnostics))  # the node's clock

    def _new_bridge(self, service: ServiceConfig) -> ServiceBridge:
        assert self.config is not None
        # A frame unanswered after unavailable_after makes the depth status "stalled": timed by
        # the bridge's own loop (wall time), so no timer wakes the executor to look.
        bridge = ServiceBridge(
            service, self._on_result, self._on_skipped, self._on_lost, self._on_state,
            on_stall=self._update_status, stall_after_s=self.config.unavailable_after_s,
        )  # fmt: skip
        bridge.start()
        return bridge

    # ------------------------------------------------------------------ parameters

    def _validate_parameters(self, parameters: list[RosParameter]) -> SetParametersResult:
        """Refuse a change that cannot work, with the reason (rclpy has checked types and ranges)."""
        ours = {p.name: p.value for p in parameters if p.name in BY_NAME}
        if not ours:
            return SetParametersResult(successful=True)
        try:
            config = config_from_parameters({**self._values(), **ours})
            if any(BY_NAME[name].apply == Apply.RECONNECT for name in ours):
                check_tls(config.service)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: list[RosParameter]) -> None:
        """Apply accepted changes to a configured node (an unconfigured one reads them at configure)."""
        old = self.config
        if old is None or not any(p.name in BY_NAME for p in parameters):
            return
        new = self.config = config_from_parameters(self._values())
        if new.service.connection() != old.service.connection():
            if self.bridge is not None:
                self.get_logger().info(f"new service settings: reconnecting to {new.service.target}")
                self.bridge.stop()
                self._connected_once = False
                self.bridge = self._new_bridge(new.service)
        elif new.service != old.service and self.bridge is not None:
            self.bridge.update(new.service)
        if self.bridge is not None:
            self.bridge.stall_after_s = new.unavailable_after_s
        if self.inputs is not None:
            if new.sync != old.sync:
                self.inputs.set_sync(new.sync)
            if new.image_transport != old.image_transport:
                self.inputs.set_transport(new.image_transport)
        if new.diagnostics_period_s != old.diagnostics_period_s:
            self.destroy_timer(self._node_timers["diagnostics"])
            self._node_timers["diagnostics"] = self._diagnostics_timer(new.diagnostics_period_s)
        self.get_logger().info(f"parameters set: {', '.join(f'{p.name}={p.value!r}' for p in parameters)}")
        self._update_status()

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
            self.get_logger().warning(message)

    def _listened(self) -> bool:
        return any(pub.get_subscription_count() for pub in self.outputs.values())

    def _update_inputs(self) -> None:
        """Inputs subscribed while active and an output has a subscriber (stereo_image_proc's rule)."""
        if self.inputs is None:
            return
        if self._active and self._listened():
            self.inputs.subscribe()
        elif self.inputs.subscribed:
            self.inputs.unsubscribe()
            self.inputs.drop_waiting()

    def _on_pairs(self, pairs: list[Pair]) -> None:
        for pair in pairs:
            self._send(pair)

    def _camera(self, pair: Pair) -> StereoCamera | None:
        try:
            camera = pair_camera(pair, pair.left.image.height, pair.left.image.width)
        except CameraInfoError as exc:
            self._camera_state = CameraState(False, exc.reason)
            self._once(f"camera:{exc.kind}", f"{exc.reason}: DisparityImage f and T are NaN, no depth or points2")
            return None
        self._camera_state = CameraState(True, "ok")
        return camera

    def _send(self, pair: Pair) -> None:
        self.stats.add("pairs")
        left, right = pair.left.image, pair.right.image
        if (left.height, left.width) != (right.height, right.width):
            self.stats.add("dropped_size_mismatch")
            self.get_logger().warning(
                f"left image is {left.width}x{left.height} but right is {right.width}x{right.height}: pair dropped",
                throttle_duration_sec=10.0,
            )
            return
        camera = self._camera(pair)
        bridge, config = self.bridge, self.config
        if bridge is None or config is None or not self._listened():
            self.stats.add("idle")  # nobody listens any more: spare the service, drop the inputs now
            self._update_inputs()
            return
        self.stats.time("convert", pair.left.convert_s + pair.right.convert_s)
        frame = Frame(
            left=left.payload, right=right.payload, frame_id=str(next(self._ids)),
            timeout_s=config.service.timeout_s, skip_stale=True,
        )  # fmt: skip
        bridge.submit(Job(frame, PairContext(pair.left.header, pair.stamp_ns, left, camera)))

    def publish_diagnostics(self) -> None:
        inputs, config = self.inputs, self.config
        if inputs is None or config is None:
            return
        self.stats.counts["images_unpaired"] = inputs.unpaired
        graph = {f"subscribers_{name.replace('/', '_')}": str(pub.get_subscription_count())
                 for name, pub in self.outputs.items()}  # fmt: skip
        graph.update(inputs.graph())
        now = self.get_clock().now()
        rates = self._rates.update(now.nanoseconds, self.stats.snapshot()[0])
        bridge = self.bridge
        link = None if bridge is None else bridge.status()
        status = depth_status(self._active, link, config.service.target, self._failing, config.unavailable_after_s)
        level, message, values = status_values(self.stats, link, self._camera_state, status, rates, graph)
        name, target = f"{self.get_fully_qualified_name()}: stereo depth", config.service.target
        self.pub_diagnostics.publish(diagnostic_array(now.to_msg(), name, target, level, message, values))

    # ------------------------------------------------------------------ depth status

    def _update_status(self) -> None:
        """Publish the latched depth_status when its cause changed (any thread)."""
        with self._status_lock:
            config, bridge = self.config, self.bridge
            link = None if bridge is None else bridge.status()
            target = "" if config is None else config.service.target
            bound = BY_NAME["unavailable_after"].default if config is None else config.unavailable_after_s
            status = depth_status(self._active, link, target, self._failing, float(bound))
            if self._status is not None and status.cause == self._status.cause:
                return
            self._status = status
            message = DiagnosticStatus(
                level=bytes([status.level]), name=f"{self.get_fully_qualified_name()}: depth", message=status.message,
                hardware_id=target, values=[KeyValue(key="available", value=str(status.available).lower()),
                                            KeyValue(key="cause", value=status.cause)],
            )  # fmt: skip
            self.pub_status.publish(message)
        if status.level == 2:
            self.get_logger().warning(status.message)
        elif status.available:
            self.get_logger().info(status.message)

    # ------------------------------------------------------------------ bridge callbacks

    def _on_state(self, state: ConnectionState, message: str) -> None:
        if state == ConnectionState.CONNECTED:
            self.get_logger().info(f"{message}{' (reconnected)' if self._connected_once else ''}")
            self._connected_once = True
        elif state == ConnectionState.RECONNECTING:
            self.get_logger().warning(f"service unavailable: {message}", throttle_duration_sec=30.0)
        elif state == ConnectionState.FAILED:
            self.get_logger().error(f"cannot reach the service: {message}")
        self._update_status()

    def _on_skipped(self, job: Job) -> None:
        self.stats.add("skipped_local")

    def _on_lost(self, jobs: list[Job], why: str) -> None:
        self.stats.add("failed", len(jobs))

    def _on_result(self, job: Job, result: StereoResult) -> None:
        """Publish one answer (runs in the bridge's worker thread, never in the executor)."""
        c0 = time.thread_time()
        try:
            self._answer(job, result)
        except Exception:
            if self._shutting_down():  # an answer arriving as the context goes (see _timed)
                return
            raise
        finally:
            self.stats.cpu("publisher", time.thread_time() - c0)

    def _answer(self, job: Job, result: StereoResult) -> None:
        self.stats.add("answered")
        self.stats.time("round_trip", job.answered - job.sent)
        self.stats.time("to_link", job.sent - job.made)
        self.stats.time("to_publisher", time.perf_counter() - job.answered)
        if result.status == "skipped":
            self.stats.add("skipped_service")
            return
        config, answers, bridge = self.config, self.answers, self.bridge
        if not result.ok or result.disparity is None or result.uncertainty is None:
            self.stats.add("failed")
            self._failing = f"{result.error_code} {result.error_reason}".strip()
            self._update_status()
            self.get_logger().warning(
                f"frame {result.frame_id}: {result.error_code} {result.error_reason}: {result.error_message}",
                throttle_duration_sec=10.0,
            )
            return
        if self._failing or (self._status is not None and not self._status.available):
            self._failing = ""  # a good answer: no longer failing, or stalled
            self._update_status()
        if config is None or answers is None or bridge is None:
            return
        answers.publish(job.context, result.disparity, result.uncertainty, config.output, bridge.status().max_disparity)
