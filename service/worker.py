"""The worker process: owns one predictor on one device and runs the batches it is sent.

This module is imported by the front-end (to name the process target) and must stay
torch-free at module level: :func:`worker_main` sets the OpenMP/MKL thread environment
first and only then imports :mod:`model.predictor`.

Protocol over the duplex pipe (small tuples only; images travel in shared memory):

* worker -> front-end: ``("loaded", info)``, ``("ready", info)``, ``("fatal", message)``,
  ``("result", batch_id, info)``, ``("error", batch_id, kind, message)``
* front-end -> worker: ``("batch", batch_id, slot_name, layout, live_slot_names)``, ``("stop",)``

``loaded`` carries ``gpu`` (the CUDA device's identity, for NVML) and ``ready`` and ``result`` carry
``gpu_memory`` (the worker's allocator bytes, peak included) when the predictor runs on CUDA.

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
from service.shm import BatchLayout, SlotAttacher, image_view, map_view

logger = logging.getLogger(__name__)

DEFAULT_PREDICTOR = "model.predictor"

#: Exit code of a worker that cannot build its predictor (bad checkpoint, no CUDA): not restarted.
EXIT_FATAL = 3
#: Batches started and not yet answered, at most: the one computing and the next one uploading
#: (a third would only wait for the device behind them).
MAX_IN_FLIGHT = 2
#: While a started batch computes and no other waits, how long to wait on the pipe before checking
#: the device again (the result is at most this late; a new batch is taken the moment it arrives).
_POLL_S = 0.0002


class PairPrediction(Protocol):
    disparity: np.ndarray
    uncertainty: np.ndarray


class BatchPredictor(Protocol):
    weights_id: str
    random_weights: bool
    device: str

    def predict_batch(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> Sequence[PairPrediction]: ...


@dataclass(frozen=True)
class WorkerSpec:
    """Everything a worker process needs (picklable; sent through ``spawn``)."""

    index: int
    device: str
    checkpoint: str | None
    allow_random_weights: bool
    seed: int
    max_disparity: int | None
    activation: str | None
    precision: str
    num_threads: int
    omp_wait_policy: str
    warmup_shape: tuple[int, int]
    log_level: str
    log_format: str
    #: Module with the predictor: ``model.predictor``, or a test module exposing
    #: ``build_predictor(spec) -> BatchPredictor`` (used by the engine's own tests).
    predictor_module: str = DEFAULT_PREDICTOR
    #: ``torch`` (the checkpoint through model.predictor) or ``onnxruntime`` / ``openvino``
    #: (``model_file`` through model.backends, which never imports torch).
    backend: str = "torch"
    model_file: str | None = None
    #: run bf16 on a CPU without AMX / AVX-512-BF16 anyway (model.predictor falls back to fp32 otherwise)
    force_precision: bool = False
    #: capture and replay CUDA graphs per padded shape and batch size (CUDA workers only)
    cuda_graphs: bool = False


def thread_environment(spec: WorkerSpec) -> dict[str, str]:
    """Environment that pins the worker's OpenMP/MKL pools (read when torch loads)."""
    n = str(spec.num_threads)
    return {
        "OMP_NUM_THREADS": n,
        "MKL_NUM_THREADS": n,
        "OPENBLAS_NUM_THREADS": n,
        "OMP_WAIT_POLICY": spec.omp_wait_policy,
    }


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


def _device_info(predictor: BatchPredictor) -> dict[str, Any]:
    """The CUDA device's name, uuid and PCI bus id (model.predictor.Predictor.device_info), else {}."""
    info = getattr(predictor, "device_info", None)
    return dict(info()) if callable(info) else {}


def _gpu_memory(predictor: BatchPredictor) -> dict[str, Any]:
    """``{"gpu_memory": {...}}`` for a CUDA predictor (model.predictor.Predictor.memory_stats), else {}."""
    stats = getattr(predictor, "memory_stats", None)
    memory = stats() if callable(stats) else None
    return {"gpu_memory": memory} if memory else {}


