"""The worker process (the child): owns one predictor on one device and runs the batches it is sent.

The only module of ``service`` that imports ``model`` (an import-linter contract). The front-end
imports it only to name the process target, so it stays torch-free at module level:
:func:`worker_main` sets the OpenMP/MKL thread environment first and only then imports
:mod:`model.predictor` (or :mod:`model.backends`).

The pipe carries the typed messages of :mod:`service.workers.messages` (images and maps travel
in shared memory): :class:`Loaded`, :class:`Ready` or :class:`Fatal` once, then a
:class:`BatchDone` or :class:`BatchFailed` for every :class:`RunBatch`, until :class:`Stop`.

Overlap: a predictor with ``submit`` (model.predictor on CUDA) lets the worker start a batch and
take its results later. When the front-end has handed over a second batch (``batches_per_worker``
≥ 2) while the first computes, the worker submits it at once: its host copy, upload and
normalisation run during the first batch's forward, and the first batch's download, cropping and
shared-memory write run during the second's. At most :data:`MAX_IN_FLIGHT` batches are started
and unfinished; results go back in order. With one batch per worker at a time there is nothing to
overlap with, and the loop is the plain receive, run, answer.
"""

from __future__ import annotations

import importlib
import logging
import os
import signal
import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any, Protocol

import numpy as np

