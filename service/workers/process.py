"""The worker process (the child): owns one predictor on one device and runs the batches it is sent.

The only module of ``service`` that imports ``model`` (an import-linter contract). The front-end
imports it only to name the process target, so it stays torch-free at module level:
:func:`worker_main` sets the OpenMP/MKL thread environment first and only then imports
:mod:`model.predictor` (or :mod:`model.backends`).

The pipe carries the typed messages of :mod:`service.workers.messages` (images and maps travel
in shared memory): :class:`Loaded`, :class:`Ready` or :class:`Fatal` once, then a
:class:`BatchDone` or :class:`BatchFailed` for every :class:`RunBatch`, until :class:`Stop`.

Every batch is started with the predictor's ``submit`` and answered once its results are taken.
A CPU predictor runs the batch at submission, so there the loop is the plain receive, run,
answer. A CUDA one (model.predictor on CUDA) returns before the forward ran: when the front-end
has handed over a second batch (``batches_per_worker`` ≥ 2) while the first computes, the worker
submits it at once, so its host copy, upload and normalisation run during the first batch's
forward, and the first batch's download, cropping and shared-memory write run during the
second's. At most :data:`MAX_IN_FLIGHT` batches are started and unfinished; results go back in
order.
"""

from __future__ import annotations

import importlib
import logging
import os
import signal
import sys
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any, Protocol

import numpy as np

from service.logs import configure_logging
from service.workers.messages import (
    BatchDone,
    BatchFailed,
    DeviceReport,
    Fatal,
    GpuDevice,
    GpuMemory,
    Loaded,
    LoadedModel,
    MemoryReport,
    Ready,
    RunBatch,
    Stop,
    WeightsLineage,
)
from service.workers.shm import BatchLayout, SlotAttacher, image_view, map_view
from service.workers.spec import DEFAULT_PREDICTOR, EXIT_FATAL, WorkerSpec, thread_environment

logger = logging.getLogger(__name__)

__all__ = ["DEFAULT_PREDICTOR", "EXIT_FATAL", "WorkerSpec", "build_predictor", "thread_environment", "worker_main"]
#: Batches started and not yet answered, at most: the one computing and the next one uploading
#: (a third would only wait for the device behind them).
MAX_IN_FLIGHT = 2
#: While a started batch computes and no other waits, how long to wait on the pipe before checking
#: the device again (the result is at most this late; a new batch is taken the moment it arrives).
_POLL_S = 0.0002


class PairPrediction(Protocol):
    """One pair's maps, float32 (H, W), px (model.maps.StereoMaps, or a test's fake)."""

    @property
    def disparity(self) -> np.ndarray: ...

    @property
    def uncertainty(self) -> np.ndarray: ...


class PendingBatch(Protocol):
    """A batch the predictor started (model.pipeline.PendingPredictions)."""

    #: host seconds the submission took; the forward's own seconds once :meth:`result` returned
    prep_s: float
    forward_s: float | None

    def ready(self) -> bool: ...

    def result(self) -> Sequence[PairPrediction]: ...


