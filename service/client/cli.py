"""``python -m service.client``: send pairs (files, folders or a ROS 2 bag) to the service.

    export CFNET_CLIENT_CA=fleet-ca.crt CFNET_CLIENT_CERT=robot-001.crt CFNET_CLIENT_KEY=robot-001.key
    python -m service.client left.png right.png --grpc-target edge.example:443 --out out/  # mTLS, gRPC stream
    python -m service.client pairs/ --transport http --http-url https://edge.example --out out/
    python -m service.client left/ right/ --transport grpc-unary --concurrency 4 \\
        --grpc-target dns:///cfnet-headless.robots.svc.cluster.local:50051 --out out/
    python -m service.client pairs/ --insecure --grpc-target 127.0.0.1:50051 --out out/   # plaintext
    python -m service.client --bag run.mcap --left-topic /stereo/left/image_rect \\
        --right-topic /stereo/right/image_rect --left-info-topic /stereo/left/camera_info \\
        --right-info-topic /stereo/right/camera_info --output-bag run_depth/

gRPC speaks TLS unless --insecure is given; HTTP follows the URL (https:// TLS, http://
plaintext). --ca, --cert, --key and --server-name default to CFNET_CLIENT_CA,
CFNET_CLIENT_CERT, CFNET_CLIENT_KEY and CFNET_CLIENT_SERVER_NAME.

It writes ``NAME_disparity.png`` (KITTI uint16), ``NAME.npz`` and ``NAME_preview.png`` per
pair under ``--out``, prints one line per frame with its latency and a summary with the
latency percentiles and the throughput; exit status 1 when a frame failed, 2 when the run
could not start or the connection failed (a TLS error names its cause).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys
import time
from collections import deque
from collections.abc import AsyncIterator, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from service.client.files import FORMATS, find_pairs, write_outputs
from service.client.types import Frame, StereoClientError, StereoResult, StereoTlsError

logger = logging.getLogger("service.client")
TRANSPORTS = ("http", "grpc-unary", "grpc-stream")


@dataclass
class Item:
    """One pair to send, with what is needed to write its outputs."""

    name: str
    frame: Frame
    #: a bag's pair (cfnet_recordings.StereoPair), and the f (px) and T (m) its output bag gets
    bag_pair: Any = None
    focal_px: float | None = None
    baseline_m: float | None = None


@dataclass
class Summary:
    frames: int = 0
    ok: int = 0
    errors: int = 0
    skipped: int = 0
    latencies_s: list[float] = field(default_factory=list)
    batch_sizes: list[int] = field(default_factory=list)
    wall_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        lat = np.asarray(self.latencies_s) if self.latencies_s else np.zeros(1)
        return {
            "frames": self.frames,
            "ok": self.ok,
            "errors": self.errors,
            "skipped": self.skipped,
            "latency_p50_s": float(np.percentile(lat, 50)),
            "latency_p90_s": float(np.percentile(lat, 90)),
            "latency_p99_s": float(np.percentile(lat, 99)),
            "latency_max_s": float(lat.max()),
            "mean_batch_size": float(np.mean(self.batch_sizes)) if self.batch_sizes else 0.0,
            "wall_s": self.wall_s,
            "throughput_fps": self.ok / self.wall_s if self.wall_s > 0 else 0.0,
        }


def _out(line: str) -> None:
    tqdm.write(line, file=sys.stdout)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m service.client", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("inputs", nargs="*", type=Path, help="LEFT RIGHT files, LEFT_DIR RIGHT_DIR, or one folder of pairs")
    p.add_argument("--transport", choices=TRANSPORTS, default="grpc-stream", help="default: %(default)s")
    p.add_argument("--http-url", default="http://127.0.0.1:8080", help="http:// or https://, default: %(default)s")
    p.add_argument(
        "--grpc-target",
        default="127.0.0.1:50051",
        help="host:port, dns:///name:port or ipv4:a:p,b:p (round robin over them), default: %(default)s",
    )
    p.add_argument("--insecure", action="store_true", help="gRPC without TLS (a plaintext server)")
    p.add_argument("--ca", type=Path, help="CA bundle of the server certificate (env CFNET_CLIENT_CA)")
    p.add_argument("--cert", type=Path, help="client certificate for mutual TLS (env CFNET_CLIENT_CERT)")
    p.add_argument("--key", type=Path, help="its private key (env CFNET_CLIENT_KEY)")
    p.add_argument(
        "--server-name", help="name to check in the server certificate, e.g. when the target is an IP address "
        "(env CFNET_CLIENT_SERVER_NAME)",
    )  # fmt: skip
    p.add_argument("--out", type=Path, help="folder for the per-pair files")
    p.add_argument("--formats", default=",".join(FORMATS), help="comma-separated subset of kitti,npz,preview")
    p.add_argument("--focal-px", type=float, help="focal length in px (adds depth, with --baseline-m)")
    p.add_argument("--baseline-m", type=float, help="baseline in metres")
    p.add_argument("--max-uncertainty", type=float, help="adds the validity mask")
    p.add_argument("--timeout-s", type=float, help="per-frame deadline")
    p.add_argument("--concurrency", type=int, default=1, help="requests in flight (http, grpc-unary)")
    p.add_argument("--skip-stale", action="store_true", help="grpc-stream: let the server skip stale frames")
    p.add_argument(
        "--retries", type=int, default=3, help="gRPC attempts of a unary call on UNAVAILABLE (1-5, default 3)"
    )
    p.add_argument("--bag", type=Path, help="a rosbag2 (SQLite or MCAP) to read the pairs from")
    p.add_argument("--left-topic", help="left sensor_msgs/Image or CompressedImage topic")
    p.add_argument("--right-topic", help="right image topic")
    p.add_argument("--left-info-topic", help="left CameraInfo (with --right-info-topic: the camera from their P)")
    p.add_argument("--right-info-topic", help="right CameraInfo")
    p.add_argument(
        "--max-dt-ms", type=float, default=5.0,
        help="largest stamp difference of a left/right pair, and of an image and its CameraInfo (default 5)",
    )  # fmt: skip
    p.add_argument(
        "--info-wait-s", type=float, default=2.0,
        help="how long (in bag stamps) a pair waits for its CameraInfo (default 2)",
    )  # fmt: skip
    p.add_argument("--output-bag", type=Path, help="new bag with the DisparityImage and uncertainty topics")
    p.add_argument("--output-storage", choices=("mcap", "sqlite3"), default="mcap")
    p.add_argument("--output-topic-prefix", default="/cfnet")
    p.add_argument("--summary-json", type=Path, help="also write the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no per-frame lines, no progress bar")
    args = p.parse_args(argv)
    if args.bag is None and not args.inputs:
        p.error("give input files or folders, or --bag")
    if args.bag is not None and not (args.left_topic and args.right_topic):
        p.error("--bag needs --left-topic and --right-topic")
    if args.output_bag is not None and args.bag is None:
        p.error("--output-bag needs --bag")
    if (args.left_info_topic is None) != (args.right_info_topic is None):
        p.error("--left-info-topic and --right-info-topic go together (the camera needs both P matrices)")
    args.formats = tuple(f for f in args.formats.split(",") if f)
    if not set(args.formats) <= set(FORMATS):
        p.error(f"--formats: choose from {','.join(FORMATS)}")
    if not 1 <= args.retries <= 5:
        p.error("--retries: 1 to 5 (gRPC caps a retry policy at 5 attempts)")
    return args


def _tls_args(args: argparse.Namespace) -> dict[str, Any]:
    return {"ca_file": args.ca, "cert_file": args.cert, "key_file": args.key, "server_name": args.server_name}


def grpc_client(args: argparse.Namespace, max_attempts: int | None = None) -> Any:
    """The asyncio gRPC client the flags describe (TLS unless --insecure)."""
    from service.client.grpc_client import AsyncStereoClient

    return AsyncStereoClient(
        args.grpc_target,
        plaintext=args.insecure,
        max_attempts=args.retries if max_attempts is None else max_attempts,
        **_tls_args(args),
    )


def http_client(args: argparse.Namespace) -> Any:
    """The asyncio HTTP client of --http-url (TLS for https://; TLS flags with http:// are refused)."""
    from service.client.http_client import AsyncHttpStereoClient

    return AsyncHttpStereoClient(args.http_url, **_tls_args(args))


def _frame(args: argparse.Namespace, left: Any, right: Any, name: str, focal: Any, baseline: Any) -> Frame:
    return Frame(
        left=left,
        right=right,
        frame_id=name,
        focal_px=focal,
        baseline_m=baseline,
        max_uncertainty=args.max_uncertainty,
        timeout_s=args.timeout_s,
        skip_stale=args.skip_stale,
    )


def _items(args: argparse.Namespace) -> tuple[Iterator[Item], int | None]:
    if args.bag is not None:
        from cfnet_recordings.bag import BAG_SYNC, read_stereo_pairs
        from cfnet_recordings.pairing import SyncConfig

        sync = SyncConfig(
            approximate=True, slop_s=args.max_dt_ms / 1e3, queue_size=BAG_SYNC.queue_size,
            camera_info_wait_s=args.info_wait_s,
        )  # fmt: skip
        with_infos = args.left_info_topic is not None
        pairs = read_stereo_pairs(
            args.bag, args.left_topic, args.right_topic, left_info_topic=args.left_info_topic,
            right_info_topic=args.right_info_topic, camera_info=with_infos, sync=sync,
        )  # fmt: skip
        if not with_infos and (args.focal_px is None or args.baseline_m is None):
            logger.warning(
                "no --left-info-topic/--right-info-topic (or --focal-px/--baseline-m): f and T are unknown, "
                "written as NaN in the output bag, and no depth is computed"
            )

        def from_bag() -> Iterator[Item]:
            for pair in pairs:
                # --focal-px / --baseline-m stand for the camera's f and T; the service gets both or none
                camera = pair.camera
                focal = args.focal_px if args.focal_px is not None else camera.fx if camera else None
                baseline = args.baseline_m if args.baseline_m is not None else camera.baseline_m if camera else None
                sent = (focal, baseline) if focal is not None and baseline is not None else (None, None)
                frame = _frame(args, pair.left.payload, pair.right.payload, pair.name, *sent)
                yield Item(pair.name, frame, pair, focal, baseline)

        return from_bag(), None
    files = find_pairs(list(args.inputs))

    def from_files() -> Iterator[Item]:
        for pf in files:
            frame = _frame(args, pf.left.read_bytes(), pf.right.read_bytes(), pf.name, args.focal_px, args.baseline_m)
            yield Item(pf.name, frame)

    return from_files(), len(files)


async def _aitems(items: Iterator[Item]) -> AsyncIterator[Item]:
    """The items, read in one dedicated thread (file and bag reads never block the loop; a
    SQLite bag must stay in the thread that opened it)."""
    done = object()
    loop = asyncio.get_running_loop()
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="cfnet-client-read") as reader:
        while True:
            item = await loop.run_in_executor(reader, next, items, done)
            if item is done:
                return
            assert isinstance(item, Item)
            yield item


