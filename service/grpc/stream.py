"""The window of a streaming call: frames read, kept in flight (at most ``window``), answered in order.

At most ``grpc_stream_window`` frames of a call are in flight (decoding, queued or running);
further frames wait in the call, which stops reading when the window is full (HTTP/2 flow
control pushes back on the client). A frame sent with ``SKIP_POLICY_SKIP_STALE`` that still waits
for room when a newer frame arrives is answered as skipped. A frame's error is answered in its
own result and the stream goes on; results come out in arrival order. PredictSequence holds every
result until the end; StreamPredict bounds the unsent ones (4 windows) and, when the front-end
drains, stops reading and answers what it received.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import time
from collections import deque
from collections.abc import AsyncIterator
from dataclasses import dataclass, field

from service.errors import InvalidParameterError, ServiceError
from service.grpc.builders import error_result, skipped_result
from service.grpc.edge import TRANSPORT, Call
from service.grpc.frames import FrameRunner
from service.metrics import Metrics
from service.wire.stubs import pb

logger = logging.getLogger(__name__)


#: The requests of a streaming call (each carries one frame).
StreamRequest = pb.PredictSequenceRequest | pb.StreamPredictRequest


@dataclass(eq=False)
class Slot:
    """One frame of a streaming call, from its arrival to its answer."""

    index: int
    received_at: float
    #: "" when the message did not parse
    frame_id: str
    skippable: bool
    answer: asyncio.Future[pb.FrameResult] = field(default_factory=lambda: asyncio.get_running_loop().create_future())


@dataclass(eq=False)
class _Waiting:
    """A frame that parsed, waiting for room in the window."""

    slot: Slot
    frame: pb.StereoFrame


class FrameStream:
    """The frames of one streaming call: read, windowed, answered in order (see the module doc).

    ``drain`` is the front-end's drain event: a StreamPredict (``hold_results=False``) stops
    reading when it is set, answers what it received and reports :attr:`drained`.
    """

    def __init__(
        self,
        frames: FrameRunner,
        metrics: Metrics,
        window: int,
        drain: asyncio.Event,
        call: Call,
        request_type: type[StreamRequest],
        hold_results: bool,
    ) -> None:
        self.frames = frames
        self.metrics = metrics
        self._drain = drain
        self.call = call
        self.request_type = request_type
        self.window = window
        #: PredictSequence holds every result until the end; StreamPredict bounds unsent ones.
        self.max_unanswered = None if hold_results else 4 * self.window
        self.pending: deque[_Waiting] = deque()
        self.in_flight = 0
        self.unanswered = 0
        self.order: asyncio.Queue[Slot | None] = asyncio.Queue()
        self.room = asyncio.Event()
        self.tasks: set[asyncio.Task[None]] = set()
        self.drained = False
        self.reader_error: BaseException | None = None
        self._indices = itertools.count()

    @contextlib.asynccontextmanager
    async def running(self, requests: AsyncIterator[bytes]) -> AsyncIterator[None]:
        reader = asyncio.ensure_future(self._read(requests))
        watcher = asyncio.ensure_future(self._watch_drain(reader)) if self.max_unanswered is not None else None
        try:
            yield
        finally:
            for task in (reader, watcher, *self.tasks):
                if task is not None and not task.done():
                    task.cancel()
            await asyncio.gather(reader, *(t for t in (watcher,) if t), *self.tasks, return_exceptions=True)

    async def _watch_drain(self, reader: asyncio.Task[None]) -> None:
        await self._drain.wait()
        if not reader.done():
            self.drained = True
            reader.cancel()

    def _has_room(self) -> bool:
        if len(self.pending) >= self.window:
            return False
        return self.max_unanswered is None or self.unanswered < self.max_unanswered

    def _update_room(self) -> None:
        if self._has_room():
            self.room.set()
        else:
            self.room.clear()

    async def _read(self, requests: AsyncIterator[bytes]) -> None:
        try:
            async for data in requests:
                received_at = time.monotonic()
                index = next(self._indices)
                self.call.frames = index + 1
                try:
                    message = await self.frames.parse(self.request_type, data)
                except ServiceError as error:
                    self._refuse(Slot(index=index, received_at=received_at, frame_id="", skippable=False), error)
                else:
                    self._take(index, received_at, message)
                self._update_room()
                await self.room.wait()
        except asyncio.CancelledError:
            if not self.drained:
                raise
        except Exception as exc:
            self.reader_error = exc
        finally:
            self.order.put_nowait(None)

    def _take(self, index: int, received_at: float, message: StreamRequest) -> None:
        """A parsed frame: into the window, or answered at once when it has no frame."""
        skippable = isinstance(message, pb.StreamPredictRequest) and message.skip_policy == pb.SKIP_POLICY_SKIP_STALE
        slot = Slot(index=index, received_at=received_at, frame_id=message.frame.frame_id, skippable=skippable)
        if not message.HasField("frame"):
            self._refuse(slot, InvalidParameterError(f"{self.request_type.DESCRIPTOR.name}.frame is missing"))
            return
        self._enter(slot)
        self._skip_stale(slot)
        self.pending.append(_Waiting(slot, message.frame))
        self._pump()

    def _refuse(self, slot: Slot, error: ServiceError) -> None:
        """A frame answered with its error at once, in its place in the order."""
        self._enter(slot)
        slot.answer.set_result(error_result(slot.frame_id, slot.index, error))

    def _enter(self, slot: Slot) -> None:
        self.unanswered += 1
        self.order.put_nowait(slot)

    def _skip_stale(self, newer: Slot) -> None:
        kept: deque[_Waiting] = deque()
        for waiting in self.pending:
            slot = waiting.slot
            if slot.skippable:
                reason = (
                    f"stale: frame {newer.index} ({newer.frame_id!r}) arrived while this frame waited for room "
                    f"in the stream's window of {self.window} frame(s) in flight"
                )
                slot.answer.set_result(skipped_result(slot.frame_id, slot.index, reason))
                self.metrics.skipped_frames.labels(TRANSPORT, self.call.method, "stale").inc()
            else:
                kept.append(waiting)
        self.pending = kept

    def _pump(self) -> None:
        while self.pending and self.in_flight < self.window:
            waiting = self.pending.popleft()
            self.in_flight += 1
            task = asyncio.ensure_future(self._run(waiting.slot, waiting.frame))
            self.tasks.add(task)
            task.add_done_callback(self.tasks.discard)
        self._update_room()

    async def _run(self, slot: Slot, frame: pb.StereoFrame) -> None:
        try:
            result = await self.frames.answer(self.call, frame, slot.frame_id, slot.index, slot.received_at)
            if not slot.answer.done():
                slot.answer.set_result(result)
        except asyncio.CancelledError:
            if not slot.answer.done():
                slot.answer.cancel()
            raise
        except Exception as exc:  # a bug: answer the frame rather than hang the stream
            logger.exception("gRPC %s frame %d failed", self.call.method, slot.index)
            if not slot.answer.done():
                slot.answer.set_result(
                    error_result(slot.frame_id, slot.index, ServiceError(f"internal error ({type(exc).__name__})"))
                )
        finally:
            self.in_flight -= 1
            self._pump()

    async def results(self) -> AsyncIterator[tuple[Slot, pb.FrameResult]]:
        """Every frame's result, in arrival order."""
        while True:
            slot = await self.order.get()
            if slot is None:
                break
            result = await slot.answer
            self.unanswered -= 1
            self._update_room()
            yield slot, result
        if self.reader_error is not None:
            raise self.reader_error
