"""What the ROS 2 node adds per frame, against a service that answers at once.

    python bench/bench_ros2.py [--frames 60] [--height 480 --width 640] [--json out.json]

A stand-in service (this script with ``--fake-service``, its own process) answers every
StreamPredict frame at once with precomputed 640×480 maps, so the service's own time is ~0. The
node runs as ``python -m service.ros2`` (its own process), and this process plays a stereo
camera (rgb8 images + camera_info, lock-step: the next pair after the last output arrived) and
subscribes to the outputs. Per frame it reports:

* the node's own stage timings from ``/diagnostics`` (p50/p90 ms): converting the two images,
  making the outputs (depth, cloud, messages), publishing them; and the round trip to the
  service (gRPC both ways plus the stand-in's parse and answer);
* the node process's CPU time per frame (every thread: executor, gRPC, DDS), from /proc;
* end-to-end latency: the left image published -> the last output received here;
* with a slow stand-in (``--slow-s``, 0.5 s), the executor's callbacks (p50/p90/max ms) while
  service calls are in flight: they never wait for the service.

Scenarios: all four outputs subscribed, or disparity + uncertainty only; Fast DDS over shared
memory (its default for local peers) or over UDP on loopback (the tests' profile). Everything
stays on 127.0.0.1 (discovery by unicast to 127.0.0.1, no multicast) in a domain of its own.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.ros2.support import (  # noqa: E402
    FASTDDS_XML,
    Harness,
    NodeProcess,
    camera_infos,
    image_message,
    ros_environment,
    wait_for,
)

SHM_XML = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm</transport_id><type>SHM</type>
      <!-- the default 512 KB segment holds no 640x480 image: large samples would be lost -->
      <segment_size>33554432</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>loopback_udp</transport_id><type>UDPv4</type>
      <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="bench_shm" is_default_profile="true">
    <rtps>
      <userTransports><transport_id>shm</transport_id><transport_id>loopback_udp</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <metatrafficUnicastLocatorList><locator><udpv4><address>127.0.0.1</address></udpv4></locator></metatrafficUnicastLocatorList>
        <initialPeersList><locator><udpv4><address>127.0.0.1</address></udpv4></locator></initialPeersList>
      </builtin>
    </rtps>
  </participant>
</profiles>
"""


# ----------------------------------------------------------------------------- the stand-in service


async def fake_service(port_file: Path, delay_s: float, height: int, width: int) -> None:
    """StreamPredict and GetModelInfo, answered at once (after ``delay_s``) with fixed maps."""
    import grpc

    from service.wire.messages import map_message
    from service.wire.stubs import SERVICE_NAME, pb

    rng = np.random.default_rng(0)
    disparity = map_message(rng.uniform(5, 60, (height, width)).astype(np.float32))
    uncertainty = map_message(rng.uniform(0, 3, (height, width)).astype(np.float32))

    async def stream(requests: Any, context: Any) -> Any:
        index = 0
        async for request in requests:
            if delay_s:
                await asyncio.sleep(delay_s)
            result = pb.FrameResult(frame_id=request.frame.frame_id, index=index, status=pb.FRAME_STATUS_OK)
            result.disparity.CopyFrom(disparity)
            result.uncertainty.CopyFrom(uncertainty)
            index += 1
            yield pb.StreamPredictResponse(result=result)

    async def info(request: Any, context: Any) -> Any:
        return pb.GetModelInfoResponse(max_disparity=64, weights_id="bench-stand-in", random_weights=True, ready=True)

    handlers = {
        "StreamPredict": grpc.stream_stream_rpc_method_handler(
            stream, request_deserializer=pb.StreamPredictRequest.FromString,
            response_serializer=pb.StreamPredictResponse.SerializeToString,
        ),
        "GetModelInfo": grpc.unary_unary_rpc_method_handler(
            info, request_deserializer=pb.GetModelInfoRequest.FromString,
            response_serializer=pb.GetModelInfoResponse.SerializeToString,
        ),
    }  # fmt: skip
    limit = 64 * 1024 * 1024
    server = grpc.aio.server(
        options=[("grpc.max_receive_message_length", limit), ("grpc.max_send_message_length", limit)]
    )
    server.add_generic_rpc_handlers([grpc.method_handlers_generic_handler(SERVICE_NAME, handlers)])
    port = server.add_insecure_port("127.0.0.1:0")
    await server.start()
    port_file.write_text(str(port))
    await server.wait_for_termination()


