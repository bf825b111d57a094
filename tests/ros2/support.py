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
                self.statuses[status.name] = values

    def status(self, node_name: str) -> dict[str, str]:
        """The latest diagnostics of the node whose fully qualified name is ``node_name``."""
        with self.lock:
            return dict(self.statuses.get(node_name + STATUS_SUFFIX, {}))

    def camera(self, namespace: str, transport: str = "raw", outputs: Sequence[str] = OUTPUTS) -> Camera:
        return Camera(self, namespace, transport, outputs)

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=5)
        self.node.destroy_node()
        self.context.try_shutdown()
        self._thread.join(timeout=10)


class Camera:
    """A stereo camera's topics in ``namespace`` (what a driver publishes) and recorders of the
    node's outputs there, keyed by the header stamp (ns)."""

    def __init__(self, harness: Harness, namespace: str, transport: str, outputs: Sequence[str]) -> None:
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
        from stereo_msgs.msg import DisparityImage

        self.harness, self.namespace = harness, namespace.rstrip("/")
        node = harness.node
        suffix, image_type = ("/compressed", CompressedImage) if transport == "compressed" else ("", Image)
        # Reliable publishers, as many drivers' (a best-effort reader still matches them).
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.images = {
            s: node.create_publisher(image_type, f"{self.namespace}/{s}/image_rect{suffix}", qos)
            for s in ("left", "right")
        }
        self.infos = {
            s: node.create_publisher(CameraInfo, f"{self.namespace}/{s}/camera_info", qos) for s in ("left", "right")
        }
        types = {"disparity": DisparityImage, "uncertainty": Image, "depth": Image, "points2": PointCloud2}
        self.received: dict[str, dict[int, Any]] = {name: {} for name in outputs}
        self.subscriptions = []
        out_qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        for name in outputs:
            self.subscriptions.append(
                node.create_subscription(types[name], f"{self.namespace}/{name}", self._recorder(name), out_qos)
            )

    def _recorder(self, name: str) -> Callable[[Any], None]:
        def record(msg: Any) -> None:
            with self.harness.lock:
                self.received[name][stamp_of(msg)] = msg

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
        return wait_for(lambda: self.got(name, stamp_ns), timeout, f"no {self.namespace}/{name} stamped {stamp_ns}")

    def stamps(self, name: str) -> list[int]:
        with self.harness.lock:
            return sorted(self.received[name])

    def matched(self) -> bool:
        """Whether this side sees the node: its inputs read by it, its outputs published to us."""
        return all(p.get_subscription_count() > 0 for p in (*self.images.values(), *self.infos.values())) and all(
            s.get_publisher_count() > 0 for s in self.subscriptions
        )


# ----------------------------------------------------------------------------- the node under test


class NodeProcess:
    """``python -m service.ros2`` in ``namespace`` with ``parameters``; stopped with SIGINT."""

    def __init__(self, namespace: str, parameters: Mapping[str, Any], env: Mapping[str, str], log: Path,
                 name: str = "cfnet_stereo") -> None:  # fmt: skip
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
        for key, value in parameters.items():
            text = str(value).lower() if isinstance(value, bool) else str(value)
            args += ["-p", f"{key}:={text}"]
        self.log_path = log
        self._log = open(log, "wb")  # noqa: SIM115 - closed in stop()
        child_env = {k: v for k, v in os.environ.items() if k not in UNSET}
        child_env.update(env)
        child_env["PYTHONPATH"] = str(REPO)
        self.proc = subprocess.Popen(args, cwd=REPO, env=child_env, stdout=self._log, stderr=subprocess.STDOUT)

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
        self._thread = threading.Thread(target=self._accept, name="tcp-proxy", daemon=True)
        self._thread.start()

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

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
                threading.Thread(target=_pump, args=(a, b), daemon=True).start()

    def close(self) -> None:
        _close(self.sock)  # shutdown() wakes the thread blocked in accept(); close() alone does not
        self.set_upstream(None)
        self._thread.join(timeout=10)


def _pump(src: socket.socket, dst: socket.socket) -> None:
    try:
        while data := src.recv(1 << 16):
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
