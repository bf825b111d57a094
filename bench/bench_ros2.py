"""What the ROS 2 node adds per frame, against a service that answers at once.

    python bench/bench_ros2.py [--frames 100] [--repeat 3] [--height 480 --width 640] [--json out.json]
    python bench/bench_ros2.py --before /tmp/main-checkout    # the same scenarios, that node's and this one's

A stand-in service (this script with ``--fake-service``, its own process) answers every
StreamPredict frame at once with precomputed 640×480 maps, so the service's own time is ~0. The
node runs as ``python -m service.ros2`` (its own process), and this process plays a stereo
camera (rgb8 images + camera_info, lock-step: the next pair after the last output arrived) and
subscribes to the outputs. Per frame it reports:

* the node process's CPU time (every thread), and where it goes, from ``/proc/<pid>/task`` and
  the node's own CPU counters in ``/diagnostics`` (``cpu_*_s``):

  - **node**: the node's own Python and numpy: the executor's callbacks (convert the images,
    pair, hand over) and making the outputs (adjusted disparity, depth, cloud, messages);
  - **rclpy/DDS**: rclpy's executor and its taking of the inputs (the executor thread minus the
    callbacks), ``Publisher.publish`` (rclpy's C conversion, Fast DDS's serialisation and
    transport) and Fast DDS's own threads;
  - **gRPC**: the client's thread (requests, answers, protobuf, grpc.aio) and gRPC's threads;

* the node's stage wall times (p50 ms) and the round trip to the service;
* end-to-end latency: the left image published -> the last output received here, timed in the
  recorder's own callback (the moment the subscriber has it; a waiting loop would add its own
  polling), and what the node adds over the service's round trip (end to end minus round trip);
* with a slow stand-in (``--slow-s``, 0.5 s), the executor's callbacks (p50/p90/max ms) while
  service calls are in flight: they never wait for the service.

Scenarios over Fast DDS shared memory (its default for local peers): disparity only, disparity +
uncertainty, all four outputs; and all four over UDP on loopback (the tests' profile). With
``--repeat N`` each runs N times and the table shows medians. Everything stays on 127.0.0.1
(discovery by unicast to 127.0.0.1, no multicast) in a domain of its own. ``--node-repo`` runs
another checkout's node instead; ``--before DIR`` runs every scenario with DIR's node and this
checkout's, alternating (a before/after comparison on the same machine, load and bench).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import statistics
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

#: The node's output configurations: (name, outputs subscribed).
CONFIGS = (
    ("disparity", ("disparity",)),
    ("disparity_uncertainty", ("disparity", "uncertainty")),
    ("all", ("disparity", "uncertainty", "depth", "points2")),
)
#: Threads of other libraries, by the name they give themselves (comm).
GRPC_THREADS = ("event_engine", "grpc_global_tim", "lifeguard", "resolver-execut", "default-execut")


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def thread_cpu(pid: int) -> dict[int, tuple[str, float]]:
    """CPU seconds of each thread of ``pid``: tid -> (name, seconds)."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            stat = (task / "stat").read_text()
        except OSError:  # the thread ended meanwhile
            continue
        comm = stat[stat.index("(") + 1 : stat.rindex(")")]
        fields = stat.rsplit(")", 1)[1].split()
        out[int(task.name)] = (comm, (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"))
    return out


def scenario(harness: Harness, env: dict[str, str], tmp: Path, name: str, target: str, outputs: tuple[str, ...],
             frames: int, height: int, width: int, repo: Path = REPO) -> dict[str, Any]:  # fmt: skip
    namespace = f"/bench/{name}"
    node = NodeProcess(namespace, {"target": target, "plaintext": True}, env, tmp / f"{name}.log", repo=repo)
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
        stamp_ns = 0
        for i in range(warmup + frames):
            if i == warmup:
                start = snapshot(harness, node, warmup)
            # The wall clock, as a camera driver stamps: the node's stamp_age is then the time from
            # the camera's stamp to the node's publishing, on this machine's one clock.
            stamp_ns = max(stamp_ns + 1, time.time_ns())
            infos = camera_infos(stamp_ns, (height, width), 500.0, width / 2, height / 2, 0.1)
            images = image_message(left, "rgb8", stamp_ns), image_message(right, "rgb8", stamp_ns)
            t0 = time.perf_counter()
            cam.publish_pair(*images, infos)
            for topic in outputs:
                cam.wait(topic, stamp_ns, timeout=60)
            if i >= warmup:  # when the last output reached the recorder's callback
                latencies.append(max(cam.arrival(topic, stamp_ns) for topic in outputs) - t0)
        end = snapshot(harness, node, warmup + frames)
        status = end["status"]
    finally:
        code = node.stop()
    assert code == 0, node.log()
    lat = np.asarray(latencies) * 1e3

    def per_frame(role: str) -> float:
        key = f"cpu_{role}_s"
        if key not in end["status"]:  # a node without this counter (--node-repo)
            return float("nan")
        return (float(end["status"][key]) - float(start["status"][key])) / frames * 1e3

    row: dict[str, Any] = {
        "scenario": name, "frames": frames, "node_cpu_ms": (end["process"] - start["process"]) / frames * 1e3,
        "end_to_end_p50_ms": float(np.percentile(lat, 50)), "end_to_end_p90_ms": float(np.percentile(lat, 90)),
    }  # fmt: skip
    for stage in ("convert", "outputs", "publish", "round_trip", "callback", "to_link", "to_publisher", "stamp_age"):
        # (a node without this timing, --before: NaN)
        row[f"{stage}_p50_ms"] = float(status.get(f"{stage}_p50_ms", "nan"))
    # what the node (and DDS on both sides) adds to the service's round trip
    row["node_added_p50_ms"] = row["end_to_end_p50_ms"] - row["round_trip_p50_ms"]
    row["callback_max_ms"] = float(status["callback_max_ms"])
    # CPU ms per frame by thread: the executor (main) thread, the node's two worker threads
    # (their own counters), Fast DDS's and gRPC's threads (by name), the rest.
    threads = {"executor_thread": 0.0, "python_threads": 0.0, "dds_threads": 0.0, "grpc_threads": 0.0, "other": 0.0}
    for tid, (comm, cpu) in end["threads"].items():
        used = (cpu - start["threads"].get(tid, (comm, 0.0))[1]) / frames * 1e3
        if tid == node.proc.pid:
            threads["executor_thread"] += used
        elif comm == "python":
            threads["python_threads"] += used
        elif comm.startswith("dds."):
            threads["dds_threads"] += used
        elif comm.startswith(GRPC_THREADS):
            threads["grpc_threads"] += used
        else:
            threads["other"] += used
    roles = {role: per_frame(role) for role in ("executor", "link", "publisher", "outputs", "publish")}
    # Other Python threads than the node's two: grpc.aio's poller.
    grpc_python = threads["python_threads"] - roles["link"] - roles["publisher"]
    row["cpu_ms"] = {
        "callbacks": roles["executor"], "executor_rest": threads["executor_thread"] - roles["executor"],
        "outputs": roles["outputs"], "publish": roles["publish"], "dds_threads": threads["dds_threads"],
        "grpc_client_thread": roles["link"], "grpc_threads": threads["grpc_threads"] + grpc_python,
        "other": threads["other"] + roles["publisher"] - roles["outputs"] - roles["publish"],
    }  # fmt: skip
    c = row["cpu_ms"]
    row["node_ms"] = c["callbacks"] + c["outputs"]
    row["rclpy_dds_ms"] = c["executor_rest"] + c["publish"] + c["dds_threads"]
    row["grpc_ms"] = c["grpc_client_thread"] + c["grpc_threads"]
    return row


def snapshot(harness: Harness, node: NodeProcess, frames_out: int) -> dict[str, Any]:
    """The node's diagnostics once they count ``frames_out``, and its CPU seconds then."""
    status = wait_for(
        lambda: (s := harness.status(node.fqn)).get("frames_out") == str(frames_out) and s, 60,
        lambda: f"frames_out != {frames_out}: {harness.status(node.fqn).get('frames_out')}",
    )  # fmt: skip
    return {"status": status, "process": cpu_seconds(node.proc.pid), "threads": thread_cpu(node.proc.pid)}


def median_row(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The median of each number over repeated runs of one scenario."""
    out: dict[str, Any] = {"scenario": rows[0]["scenario"], "runs": len(rows)}
    for key, value in rows[0].items():
        if isinstance(value, dict):
            out[key] = {k: statistics.median(r[key][k] for r in rows) for k in value}
        elif isinstance(value, int | float) and key != "frames":
            out[key] = statistics.median(r[key] for r in rows)
        elif key == "frames":
            out[key] = value
    return out


def slow_service(harness: Harness, env: dict[str, str], tmp: Path, target: str, delay_s: float,
                 label: str = "", repo: Path = REPO) -> dict[str, Any]:  # fmt: skip
    """Pairs at 10 Hz for 4 s against a service that takes ``delay_s``: executor callback times."""
    namespace = f"/bench/{label}slow"
    node = NodeProcess(namespace, {"target": target, "plaintext": True, "diagnostics_period": 0.5}, env,
                       tmp / f"{label}slow.log", repo=repo)  # fmt: skip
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
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--repeat", type=int, default=1, help="runs of each scenario; the table shows medians")
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--slow-s", type=float, default=0.5, help="the slow stand-in's answer time (0: skip)")
    p.add_argument("--no-udp", action="store_true", help="skip the UDP loopback scenario")
    p.add_argument("--node-repo", type=Path, help="run the node of this checkout (default: this one)")
    p.add_argument("--before", type=Path, help="also run each scenario with this checkout's node, alternating")
    p.add_argument("--json", type=Path)
    p.add_argument("--fake-service", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--delay-s", type=float, default=0.0, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.fake_service is not None:
        asyncio.run(fake_service(args.fake_service, args.delay_s, args.height, args.width))
        return 0
    nodes = {"": (args.node_repo or REPO).resolve()}
    if args.before is not None:
        nodes = {"before_": args.before.resolve(), "after_": nodes[""]}
    tmp = Path(tempfile.mkdtemp(prefix="bench-ros2-"))
    (tmp / "shm.xml").write_text(SHM_XML)
    load_before = os.getloadavg()
    runs: dict[str, list[dict[str, Any]]] = {}
    slow: dict[str, dict[str, Any]] = {}
    stand_in = StandIn(tmp, 0.0, args.height, args.width)
    slow_in = StandIn(tmp, args.slow_s, args.height, args.width) if args.slow_s > 0 else None
    profiles = [("shm", tmp / "shm.xml")] + ([] if args.no_udp else [("udp", FASTDDS_XML)])
    try:
        for profile, xml in profiles:
            env = ros_environment(tmp)
            env.update(FASTRTPS_DEFAULT_PROFILES_FILE=str(xml), FASTDDS_DEFAULT_PROFILES_FILE=str(xml))
            os.environ.update(env)
            harness = Harness()
            try:
                size = (args.frames, args.height, args.width)
                configs = CONFIGS if profile == "shm" else CONFIGS[-1:]
                for k in range(args.repeat):
                    for config, outputs in configs:
                        # before and after back to back (the same load), in turn first
                        order = list(nodes.items())
                        for label, repo in order[::-1] if k % 2 else order:
                            name = f"{label}{profile}_{config}"
                            row = scenario(harness, env, tmp, f"{name}_{k}", stand_in.target, outputs, *size, repo=repo)
                            runs.setdefault(name, []).append({**row, "scenario": name})
                if profile == "shm" and slow_in is not None:
                    for label, repo in nodes.items():
                        slow[label] = slow_service(harness, env, tmp, slow_in.target, args.slow_s, label, repo)
            finally:
                harness.close()
    finally:
        stand_in.stop()
        if slow_in is not None:
            slow_in.stop()
    load_after = os.getloadavg()
    rows = [median_row(r) for r in runs.values()]
    load = f"load average {load_before[0]:.1f} at start, {load_after[0]:.1f} at end"
    print(f"ROS 2 node per {args.width}x{args.height} frame ({args.frames} frames lock-step, median of {args.repeat} "
          f"run(s)), {cpu_name()}, {os.cpu_count()} cores, {load}, Python {platform.python_version()}")  # fmt: skip
    print("CPU ms per frame: node = callbacks + outputs (the node's Python and numpy); rclpy/DDS = executor and "
          "take + publish + DDS threads; gRPC = client thread + gRPC threads")  # fmt: skip
    cols = ["scenario", "node_cpu_ms", "node_ms", "rclpy_dds_ms", "grpc_ms", "round_trip_p50_ms",
            "end_to_end_p50_ms", "end_to_end_p90_ms", "node_added_p50_ms"]  # fmt: skip
    print(" | ".join(cols))
    for row in rows:
        print(" | ".join(row["scenario"] if c == "scenario" else f"{row[c]:.2f}" for c in cols))
    for row in rows:
        detail = ", ".join(f"{k} {v:.2f}" for k, v in row["cpu_ms"].items())
        print(f"{row['scenario']}: CPU ms per frame: {detail}; wall p50: convert {row['convert_p50_ms']:.2f}, "
              f"to link {row['to_link_p50_ms']:.2f}, to publisher {row['to_publisher_p50_ms']:.2f}, "
              f"outputs {row['outputs_p50_ms']:.2f}, publish {row['publish_p50_ms']:.2f}, "
              f"stamp age {row['stamp_age_p50_ms']:.2f}")  # fmt: skip
    for label, row in slow.items():
        print(f"{label}slow service ({row['service_s']} s a frame, 10 Hz camera): {row['frames_in']} in, "
              f"{row['frames_out']} out, {row['skipped']} skipped; executor callbacks p50 "
              f"{row['callback_p50_ms']:.2f} ms, p90 {row['callback_p90_ms']:.2f} ms, "
              f"max {row['callback_max_ms']:.2f} ms; round trip {row['round_trip_p50_ms']:.0f} ms")  # fmt: skip
    if args.json is not None:
        document = {"rows": rows, "runs": runs, "slow": slow, "cpu": cpu_name(), "load": [load_before, load_after],
                    "nodes": {k or "node": str(v) for k, v in nodes.items()}}  # fmt: skip
        args.json.write_text(json.dumps(document, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