class StandIn:
    """The stand-in service as a subprocess of this script."""

    def __init__(self, tmp: Path, delay_s: float, height: int, width: int) -> None:
        self.port_file = tmp / f"stand-in-{delay_s}.port"
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--fake-service", str(self.port_file), "--delay-s", str(delay_s),
             "--height", str(height), "--width", str(width)],
            cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
        )  # fmt: skip
        wait_for(lambda: self.port_file.exists() and self.port_file.read_text(), 60, "stand-in service did not start")
        self.target = f"127.0.0.1:{self.port_file.read_text()}"

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=30)


# ----------------------------------------------------------------------------- one scenario


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def scenario(harness: Harness, env: dict[str, str], tmp: Path, name: str, target: str, outputs: tuple[str, ...],
             frames: int, height: int, width: int) -> dict[str, Any]:  # fmt: skip
    namespace = f"/bench/{name}"
    node = NodeProcess(namespace, {"target": target, "plaintext": True, "diagnostics_period": 0.5}, env,
                       tmp / f"{name}.log")  # fmt: skip
    cam = harness.camera(namespace, outputs=outputs)
    try:
        wait_for(lambda: cam.matched() and harness.status(node.fqn).get("connection") == "connected", 120,
                 lambda: f"{name}: node not ready\n{node.log()}")  # fmt: skip
        rng = np.random.default_rng(1)
        left = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
        right = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
        latencies = []
        warmup = 5
        start: dict[str, Any] = {}
        for i in range(warmup + frames):
            if i == warmup:
                start = snapshot(harness, node, warmup)
            stamp_ns = 1_700_000_000_000_000_000 + i * 100_000_000
            infos = camera_infos(stamp_ns, (height, width), 500.0, width / 2, height / 2, 0.1)
            images = image_message(left, "rgb8", stamp_ns), image_message(right, "rgb8", stamp_ns)
            t0 = time.perf_counter()
            cam.publish_pair(*images, infos)
            for topic in outputs:
                cam.wait(topic, stamp_ns, timeout=60)
            if i >= warmup:
                latencies.append(time.perf_counter() - t0)
        end = snapshot(harness, node, warmup + frames)
        status = end["status"]
    finally:
        code = node.stop()
    assert code == 0, node.log()
    lat = np.asarray(latencies) * 1e3
    cpu = (end["process"] - start["process"]) / frames

    def per_frame(role: str) -> float:
        return (float(end["status"][f"cpu_{role}_s"]) - float(start["status"][f"cpu_{role}_s"])) / frames * 1e3

    row = {
        "scenario": name, "frames": frames, "node_cpu_ms_per_frame": cpu * 1e3,
        "end_to_end_p50_ms": float(np.percentile(lat, 50)), "end_to_end_p90_ms": float(np.percentile(lat, 90)),
    }  # fmt: skip
    for stage in ("convert", "outputs", "publish", "round_trip", "callback"):
        row[f"{stage}_p50_ms"] = float(status[f"{stage}_p50_ms"])
        row[f"{stage}_p90_ms"] = float(status[f"{stage}_p90_ms"])
    row["callback_max_ms"] = float(status["callback_max_ms"])
    row["node_adds_p50_ms"] = row["convert_p50_ms"] + row["outputs_p50_ms"] + row["publish_p50_ms"]
    roles = {role: per_frame(role) for role in ("executor", "link", "publisher")}
    roles["other"] = row["node_cpu_ms_per_frame"] - sum(roles.values())  # gRPC core, DDS, the rest
    row["cpu_ms_per_frame_by_role"] = {k: round(v, 2) for k, v in roles.items()}
    return row


def snapshot(harness: Harness, node: NodeProcess, frames_out: int) -> dict[str, Any]:
    """The node's diagnostics once they count ``frames_out``, and its process CPU seconds then."""
    status = wait_for(
        lambda: (s := harness.status(node.fqn)).get("frames_out") == str(frames_out) and s, 60,
        lambda: f"frames_out != {frames_out}: {harness.status(node.fqn).get('frames_out')}",
    )  # fmt: skip
    return {"status": status, "process": cpu_seconds(node.proc.pid)}


