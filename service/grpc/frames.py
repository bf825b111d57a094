"""One frame's way through the gRPC front-end: parse, options, decode, infer, answer.

:class:`FrameRunner` does the CPU work (parsing, decoding, serialising) in the front-end's
sized thread pool, so the event loop only keeps the books; it turns a ``pb.StereoFrame`` into
``pb.FrameResult`` or raises the engine's :class:`ServiceError`, and counts and logs each frame.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from concurrent.futures import Executor
from functools import partial
from typing import TypeVar

from google.protobuf.message import DecodeError, Message

from service.engine import ListenableEngine
from service.errors import DeadlineExceededError, InvalidParameterError, ServiceError
from service.grpc.builders import error_result, frame_result
from service.grpc.edge import Call
from service.grpc.images import decode_frame_images
from service.metrics import Metrics
from service.options import InferenceOptions, resolve_deadline
from service.settings import Settings
from service.wire.stubs import pb

access_logger = logging.getLogger("service.access")

T = TypeVar("T")
M = TypeVar("M", bound=Message)


class FrameRunner:
    """Runs the frames of every call of one front-end (its engine, metrics, settings and pool)."""

    def __init__(self, engine: ListenableEngine, metrics: Metrics, settings: Settings, pool: Executor) -> None:
        self.engine = engine
        self.metrics = metrics
        self.settings = settings
        self._pool = pool

    async def in_pool(self, fn: Callable[[], T]) -> T:
        """``fn()`` in the front-end's thread pool (CPU work off the event loop)."""
        return await asyncio.get_running_loop().run_in_executor(self._pool, fn)

    async def parse(self, message_type: type[M], data: object) -> M:
        """``message_type`` parsed from the call's bytes; INVALID_ARGUMENT when they are not one."""
        if not isinstance(data, bytes | bytearray | memoryview):
            raise InvalidParameterError(f"expected the bytes of a {message_type.DESCRIPTOR.full_name}")
        try:
            message: M = await self.in_pool(partial(message_type.FromString, bytes(data)))
            return message
        except (DecodeError, ValueError) as exc:
            raise InvalidParameterError(
                f"the message ({len(data)} bytes) does not parse as {message_type.DESCRIPTOR.full_name}: {exc}"
            ) from None

    def _options(self, frame: pb.StereoFrame, received_at: float, call: Call) -> tuple[InferenceOptions, float]:
        options = InferenceOptions.create(
            frame.focal_px if frame.HasField("focal_px") else None,
            frame.baseline_m if frame.HasField("baseline_m") else None,
            frame.max_uncertainty if frame.HasField("max_uncertainty") else None,
        )
        timeout_s = frame.timeout_s if frame.HasField("timeout_s") else None
        deadline = resolve_deadline(timeout_s, self.settings, now=received_at)
        if call.deadline is not None:
            deadline = min(deadline, call.deadline)
        return options, deadline

    async def run(self, call: Call, frame: pb.StereoFrame, index: int, received_at: float) -> pb.FrameResult:
        """The ``pb.FrameResult`` of one frame; raises :class:`ServiceError`."""
        request_id = call.request_id if call.method == "Predict" else f"{call.request_id}:{index}"
        fields: dict[str, object] = {"request_id": request_id, "frame": index}
        status = "UNKNOWN"
        self.metrics.in_flight.inc()
        try:
            options, deadline = self._options(frame, received_at, call)
            s = self.settings
            left, right = await self.in_pool(
                partial(decode_frame_images, frame, s.max_image_pixels, s.max_upload_bytes)
            )
            height, width = int(left.shape[0]), int(left.shape[1])
            fields.update(height=height, width=width)
            if time.monotonic() >= deadline:
                self.metrics.deadline_expired.inc()
                raise DeadlineExceededError("the deadline passed while the frame waited in its stream or decoded")
            result = await self.engine.infer(left, right, options, deadline, request_id, call.admission)
            fields.update(result.log_fields())
            message = await self.in_pool(
                partial(frame_result, result, frame.frame_id, index, request_id, height, width, received_at)
            )
            status = "OK"
            return message
        except ServiceError as error:
            status = error.grpc_code
            fields["error"] = error.code
            raise
        except asyncio.CancelledError:
            status = "CANCELLED"
            raise
        finally:
            self.metrics.in_flight.dec()
            elapsed = time.monotonic() - received_at
            access_logger.info(
                "grpc %s frame %d %s %.3fs",
                call.method,
                index,
                status,
                elapsed,
                extra={**fields, "status": status, "total_s": round(elapsed, 4)},
            )

    async def answer(
        self, call: Call, frame: pb.StereoFrame, frame_id: str, index: int, received_at: float
    ) -> pb.FrameResult:
        """The result of a stream's frame, its :class:`ServiceError` turned into an error result."""
        try:
            return await self.run(call, frame, index, received_at)
        except ServiceError as exc:
            return error_result(frame_id, index, exc)
