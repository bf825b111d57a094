"""The transport-neutral serving engine.

``await engine.infer(left, right, options, deadline)`` puts a decoded pair into the bounded
:class:`ShapeBatchQueue`; one dispatcher task hands batches to the least-loaded ready worker;
the answer is an :class:`EngineResult` or a :class:`ServiceError`. The HTTP app (and the gRPC
server) are thin adapters over this API. Create, start and use the engine inside the
running event loop.

Draining: a transport takes an :class:`Admission` (``engine.admit()``) the moment it starts
receiving a request, before the body is read or decoded, and passes it to ``infer``. Once
:meth:`Engine.begin_drain` ran, readiness is off and ``admit()`` refuses, but every request
admitted before still runs to its answer: "accepted" means the server began to receive it,
not that it got as far as the queue.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import math
import time
from collections.abc import Callable
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from service.batching import QueuedRequest, ShapeBatchQueue
from service.errors import (
    DeadlineExceededError,
    DrainingError,
    InferenceFailedError,
    NoWorkerReadyError,
    OverloadedError,
    ServiceError,
)
from service.metrics import Metrics
from service.options import InferenceOptions, depth_from_disparity, validity_mask
from service.settings import Settings
from service.worker import DEFAULT_PREDICTOR, WorkerSpec
from service.workers import Reservation, WorkerHandle, WorkerState

logger = logging.getLogger(__name__)

RANDOM_WEIGHTS_WARNING = "RANDOM WEIGHTS: this service runs CFNet without a checkpoint; outputs are meaningless"


@dataclass(frozen=True)
class _PairOutput:
    disparity: np.ndarray
    uncertainty: np.ndarray
    batch_id: int
    batch_size: int
    queue_wait_s: float
    inference_s: float
    ipc_s: float
    worker: WorkerHandle


@dataclass(frozen=True)
class EngineResult:
    """The answer to one pair: maps at the input's size plus how it was computed."""

    disparity: np.ndarray  # float32 (H, W), px
    uncertainty: np.ndarray  # float32 (H, W), px
    depth: np.ndarray | None  # float32 (H, W), m; when focal_px and baseline_m were given
    valid: np.ndarray | None  # bool (H, W); when max_uncertainty was given
    batch_id: int
    batch_size: int
    queue_wait_s: float
    inference_s: float
    ipc_s: float
    weights_id: str
    random_weights: bool
    device: str
    worker_index: int


class Admission:
    """One request the engine accepted, from the moment its transport began to receive it.

    Taken with ``engine.admit()`` before the request's body is read or decoded and released
    (idempotently) when its answer has been sent or it failed; ``with`` releases it too. A request
    admitted before a drain runs to the end even though the engine refuses new ones by then.
    """

    __slots__ = ("_on_release", "_open")

    def __init__(self, on_release: Callable[[], None]) -> None:
        self._on_release = on_release
        self._open = True

    @property
    def open(self) -> bool:
        return self._open

    def release(self) -> None:
        if self._open:
            self._open = False
            self._on_release()

    def __enter__(self) -> Admission:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


class InferenceEngine(Protocol):
    """What a front-end needs of the engine (the real :class:`Engine` or a test fake)."""

    @property
    def ready(self) -> bool: ...

    @property
    def draining(self) -> bool: ...

    @property
    def leaving(self) -> bool: ...

    def admit(self) -> Admission: ...

    async def infer(
        self,
        left: np.ndarray,
        right: np.ndarray,
        options: InferenceOptions,
        deadline: float,
        request_id: str = "",
        admission: Admission | None = None,
    ) -> EngineResult: ...

    def model_info(self) -> dict[str, Any]: ...


class ListenableEngine(InferenceEngine, Protocol):
    """An engine that also reports worker-state changes (gRPC health follows them)."""

    def add_listener(self, callback: Callable[[], None]) -> None: ...


def _postprocess(
    disparity: np.ndarray, uncertainty: np.ndarray, options: InferenceOptions
) -> tuple[np.ndarray | None, np.ndarray | None]:
    valid = None if options.max_uncertainty is None else validity_mask(uncertainty, options.max_uncertainty)
    depth = None
    if options.focal_px is not None and options.baseline_m is not None:
        depth = depth_from_disparity(disparity, options.focal_px, options.baseline_m, valid)
    return depth, valid


