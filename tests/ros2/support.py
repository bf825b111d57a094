"""A live ROS 2 graph for the node's tests: the environment (Fast DDS on loopback, a domain of
the test run's own), a player/recorder node in the test process, the node under test as a
subprocess, and a TCP proxy that lets a restarted service keep the node's target.

Every wait polls a condition with a generous bound; nothing sleeps and then asserts.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tests.service.helpers import REPO

HERE = Path(__file__).resolve().parent
FASTDDS_XML = HERE / "fastdds_loopback.xml"
OUTPUTS = ("disparity", "uncertainty", "depth", "points2")
#: Every output the node publishes (the four above and depth's siblings).
ALL_OUTPUTS = ("disparity", "uncertainty", "depth", "depth/camera_info", "depth_uncertainty", "points2")
#: The checkout whose node the tests run (CFNET_TEST_NODE_REPO: another one's, to compare).
NODE_REPO = Path(os.environ.get("CFNET_TEST_NODE_REPO") or REPO).resolve()
#: Where a status of the node under test shows in /diagnostics (see service.ros2.node).
STATUS_SUFFIX = ": stereo depth"


def ros_environment(log_dir: Path) -> dict[str, str]:
    """The variables every ROS process of a test run gets: its own domain (from the pid, in
    1..100), discovery on localhost only, Fast DDS with the loopback-only profile, logs in
    ``log_dir``. A run may pin its domain with ``CFNET_TEST_ROS_DOMAIN_ID``."""
    domain = os.environ.get("CFNET_TEST_ROS_DOMAIN_ID") or str(1 + os.getpid() % 100)
    return {
        "ROS_DOMAIN_ID": domain,
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
        "FASTRTPS_DEFAULT_PROFILES_FILE": str(FASTDDS_XML),
        "FASTDDS_DEFAULT_PROFILES_FILE": str(FASTDDS_XML),
        "ROS_LOG_DIR": str(log_dir),
        "RCUTILS_COLORIZED_OUTPUT": "0",
        "OMP_NUM_THREADS": "1",
        "OMP_WAIT_POLICY": "PASSIVE",
    }


def rclpy_error() -> str | None:
    """None when rclpy and the message packages import and load here, else why not."""
    try:
        import rclpy  # noqa: F401
        from stereo_msgs.msg import DisparityImage  # noqa: F401
    except ImportError as exc:
        return f"rclpy is not usable here ({exc}); install it with pip install 'cfnet-service[ros]'"
    return None


#: Variables that would widen discovery or change the middleware: removed for the test run.
UNSET = ("ROS_LOCALHOST_ONLY", "ROS_DISCOVERY_SERVER", "ROS_STATIC_PEERS", "RMW_FASTRTPS_USE_QOS_FROM_XML")


def wait_for(predicate: Callable[[], Any], timeout: float, what: str | Callable[[], str], poll: float = 0.05) -> Any:
    """The first truthy ``predicate()`` within ``timeout`` seconds, else AssertionError(what)."""
    end = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= end:
            raise AssertionError(f"after {timeout:.0f} s: {what() if callable(what) else what}")
        time.sleep(poll)


# ----------------------------------------------------------------------------- messages


def stamp(ns: int) -> Any:
    from builtin_interfaces.msg import Time

    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def header(stamp_ns: int, frame_id: str = "stereo_left_optical") -> Any:
    from std_msgs.msg import Header

    return Header(stamp=stamp(stamp_ns), frame_id=frame_id)


def image_message(pixels: np.ndarray, encoding: str, stamp_ns: int, *, bigendian: bool = False) -> Any:
    """A ``sensor_msgs/Image`` of an array as it is (uint8 (H, W, C) / (H, W), or uint16 (H, W))."""
    from sensor_msgs.msg import Image

    data = np.ascontiguousarray(pixels)
    if data.dtype == np.uint16:
        data = data.astype(">u2" if bigendian else "<u2")
    height, width = data.shape[:2]
    step = data.nbytes // height
    return Image(
        header=header(stamp_ns), height=height, width=width, encoding=encoding,
        is_bigendian=int(bigendian), step=step, data=data.tobytes(),
    )  # fmt: skip


def compressed_message(encoded: bytes, fmt: str, stamp_ns: int) -> Any:
    from sensor_msgs.msg import CompressedImage

    return CompressedImage(header=header(stamp_ns), format=fmt, data=encoded)


def camera_infos(
    stamp_ns: int,
    size: tuple[int, int],
    fx: float,
    cx: float,
    cy: float,
    baseline_m: float,
    cx_right: float | None = None,
) -> tuple[Any, Any]:
    """Left and right ``sensor_msgs/CameraInfo`` of a rectified pair (``size`` = (H, W))."""
    from sensor_msgs.msg import CameraInfo

    height, width = size
    right_cx = cx if cx_right is None else cx_right
    out = []
    for c, tx in ((cx, 0.0), (right_cx, -fx * baseline_m)):
        info = CameraInfo(header=header(stamp_ns), height=height, width=width, distortion_model="plumb_bob")
        info.k = [fx, 0.0, c, 0.0, fx, cy, 0.0, 0.0, 1.0]
        info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        info.p = [fx, 0.0, c, tx, 0.0, fx, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        out.append(info)
    return out[0], out[1]


def float_map(image_msg: Any) -> np.ndarray:
    """float32 (H, W) of a 32FC1 Image."""
    assert image_msg.encoding == "32FC1" and image_msg.step == 4 * image_msg.width
    dtype = ">f4" if image_msg.is_bigendian else "<f4"
    return np.frombuffer(bytes(image_msg.data), dtype=dtype).reshape(image_msg.height, image_msg.width)


def disparity_of(network: np.ndarray, doffs: float = 0.0, focal_baseline: float | None = None) -> np.ndarray:
    """The DisparityImage the node publishes for the network's map (px): minus ``doffs``
    (cx_l - cx_r), the pixels that are no measurement (d <= 0 before or after the shift, or, with
    ``f·T`` known, a depth that overflows float32) set to min_disparity - 1."""
    shifted = network if doffs == 0 else (network - np.float32(doffs)).astype(np.float32)
    measured = (network > 0) & (shifted > 0)
    if focal_baseline is not None:
        with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
            measured &= np.isfinite(np.float32(focal_baseline) / shifted)
    return np.where(measured, shifted, np.float32(-doffs - 1.0))


def stamp_of(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


# ----------------------------------------------------------------------------- the test's own node


class Harness:
    """One rclpy node in the test process, spun in a thread: camera publishers and recorders of
    the node's outputs per namespace (:class:`Camera`), and the latest status of every node on
    ``/diagnostics``."""

    def __init__(self) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(f"cfnet_test_harness_{os.getpid()}", context=self.context)
        self.lock = threading.Lock()
        self.statuses: dict[str, dict[str, str]] = {}
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 50)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, name="ros-harness", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        with contextlib.suppress(ExternalShutdownException):
            self.executor.spin()

    def _on_diagnostics(self, msg: Any) -> None:
        with self.lock:
            for status in msg.status:
                values = {kv.key: kv.value for kv in status.values}
                values["_level"] = str(status.level[0] if isinstance(status.level, bytes) else status.level)
                values["_message"] = status.message
                values["_stamp_ns"] = str(stamp_of(msg))
                self.statuses[status.name] = values

    def status(self, node_name: str) -> dict[str, str]:
        """The latest diagnostics of the node whose fully qualified name is ``node_name``."""
        with self.lock:
            return dict(self.statuses.get(node_name + STATUS_SUFFIX, {}))

    def camera(self, namespace: str, transport: str = "raw", outputs: Sequence[str] = OUTPUTS,
               image_topics: Mapping[str, str] | None = None) -> Camera:  # fmt: skip
        return Camera(self, namespace, transport, outputs, image_topics)

    def call(self, srv_type: Any, name: str, request: Any, timeout: float = 60.0) -> Any:
        """The response of service ``name`` (a node's parameter or lifecycle service)."""
        client = self.node.create_client(srv_type, name)
        try:
            wait_for(lambda: client.service_is_ready(), timeout, f"no service {name}")
            future = client.call_async(request)
            done = threading.Event()
            future.add_done_callback(lambda _: done.set())
            assert done.wait(timeout), f"{name}: no response in {timeout:.0f} s"
            return future.result()
        finally:
            self.node.destroy_client(client)

    def set_parameters(self, fqn: str, **values: Any) -> list[Any]:
        """``ros2 param set``: the SetParametersResult of each value, in order."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        messages = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        request = SetParameters.Request(parameters=messages)
        return list(self.call(SetParameters, f"{fqn}/set_parameters", request).results)

    def get_parameters(self, fqn: str, *names: str) -> dict[str, Any]:
        """``ros2 param get``: the values of ``names``."""
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        response = self.call(GetParameters, f"{fqn}/get_parameters", GetParameters.Request(names=list(names)))
        return {n: parameter_value_to_python(v) for n, v in zip(names, response.values, strict=True)}

    def list_parameters(self, fqn: str) -> list[str]:
        from rcl_interfaces.srv import ListParameters

        return sorted(self.call(ListParameters, f"{fqn}/list_parameters", ListParameters.Request()).result.names)

    def lifecycle_state(self, fqn: str) -> str:
        """``ros2 lifecycle get``: the node's state label (unconfigured, inactive, active, finalized)."""
        from lifecycle_msgs.srv import GetState

        return str(self.call(GetState, f"{fqn}/get_state", GetState.Request()).current_state.label)

    def change_state(self, fqn: str, transition: str) -> bool:
        """``ros2 lifecycle set``: whether ``transition`` (configure, activate, deactivate, cleanup,
        shutdown) succeeded."""
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState

        if transition == "shutdown":
            ids = {"unconfigured": Transition.TRANSITION_UNCONFIGURED_SHUTDOWN,
                   "inactive": Transition.TRANSITION_INACTIVE_SHUTDOWN,
                   "active": Transition.TRANSITION_ACTIVE_SHUTDOWN}  # fmt: skip
            transition_id = ids[self.lifecycle_state(fqn)]
        else:
            transition_id = getattr(Transition, f"TRANSITION_{transition.upper()}")
        request = ChangeState.Request(transition=Transition(id=transition_id))
        return bool(self.call(ChangeState, f"{fqn}/change_state", request).success)

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=5)
        self.node.destroy_node()
        self.context.try_shutdown()
        self._thread.join(timeout=10)


