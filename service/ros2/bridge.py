"""The node's link to the service: one gRPC ``StreamPredict`` in an asyncio loop of its own thread.

The ROS executor never waits for the service. Its callbacks :meth:`ServiceBridge.submit` a
:class:`Job` into a one-slot mailbox that keeps only the newest pair (a replaced job is
*skipped*, stale before it was sent); the loop sends from it whenever fewer than
``max_in_flight`` frames are unanswered, each with ``skip_stale`` so the service may skip a frame
that is still waiting when a newer one arrives. A slow service therefore never builds a backlog
on the robot: memory is one mailbox slot plus the frames in flight, whatever the camera's rate.

Answers are handed to ``on_result`` in a worker thread, in order (the loop keeps reading and
sending meanwhile). When the stream fails (the service stopped, restarted, a network cut) the
frames in flight are reported to ``on_lost``, and the bridge reconnects with a fresh channel
after a back-off (``reconnect_initial_s`` doubling up to ``reconnect_max_s``, with jitter),
until :meth:`ServiceBridge.stop`. It only uses the public client (:mod:`service.client`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
import threading
import time
from collections import deque
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from service.client import AsyncStereoClient, Frame, StereoClientError, StereoResult, TlsConfigError
from service.ros2.config import ServiceConfig

logger = logging.getLogger(__name__)


class ConnectionState(str, Enum):
    """Where the link stands (``/diagnostics`` shows it)."""

    STARTING = "starting"
    CONNECTING = "connecting"
    CONNECTED = "connected"
    RECONNECTING = "reconnecting"
    FAILED = "failed"  # the TLS settings cannot work: no retry helps
    STOPPED = "stopped"


@dataclass
class Job:
    """One pair for the service and what the node needs to publish its answer (``context``).

    Times are ``time.perf_counter`` seconds: made, sent on the stream, answered."""

    frame: Frame
    context: Any = None
    made: float = field(default_factory=time.perf_counter)
    sent: float = 0.0
    answered: float = 0.0


@dataclass(frozen=True)
class BridgeStatus:
    """A snapshot for diagnostics: state, the last failure, the service's model, queue sizes."""

    state: ConnectionState
    last_error: str
    weights_id: str
    random_weights: bool
    max_disparity: float
    in_flight: int
    pending: int
    connections: int
    #: CPU seconds the loop thread has used (requests, answers, gRPC's Python side)
    loop_cpu_s: float = 0.0
    #: seconds the oldest frame in flight has waited for its answer (0: none in flight)
    waiting_s: float = 0.0
    #: no connection made yet, within ``connect_timeout_s`` of the start: a normal start (a service
    #: that comes up with the node refuses the first attempts)
    first_connecting: bool = False