class Engine:
    """Queue, batcher, supervised workers. See the module docstring."""

    def __init__(
        self,
        settings: Settings,
        metrics: Metrics,
        *,
        predictor_module: str = DEFAULT_PREDICTOR,
        executor: Executor | None = None,
        on_fatal: Callable[[str], None] | None = None,
    ) -> None:
        self.settings = settings
        self.metrics = metrics
        self._predictor_module = predictor_module
        self._own_executor = executor is None
        self._executor: Executor = executor or ThreadPoolExecutor(max_workers=2, thread_name_prefix="cfnet-engine")
        self._on_fatal = on_fatal
        self._batch_ids = itertools.count(1)
        self._draining = False
        self._leaving = False
        #: Requests admitted and not yet released (see :class:`Admission`).
        self._admitted = 0
        self._started = False
        self._closed = False
        self.workers: list[WorkerHandle] = []
        self._queue: ShapeBatchQueue | None = None
        self._capacity: asyncio.Event | None = None
        self._dispatcher: asyncio.Task[None] | None = None
        self._supervisors: list[asyncio.Task[None]] = []
        self._batch_tasks: set[asyncio.Task[None]] = set()
        self._batch_seconds_ewma: float | None = None
        self.fatal_error: str | None = None
        self._listeners: list[Callable[[], None]] = []

    # ------------------------------------------------------------------ lifecycle

    def _spec(self, index: int, device: str) -> WorkerSpec:
        s = self.settings
        return WorkerSpec(
            index=index,
            device=device,
            checkpoint=None if s.checkpoint is None else str(s.checkpoint),
            allow_random_weights=s.allow_random_weights,
            seed=s.seed,
            max_disparity=s.max_disparity,
            activation=s.activation,
            precision=s.precision,
            num_threads=s.threads_per_worker(),
            omp_wait_policy=s.omp_wait_policy,
            warmup_shape=(s.warmup_height, s.warmup_width),
            log_level=s.log_level,
            log_format=s.log_format,
            predictor_module=self._predictor_module,
            backend=s.backend,
            model_file=None if s.model_file is None else str(s.model_file),
            force_precision=s.force_precision,
            cuda_graphs=s.cuda_graphs,
        )

    async def start(self) -> None:
        """Create the queue and start one supervised worker per device (returns at once)."""
        if self._started:
            return
        self._started = True
        s = self.settings
        if s.checkpoint is None:
            logger.warning("%s (seed %d)", RANDOM_WEIGHTS_WARNING, s.seed)
        self._queue = ShapeBatchQueue(
            capacity=s.queue_size,
            max_batch_size=s.max_batch_size,
            max_wait_s=s.max_wait_ms / 1000.0,
            retry_after_s=self.retry_after_s,
        )
        self._capacity = asyncio.Event()
        for index, device in enumerate(s.devices):
            handle = WorkerHandle(
                self._spec(index, device),
                self.metrics,
                self._executor,
                on_change=self._on_worker_change,
                start_timeout_s=s.worker_start_timeout_s,
                max_batches=s.batches_per_worker,
            )
            self.workers.append(handle)
        for handle in self.workers:
            task = asyncio.create_task(handle.supervise(), name=f"cfnet-supervise-{handle.spec.index}")
            task.add_done_callback(self._supervisor_done)
            self._supervisors.append(task)
        self._dispatcher = asyncio.create_task(self._dispatch_loop(), name="cfnet-dispatcher")
        self._dispatcher.add_done_callback(self._dispatcher_done)

    def _supervisor_done(self, task: asyncio.Task[None]) -> None:
        if not task.cancelled() and task.exception() is not None:
            logger.error("worker supervisor crashed", exc_info=task.exception())

    def _dispatcher_done(self, task: asyncio.Task[None]) -> None:
        if not task.cancelled() and task.exception() is not None:
            logger.critical("the dispatcher crashed", exc_info=task.exception())
            if self._on_fatal is not None:
                self._on_fatal(f"dispatcher crashed: {task.exception()!r}")

    @property
    def ready(self) -> bool:
        """A worker is warm and the engine is neither leaving nor draining."""
        return not self._leaving and not self._draining and any(w.ready for w in self.workers)

    @property
    def leaving(self) -> bool:
        """Readiness is off for the shutdown delay, but requests are still admitted (see begin_leave)."""
        return self._leaving and not self._draining

    def begin_leave(self) -> None:
        """Turn readiness off and keep serving: the first step of a shutdown.

        Load balancers (the edge's watcher, Kubernetes endpoints) stop sending new requests once
        readiness is off, but only after their next check; requests that still arrive in between
        are served, not refused, until :meth:`begin_drain`.
        """
        if self._leaving:
            return
        self._leaving = True
        logger.info("leaving: readiness off, still serving until the drain begins")
        self._notify()

    @property
    def draining(self) -> bool:
        return self._draining

    def add_listener(self, callback: Callable[[], None]) -> None:
        """Call ``callback()`` (in the loop) whenever readiness may have changed: a worker
        started, got ready, died or stopped, or draining began. Transports use it for health."""
        self._listeners.append(callback)

    def _notify(self) -> None:
        for callback in list(self._listeners):
            try:
                callback()
            except Exception:
                logger.exception("engine listener %r failed", callback)

    def admit(self) -> Admission:
        """Accept one request now, before its body is read (see :class:`Admission`).

        Raises :class:`DrainingError` once draining began.
        """
        if self._draining:
            raise DrainingError("the service is shutting down and accepts no new requests")
        self._admitted += 1
        return Admission(self._release)

    def _release(self) -> None:
        self._admitted -= 1

    @property
    def admitted(self) -> int:
        """Requests admitted and not yet answered (receiving, decoding, queued or running)."""
        return self._admitted

    def begin_drain(self) -> None:
        """Refuse new requests (readiness off); admitted and queued ones still run, without waiting windows."""
        if self._draining:
            return
        self._draining = True
        logger.info(
            "draining: refusing new requests, finishing %d accepted (%d queued)", self._admitted, self.queue_depth
        )
        if self._queue is not None:
            self._queue.flush = True
            self._queue.wake()
        self._notify()

    @property
    def queue_depth(self) -> int:
        return 0 if self._queue is None else len(self._queue)

    @property
    def batches_in_flight(self) -> int:
        return len(self._batch_tasks)

    async def shutdown(self, grace_s: float | None = None) -> None:
        """Drain: finish admitted requests, queued and running batches (at most ``grace_s``), then stop
        the workers."""
        if self._closed:
            return
        self._closed = True
        self.begin_drain()
        grace = self.settings.shutdown_grace_s if grace_s is None else grace_s
        end = time.monotonic() + grace
        while (self._admitted or self.queue_depth or self._batch_tasks) and time.monotonic() < end:
            await asyncio.sleep(0.02)
        if self._admitted:
            logger.warning("shutdown: %d accepted request(s) did not finish within %.0f s", self._admitted, grace)
        if self._dispatcher is not None:
            self._dispatcher.cancel()
            await asyncio.gather(self._dispatcher, return_exceptions=True)
        if self._queue is not None:
            left = self._queue.fail_all(DrainingError("the service shut down before this request ran"))
            if left:
                logger.warning("shutdown: %d queued request(s) did not run", left)
        for task in list(self._batch_tasks):
            task.cancel()
        await asyncio.gather(*self._batch_tasks, return_exceptions=True)
        await asyncio.gather(*(w.stop() for w in self.workers), return_exceptions=True)
        for task in self._supervisors:
            task.cancel()
        await asyncio.gather(*self._supervisors, return_exceptions=True)
        self.metrics.workers_ready.set(0)
        if self._own_executor:
            self._executor.shutdown(wait=False, cancel_futures=True)
        logger.info("engine stopped")

    # ------------------------------------------------------------------ workers

    def _on_worker_change(self) -> None:
        self.metrics.workers_ready.set(sum(1 for w in self.workers if w.ready))
        if self._capacity is not None:
            self._capacity.set()
        if self._queue is not None and len(self._queue) and not any(w.ready for w in self.workers):
            failed = self._queue.fail_all(
                NoWorkerReadyError("no worker is ready (the worker died and is restarting); retry shortly")
            )
            logger.warning("no worker ready: failed %d queued request(s)", failed)
        if self.workers and all(w.state is WorkerState.FAILED for w in self.workers):
            errors = "; ".join(sorted({w.fatal_error or "unknown error" for w in self.workers}))
            if self.fatal_error is None:
                self.fatal_error = errors
                logger.critical("no worker can start: %s", errors)
                if self._on_fatal is not None:
                    self._on_fatal(errors)
        self._notify()

    def _pick_worker(self) -> WorkerHandle | None:
        """The least-loaded ready worker that can take a batch now."""
        candidates = [w for w in self.workers if w.has_capacity]
        if not candidates:
            return None
        return min(candidates, key=lambda w: (w.load_pairs, w.spec.index))

    def retry_after_s(self) -> float:
        """Rough time until the queue has room: queued batches times the recent batch time."""
        per_batch = self._batch_seconds_ewma or 1.0
        ready = max(1, sum(1 for w in self.workers if w.ready))
        batches_ahead = self.queue_depth / (self.settings.max_batch_size * ready)
        return float(max(1, math.ceil(per_batch * max(1.0, batches_ahead))))

    # ------------------------------------------------------------------ dispatch

    async def _dispatch_loop(self) -> None:
        assert self._queue is not None and self._capacity is not None
        while True:
            if self._pick_worker() is None:
                self._capacity.clear()
                await self._capacity.wait()
                continue
            batch = await self._queue.get_batch()
            self.metrics.queue_depth.set(len(self._queue))
            worker = self._pick_worker()
            if worker is None:
                error = NoWorkerReadyError("no worker is ready (the worker died and is restarting); retry shortly")
                for request in batch:
                    if not request.future.done():
                        request.future.set_exception(error)
                continue
            batch_id = next(self._batch_ids)
            reservation = worker.reserve(batch_id, len(batch))
            task = asyncio.create_task(self._run_batch(worker, reservation, batch_id, batch))
            self._batch_tasks.add(task)
            task.add_done_callback(self._batch_tasks.discard)

    async def _run_batch(
        self, worker: WorkerHandle, reservation: Reservation, batch_id: int, batch: list[QueuedRequest]
    ) -> None:
        dispatched = time.monotonic()
        for request in batch:
            self.metrics.queue_wait.observe(dispatched - request.enqueued_at)
        self.metrics.batch_size.observe(len(batch))
        try:
            output = await worker.run_batch(reservation, [r.left for r in batch], [r.right for r in batch])
            if len(output.maps) != len(batch):
                raise InferenceFailedError(f"the worker returned {len(output.maps)} results for {len(batch)} pairs")
        except ServiceError as error:
            for request in batch:
                if not request.future.done():
                    request.future.set_exception(error)
            return
        except Exception as exc:  # a bug: still resolve every future, never leave one hanging
            logger.exception("batch %d failed", batch_id)
            failure = InferenceFailedError(f"batch failed: {type(exc).__name__}: {exc}")
            for request in batch:
                if not request.future.done():
                    request.future.set_exception(failure)
            return
        elapsed = time.monotonic() - dispatched
        self._batch_seconds_ewma = (
            elapsed if self._batch_seconds_ewma is None else 0.8 * self._batch_seconds_ewma + 0.2 * elapsed
        )
        self.metrics.inference.observe(output.inference_s)
        self.metrics.ipc.observe(output.ipc_s)
        for request, (disparity, uncertainty) in zip(batch, output.maps, strict=True):
            if not request.future.done():
                request.future.set_result(
                    _PairOutput(
                        disparity=disparity,
                        uncertainty=uncertainty,
                        batch_id=batch_id,
                        batch_size=len(batch),
                        queue_wait_s=dispatched - request.enqueued_at,
                        inference_s=output.inference_s,
                        ipc_s=output.ipc_s,
                        worker=worker,
                    )
                )

    # ------------------------------------------------------------------ the API

    async def infer(
        self,
        left: np.ndarray,
        right: np.ndarray,
        options: InferenceOptions,
        deadline: float,
        request_id: str = "",
        admission: Admission | None = None,
    ) -> EngineResult:
        """Disparity and uncertainty of one decoded pair (H x W x 3 uint8 each).

        ``deadline`` is an absolute ``time.monotonic()``. ``admission``, taken with :meth:`admit`
        when the transport began to receive the request, lets it run while the engine drains;
        without one the request is refused once draining began. Raises :class:`DrainingError` or
        :class:`NoWorkerReadyError` (503), :class:`OverloadedError` (429), :class:`DeadlineExceededError`
        (504), :class:`WorkerCrashedError` (503) or :class:`InferenceFailedError` (500).
        """
        if self._queue is None:
            raise NoWorkerReadyError("the engine has not started")
        if self._draining and (admission is None or not admission.open):
            raise DrainingError("the service is shutting down and accepts no new requests")
        if not any(w.ready for w in self.workers):
            raise NoWorkerReadyError("no worker is ready yet (loading or restarting); retry shortly")
        if time.monotonic() >= deadline:
            self.metrics.deadline_expired.inc()
            raise DeadlineExceededError("the deadline passed before the request was queued")
        loop = asyncio.get_running_loop()
        future: asyncio.Future[_PairOutput] = loop.create_future()
        request = QueuedRequest(left=left, right=right, deadline=deadline, future=future, request_id=request_id)
        try:
            self._queue.put(request)
        except OverloadedError:
            self.metrics.overload_rejections.inc()
            raise
        self.metrics.queue_depth.set(len(self._queue))
        try:
            output = await asyncio.wait_for(future, max(0.0, deadline - time.monotonic()))
        except asyncio.TimeoutError:
            self.metrics.deadline_expired.inc()
            raise DeadlineExceededError(
                f"the deadline passed after {time.monotonic() - request.enqueued_at:.3f} s (queued or running)"
            ) from None
        except DeadlineExceededError:
            self.metrics.deadline_expired.inc()
            raise
        finally:
            self.metrics.queue_depth.set(len(self._queue))
        depth, valid = await loop.run_in_executor(
            self._executor, _postprocess, output.disparity, output.uncertainty, options
        )
        info = output.worker.info
        return EngineResult(
            disparity=output.disparity,
            uncertainty=output.uncertainty,
            depth=depth,
            valid=valid,
            batch_id=output.batch_id,
            batch_size=output.batch_size,
            queue_wait_s=output.queue_wait_s,
            inference_s=output.inference_s,
            ipc_s=output.ipc_s,
            weights_id=str(info.get("weights_id", "")),
            random_weights=bool(info.get("random_weights", False)),
            device=str(info.get("device", output.worker.spec.device)),
            worker_index=output.worker.spec.index,
        )

    # ------------------------------------------------------------------ introspection

    def model_info(self) -> dict[str, Any]:
        """What ``GET /v1/model`` reports."""
        s = self.settings
        loaded = [w.info for w in self.workers if w.info]
        weights_id = loaded[0]["weights_id"] if loaded else (f"random-seed{s.seed}" if s.checkpoint is None else None)
        info: dict[str, Any] = {
            "architecture": "CFNet",
            "max_disparity": loaded[0].get("max_disparity", s.max_disparity) if loaded else s.max_disparity,
            "activation": loaded[0].get("activation", s.activation) if loaded else s.activation,
            # what runs, as the first loaded worker reports it (auto resolved, bf16 fallen back)
            "precision": loaded[0].get("precision", s.precision) if loaded else s.precision,
            "precision_requested": s.precision,
            "precision_note": loaded[0].get("precision_note") if loaded else None,
            "cuda_graphs": s.cuda_graphs,
            "backend": s.backend,
            "model_file": None if s.model_file is None else str(s.model_file),
            "weights_id": weights_id,
            # what a loaded worker reports (an exported model file says whether its weights are random)
            "random_weights": bool(loaded[0]["random_weights"]) if loaded else s.checkpoint is None,
            "checkpoint": None if s.checkpoint is None or s.backend != "torch" else str(s.checkpoint),
            "devices": list(s.devices),
            "ready": self.ready,
            "draining": self._draining,
            "workers": [w.describe() for w in self.workers],
            "batching": {
                "max_batch_size": s.max_batch_size,
                "max_wait_ms": s.max_wait_ms,
                "queue_size": s.queue_size,
                "batches_per_worker": s.batches_per_worker,
                "bucketing": "padded shape (each side rounded up to a multiple of 32)",
            },
            "limits": {
                "min_side_px": 64,
                "max_image_pixels": s.max_image_pixels,
                "max_upload_bytes": s.max_upload_bytes,
                "default_timeout_s": s.default_timeout_s,
                "max_timeout_s": s.max_timeout_s,
            },
        }
        if info["random_weights"]:
            info["warning"] = RANDOM_WEIGHTS_WARNING
        return info