class Camera:
    """A stereo camera's topics (what a driver publishes: ``<namespace>/left/image_rect`` and
    ``left/camera_info`` beside it, or the image topics of ``image_topics``) and recorders of
    the node's outputs in ``namespace``, keyed by the header stamp (ns)."""

    def __init__(self, harness: Harness, namespace: str, transport: str, outputs: Sequence[str],
                 image_topics: Mapping[str, str] | None = None) -> None:  # fmt: skip
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image

        from cfnet_recordings.topics import camera_info_topic

        self.harness, self.namespace = harness, namespace.rstrip("/")
        node = harness.node
        suffix, image_type = ("/compressed", CompressedImage) if transport == "compressed" else ("", Image)
        topics = image_topics or {s: f"{self.namespace}/{s}/image_rect" for s in ("left", "right")}
        # Reliable publishers, as many drivers' (a best-effort reader still matches them).
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        sides = ("left", "right")
        self.images = {s: node.create_publisher(image_type, f"{topics[s]}{suffix}", qos) for s in sides}
        self.infos = {s: node.create_publisher(CameraInfo, camera_info_topic(topics[s]), qos) for s in sides}
        self.received: dict[str, dict[int, Any]] = {}
        #: when each output arrived (time.perf_counter of the recorder's callback), by stamp
        self.arrived: dict[str, dict[int, float]] = {}
        self.recorders: dict[str, Any] = {}
        self._arrival = threading.Condition(harness.lock)
        #: depth_status messages (record_status): (arrival, level, cause, message)
        self.statuses: list[tuple[float, int, str, str]] = []
        self._status_seen = 0
        for name in outputs:
            self.record(name)

    @property
    def subscriptions(self) -> list[Any]:
        return list(self.recorders.values())

    def record(self, name: str, qos: Any = None) -> None:
        """Subscribe to output ``name`` (reliable, depth 50, unless ``qos``) and keep what comes."""
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image, PointCloud2
        from stereo_msgs.msg import DisparityImage

        types = {"disparity": DisparityImage, "uncertainty": Image, "depth": Image, "depth/camera_info": CameraInfo,
                 "depth_uncertainty": Image, "points2": PointCloud2}  # fmt: skip
        with self.harness.lock:
            self.received.setdefault(name, {})
            self.arrived.setdefault(name, {})
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE) if qos is None else qos
        self.recorders[name] = self.harness.node.create_subscription(
            types[name], f"{self.namespace}/{name}", self._recorder(name), qos
        )

    def record_status(self) -> None:
        """Subscribe to the node's latched ``depth_status`` (transient local: the current one at once)."""
        from diagnostic_msgs.msg import DiagnosticStatus
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)

        def record(msg: Any) -> None:
            values = {kv.key: kv.value for kv in msg.values}
            with self._arrival:
                self.statuses.append((time.perf_counter(), int(msg.level[0]), values.get("cause", ""), msg.message))
                self._arrival.notify_all()

        self.recorders["depth_status"] = self.harness.node.create_subscription(
            DiagnosticStatus, f"{self.namespace}/depth_status", record, qos
        )

    def wait_status(self, cause: str, timeout: float = 60.0) -> tuple[float, int, str, str]:
        """The first depth_status of ``cause`` (after those already taken): (arrival, level, cause, message)."""
        with self._arrival:
            if self._arrival.wait_for(lambda: any(s[2] == cause for s in self.statuses[self._status_seen :]), timeout):
                for i in range(self._status_seen, len(self.statuses)):
                    if self.statuses[i][2] == cause:
                        self._status_seen = i + 1
                        return self.statuses[i]
        raise AssertionError(f"after {timeout:.0f} s: no depth_status {cause!r}; got {self.statuses}")

    def stop_recording(self, name: str) -> None:
        self.harness.node.destroy_subscription(self.recorders.pop(name))

    def _recorder(self, name: str) -> Callable[[Any], None]:
        def record(msg: Any) -> None:
            now = time.perf_counter()  # the arrival itself, not when a waiting test looks
            with self._arrival:
                self.received[name][stamp_of(msg)] = msg
                self.arrived[name].setdefault(stamp_of(msg), now)
                self._arrival.notify_all()

        return record

    def publish(self, side: str, image: Any = None, info: Any = None) -> None:
        if info is not None:
            self.infos[side].publish(info)
        if image is not None:
            self.images[side].publish(image)

    def publish_pair(
        self, left: Any, right: Any, infos: tuple[Any, Any] | None = None, infos_first: bool = True
    ) -> None:
        """Both images (and their camera_infos, before or after the images)."""
        if infos is not None and infos_first:
            self.publish("left", info=infos[0])
            self.publish("right", info=infos[1])
        self.publish("left", image=left)
        self.publish("right", image=right)
        if infos is not None and not infos_first:
            self.publish("left", info=infos[0])
            self.publish("right", info=infos[1])

    def got(self, name: str, stamp_ns: int) -> Any:
        with self.harness.lock:
            return self.received[name].get(stamp_ns)

    def wait(self, name: str, stamp_ns: int, timeout: float = 120.0) -> Any:
        """Output ``name`` stamped ``stamp_ns``, as soon as it arrives (woken by the recorder)."""
        with self._arrival:
            if self._arrival.wait_for(lambda: stamp_ns in self.received[name], timeout):
                return self.received[name][stamp_ns]
        raise AssertionError(f"after {timeout:.0f} s: no {self.namespace}/{name} stamped {stamp_ns}")

    def arrival(self, name: str, stamp_ns: int) -> float:
        """When output ``name`` stamped ``stamp_ns`` arrived (time.perf_counter, this process)."""
        with self.harness.lock:
            return self.arrived[name][stamp_ns]

    def stamps(self, name: str) -> list[int]:
        with self.harness.lock:
            return sorted(self.received[name])

    def matched(self) -> bool:
        """Whether this side sees the node: its inputs read by it, its outputs published to us."""
        return self.inputs_read() and all(s.get_publisher_count() > 0 for s in self.subscriptions)

    def inputs_read(self) -> bool:
        """Whether the node subscribes to all four camera topics."""
        return all(p.get_subscription_count() > 0 for p in (*self.images.values(), *self.infos.values()))

    def inputs_unread(self) -> bool:
        """Whether nothing subscribes to any of the camera topics."""
        return all(p.get_subscription_count() == 0 for p in (*self.images.values(), *self.infos.values()))