async def _unary(args: argparse.Namespace, items: Iterator[Item]) -> AsyncIterator[tuple[Item, StereoResult, float]]:
    """Unary calls (HTTP or gRPC), ``--concurrency`` in flight, answered in input order."""
    client = http_client(args) if args.transport == "http" else grpc_client(args)

    async def one(item: Item) -> tuple[Item, StereoResult, float]:
        t0 = time.perf_counter()
        try:
            result = await client.predict(item.frame)
        except StereoTlsError:
            raise  # the same for every frame: stop with the cause
        except StereoClientError as exc:
            result = StereoResult(
                item.name, 0, "error", error_code=exc.code, error_reason=exc.reason, error_message=exc.message
            )
        return item, result, time.perf_counter() - t0

    window: deque[asyncio.Task[tuple[Item, StereoResult, float]]] = deque()
    try:
        async for item in _aitems(items):
            window.append(asyncio.create_task(one(item)))
            if len(window) >= max(1, args.concurrency):
                yield await window.popleft()
        while window:
            yield await window.popleft()
    finally:
        for task in window:
            task.cancel()
        await client.close()


async def _stream(args: argparse.Namespace, items: Iterator[Item]) -> AsyncIterator[tuple[Item, StereoResult, float]]:
    """One StreamPredict call; latency from sending a frame to receiving its answer.

    grpc.aio cancels a call whose request iterator raised, and reports a bare CancelledError:
    the reader's own error (a bag that cannot be read, a missing topic) is raised instead."""
    sent: deque[tuple[Item, float]] = deque()
    failed: list[Exception] = []

    async def frames() -> AsyncIterator[Frame]:
        try:
            async for item in _aitems(items):
                sent.append((item, time.perf_counter()))
                yield item.frame
        except Exception as exc:
            failed.append(exc)
            raise

    async with grpc_client(args) as client:
        try:
            async for result in client.stream_predict(frames()):
                item, t0 = sent.popleft()
                yield item, result, time.perf_counter() - t0
        except (asyncio.CancelledError, StereoClientError):
            if failed:
                raise failed[0] from None
            raise
        if failed:
            raise failed[0]