class ServiceBridge:
    """See the module. ``on_result(job, result)`` runs in a worker thread, one answer at a time;
    ``on_skipped(job)`` and ``on_lost(jobs, why)`` run in the bridge's loop thread; ``on_state``
    gets each change of :class:`ConnectionState` with a message, for the node's log; ``on_stall()``
    (loop thread) when a frame is still unanswered ``stall_after_s`` (wall time) after it was sent,
    and when ``connect_timeout_s`` have passed since the start without a connection (the start's
    grace is over: :attr:`BridgeStatus.first_connecting` turns false)."""

    def __init__(
        self,
        config: ServiceConfig,
        on_result: Callable[[Job, StereoResult], None],
        on_skipped: Callable[[Job], None],
        on_lost: Callable[[list[Job], str], None],
        on_state: Callable[[ConnectionState, str], None],
        on_stall: Callable[[], None] | None = None,
        stall_after_s: float = 1.0,
    ) -> None:
        self.config = config
        self._on_result, self._on_skipped, self._on_lost, self._on_state = on_result, on_skipped, on_lost, on_state
        self._on_stall, self.stall_after_s = on_stall, stall_after_s
        self._lock = threading.Lock()
        self._state = ConnectionState.STARTING
        self._last_error = ""
        self._model: dict[str, Any] = {}
        self._connections = 0
        self._mailbox: Job | None = None
        self._in_flight: deque[Job] = deque()
        self._session_id = 0  # a stream's request generator stops once its session ended
        self._loop_cpu_s = 0.0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task[None] | None = None
        self._ready = threading.Event()
        self._started = time.perf_counter()
        # One thread publishes the answers in order; the loop stays free for the stream.
        self._publisher = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cfnet-ros2-publish")
        self._thread = threading.Thread(target=self._run_thread, name="cfnet-ros2-service", daemon=True)

    # ------------------------------------------------------------------ executor side

    def start(self) -> None:
        self._started = time.perf_counter()
        self._thread.start()
        self._ready.wait()

    def submit(self, job: Job) -> None:
        """Hand a pair to the service (thread-safe, never blocks); the newest pair wins the slot."""
        loop = self._loop
        if loop is None or loop.is_closed():
            self._on_skipped(job)
            return
        try:
            loop.call_soon_threadsafe(self._put, job)
        except RuntimeError:  # the loop closed meanwhile (shutting down)
            self._on_skipped(job)

    def update(self, config: ServiceConfig) -> None:
        """Take a new configuration of the same connection (target and TLS unchanged): the
        per-frame timeout, ``max_in_flight`` and the back-off apply from the next frame."""
        if config.connection() != self.config.connection():
            raise ValueError("a new target or TLS setting needs a new bridge (a new connection)")
        self.config = config
        loop, wake = self._loop, self._wake
        if loop is not None and wake is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(wake.set)  # a larger max_in_flight frees a slot

    def status(self) -> BridgeStatus:
        with self._lock:
            oldest = self._in_flight[0].sent if self._in_flight else None
            starting = self._connections == 0 and self._state in (
                ConnectionState.STARTING, ConnectionState.CONNECTING, ConnectionState.RECONNECTING,
            ) and time.perf_counter() - self._started < self.config.connect_timeout_s  # fmt: skip
            return BridgeStatus(
                state=self._state,
                last_error=self._last_error,
                weights_id=str(self._model.get("weights_id", "")),
                random_weights=bool(self._model.get("random_weights", False)),
                max_disparity=float(self._model.get("max_disparity", 0) or 0),
                in_flight=len(self._in_flight),
                pending=0 if self._mailbox is None else 1,
                connections=self._connections,
                loop_cpu_s=self._loop_cpu_s,
                waiting_s=0.0 if oldest is None else time.perf_counter() - oldest,
                first_connecting=starting,
            )

    def stop(self, timeout: float = 10.0) -> None:
        """End the stream and the thread (frames in flight are reported lost)."""
        loop, task = self._loop, self._task
        if loop is not None and task is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(task.cancel)
        self._thread.join(timeout)
        self._publisher.shutdown(wait=True)

    # ------------------------------------------------------------------ loop side

    def _run_thread(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        # Loop objects are made inside the running loop (never "attached to a different loop").
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._task = asyncio.current_task()
        self._ready.set()
        grace = self.config.connect_timeout_s - (time.perf_counter() - self._started)
        self._loop.call_later(max(grace, 0.0), self._start_over)
        backoff = self.config.reconnect_initial_s
        try:
            while True:
                answered = await self._session()
                if self.status().state == ConnectionState.FAILED:
                    await asyncio.Event().wait()  # stay failed until stopped
                backoff = self.config.reconnect_initial_s if answered else backoff
                wait = backoff * random.uniform(0.8, 1.2)  # jitter: robots of a fleet do not retry in step
                self._set_state(ConnectionState.RECONNECTING, f"{self._last_error}; retrying in {wait:.1f} s")
                await asyncio.sleep(wait)
                backoff = min(backoff * 2, self.config.reconnect_max_s)
        except asyncio.CancelledError:
            pass
        finally:
            self._set_state(ConnectionState.STOPPED, "stopped")
            if self._mailbox is not None:
                self._on_skipped(self._mailbox)
                self._mailbox = None

    def _check_stall(self, job: Job) -> None:
        """``on_stall`` when ``job`` is still unanswered ``stall_after_s`` after it was sent."""
        with self._lock:  # by identity: a Job's == would compare its frames' pixels
            waiting = any(j is job for j in self._in_flight)
        if waiting and self._on_stall is not None:
            self._on_stall()

    def _start_over(self) -> None:
        """``on_stall`` when the start's grace ends without a connection (no longer "connecting")."""
        with self._lock:
            never = self._connections == 0
        if never and self._on_stall is not None:
            self._on_stall()

    def _put(self, job: Job) -> None:
        assert self._wake is not None
        old, self._mailbox = self._mailbox, job
        self._wake.set()
        if old is not None:
            self._on_skipped(old)

    def _set_state(self, state: ConnectionState, message: str) -> None:
        with self._lock:
            changed = state != self._state
            self._state = state
        if changed:
            self._on_state(state, message)

    async def _frames(self, session: int) -> AsyncIterator[Frame]:
        """The stream's requests: the mailbox's pair whenever a slot is free.

        grpc.aio may keep reading a failed call's request iterator for a while: a generator
        whose session ended must not take the next session's pairs, so it checks its session."""
        assert self._wake is not None and self._loop is not None
        while True:
            while self._mailbox is None or len(self._in_flight) >= self.config.max_in_flight:
                if session != self._session_id:
                    return
                self._wake.clear()
                await self._wake.wait()
            if session != self._session_id:
                return
            job, self._mailbox = self._mailbox, None
            job.sent = time.perf_counter()
            with self._lock:
                self._in_flight.append(job)
            if self._on_stall is not None:  # a timer of this loop: no periodic wake-up anywhere
                self._loop.call_later(self.stall_after_s, self._check_stall, job)
            yield job.frame

    async def _session(self) -> bool:
        """One connection: GetModelInfo, then one stream until it ends. True if a frame was answered."""
        assert self._loop is not None and self._wake is not None
        self._set_state(ConnectionState.CONNECTING, f"connecting to {self.config.target}")
        try:
            client = AsyncStereoClient(self.config.target, **self.config.client_arguments())
        except TlsConfigError as exc:
            self._last_error = str(exc)
            self._set_state(ConnectionState.FAILED, str(exc))
            return False
        answered = False
        try:
            info = await client.model_info(timeout=self.config.connect_timeout_s)
            with self._lock:
                self._model = info
                self._connections += 1
            self._set_state(
                ConnectionState.CONNECTED,
                f"connected to {self.config.target}: weights {info.get('weights_id', '?')}, "
                f"max disparity {info.get('max_disparity', '?')}",
            )
            async for result in client.stream_predict(self._frames(self._session_id)):
                with self._lock:
                    job = self._in_flight.popleft()
                job.answered = time.perf_counter()
                self._loop_cpu_s = time.thread_time()  # this thread's CPU so far (it runs nothing else)
                answered = True
                await self._loop.run_in_executor(self._publisher, self._deliver, job, result)
                self._wake.set()  # a slot is free
            self._last_error = "the service ended the stream"
        except StereoClientError as exc:
            self._last_error = f"{exc.code}{f' ({exc.reason})' if exc.reason else ''}: {exc.message}"
        except asyncio.CancelledError:
            self._last_error = "stopped"
            raise
        except Exception as exc:  # never let the link die of an unexpected error: report, reconnect
            logger.exception("service stream failed")
            self._last_error = f"{type(exc).__name__}: {exc}"
        finally:
            self._session_id += 1
            self._wake.set()  # lets this session's request generator see that it ended
            with self._lock:
                lost, self._in_flight = list(self._in_flight), deque()
            if lost:
                self._on_lost(lost, self._last_error)
            await client.close()
        return answered

    def _deliver(self, job: Job, result: StereoResult) -> None:
        try:
            self._on_result(job, result)
        except Exception:  # a failed publish must not end the stream
            logger.exception("handling the answer for frame %s failed", job.frame.frame_id)