def _run_batch(predictor: BatchPredictor, attacher: SlotAttacher, conn: Connection, msg: tuple[Any, ...]) -> None:
    _, batch_id, slot_name, layout, live = msg
    assert isinstance(layout, BatchLayout)
    try:
        attacher.forget(set(live))
        buf = attacher.get(slot_name)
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
        conn.send(("error", batch_id, "input", str(exc)))
        return
    except Exception as exc:
        logger.exception("batch %d failed", batch_id)
        conn.send(("error", batch_id, "runtime", f"{type(exc).__name__}: {exc}"))
        return
    info = {"predict_s": t2 - t1, "worker_io_s": (t1 - t0) + (t3 - t2), **_gpu_memory(predictor)}
    conn.send(("result", batch_id, info))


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
    predictor: BatchPredictor, attacher: SlotAttacher, conn: Connection, msg: tuple[Any, ...], overlapped: bool
) -> _Started | None:
    """Submit a batch (the image views are copied at submission); errors are answered here."""
    _, batch_id, slot_name, layout, live = msg
    assert isinstance(layout, BatchLayout)
    try:
        attacher.forget(set(live))
        buf = attacher.get(slot_name)
        t0 = time.perf_counter()
        lefts = [image_view(buf, p, "left") for p in layout.pairs]
        rights = [image_view(buf, p, "right") for p in layout.pairs]
        t1 = time.perf_counter()
        pending = predictor.submit(lefts, rights)  # type: ignore[attr-defined]
        return _Started(batch_id, buf, layout, pending, t1 - t0, t1, overlapped)
    except ValueError as exc:  # model.predictor.InputError is a ValueError
        logger.warning("batch %d refused by the predictor: %s", batch_id, exc)
        conn.send(("error", batch_id, "input", str(exc)))
    except Exception as exc:
        logger.exception("batch %d failed", batch_id)
        conn.send(("error", batch_id, "runtime", f"{type(exc).__name__}: {exc}"))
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
        conn.send(("error", job.batch_id, "runtime", f"{type(exc).__name__}: {exc}"))
        return
    # Alone, the batch's predict time is its wall time, as in _run_batch. Overlapped, its wall
    # time includes waiting behind the other batch: count its own host work and device forward.
    wall = t2 - job.started
    own = job.pending.prep_s + (job.pending.forward_s if job.pending.forward_s is not None else wall)
    predict_s = min(wall, own) if job.overlapped else wall
    conn.send(("result", job.batch_id, {"predict_s": predict_s, "worker_io_s": job.io_s + (t3 - t2),
                                        **_gpu_memory(predictor)}))  # fmt: skip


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
            if msg[0] == "stop":
                break
            if msg[0] == "batch":
                if overlap:
                    job = _start_batch(predictor, attacher, conn, msg, overlapped=bool(started))
                    if job is not None:
                        started.append(job)
                else:
                    _run_batch(predictor, attacher, conn, msg)
            else:
                logger.error("worker %d: unknown message %r", index, msg[0])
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
        conn.send(("fatal", f"{type(exc).__name__}: {exc}"))
        conn.close()
        sys.exit(EXIT_FATAL)
    load_s = time.perf_counter() - t0
    conn.send(
        (
            "loaded",
            {
                "weights_id": predictor.weights_id,
                "random_weights": predictor.random_weights,
                "device": predictor.device,
                "max_disparity": getattr(predictor, "max_disparity", spec.max_disparity),
                "activation": getattr(predictor, "activation", spec.activation),
                "pid": os.getpid(),
                "load_s": load_s,
                "threads": spec.num_threads,
                "backend": spec.backend,
                # the precision that runs (a CPU without native bf16 falls back to fp32) and why
                "precision": getattr(predictor, "precision", spec.precision),
                "precision_note": getattr(predictor, "precision_note", None),
                # the CUDA device's identity, so that the front-end finds it in NVML
                "gpu": _device_info(predictor),
            },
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
    conn.send(("ready", {"warmup_s": warmup_s, **_gpu_memory(predictor)}))
    attacher = SlotAttacher()
    try:
        _serve(predictor, attacher, conn, spec.index)
    finally:
        attacher.close()
        conn.close()