# ----------------------------------------------------------------------------- the node under test


class NodeProcess:
    """``python -m service.ros2`` (of ``repo``) in ``namespace`` with ``parameters``, ``remaps``
    and ``extra`` arguments; stopped with SIGINT."""

    def __init__(self, namespace: str, parameters: Mapping[str, Any], env: Mapping[str, str], log: Path,
                 name: str = "cfnet_stereo", remaps: Mapping[str, str] | None = None,
                 extra: Sequence[str] = (), repo: Path = NODE_REPO) -> None:  # fmt: skip
        self.namespace, self.name = namespace.rstrip("/"), name
        self.fqn = f"{self.namespace}/{name}"
        args = [
            sys.executable,
            "-m",
            "service.ros2",
            "--ros-args",
            "-r",
            f"__ns:={self.namespace}",
            "-r",
            f"__node:={name}",
        ]
        for source, target in (remaps or {}).items():
            args += ["-r", f"{source}:={target}"]
        args += list(extra)  # e.g. --params-file FILE, before the -p overrides that win over it
        for key, value in parameters.items():
            text = str(value).lower() if isinstance(value, bool) else str(value)
            args += ["-p", f"{key}:={text}"]
        self.log_path = log
        self._log = open(log, "wb")  # noqa: SIM115 - closed in stop()
        child_env = {k: v for k, v in os.environ.items() if k not in UNSET}
        child_env.update(env)
        child_env["PYTHONPATH"] = str(repo)  # another checkout's node: a before/after on one machine
        self.proc = subprocess.Popen(args, cwd=repo, env=child_env, stdout=self._log, stderr=subprocess.STDOUT)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def rss_bytes(self) -> int:
        with open(f"/proc/{self.proc.pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
        return 0


def counts(status: Mapping[str, str], *names: str) -> dict[str, int]:
    return {n: int(status.get(n, "0")) for n in names}


# ----------------------------------------------------------------------------- a restartable target


class TcpProxy:
    """127.0.0.1 on a port the OS picked, forwarding each connection to ``127.0.0.1:upstream``.

    A restarted service gets a new port (it binds port 0 itself); the node keeps its target,
    this proxy's. With no upstream, or a dead one, a connection is accepted and closed at once
    (what a client sees of a stopped server). Changing the upstream closes live connections."""

    def __init__(self) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = int(self.sock.getsockname()[1])
        self.upstream: int | None = None
        self._lock = threading.Lock()
        self._conns: list[socket.socket] = []
        self._flowing = threading.Event()
        self._flowing.set()
        self._thread = threading.Thread(target=self._accept, name="tcp-proxy", daemon=True)
        self._thread.start()

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def hold(self, held: bool) -> None:
        """Stop forwarding (the connections stay open, nothing passes: a service that accepts and
        never answers), or forward again what waited."""
        if held:
            self._flowing.clear()
        else:
            self._flowing.set()

    def set_upstream(self, port: int | None) -> None:
        with self._lock:
            self.upstream = port
            conns, self._conns = self._conns, []
        for c in conns:
            _close(c)

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.sock.accept()
            except OSError:
                return
            with self._lock:
                upstream = self.upstream
            try:
                if upstream is None:
                    raise OSError("no upstream")
                server = socket.create_connection(("127.0.0.1", upstream), timeout=10)
                server.settimeout(None)
            except OSError:
                _close(client)
                continue
            with self._lock:
                self._conns += [client, server]
            for a, b in ((client, server), (server, client)):
                threading.Thread(target=_pump, args=(a, b, self._flowing), daemon=True).start()

    def close(self) -> None:
        _close(self.sock)  # shutdown() wakes the thread blocked in accept(); close() alone does not
        self.set_upstream(None)
        self._thread.join(timeout=10)


def _pump(src: socket.socket, dst: socket.socket, flowing: threading.Event) -> None:
    try:
        while data := src.recv(1 << 16):
            flowing.wait()
            dst.sendall(data)
    except OSError:
        pass
    finally:
        for s in (src, dst):
            _close(s)


def _close(s: socket.socket) -> None:
    with contextlib.suppress(OSError):
        s.shutdown(socket.SHUT_RDWR)
    s.close()


def first(items: Iterable[Any]) -> Any:
    return next(iter(items))
