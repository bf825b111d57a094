"""Benchmark of the service against the bare predictor (random weights; CPU by default).

    python bench/bench_service.py [--height 256 --width 512 --max-disparity 256 ...]
    python bench/bench_service.py --device cuda:0 --precision bf16 --cuda-graphs --batches-per-worker 2 \
        --height 384 --width 1248 --json out.json        # on a GPU (bench/gpu_check.sh runs this)

1. The predictor in this process: forward time of one pair, and batched throughput.
2. ``python -m service`` as a subprocess: HTTP latency p50/p99 at concurrency 1, and
   throughput at concurrency 1, 4 and 16 (same pair size, npz responses).
3. The IPC cost per pair at 384x1248: the engine's real transport (shared memory + pipe)
   with a worker whose predictor returns at once, so only the transport is timed.

It prints one table (and with ``--json`` writes the numbers). On a small CPU the forward dominates
everything; keep the request counts small (``--requests``) to bound the run time. The predictor
baseline runs ``predict_batch``, the worker's own call (on CUDA: the staged runner). On CUDA every
batch size is run once, untimed, before the timed runs, so that warm-up and CUDA graph captures
(``--cuda-graphs``) stay out of the numbers.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import platform
import statistics
import sys
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from tests.service.helpers import ServiceProcess, metric, pair_files, random_pair  # noqa: E402

# ----------------------------------------------------------------------------- null predictor (IPC)


@dataclass
class _Zero:
    disparity: np.ndarray
    uncertainty: np.ndarray


class _Done:
    """A batch of zeros, ready at once (the worker's PendingBatch)."""

    def __init__(self, maps: list[_Zero]) -> None:
        self.maps = maps
        self.prep_s = 0.0
        self.forward_s: float | None = 0.0

    def ready(self) -> bool:
        return True

    def result(self) -> list[_Zero]:
        return self.maps


class NullPredictor:
    """Returns zeros at once: what is left of a batch's round trip is the transport.

    It is the worker's ``BatchPredictor`` (service/workers/process.py), so the engine and workers run
    unchanged around it.
    """

    weights_id = "null"
    random_weights = True
    max_disparity = 192
    activation: str | None = None
    precision = "fp32"
    precision_note: str | None = None
    lineage = None

    def __init__(self, device: str) -> None:
        self.device = device

    def predict_batch(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> list[_Zero]:
        return [_Zero(np.zeros(x.shape[:2], np.float32), np.zeros(x.shape[:2], np.float32)) for x in lefts]

    def submit(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> _Done:
        return _Done(self.predict_batch(lefts, rights))

    def device_info(self) -> None:
        return None

    def memory_stats(self) -> None:
        return None


def build_predictor(spec: Any) -> NullPredictor:
    return NullPredictor(spec.device)


async def _ipc_per_pair(height: int, width: int, batch: int, rounds: int) -> tuple[float, float]:
    """Median IPC seconds per pair, and the mean batch round trip, through the real engine."""
    from service.engine import Engine
    from service.metrics import Metrics
    from service.options import InferenceOptions
    from service.settings import Settings

    settings = Settings(
        allow_random_weights=True,
        max_batch_size=batch,
        max_wait_ms=50,
        queue_size=64,
        worker_threads=1,
        warmup_height=64,
        warmup_width=64,
    )
    engine = Engine(settings, Metrics(), predictor_module="bench.bench_service")
    await engine.start()
    try:
        while not engine.ready:
            await asyncio.sleep(0.02)
        pairs = [random_pair(height, width, seed=i) for i in range(batch)]
        per_pair: list[float] = []
        for _ in range(rounds):
            results = await asyncio.gather(
                *[engine.infer(lft, rgt, InferenceOptions(), time.monotonic() + 60) for lft, rgt in pairs]
            )
            per_pair.append(results[0].ipc_s / results[0].batch_size)
        return statistics.median(per_pair), statistics.mean(per_pair) * batch
    finally:
        await engine.shutdown(grace_s=5)


# ----------------------------------------------------------------------------- measurements


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def _cuda(args: argparse.Namespace) -> bool:
    return str(args.device).startswith("cuda")


def predictor_baseline(args: argparse.Namespace) -> dict[str, float]:
    from model.predictor import Predictor, PredictorConfig

    p = Predictor(
        PredictorConfig(
            max_disparity=args.max_disparity,
            allow_random_weights=True,
            seed=0,
            num_threads=args.threads,
            device=args.device,
            precision=args.precision,
            cuda_graphs=args.cuda_graphs,
        )
    )
    left, right = random_pair(args.height, args.width, seed=0)
    p.predict_batch([left], [right])  # warm-up (and, with --cuda-graphs, the capture)
    times = []
    for _ in range(args.forward_runs):
        t0 = time.perf_counter()
        p.predict_batch([left], [right])
        times.append(time.perf_counter() - t0)
    pairs = [random_pair(args.height, args.width, seed=i) for i in range(args.batch)]
    lefts, rights = [a for a, _ in pairs], [b for _, b in pairs]
    runs = 1
    if _cuda(args):
        p.predict_batch(lefts, rights)  # warm-up of the batch size
        runs = max(1, args.forward_runs // 2)
    batched = []
    for _ in range(runs):
        t0 = time.perf_counter()
        p.predict_batch(lefts, rights)
        batched.append(time.perf_counter() - t0)
    del p
    gc.collect()
    if _cuda(args):
        import torch

        torch.cuda.empty_cache()  # leave the GPU's memory to the service's worker
    return {"forward_s": statistics.median(times), "batched_pairs_per_s": args.batch / statistics.median(batched)}


def service_runs(args: argparse.Namespace, log_dir: Path) -> dict[str, Any]:
    extra = {"devices": args.device, "precision": args.precision, "cuda_graphs": str(args.cuda_graphs).lower()}
    server = ServiceProcess(
        log_dir / "bench_service.log",
        **extra,
        batches_per_worker=str(args.batches_per_worker),
        max_disparity=str(args.max_disparity),
        worker_threads=str(args.threads),
        max_batch_size=str(args.batch),
        max_wait_ms=str(args.max_wait_ms),
        queue_size="64",
        default_timeout_s="1800",
        max_timeout_s="1800",
        warmup_height=str(args.height),
        warmup_width=str(args.width),
        log_level="warning",
    )
    out: dict[str, Any] = {}
    try:
        server.wait_ready(timeout=900)
        files = [pair_files(*random_pair(args.height, args.width, seed=i)) for i in range(16)]

        def one(i: int) -> float:
            t0 = time.perf_counter()
            r = server.client.post("/disparity", files=files[i % len(files)], timeout=900)
            assert r.status_code == 200, r.text
            return time.perf_counter() - t0

        one(0)  # first request after warm-up
        if _cuda(args):  # every batch size once, untimed: cuDNN set-up and graph captures
            with ThreadPoolExecutor(16) as pool:
                list(pool.map(one, range(16)))
        latencies = [one(i) for i in range(args.requests)]
        out["c1_p50_s"] = _percentile(latencies, 50)
        out["c1_p99_s"] = _percentile(latencies, 99)
        out["c1_pairs_per_s"] = len(latencies) / sum(latencies)
        for concurrency in (4, 16):
            n = max(concurrency, args.requests) if concurrency == 4 else concurrency
            with ThreadPoolExecutor(concurrency) as pool:
                t0 = time.perf_counter()
                list(pool.map(one, range(n)))
                out[f"c{concurrency}_pairs_per_s"] = n / (time.perf_counter() - t0)
        if not args.no_grpc:
            out.update(grpc_runs(server, args, files))
        samples = server.metrics()
        pairs = metric(samples, "cfnet_batch_size_sum")
        out["ipc_per_pair_s"] = metric(samples, "cfnet_batch_ipc_seconds_sum") / max(pairs, 1)
        out["mean_batch"] = pairs / max(metric(samples, "cfnet_batch_size_count"), 1)
    finally:
        server.stop()
    return out


def grpc_runs(server: ServiceProcess, args: argparse.Namespace, files: list[dict[str, Any]]) -> dict[str, Any]:
    """gRPC unary and streaming on the same server: p50/p99 at concurrency 1, throughput at 1, 4, 16."""
    from service.client import Frame, StereoClient

    frames = [Frame(f["left"][1], f["right"][1], frame_id=str(i)) for i, f in enumerate(files)]
    out: dict[str, Any] = {}
    with StereoClient(server.grpc_target, plaintext=True) as client:

        def unary(i: int) -> float:
            t0 = time.perf_counter()
            assert client.predict(frames[i % len(frames)], timeout=900).ok
            return time.perf_counter() - t0

        def stream(n: int, offset: int = 0) -> list[float]:
            """One StreamPredict call in lock-step (next frame after the answer): per-frame latencies."""
            latencies: list[float] = []
            sent: list[float] = []
            ready = threading.Semaphore(1)

            def gen() -> Any:
                for i in range(n):
                    ready.acquire()
                    sent.append(time.perf_counter())
                    yield frames[(offset + i) % len(frames)]

            for result in client.stream_predict(gen(), timeout=900):
                assert result.ok, result.error_message
                latencies.append(time.perf_counter() - sent[len(latencies)])
                ready.release()
            return latencies

        unary(0)
        lat = [unary(i) for i in range(args.requests)]
        out.update(unary_p50_s=_percentile(lat, 50), unary_p99_s=_percentile(lat, 99), unary_c1=len(lat) / sum(lat))
        lat = stream(args.requests)
        out.update(stream_p50_s=_percentile(lat, 50), stream_p99_s=_percentile(lat, 99), stream_c1=len(lat) / sum(lat))
        for concurrency in (4, 16):
            n = max(concurrency, args.requests) if concurrency == 4 else concurrency
            with ThreadPoolExecutor(concurrency) as pool:
                t0 = time.perf_counter()
                list(pool.map(unary, range(n)))
                out[f"unary_c{concurrency}"] = n / (time.perf_counter() - t0)
            per_stream = max(1, n // concurrency)
            with ThreadPoolExecutor(concurrency) as pool:
                t0 = time.perf_counter()
                list(pool.map(stream, [per_stream] * concurrency, range(concurrency)))
                out[f"stream_c{concurrency}"] = per_stream * concurrency / (time.perf_counter() - t0)
    return out


def grpc_rows(svc: dict[str, Any], base: dict[str, float]) -> list[tuple[str, str, str]]:
    """Table rows of :func:`grpc_runs`, in the format of the HTTP rows."""
    forward, batched = base["forward_s"], base["batched_pairs_per_s"]
    rows = []
    for kind, label in (("unary", "gRPC unary"), ("stream", "gRPC stream")):
        for q in ("p50", "p99"):
            value = svc[f"{kind}_{q}_s"]
            over = f"{100 * (value / forward - 1):+.1f}% over forward"
            rows.append((f"{label} latency {q}, concurrency 1", f"{value:.3f} s", over))
        rows.append((f"{label} throughput, concurrency 1", f"{svc[f'{kind}_c1']:.3f} pairs/s",
                     f"{100 * svc[f'{kind}_c1'] * forward:.0f}% of 1/forward"))  # fmt: skip
        for c in (4, 16):
            unit = "streams" if kind == "stream" else "concurrency"
            rows.append((f"{label} throughput, {unit} {c}", f"{svc[f'{kind}_c{c}']:.3f} pairs/s",
                         f"{100 * svc[f'{kind}_c{c}'] / batched:.0f}% of batched"))  # fmt: skip
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--max-disparity", type=int, default=256)
    parser.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    parser.add_argument("--batch", type=int, default=4, help="max_batch_size of the service and the baseline")
    parser.add_argument("--max-wait-ms", type=float, default=10.0)
    parser.add_argument("--requests", type=int, default=5, help="requests at concurrency 1")
    parser.add_argument("--forward-runs", type=int, default=3)
    parser.add_argument("--ipc-height", type=int, default=384)
    parser.add_argument("--ipc-width", type=int, default=1248)
    parser.add_argument("--log-dir", type=Path, default=Path("/tmp"))
    parser.add_argument("--no-grpc", action="store_true", help="skip the gRPC unary and streaming rows")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N]: the predictor's and the worker's device")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "fp16", "auto"])
    parser.add_argument("--cuda-graphs", action="store_true", help="CUDA graphs in the predictor and the worker")
    parser.add_argument("--batches-per-worker", type=int, default=1, help="the service's CFNET_BATCHES_PER_WORKER")
    parser.add_argument("--json", type=Path, help="also write every number to this JSON file")
    args = parser.parse_args()

    t_start = time.perf_counter()
    ipc_pair_s, ipc_batch_s = asyncio.run(_ipc_per_pair(args.ipc_height, args.ipc_width, args.batch, rounds=10))
    print(f"IPC per pair at {args.ipc_height}x{args.ipc_width}: {1e3 * ipc_pair_s:.2f} ms", file=sys.stderr)
    base = predictor_baseline(args)
    print(f"predictor: {base}", file=sys.stderr)
    svc = service_runs(args, args.log_dir)
    print(f"service: {svc}", file=sys.stderr)
    forward = base["forward_s"]

    print(
        f"\nmachine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs "
        f"({len(os.sched_getaffinity(0))} usable), python {platform.python_version()}"
    )
    print(
        f"CFNet random weights, max_disparity {args.max_disparity}, {args.height}x{args.width}, "
        f"{args.threads} threads, max_batch_size {args.batch}, max_wait_ms {args.max_wait_ms}, "
        f"{args.device} {args.precision}{' CUDA graphs' if args.cuda_graphs else ''}, "
        f"batches_per_worker {args.batches_per_worker}\n"
    )
    rows = [
        ("predictor forward, 1 pair", f"{forward:.3f} s", ""),
        (
            "HTTP latency p50, concurrency 1",
            f"{svc['c1_p50_s']:.3f} s",
            f"{100 * (svc['c1_p50_s'] / forward - 1):+.1f}% over forward",
        ),
        (
            "HTTP latency p99, concurrency 1",
            f"{svc['c1_p99_s']:.3f} s",
            f"{100 * (svc['c1_p99_s'] / forward - 1):+.1f}% over forward",
        ),
        ("predictor batched throughput", f"{base['batched_pairs_per_s']:.3f} pairs/s", f"batch {args.batch}"),
        (
            "HTTP throughput, concurrency 1",
            f"{svc['c1_pairs_per_s']:.3f} pairs/s",
            f"{100 * svc['c1_pairs_per_s'] * forward:.0f}% of 1/forward",
        ),
        (
            "HTTP throughput, concurrency 4",
            f"{svc['c4_pairs_per_s']:.3f} pairs/s",
            f"{100 * svc['c4_pairs_per_s'] / base['batched_pairs_per_s']:.0f}% of batched",
        ),
        (
            "HTTP throughput, concurrency 16",
            f"{svc['c16_pairs_per_s']:.3f} pairs/s",
            f"{100 * svc['c16_pairs_per_s'] / base['batched_pairs_per_s']:.0f}% of batched",
        ),
        (
            f"IPC per pair, {args.height}x{args.width} (service metric)",
            f"{1e3 * svc['ipc_per_pair_s']:.2f} ms",
            f"{100 * svc['ipc_per_pair_s'] / forward:.3f}% of forward; mean batch {svc['mean_batch']:.1f}",
        ),
        (
            f"IPC per pair, {args.ipc_height}x{args.ipc_width} (null model)",
            f"{1e3 * ipc_pair_s:.2f} ms",
            f"batch of {args.batch}: {1e3 * ipc_batch_s:.1f} ms round trip",
        ),
    ]
    if not args.no_grpc:
        rows[-2:-2] = grpc_rows(svc, base)
    width = max(len(r[0]) for r in rows)
    print(f"| {'measure'.ljust(width)} | value | note |")
    print(f"|{'-' * (width + 2)}|---|---|")
    for name, value, note in rows:
        print(f"| {name.ljust(width)} | {value} | {note} |")
    print(f"\n(total benchmark time {time.perf_counter() - t_start:.0f} s)")
    if args.json is not None:
        settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
        record = {"settings": settings, "predictor": base, "service": svc, "ipc_null_model_per_pair_s": ipc_pair_s,
                  "ipc_null_model_batch_round_trip_s": ipc_batch_s, "rows": [list(r) for r in rows],
                  "total_s": time.perf_counter() - t_start}  # fmt: skip
        args.json.write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
