"""The front-end's handle on one worker (the parent's side): its process, restarted when it dies,
its pipe and its shared memory.

A :class:`WorkerHandle` supervises one device. It spawns the worker process, reads the pipe
in a daemon thread (posting every message to the event loop), and when the process dies it
fails the batches it held with :class:`WorkerCrashedError` at once and starts a new one (with
back-off). It is ``ready`` only between the worker's warm-up pass and its death.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import multiprocessing
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import Any

import numpy as np

from service.errors import InferenceFailedError, ServiceError, UnavailableError, WorkerCrashedError
from service.metrics import Metrics
from service.workers.messages import (
    BatchDone,
    BatchFailed,
    Fatal,
    GpuMemory,
    Loaded,
    LoadedModel,
    Ready,
    RunBatch,
    Stop,
    WorkerMessage,
)
from service.workers.process import worker_main
from service.workers.shm import BatchLayout, ShmSlot, image_view, map_view
from service.workers.spec import EXIT_FATAL, WorkerSpec

logger = logging.getLogger(__name__)

_MAX_BACKOFF_S = 30.0
_STABLE_AFTER_S = 60.0


class WorkerState(enum.Enum):
    STARTING = "starting"
    READY = "ready"
    DEAD = "dead"
    STOPPED = "stopped"
    FAILED = "failed"  # cannot build its predictor: not restarted


@dataclass(frozen=True)
class Reservation:
    """A batch's claim on a worker: its id, size, shared-memory slot and reply future."""

    batch_id: int
    pairs: int
    slot: ShmSlot
    future: asyncio.Future[BatchDone]


@dataclass(frozen=True)
class BatchOutput:
    """A batch's answer: float32 (H, W) maps per pair, px, and its forward and IPC times, s."""

    maps: list[tuple[np.ndarray, np.ndarray]]  # (disparity, uncertainty) per pair
    inference_s: float
    ipc_s: float