async def run(args: argparse.Namespace) -> Summary:
    items, total = _items(args)
    summary = Summary()
    bag_writer = None
    loop = asyncio.get_running_loop()
    bag_thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cfnet-client-bag")  # one thread per SQLite bag
    if args.output_bag is not None:
        from service.client.bag import DisparityBagWriter

        max_disparity = await _max_disparity(args)
        bag_writer = await loop.run_in_executor(
            bag_thread,
            DisparityBagWriter,
            args.output_bag,
            args.output_topic_prefix,
            args.output_storage,
            max_disparity,
        )
    progress = tqdm(total=total, unit="pair", disable=args.quiet or (total is not None and total <= 1), file=sys.stderr)
    source = _stream(args, items) if args.transport == "grpc-stream" else _unary(args, items)
    started = time.perf_counter()
    try:
        async for item, result, latency in source:
            summary.frames += 1
            if result.ok:
                summary.ok += 1
                summary.latencies_s.append(latency)
                summary.batch_sizes.append(result.metadata.batch_size)
                if args.out is not None:
                    await asyncio.to_thread(write_outputs, args.out, item.name, result, item.frame.left, args.formats)
                if bag_writer is not None:
                    await loop.run_in_executor(
                        bag_thread, bag_writer.write, item.bag_pair, result, item.focal_px, item.baseline_m
                    )
                line = f"{item.name}: ok {latency * 1e3:.1f} ms (batch {result.metadata.batch_size})"
            elif result.status == "skipped":
                summary.skipped += 1
                line = f"{item.name}: skipped ({result.skip_reason})"
            else:
                summary.errors += 1
                line = f"{item.name}: error {result.error_code} {result.error_reason}: {result.error_message}"
            if not args.quiet:
                _out(line)
            progress.update(1)
    finally:
        summary.wall_s = time.perf_counter() - started
        progress.close()
        if bag_writer is not None:
            await loop.run_in_executor(bag_thread, bag_writer.close)
        bag_thread.shutdown(wait=True)
    return summary


async def _max_disparity(args: argparse.Namespace) -> float:
    """The service's max_disparity (DisparityImage.max_disparity)."""
    if args.transport == "http":
        async with http_client(args) as http:
            return float((await http.model_info()).get("max_disparity") or 0)
    async with grpc_client(args) as client:
        return float((await client.model_info()).get("max_disparity") or 0)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        summary = asyncio.run(run(args))
    except (ValueError, OSError, StereoClientError) as exc:
        logger.error("%s", exc)
        return 2
    stats = summary.as_dict()
    _out(
        f"{stats['frames']} frame(s) over {args.transport}: {stats['ok']} ok, {stats['errors']} error(s), "
        f"{stats['skipped']} skipped; latency p50 {stats['latency_p50_s'] * 1e3:.1f} ms, "
        f"p90 {stats['latency_p90_s'] * 1e3:.1f} ms, p99 {stats['latency_p99_s'] * 1e3:.1f} ms; "
        f"throughput {stats['throughput_fps']:.2f} frames/s over {stats['wall_s']:.2f} s "
        f"(mean batch {stats['mean_batch_size']:.1f})"
    )
    if args.summary_json is not None:
        args.summary_json.write_text(json.dumps(stats, indent=2))
    return 1 if summary.errors else 0