class BatchPredictor(Protocol):
    """What the worker needs of a predictor (model.pipeline.PairPipeline, or a test's fake)."""

    @property
    def weights_id(self) -> str: ...

    @property
    def random_weights(self) -> bool: ...

    @property
    def device(self) -> str: ...

    @property
    def max_disparity(self) -> int | None: ...

    @property
    def activation(self) -> str | None: ...

    @property
    def precision(self) -> str: ...

    @property
    def precision_note(self) -> str | None: ...

    @property
    def lineage(self) -> Mapping[str, Any] | None:
        """Adapted weights' ``cfnet.lineage`` entry (``model.adapt`` writes it); None for other weights."""
        ...

    def predict_batch(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> Sequence[PairPrediction]: ...

    def submit(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> PendingBatch: ...

    def device_info(self) -> DeviceReport | None: ...

    def memory_stats(self) -> MemoryReport | None: ...


def build_predictor(spec: WorkerSpec) -> BatchPredictor:
    """The predictor of ``spec`` (imports torch through ``model.predictor``)."""
    if spec.backend != "torch" and spec.predictor_module == DEFAULT_PREDICTOR:
        from model.backends import build_runtime_predictor

        runtime = build_runtime_predictor(spec.backend, spec.model_file, spec.num_threads, spec.precision, spec.device)
        if spec.max_disparity is not None and spec.max_disparity != runtime.max_disparity:
            raise ValueError(
                f"max_disparity {spec.max_disparity} is set, but {spec.model_file} was exported "
                f"for {runtime.max_disparity}"
            )
        return runtime
    module = importlib.import_module(spec.predictor_module)
    if spec.predictor_module != DEFAULT_PREDICTOR:
        predictor: BatchPredictor = module.build_predictor(spec)
        return predictor
    config = module.PredictorConfig(
        max_disparity=spec.max_disparity,
        activation=spec.activation,
        device=spec.device,
        precision=spec.precision,
        checkpoint=spec.checkpoint,
        allow_random_weights=spec.allow_random_weights,
        seed=spec.seed,
        num_threads=spec.num_threads,
        force_precision=spec.force_precision,
        cuda_graphs=spec.cuda_graphs,
    )
    real: BatchPredictor = module.Predictor(config)
    return real


def warmup_pair(shape: tuple[int, int], seed: int = 1234) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 256, size=(*shape, 3), dtype=np.uint8)
    return left, np.roll(left, -4, axis=1)


def _failed(batch_id: int, exc: Exception, submitting: bool) -> BatchFailed:
    """The answer of a batch that did not run: a ValueError at submission is the predictor refusing
    its input (model.pipeline.InputError is one), anything else a failure of the run."""
    if submitting and isinstance(exc, ValueError):
        logger.warning("batch %d refused by the predictor: %s", batch_id, exc)
        return BatchFailed(batch_id, "input", str(exc))
    logger.error("batch %d failed", batch_id, exc_info=exc)
    return BatchFailed(batch_id, "runtime", f"{type(exc).__name__}: {exc}")


@dataclass
class _Started:
    """A batch submitted to the predictor and not yet answered."""

    batch_id: int
    buf: memoryview
    layout: BatchLayout
    pending: PendingBatch
    io_s: float
    started: float
    overlapped: bool  # another batch was in flight when this one was submitted


def _start_batch(
    predictor: BatchPredictor, attacher: SlotAttacher, msg: RunBatch, overlapped: bool
) -> _Started | BatchFailed:
    """Submit a batch (the image views are copied at submission), or the answer of its failure."""
    try:
        attacher.forget(set(msg.live_slots))
        buf = attacher.get(msg.slot_name)
        t0 = time.perf_counter()
        lefts = [image_view(buf, p, "left") for p in msg.layout.pairs]
        rights = [image_view(buf, p, "right") for p in msg.layout.pairs]
        t1 = time.perf_counter()
        pending = predictor.submit(lefts, rights)
    except Exception as exc:
        return _failed(msg.batch_id, exc, submitting=True)
    return _Started(msg.batch_id, buf, msg.layout, pending, t1 - t0, t1, overlapped)


def _finish_batch(predictor: BatchPredictor, job: _Started) -> BatchDone | BatchFailed:
    """Wait for a started batch and write its maps into shared memory; its answer."""
    try:
        predictions = job.pending.result()
        t2 = time.perf_counter()
        if len(predictions) != len(job.layout.pairs):
            raise RuntimeError(f"predictor returned {len(predictions)} results for {len(job.layout.pairs)} pairs")
        for pair, prediction in zip(job.layout.pairs, predictions, strict=True):
            map_view(job.buf, pair, "disparity")[...] = prediction.disparity
            map_view(job.buf, pair, "uncertainty")[...] = prediction.uncertainty
        del predictions
        t3 = time.perf_counter()
    except Exception as exc:
        return _failed(job.batch_id, exc, submitting=False)
    # Alone, the batch's predict time is its wall time from submission. Overlapped, its wall time
    # includes waiting behind the other batch: count its own host work and device forward.
    wall = t2 - job.started
    own = job.pending.prep_s + (job.pending.forward_s if job.pending.forward_s is not None else wall)
    predict_s = min(wall, own) if job.overlapped else wall
    return BatchDone(job.batch_id, predict_s, job.io_s + (t3 - t2), GpuMemory.from_report(predictor.memory_stats()))


def _serve(predictor: BatchPredictor, attacher: SlotAttacher, conn: Connection, index: int) -> None:
    """The batch loop: receive, start, answer; two batches overlap when the predictor's run at once."""
    started: deque[_Started] = deque()
    try:
        while True:
            if started:
                if started[0].pending.ready():  # done (a CPU predictor's batch is done at submission)
                    conn.send(_finish_batch(predictor, started.popleft()))
                    continue
                if len(started) < MAX_IN_FLIGHT and conn.poll():
                    msg = conn.recv()  # take the next batch now: it uploads while this one computes
                elif len(started) >= MAX_IN_FLIGHT:
                    conn.send(_finish_batch(predictor, started.popleft()))  # waits for the device
                    continue
                else:
                    conn.poll(_POLL_S)
                    continue
            else:
                msg = conn.recv()
            if isinstance(msg, Stop):
                break
            if isinstance(msg, RunBatch):
                job = _start_batch(predictor, attacher, msg, overlapped=bool(started))
                if isinstance(job, BatchFailed):
                    conn.send(job)
                else:
                    started.append(job)
            else:
                logger.error("worker %d: unknown message %r", index, type(msg).__name__)
        while started:
            conn.send(_finish_batch(predictor, started.popleft()))
    except (EOFError, OSError):
        logger.warning("worker %d: front-end went away, exiting", index)


def worker_main(spec: WorkerSpec, conn: Connection) -> None:
    """Process target: build the predictor, warm up, then serve batches until told to stop."""
    os.environ.update(thread_environment(spec))
    configure_logging(spec.log_level, spec.log_format)
    # Ctrl-C (and systemd's SIGTERM) reach the whole process group: the front-end decides
    # when workers stop, so that a draining front-end can finish its batches. A worker
    # whose front-end dies sees its pipe close and exits.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    t0 = time.perf_counter()
    try:
        predictor = build_predictor(spec)
    except Exception as exc:
        logger.exception("worker %d on %s cannot build its predictor", spec.index, spec.device)
        conn.send(Fatal(f"{type(exc).__name__}: {exc}"))
        conn.close()
        sys.exit(EXIT_FATAL)
    load_s = time.perf_counter() - t0
    conn.send(
        Loaded(
            LoadedModel(
                weights_id=predictor.weights_id,
                random_weights=predictor.random_weights,
                device=predictor.device,
                max_disparity=predictor.max_disparity,
                activation=predictor.activation,
                precision=predictor.precision,
                precision_note=predictor.precision_note,
                backend=spec.backend,
                pid=os.getpid(),
                threads=spec.num_threads,
                load_s=load_s,
                gpu=GpuDevice.from_report(predictor.device_info()),
                lineage=WeightsLineage.from_report(predictor.lineage),
            )
        )
    )
    t1 = time.perf_counter()
    left, right = warmup_pair(spec.warmup_shape)
    predictor.predict_batch([left], [right])
    warmup_s = time.perf_counter() - t1
    logger.info(
        "worker %d ready on %s: weights %s, load %.2f s, warm-up %dx%d %.2f s, %d threads",
        spec.index,
        predictor.device,
        predictor.weights_id,
        load_s,
        *spec.warmup_shape,
        warmup_s,
        spec.num_threads,
    )
    conn.send(Ready(warmup_s, GpuMemory.from_report(predictor.memory_stats())))
    attacher = SlotAttacher()
    try:
        _serve(predictor, attacher, conn, spec.index)
    finally:
        attacher.close()
        conn.close()