class WorkerHandle:
    """One supervised worker slot. Create and use it inside the running event loop."""

    def __init__(
        self,
        spec: WorkerSpec,
        metrics: Metrics,
        executor: Executor,
        on_change: Callable[[], None],
        start_timeout_s: float,
        max_batches: int = 1,
    ) -> None:
        self.spec = spec
        self.metrics = metrics
        self._executor = executor
        self._on_change = on_change
        self._start_timeout_s = start_timeout_s
        self.max_batches = max_batches
        self._loop = asyncio.get_running_loop()
        self._ctx = multiprocessing.get_context("spawn")
        self.state = WorkerState.STARTING
        self.process: BaseProcess | None = None
        self._conn: Connection | None = None
        self._generation = 0
        self._batches: dict[int, asyncio.Future[BatchDone]] = {}
        self._slots = [ShmSlot(f"w{spec.index}s{i}") for i in range(max_batches)]
        self._free_slots = list(self._slots)
        self.load_pairs = 0
        #: What the running worker reported once loaded (None until then; kept across a restart).
        self.loaded: LoadedModel | None = None
        self.warmup_s: float | None = None
        self.restarts = 0
        self.fatal_error: str | None = None
        self._stopping = False
        self._ready_event = asyncio.Event()
        self._exit_future: asyncio.Future[int | None] | None = None
        self._model_labels: tuple[str, str, str, str] | None = None

    # ------------------------------------------------------------------ state

    @property
    def ready(self) -> bool:
        return self.state is WorkerState.READY

    @property
    def has_capacity(self) -> bool:
        return self.ready and len(self._batches) < self.max_batches and bool(self._free_slots)

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    @property
    def batches_in_flight(self) -> int:
        return len(self._batches)

    def _set_state(self, state: WorkerState) -> None:
        if state is self.state:
            return
        self.state = state
        if state is WorkerState.READY:
            self._ready_event.set()
        else:
            self._ready_event.clear()
        self._on_change()

    # ------------------------------------------------------------------ supervision

    async def supervise(self) -> None:
        """Run the worker, restarting it when it dies, until :meth:`stop` or a fatal error."""
        backoff = 0.5
        while not self._stopping:
            started = time.monotonic()
            exit_code = await self._run_once()
            if self._stopping:
                break
            if exit_code == EXIT_FATAL or self.fatal_error is not None:
                logger.error("worker %d on %s cannot start: %s", self.spec.index, self.spec.device, self.fatal_error)
                self._set_state(WorkerState.FAILED)
                return
            self.restarts += 1
            self.metrics.worker_restarts.labels(device=self.spec.device).inc()
            if time.monotonic() - started > _STABLE_AFTER_S:
                backoff = 0.5
            logger.warning(
                "worker %d on %s exited with code %s; restarting in %.1f s",
                self.spec.index,
                self.spec.device,
                exit_code,
                backoff,
            )
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, _MAX_BACKOFF_S)
        self._set_state(WorkerState.STOPPED)

    async def _run_once(self) -> int | None:
        """Spawn a worker and wait for it to exit; returns its exit code."""
        self._generation += 1
        generation = self._generation
        parent_conn, child_conn = self._ctx.Pipe(duplex=True)
        process = self._ctx.Process(
            target=worker_main,
            args=(self.spec, child_conn),
            name=f"cfnet-worker-{self.spec.index}",
            daemon=True,
        )
        self._exit_future = self._loop.create_future()
        self._set_state(WorkerState.STARTING)
        await self._loop.run_in_executor(self._executor, process.start)
        child_conn.close()
        self.process, self._conn = process, parent_conn
        logger.info("worker %d on %s started, pid %s", self.spec.index, self.spec.device, process.pid)
        reader = threading.Thread(
            target=self._read_pipe,
            args=(generation, parent_conn, process),
            name=f"cfnet-worker-{self.spec.index}-reader",
            daemon=True,
        )
        reader.start()
        exit_future = self._exit_future
        ready_task = asyncio.ensure_future(self._ready_event.wait())
        waiting: set[asyncio.Future[Any]] = {ready_task, exit_future}
        try:
            done, _ = await asyncio.wait(waiting, timeout=self._start_timeout_s, return_when=asyncio.FIRST_COMPLETED)
            if not done:
                logger.error(
                    "worker %d did not get ready within %.0f s; killing it",
                    self.spec.index,
                    self._start_timeout_s,
                )
                process.kill()
            return await exit_future
        except asyncio.CancelledError:
            process.kill()
            raise
        finally:
            ready_task.cancel()

    def _read_pipe(self, generation: int, conn: Connection, process: BaseProcess) -> None:
        """Reader thread: forward messages to the loop; on EOF wait for the exit code."""
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break
            self._loop.call_soon_threadsafe(self._on_message, generation, msg)
        process.join()
        self._loop.call_soon_threadsafe(self._on_exit, generation, process.exitcode)

    def _on_message(self, generation: int, msg: WorkerMessage) -> None:
        if generation != self._generation:
            return
        if isinstance(msg, Loaded):
            self._on_loaded(msg.model)
        elif isinstance(msg, Ready):
            self.warmup_s = msg.warmup_s
            self._record_gpu_memory(msg.gpu_memory)
            self._set_state(WorkerState.READY)
        elif isinstance(msg, Fatal):
            self.fatal_error = msg.message
        elif isinstance(msg, BatchDone | BatchFailed):
            if isinstance(msg, BatchDone):
                self._record_gpu_memory(msg.gpu_memory)
            future = self._batches.get(msg.batch_id)
            if future is not None and not future.done():
                if isinstance(msg, BatchDone):
                    future.set_result(msg)
                elif msg.kind == "input":
                    future.set_exception(InferenceFailedError(f"the predictor refused the batch: {msg.message}"))
                else:
                    future.set_exception(InferenceFailedError(f"inference failed: {msg.message}"))
        else:
            logger.error("worker %d sent an unknown message %r", self.spec.index, type(msg).__name__)

    def _on_loaded(self, model: LoadedModel) -> None:
        self.loaded = model
        max_disparity = model.max_disparity if model.max_disparity is not None else self.spec.max_disparity
        self._model_labels = (
            model.weights_id,
            str(max_disparity),
            model.device,
            str(model.random_weights).lower(),
        )
        self.metrics.model_info.labels(*self._model_labels).set(1)
        if model.gpu is not None:  # a CUDA worker: NVML gauges of its GPU from now on
            self.metrics.gpu.watch(self.spec.device, model.gpu.identity())
        if model.random_weights:
            logger.warning(
                "worker %d serves RANDOM weights (%s): outputs are meaningless", self.spec.index, model.weights_id
            )

    def _record_gpu_memory(self, memory: GpuMemory | None) -> None:
        """The worker's allocator report (CUDA workers only) -> its peak-allocated gauge."""
        if memory is not None:
            gauge = self.metrics.gpu_worker_peak_allocated
            gauge.labels(device=self.spec.device, worker=str(self.spec.index)).set(memory.peak_allocated_bytes)

    def _forget_gpu_memory(self) -> None:
        with contextlib.suppress(KeyError):
            self.metrics.gpu_worker_peak_allocated.remove(self.spec.device, str(self.spec.index))

    def _on_exit(self, generation: int, exit_code: int | None) -> None:
        if generation != self._generation:
            return
        was = self.state
        self._conn = None
        self._forget_gpu_memory()  # a restarted worker reports its own peak once it is ready
        if self._stopping:
            self._set_state(WorkerState.STOPPED)
        else:
            self._set_state(WorkerState.DEAD)
        error = WorkerCrashedError(
            f"worker {self.spec.index} on {self.spec.device} (pid {self.pid}) died with exit code "
            f"{exit_code} while running this request"
        )
        for future in self._batches.values():
            if not future.done():
                future.set_exception(error)
        if was is WorkerState.READY and not self._stopping:
            logger.error(
                "worker %d (pid %s) died with exit code %s, failing %d batch(es)",
                self.spec.index,
                self.pid,
                exit_code,
                len(self._batches),
            )
        if self._exit_future is not None and not self._exit_future.done():
            self._exit_future.set_result(exit_code)

    async def stop(self, timeout_s: float = 10.0) -> None:
        """Ask the worker to exit, kill it after ``timeout_s``; release the shared memory."""
        self._stopping = True
        process, conn = self.process, self._conn
        if process is not None and process.is_alive():
            if conn is not None:
                with contextlib.suppress(BrokenPipeError, OSError):
                    conn.send(Stop())
            exit_future = self._exit_future
            if exit_future is not None:
                try:
                    await asyncio.wait_for(asyncio.shield(exit_future), timeout_s)
                except asyncio.TimeoutError:
                    logger.warning("worker %d did not stop in %.0f s; killing it", self.spec.index, timeout_s)
                    process.kill()
                    await asyncio.wait_for(asyncio.shield(exit_future), 10.0)
        self._set_state(WorkerState.STOPPED)
        if self._model_labels is not None:
            with contextlib.suppress(KeyError):
                self.metrics.model_info.remove(*self._model_labels)
        self._forget_gpu_memory()
        self.metrics.gpu.unwatch(self.spec.device)
        for slot in self._slots:
            slot.close()

    # ------------------------------------------------------------------ batches

    def reserve(self, batch_id: int, pairs: int) -> Reservation:
        """Claim a slot for a batch now (synchronously, so the dispatcher sees the load at once)."""
        if not self.has_capacity:
            raise UnavailableError(f"worker {self.spec.index} cannot take a batch now ({self.state.value})")
        reservation = Reservation(
            batch_id=batch_id, pairs=pairs, slot=self._free_slots.pop(), future=self._loop.create_future()
        )
        self._batches[batch_id] = reservation.future
        self.load_pairs += pairs
        return reservation

    def _release(self, reservation: Reservation) -> None:
        self._batches.pop(reservation.batch_id, None)
        self._free_slots.append(reservation.slot)
        self.load_pairs -= reservation.pairs
        self._on_change()

    async def run_batch(
        self, reservation: Reservation, lefts: list[np.ndarray], rights: list[np.ndarray]
    ) -> BatchOutput:
        """Run a reserved batch; raises a :class:`ServiceError` on any failure."""
        slot, future = reservation.slot, reservation.future
        try:
            layout = BatchLayout.plan([(int(x.shape[0]), int(x.shape[1])) for x in lefts])
            t0 = time.perf_counter()
            await self._loop.run_in_executor(self._executor, _write_inputs, slot, layout, lefts, rights)
            t1 = time.perf_counter()
            if future.done():
                future.result()  # the worker died meanwhile: raises WorkerCrashedError
            conn = self._conn
            if conn is None:
                raise WorkerCrashedError(f"worker {self.spec.index} died before the batch was sent")
            try:
                live = tuple(s.name for s in self._slots if s.size)
                conn.send(RunBatch(reservation.batch_id, slot.name, layout, live))
            except (BrokenPipeError, OSError) as exc:
                raise WorkerCrashedError(f"worker {self.spec.index} died before the batch was sent") from exc
            reply = await future
            t2 = time.perf_counter()
            maps = await self._loop.run_in_executor(self._executor, _read_outputs, slot, layout)
            t3 = time.perf_counter()
        except ServiceError:
            raise
        except OSError as exc:
            raise UnavailableError(f"shared memory for the batch: {exc}") from exc
        finally:
            self._release(reservation)
        inference_s = reply.predict_s
        ipc_s = (t1 - t0) + max(0.0, (t2 - t1) - inference_s) + (t3 - t2)
        return BatchOutput(maps=maps, inference_s=inference_s, ipc_s=ipc_s)


def _write_inputs(slot: ShmSlot, layout: BatchLayout, lefts: list[np.ndarray], rights: list[np.ndarray]) -> None:
    slot.ensure(layout.nbytes)
    buf = slot.buf
    for pair, left, right in zip(layout.pairs, lefts, rights, strict=True):
        image_view(buf, pair, "left")[...] = left
        image_view(buf, pair, "right")[...] = right


def _read_outputs(slot: ShmSlot, layout: BatchLayout) -> list[tuple[np.ndarray, np.ndarray]]:
    buf = slot.buf
    return [
        (map_view(buf, pair, "disparity").copy(), map_view(buf, pair, "uncertainty").copy()) for pair in layout.pairs
    ]