def slow_service(harness: Harness, env: dict[str, str], tmp: Path, target: str, delay_s: float) -> dict[str, Any]:
    """Pairs at 10 Hz for 4 s against a service that takes ``delay_s``: executor callback times."""
    namespace = "/bench/slow"
    node = NodeProcess(namespace, {"target": target, "plaintext": True, "diagnostics_period": 0.5}, env,
                       tmp / "slow.log")  # fmt: skip
    cam = harness.camera(namespace, outputs=("disparity",))
    try:
        wait_for(lambda: cam.matched() and harness.status(node.fqn).get("connection") == "connected", 120,
                 lambda: f"slow: node not ready\n{node.log()}")  # fmt: skip
        rng = np.random.default_rng(2)
        left = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        for i in range(40):
            stamp_ns = 1_800_000_000_000_000_000 + i * 100_000_000
            cam.publish_pair(image_message(left, "rgb8", stamp_ns), image_message(left, "rgb8", stamp_ns))
            time.sleep(0.1)  # a 10 Hz camera
        wait_for(lambda: int(harness.status(node.fqn).get("frames_out", "0")) >= 2, 60, "no answer")
        time.sleep(1.0)
        status = harness.status(node.fqn)
    finally:
        code = node.stop()
    assert code == 0, node.log()
    return {
        "service_s": delay_s, "frames_in": int(status["frames_in"]), "frames_out": int(status["frames_out"]),
        "skipped": int(status["frames_skipped"]), "round_trip_p50_ms": float(status["round_trip_p50_ms"]),
        "callback_p50_ms": float(status["callback_p50_ms"]), "callback_p90_ms": float(status["callback_p90_ms"]),
        "callback_max_ms": float(status["callback_max_ms"]),
    }  # fmt: skip


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--slow-s", type=float, default=0.5, help="the slow stand-in's answer time (0: skip)")
    p.add_argument("--json", type=Path)
    p.add_argument("--fake-service", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--delay-s", type=float, default=0.0, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.fake_service is not None:
        asyncio.run(fake_service(args.fake_service, args.delay_s, args.height, args.width))
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="bench-ros2-"))
    (tmp / "shm.xml").write_text(SHM_XML)
    rows, slow = [], None
    stand_in = StandIn(tmp, 0.0, args.height, args.width)
    slow_in = StandIn(tmp, args.slow_s, args.height, args.width) if args.slow_s > 0 else None
    try:
        for profile, xml in (("shm", tmp / "shm.xml"), ("udp", FASTDDS_XML)):
            env = ros_environment(tmp)
            env.update(FASTRTPS_DEFAULT_PROFILES_FILE=str(xml), FASTDDS_DEFAULT_PROFILES_FILE=str(xml))
            os.environ.update(env)
            harness = Harness()
            try:
                size = (args.frames, args.height, args.width)
                every = ("disparity", "uncertainty", "depth", "points2")
                rows.append(scenario(harness, env, tmp, f"{profile}_all", stand_in.target, every, *size))
                if profile == "shm":
                    maps = ("disparity", "uncertainty")
                    rows.append(scenario(harness, env, tmp, "shm_disparity", stand_in.target, maps, *size))
                    if slow_in is not None:
                        slow = slow_service(harness, env, tmp, slow_in.target, args.slow_s)
            finally:
                harness.close()
    finally:
        stand_in.stop()
        if slow_in is not None:
            slow_in.stop()
    print(f"ROS 2 node overhead per {args.width}x{args.height} frame ({args.frames} frames each, lock-step), "
          f"{cpu_name()}, {os.cpu_count()} cores, Python {platform.python_version()}")  # fmt: skip
    cols = [
        "scenario", "convert_p50_ms", "outputs_p50_ms", "publish_p50_ms", "node_adds_p50_ms",
        "node_cpu_ms_per_frame", "round_trip_p50_ms", "end_to_end_p50_ms", "end_to_end_p90_ms", "callback_max_ms",
    ]  # fmt: skip
    print(" | ".join(cols))
    for row in rows:
        print(" | ".join(row["scenario"] if c == "scenario" else f"{row[c]:.2f}" for c in cols))
    for row in rows:
        print(f"{row['scenario']}: node CPU ms per frame by role: {row['cpu_ms_per_frame_by_role']}")
    if slow is not None:
        print(f"slow service ({slow['service_s']} s a frame, 10 Hz camera): {slow['frames_in']} in, "
              f"{slow['frames_out']} out, {slow['skipped']} skipped; executor callbacks p50 "
              f"{slow['callback_p50_ms']:.2f} ms, p90 {slow['callback_p90_ms']:.2f} ms, "
              f"max {slow['callback_max_ms']:.2f} ms; round trip {slow['round_trip_p50_ms']:.0f} ms")  # fmt: skip
    if args.json is not None:
        args.json.write_text(json.dumps({"rows": rows, "slow": slow, "cpu": cpu_name()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
