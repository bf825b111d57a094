"""The transport-neutral serving engine: queue, dispatch, supervised workers.

``await engine.infer(left, right, options, deadline)`` puts a decoded pair into the bounded
:class:`ShapeBatchQueue`; one dispatcher task hands batches to the least-loaded ready worker;
the answer is an :class:`EngineResult` or a :class:`ServiceError`. The HTTP app (and the gRPC
server) are thin adapters over this API. Create, start and use the engine inside the
running event loop.

Which requests it takes, through a shutdown's leaving and draining phases, is
:mod:`service.engine.admission`'s; what ``GET /v1/model`` says, :mod:`service.engine.model_info`'s.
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

import numpy as np

from service.batching import QueuedRequest, ShapeBatchQueue, fail_requests
from service.engine.admission import Admission, AdmissionGate, Phase
from service.engine.model_info import RANDOM_WEIGHTS_WARNING, ModelInfo, build_model_info
from service.engine.results import EngineResult
from service.errors import (
    DeadlineExceededError,
    DrainingError,
    InferenceFailedError,
    NoWorkerReadyError,
    OverloadedError,
    ServiceError,
)
from service.metrics import Metrics
from service.options import InferenceOptions, postprocess
from service.settings import Settings
from service.workers.handle import Reservation, WorkerHandle, WorkerState
from service.workers.spec import DEFAULT_PREDICTOR, WorkerSpec

logger = logging.getLogger(__name__)

#: Why queued requests fail when no worker can take them (a crash restarts the worker).
_NO_WORKER = "no worker is ready (the worker died and is restarting); retry shortly"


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
        self._gate = AdmissionGate(on_change=self._notify)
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
                WorkerSpec.of(s, index, device, self._predictor_module),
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
        """A worker is warm and the engine is serving (neither leaving nor draining)."""
        return self._gate.open and any(w.ready for w in self.workers)

    @property
    def phase(self) -> Phase:
        return self._gate.phase

    @property
    def leaving(self) -> bool:
        """Readiness is off for the shutdown delay, but requests are still admitted (see begin_leave)."""
        return self._gate.leaving

    def begin_leave(self) -> None:
        """Turn readiness off and keep serving: the first step of a shutdown.

        Load balancers (the edge's watcher, Kubernetes endpoints) stop sending new requests once
        readiness is off, but only after their next check; requests that still arrive in between
        are served, not refused, until :meth:`begin_drain`.
        """
        self._gate.leave()

    @property
    def draining(self) -> bool:
        return self._gate.draining

    def add_listener(self, callback: Callable[[], None]) -> None:
        """Call ``callback()`` (in the loop) whenever readiness may have changed: a worker
        started, got ready, died or stopped, or leaving or draining began. Transports use it for health."""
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
        return self._gate.admit()

    @property
    def admitted(self) -> int:
        """Requests admitted and not yet answered (receiving, decoding, queued or running)."""
        return self._gate.admitted

    def begin_drain(self) -> None:
        """Refuse new requests (readiness off); admitted and queued ones still run, without waiting windows."""
        if not self._gate.drain():
            return
        logger.info(
            "draining: refusing new requests, finishing %d accepted (%d queued)", self.admitted, self.queue_depth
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
        while (self.admitted or self.queue_depth or self._batch_tasks) and time.monotonic() < end:
            await asyncio.sleep(0.02)
        if self.admitted:
            logger.warning("shutdown: %d accepted request(s) did not finish within %.0f s", self.admitted, grace)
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
            failed = self._queue.fail_all(NoWorkerReadyError(_NO_WORKER))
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
                fail_requests(batch, NoWorkerReadyError(_NO_WORKER))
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
            fail_requests(batch, error)
            return
        except Exception as exc:  # a bug: still resolve every future, never leave one hanging
            logger.exception("batch %d failed", batch_id)
            fail_requests(batch, InferenceFailedError(f"batch failed: {type(exc).__name__}: {exc}"))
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
        if self.draining and (admission is None or not admission.open):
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
            self._executor, postprocess, output.disparity, output.uncertainty, options
        )
        loaded = output.worker.loaded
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
            weights_id="" if loaded is None else loaded.weights_id,
            random_weights=False if loaded is None else loaded.random_weights,
            device=output.worker.spec.device if loaded is None else loaded.device,
            worker_index=output.worker.spec.index,
        )

    # ------------------------------------------------------------------ introspection

    def model_info(self) -> ModelInfo:
        """What ``GET /v1/model`` and ``GetModelInfo`` report."""
        return build_model_info(self.settings, self.workers, ready=self.ready, draining=self.draining)