from service.logs import configure_logging
from service.workers.messages import (
    BatchDone,
    BatchFailed,
    Fatal,
    GpuDevice,
    GpuMemory,
    Loaded,
    LoadedModel,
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


class BatchPredictor(Protocol):
    weights_id: str
    random_weights: bool
    device: str

    def predict_batch(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> Sequence[PairPrediction]: ...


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


def _lineage(predictor: BatchPredictor) -> WeightsLineage | None:
    """Adapted weights' lineage from the checkpoint metadata (model.predictor.Predictor.checkpoint_meta)."""
    meta = getattr(predictor, "checkpoint_meta", None)
    return WeightsLineage.from_report(meta.get("lineage")) if isinstance(meta, dict) else None


def _device_info(predictor: BatchPredictor) -> GpuDevice | None:
    """The CUDA device's name, uuid and PCI bus id (model.predictor.Predictor.device_info), else None."""
    info = getattr(predictor, "device_info", None)
    return GpuDevice.from_report(info()) if callable(info) else None


def _gpu_memory(predictor: BatchPredictor) -> GpuMemory | None:
    """A CUDA predictor's allocator bytes (model.predictor.Predictor.memory_stats), else None."""
    stats = getattr(predictor, "memory_stats", None)
    return GpuMemory.from_report(stats()) if callable(stats) else None


def _run_batch(predictor: BatchPredictor, attacher: SlotAttacher, conn: Connection, msg: RunBatch) -> None:
    batch_id, layout = msg.batch_id, msg.layout
    try:
        attacher.forget(set(msg.live_slots))
        buf = attacher.get(msg.slot_name)
        t0 = time.perf_counter()
        lefts = [image_view(buf, p, "left") for p in layout.pairs]
        rights = [image_view(buf, p, "right") for p in layout.pairs]
        t1 = time.perf_counter()
        predictions = predictor.predict_batch(lefts, rights)
        t2 = time.perf_counter()
        if len(predictions) != len(layout.pairs):
            raise RuntimeError(f"predictor returned {len(predictions)} results for {len(layout.pairs)} pairs")
        for pair, prediction in zip(layout.pairs, predictions, strict=True):
            map_view(buf, pair, "disparity")[...] = prediction.disparity
            map_view(buf, pair, "uncertainty")[...] = prediction.uncertainty
        del lefts, rights, predictions
        t3 = time.perf_counter()
    except ValueError as exc:  # model.predictor.InputError is a ValueError
        logger.warning("batch %d refused by the predictor: %s", batch_id, exc)
        conn.send(BatchFailed(batch_id, "input", str(exc)))
        return
    except Exception as exc:
        logger.exception("batch %d failed", batch_id)
        conn.send(BatchFailed(batch_id, "runtime", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(BatchDone(batch_id, t2 - t1, (t1 - t0) + (t3 - t2), _gpu_memory(predictor)))


@dataclass
class _Started:
    """A batch submitted to the predictor and not yet answered."""

    batch_id: int
    buf: Any
    layout: BatchLayout
    pending: Any  # model.predictor.PendingPredictions
    io_s: float
    started: float
    overlapped: bool  # another batch was in flight when this one was submitted


def _start_batch(
    predictor: BatchPredictor, attacher: SlotAttacher, conn: Connection, msg: RunBatch, overlapped: bool
) -> _Started | None:
    """Submit a batch (the image views are copied at submission); errors are answered here."""
    batch_id, layout = msg.batch_id, msg.layout
    try:
        attacher.forget(set(msg.live_slots))
        buf = attacher.get(msg.slot_name)
        t0 = time.perf_counter()
        lefts = [image_view(buf, p, "left") for p in layout.pairs]
        rights = [image_view(buf, p, "right") for p in layout.pairs]
        t1 = time.perf_counter()
        pending = predictor.submit(lefts, rights)  # type: ignore[attr-defined]
        return _Started(batch_id, buf, layout, pending, t1 - t0, t1, overlapped)
    except ValueError as exc:  # model.predictor.InputError is a ValueError
        logger.warning("batch %d refused by the predictor: %s", batch_id, exc)
        conn.send(BatchFailed(batch_id, "input", str(exc)))
    except Exception as exc:
        logger.exception("batch %d failed", batch_id)
        conn.send(BatchFailed(batch_id, "runtime", f"{type(exc).__name__}: {exc}"))
    return None


def _finish_batch(predictor: BatchPredictor, conn: Connection, job: _Started) -> None:
    """Wait for a started batch, write its maps into shared memory and answer."""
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
        logger.exception("batch %d failed", job.batch_id)
        conn.send(BatchFailed(job.batch_id, "runtime", f"{type(exc).__name__}: {exc}"))
        return
    # Alone, the batch's predict time is its wall time, as in _run_batch. Overlapped, its wall
    # time includes waiting behind the other batch: count its own host work and device forward.
    wall = t2 - job.started
    own = job.pending.prep_s + (job.pending.forward_s if job.pending.forward_s is not None else wall)
    predict_s = min(wall, own) if job.overlapped else wall
    conn.send(BatchDone(job.batch_id, predict_s, job.io_s + (t3 - t2), _gpu_memory(predictor)))


def _serve(predictor: BatchPredictor, attacher: SlotAttacher, conn: Connection, index: int) -> None:
    """The batch loop: receive, run, answer; overlapping two batches when the predictor can."""
    overlap = callable(getattr(predictor, "submit", None))
    started: deque[_Started] = deque()
    try:
        while True:
            if started:
                if started[0].pending.ready():  # done (a CPU predictor's batch is done at submission)
                    _finish_batch(predictor, conn, started.popleft())
                    continue
                if len(started) < MAX_IN_FLIGHT and conn.poll():
                    msg = conn.recv()  # take the next batch now: it uploads while this one computes
                elif len(started) >= MAX_IN_FLIGHT:
                    _finish_batch(predictor, conn, started.popleft())  # waits for the device
                    continue
                else:
                    conn.poll(_POLL_S)
                    continue
            else:
                msg = conn.recv()
            if isinstance(msg, Stop):
                break
            if isinstance(msg, RunBatch):
                if overlap:
                    job = _start_batch(predictor, attacher, conn, msg, overlapped=bool(started))
                    if job is not None:
                        started.append(job)
                else:
                    _run_batch(predictor, attacher, conn, msg)
            else:
                logger.error("worker %d: unknown message %r", index, type(msg).__name__)
        while started:
            _finish_batch(predictor, conn, started.popleft())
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
                max_disparity=getattr(predictor, "max_disparity", spec.max_disparity),
                activation=getattr(predictor, "activation", spec.activation),
                precision=getattr(predictor, "precision", spec.precision),
                precision_note=getattr(predictor, "precision_note", None),
                backend=spec.backend,
                pid=os.getpid(),
                threads=spec.num_threads,
                load_s=load_s,
                gpu=_device_info(predictor),
                lineage=_lineage(predictor),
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
    conn.send(Ready(warmup_s, _gpu_memory(predictor)))
    attacher = SlotAttacher()
    try:
        _serve(predictor, attacher, conn, spec.index)
    finally:
        attacher.close()
        conn.close()
