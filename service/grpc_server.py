"""The gRPC front-end: a thin ``grpc.aio`` adapter over the engine (``cfnet.v1.StereoDepthService``).

It runs in the front-end process and event loop, beside the FastAPI app, on its own port.
Each method parses its request itself (the handlers take raw bytes, so bytes that are not the
request message get INVALID_ARGUMENT rather than grpc's UNKNOWN), decodes the images in a
sized thread pool, awaits ``engine.infer`` and serialises the answer in the pool, so the
event loop never does more than bookkeeping. Every :class:`ServiceError` becomes a status code
in one place (:meth:`GrpcFrontEnd._abort`), from the class's ``grpc_code``.

Streams keep at most ``grpc_stream_window`` frames of a call in flight (decoding, queued or
running); more frames wait in the call, where a ``SKIP_POLICY_SKIP_STALE`` frame is answered
as skipped when a newer one arrives. A frame's error is answered in that frame's result and
the stream goes on. Health (``grpc.health.v1``) follows the engine's readiness through its
listener; draining turns it NOT_SERVING for good, ends the bidirectional streams after their
received frames are answered (UNAVAILABLE, so robots reconnect elsewhere) and stops the server
within the grace period.

An inference call is admitted by the engine (:class:`service.engine.Admission`) when it arrives,
before its first message is read: a server interceptor takes the admission in the call's own
task, so a Predict whose message is still arriving, or a PredictSequence still sending frames,
when the drain begins is answered in full, and a call that arrives after it gets
UNAVAILABLE/``draining``. The server keeps listening (refusing) until the admitted calls are
answered and only then stops, since grpc cancels calls that arrive once its stop began.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import itertools
import logging
import math
import time
from collections import deque
from collections.abc import AsyncIterator, Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, NoReturn

import grpc
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from service.engine import RANDOM_WEIGHTS_WARNING, Admission, EngineResult, ListenableEngine
from service.errors import (
    DeadlineExceededError,
    DrainingError,
    InvalidParameterError,
    OverloadedError,
    PayloadTooLargeError,
    ServiceError,
)
from service.grpc_messages import decode_frame_images, map_message, mask_message
from service.metrics import Metrics
from service.options import InferenceOptions, resolve_deadline, resolve_request_id
from service.settings import Settings
from service.stubs import SERVICE_NAME, pb

logger = logging.getLogger(__name__)
access_logger = logging.getLogger("service.access")

TRANSPORT = "grpc"
#: Room kept in a PredictSequence response for its framing beyond the results' own sizes.
_RESPONSE_SLACK_BYTES = 4096
#: The methods that run the model, admitted by the engine on arrival (GetModelInfo is not).
INFERENCE_METHODS = ("Predict", "PredictSequence", "StreamPredict")
#: What :class:`_AdmitOnArrival` decided for the call of the current task: its admission, or the
#: refusal to raise once the handler runs.
_ARRIVAL: contextvars.ContextVar[Admission | ServiceError | None] = contextvars.ContextVar(
    "cfnet_grpc_arrival", default=None
)


def status_code(error: ServiceError) -> grpc.StatusCode:
    """The gRPC status of an engine error (its class's ``grpc_code``)."""
    return grpc.StatusCode[error.grpc_code]


def server_options(settings: Settings) -> list[tuple[str, int]]:
    """Channel arguments of the server: message limits, keepalive for flaky links, connection age."""
    age: list[tuple[str, int]] = []
    if settings.grpc_max_connection_age_s > 0:
        # Clients with a dns:/// target and round_robin look the name up again only when a
        # connection closes: ageing connections out is how replicas added by a scale-up get calls.
        # The grace is unbounded so a robot's long StreamPredict is never cut; new calls move over.
        age = [
            ("grpc.max_connection_age_ms", int(settings.grpc_max_connection_age_s * 1000)),
            ("grpc.max_connection_age_grace_ms", 2**31 - 1),
        ]
    return [
        *age,
        ("grpc.max_receive_message_length", settings.grpc_max_message_bytes),
        ("grpc.max_send_message_length", settings.grpc_max_message_bytes),
        ("grpc.keepalive_time_ms", int(settings.grpc_keepalive_time_s * 1000)),
        ("grpc.keepalive_timeout_ms", int(settings.grpc_keepalive_timeout_s * 1000)),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.max_pings_without_data", 0),
        # Accept client keepalive pings every 5 s or slower, and never GOAWAY a robot for pinging.
        ("grpc.http2.min_ping_interval_without_data_ms", 5000),
        ("grpc.http2.max_ping_strikes", 0),
    ]


class _AdmitOnArrival(grpc.aio.ServerInterceptor):
    """Admits each inference call the moment it arrives, before its request message is read.

    grpc.aio runs the interceptors and then the handler in one task per call (so a context
    variable carries the admission to the handler), and a unary handler only starts once its
    whole message has arrived. The admission is released when that task ends, whatever happened
    to the call (the handler releases it earlier when it returns).
    """

    def __init__(self, engine: ListenableEngine, calls: set[asyncio.Task[Any]]) -> None:
        self._engine = engine
        self._methods = frozenset(f"/{SERVICE_NAME}/{name}" for name in INFERENCE_METHODS)
        #: The tasks of the admitted calls not yet ended (the front-end's drain waits for them).
        self._calls = calls

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        if handler_call_details.method in self._methods:
            task = asyncio.current_task()
            try:
                admission = self._engine.admit()
            except DrainingError as error:
                _ARRIVAL.set(error)
            else:
                if task is None:  # pragma: no cover - grpc.aio always runs calls in a task
                    admission.release()
                else:
                    self._calls.add(task)

                    def ended(done: asyncio.Task[Any]) -> None:
                        admission.release()
                        self._calls.discard(done)

                    task.add_done_callback(ended)
                    _ARRIVAL.set(admission)
        return await continuation(handler_call_details)


@dataclass
class _Call:
    """One RPC: its method, request id, start and (monotonic) deadline, and its admission."""

    method: str
    request_id: str
    started: float
    deadline: float | None
    frames: int = 0
    admission: Admission | None = None
    closed: bool = False


@dataclass(eq=False)
class _Slot:
    """One frame of a streaming call, from its arrival to its answer."""

    index: int
    received_at: float
    frame: Any | None  # pb.StereoFrame; None when the message did not parse
    skippable: bool
    answer: asyncio.Future[Any] = field(default_factory=lambda: asyncio.get_running_loop().create_future())

    @property
    def frame_id(self) -> str:
        return "" if self.frame is None else str(self.frame.frame_id)


class GrpcFrontEnd:
    """The ``grpc.aio`` server with the StereoDepthService, health and reflection.

    Build it with :func:`create_grpc_server` inside the running event loop.
    """

    def __init__(self, engine: ListenableEngine, metrics: Metrics, settings: Settings) -> None:
        self.engine = engine
        self.metrics = metrics
        self.settings = settings
        self.port = 0
        self._pool = ThreadPoolExecutor(max_workers=settings.decode_threads, thread_name_prefix="cfnet-grpc-codec")
        #: Tasks of the admitted inference calls still running, from their arrival (see stop()).
        self._calls: set[asyncio.Task[Any]] = set()
        self._server = grpc.aio.server(
            options=server_options(settings), interceptors=(_AdmitOnArrival(engine, self._calls),)
        )
        self.health = health.aio.HealthServicer()
        self._health_dirty = asyncio.Event()
        self._drain = asyncio.Event()
        self._background: set[asyncio.Task[Any]] = set()
        self._stop_task: asyncio.Task[None] | None = None
        self._stopped = False
        handlers = {
            "Predict": grpc.unary_unary_rpc_method_handler(self._unary("Predict", self._predict)),
            "PredictSequence": grpc.stream_unary_rpc_method_handler(
                self._unary("PredictSequence", self._predict_sequence)
            ),
            "StreamPredict": grpc.stream_stream_rpc_method_handler(self._streaming("StreamPredict", self._stream)),
            "GetModelInfo": grpc.unary_unary_rpc_method_handler(self._unary("GetModelInfo", self._model_info)),
        }
        # No request deserializer and no response serializer: the handlers get and return bytes.
        self._server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self._server)
        reflection.enable_server_reflection(
            (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME),
            self._server,
        )
        engine.add_listener(self._on_engine_change)

    # ------------------------------------------------------------------ lifecycle

    def bind(self) -> int:
        address = f"{self.settings.host}:{self.settings.grpc_port}"
        try:
            port = self._server.add_insecure_port(address)
        except RuntimeError as exc:
            raise RuntimeError(f"cannot bind the gRPC server to {address}: {exc}") from exc
        if port == 0:
            raise RuntimeError(f"cannot bind the gRPC server to {address}")
        self.port = int(port)
        return self.port

    async def start(self) -> None:
        await self._server.start()
        self._spawn(self._health_loop(), "cfnet-grpc-health")
        self._health_dirty.set()
        logger.info(
            "gRPC listening on %s:%d (%s, health, reflection; max message %d bytes)",
            self.settings.host,
            self.port,
            SERVICE_NAME,
            self.settings.grpc_max_message_bytes,
        )

    def begin_shutdown(self, grace_s: float | None = None) -> None:
        """From a signal handler: health NOT_SERVING, end streams, stop within the grace period."""
        self._drain.set()
        self._health_dirty.set()
        if self._stop_task is None:
            self._stop_task = asyncio.get_running_loop().create_task(self.stop(grace_s), name="cfnet-grpc-stop")

    async def stop(self, grace_s: float | None = None) -> None:
        """Stop accepting calls, let in-flight calls finish within ``grace_s``, then close."""
        if self._stop_task is not None and asyncio.current_task() is not self._stop_task:
            await asyncio.shield(self._stop_task)
            return
        if self._stopped:
            return
        self._stopped = True
        self._drain.set()
        grace = self.settings.shutdown_grace_s if grace_s is None else grace_s
        await self.health.enter_graceful_shutdown()
        end = time.monotonic() + grace
        # Serve on until the admitted calls are answered, refusing new ones with UNAVAILABLE/draining
        # (which robots retry elsewhere): grpc's own stop cancels calls that arrive after it began
        # (CANCELLED, which they do not retry). Only then stop, for what is left of the grace period.
        if self._calls:
            logger.info("gRPC: draining, %d admitted call(s) have %.0f s", len(self._calls), grace)
        while self._calls and time.monotonic() < end:
            await asyncio.wait(set(self._calls), timeout=max(0.0, end - time.monotonic()))
        remaining = max(0.0, end - time.monotonic())
        logger.info("gRPC: stopping, in-flight calls have %.0f s", remaining)
        await self._server.stop(remaining)
        for task in list(self._background):
            task.cancel()
        await asyncio.gather(*self._background, return_exceptions=True)
        self._pool.shutdown(wait=False, cancel_futures=True)
        logger.info("gRPC stopped")

    def _spawn(self, coro: Awaitable[Any], name: str) -> asyncio.Task[Any]:
        task = asyncio.ensure_future(coro)
        task.set_name(name)
        self._background.add(task)
        task.add_done_callback(self._background.discard)
        return task

    def _on_engine_change(self) -> None:
        if self.engine.draining:
            self._drain.set()
        self._health_dirty.set()

    async def _health_loop(self) -> None:
        serving = health_pb2.HealthCheckResponse.SERVING
        not_serving = health_pb2.HealthCheckResponse.NOT_SERVING
        last: int | None = None
        while True:
            await self._health_dirty.wait()
            self._health_dirty.clear()
            if self._drain.is_set() or self.engine.draining:
                await self.health.enter_graceful_shutdown()
                logger.info("gRPC health: NOT_SERVING (draining)")
                return
            status = serving if self.engine.ready else not_serving
            if status != last:
                for name in ("", SERVICE_NAME):
                    await self.health.set(name, status)
                logger.info("gRPC health: %s", health_pb2.HealthCheckResponse.ServingStatus.Name(status))
                last = status

    # ------------------------------------------------------------------ the edge

    def _open(self, method: str, context: grpc.aio.ServicerContext) -> _Call:
        started = time.monotonic()
        given = ""
        for key, value in context.invocation_metadata() or ():
            if key == "x-request-id" and isinstance(value, str):
                given = value
        request_id = resolve_request_id(given)
        remaining = context.time_remaining()
        deadline = None if remaining is None else started + max(0.0, float(remaining))
        return _Call(method=method, request_id=request_id, started=started, deadline=deadline)

    def _admit(self, call: _Call) -> None:
        """Give an inference call the admission its arrival took; raise the refusal if there was one."""
        arrival = _ARRIVAL.get()
        _ARRIVAL.set(None)
        if isinstance(arrival, ServiceError):
            raise arrival
        # No arrival (the interceptor did not run for this task): admit now.
        call.admission = arrival if arrival is not None else self.engine.admit()

    def _close(self, call: _Call, status: str) -> None:
        """Release the call's admission, count it and write its access-log line (once)."""
        if call.closed:
            return
        call.closed = True
        if call.admission is not None:
            call.admission.release()
        elapsed = time.monotonic() - call.started
        self.metrics.request_duration.labels(TRANSPORT, call.method, status).observe(elapsed)
        self.metrics.requests.labels(TRANSPORT, call.method, status).inc()
        level = logging.INFO if call.method != "GetModelInfo" else logging.DEBUG
        access_logger.log(
            level,
            "grpc %s %s %.3fs",
            call.method,
            status,
            elapsed,
            extra={
                "request_id": call.request_id,
                "status": status,
                "total_s": round(elapsed, 4),
                "frames": call.frames,
            },
        )

    async def _abort(self, context: grpc.aio.ServicerContext, error: ServiceError, request_id: str) -> NoReturn:
        trailers: list[tuple[str, str]] = [("cfnet-error", error.code), ("x-request-id", request_id)]
        if isinstance(error, OverloadedError):
            retry = max(1.0, math.ceil(error.retry_after_s or 1.0))
            trailers += [("retry-after-s", str(int(retry))), ("grpc-retry-pushback-ms", str(int(retry * 1000)))]
        if error.http_status >= 500:
            logger.warning("gRPC call failed: %s: %s", error.code, error.detail)
        await context.abort(status_code(error), error.detail, trailing_metadata=tuple(trailers))
        raise AssertionError("context.abort returned")  # pragma: no cover - abort always raises

    def _unary(
        self, method: str, body: Callable[[Any, grpc.aio.ServicerContext, _Call], Awaitable[bytes]]
    ) -> Callable[[Any, grpc.aio.ServicerContext], Awaitable[bytes]]:
        async def behavior(request: Any, context: grpc.aio.ServicerContext) -> bytes:
            call = self._open(method, context)
            status = "UNKNOWN"
            try:
                if method in INFERENCE_METHODS:
                    self._admit(call)
                response = await body(request, context, call)
                # Headers go out with the answer, not before the work: a proxy that has relayed no
                # response headers can still resend the call to another replica, or answer
                # UNAVAILABLE, when this one dies mid-call; after headers it can only reset the
                # stream, which clients see as INTERNAL and do not retry.
                await context.send_initial_metadata((("x-request-id", call.request_id),))
                status = "OK"
                return response
            except ServiceError as error:
                status = error.grpc_code
                self._close(call, status)  # before abort sends the status: metrics match what clients saw
                await self._abort(context, error, call.request_id)
            except asyncio.CancelledError:
                status = "CANCELLED"
                raise
            except grpc.aio.AbortError:
                status = context.code().name if context.code() is not None else "UNKNOWN"
                raise
            except Exception as exc:
                status = "INTERNAL"
                logger.exception("gRPC %s %s: unexpected error", method, call.request_id)
                self._close(call, status)
                await context.abort(grpc.StatusCode.INTERNAL, f"internal error ({type(exc).__name__})")
                raise  # pragma: no cover - abort raises
            finally:
                self._close(call, status)

        return behavior

    def _streaming(
        self, method: str, body: Callable[[Any, grpc.aio.ServicerContext, _Call], AsyncIterator[bytes]]
    ) -> Callable[[Any, grpc.aio.ServicerContext], AsyncIterator[bytes]]:
        async def behavior(requests: Any, context: grpc.aio.ServicerContext) -> AsyncIterator[bytes]:
            call = self._open(method, context)
            status = "UNKNOWN"
            try:
                if method in INFERENCE_METHODS:
                    self._admit(call)
                headers_sent = False
                async for response in body(requests, context, call):
                    if not headers_sent:  # with the first answer (see _unary)
                        await context.send_initial_metadata((("x-request-id", call.request_id),))
                        headers_sent = True
                    yield response
                status = "OK"
            except ServiceError as error:
                status = error.grpc_code
                self._close(call, status)  # before abort sends the status: metrics match what clients saw
                await self._abort(context, error, call.request_id)
            except (asyncio.CancelledError, GeneratorExit):
                status = "CANCELLED"
                raise
            except grpc.aio.AbortError:
                status = context.code().name if context.code() is not None else "UNKNOWN"
                raise
            except Exception as exc:
                status = "INTERNAL"
                logger.exception("gRPC %s %s: unexpected error", method, call.request_id)
                self._close(call, status)
                await context.abort(grpc.StatusCode.INTERNAL, f"internal error ({type(exc).__name__})")
                raise  # pragma: no cover - abort raises
            finally:
                self._close(call, status)

        return behavior

    # ------------------------------------------------------------------ frames

    async def _in_pool(self, fn: Callable[..., Any], *args: Any) -> Any:
        return await asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)

    async def _parse(self, message_type: Any, data: Any) -> Any:
        if not isinstance(data, bytes | bytearray | memoryview):
            raise InvalidParameterError(f"expected the bytes of a {message_type.DESCRIPTOR.full_name}")
        try:
            return await self._in_pool(message_type.FromString, bytes(data))
        except (DecodeError, ValueError) as exc:
            raise InvalidParameterError(
                f"the message ({len(data)} bytes) does not parse as {message_type.DESCRIPTOR.full_name}: {exc}"
            ) from None

    def _options(self, frame: Any, received_at: float, call: _Call) -> tuple[InferenceOptions, float]:
        def opt(name: str) -> float | None:
            return float(getattr(frame, name)) if frame.HasField(name) else None

        options = InferenceOptions.create(opt("focal_px"), opt("baseline_m"), opt("max_uncertainty"))
        deadline = resolve_deadline(opt("timeout_s"), self.settings, now=received_at)
        if call.deadline is not None:
            deadline = min(deadline, call.deadline)
        return options, deadline

    async def _run_frame(self, call: _Call, frame: Any, index: int, received_at: float) -> Any:
        """The ``pb.FrameResult`` of one frame; raises :class:`ServiceError`."""
        request_id = call.request_id if call.method == "Predict" else f"{call.request_id}:{index}"
        fields: dict[str, Any] = {"request_id": request_id, "frame": index}
        status = "UNKNOWN"
        self.metrics.in_flight.inc()
        try:
            options, deadline = self._options(frame, received_at, call)
            s = self.settings
            left, right = await self._in_pool(decode_frame_images, frame, s.max_image_pixels, s.max_upload_bytes)
            height, width = int(left.shape[0]), int(left.shape[1])
            fields.update(height=height, width=width)
            if time.monotonic() >= deadline:
                self.metrics.deadline_expired.inc()
                raise DeadlineExceededError("the deadline passed while the frame waited in its stream or decoded")
            result = await self.engine.infer(left, right, options, deadline, request_id, call.admission)
            fields.update(
                batch_size=result.batch_size,
                queue_wait_s=round(result.queue_wait_s, 4),
                inference_s=round(result.inference_s, 4),
                ipc_s=round(result.ipc_s, 5),
            )
            message = await self._in_pool(
                _frame_result, result, str(frame.frame_id), index, request_id, height, width, received_at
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

    async def _answer(self, call: _Call, slot: _Slot, error: ServiceError | None = None) -> Any:
        """The result of a stream's frame, its error turned into an error result."""
        try:
            if error is not None:
                raise error
            assert slot.frame is not None
            return await self._run_frame(call, slot.frame, slot.index, slot.received_at)
        except ServiceError as exc:
            return _error_result(slot.frame_id, slot.index, exc)

    # ------------------------------------------------------------------ methods

    async def _predict(self, data: Any, context: grpc.aio.ServicerContext, call: _Call) -> bytes:
        request = await self._parse(pb.PredictRequest, data)
        if not request.HasField("frame"):
            raise InvalidParameterError("PredictRequest.frame is missing")
        call.frames = 1
        result = await self._run_frame(call, request.frame, 0, call.started)
        return bytes(await self._in_pool(pb.PredictResponse(result=result).SerializeToString))

    async def _model_info(self, data: Any, context: grpc.aio.ServicerContext, call: _Call) -> bytes:
        await self._parse(pb.GetModelInfoRequest, data)
        message = model_info_message(self.engine.model_info(), self.settings)
        return bytes(message.SerializeToString())

    async def _predict_sequence(self, requests: Any, context: grpc.aio.ServicerContext, call: _Call) -> bytes:
        stream = _FrameStream(self, call, pb.PredictSequenceRequest, hold_results=True)
        budget = self.settings.grpc_max_message_bytes - _RESPONSE_SLACK_BYTES
        size = 0
        results = []
        async with stream.running(requests):
            async for slot, result in stream.results():
                item = result.ByteSize() + 8
                if result.status == pb.FRAME_STATUS_OK and size + item > budget:
                    result = _error_result(
                        slot.frame_id,
                        slot.index,
                        PayloadTooLargeError(
                            f"the PredictSequence response would exceed the message limit of "
                            f"{self.settings.grpc_max_message_bytes} bytes at frame {slot.index}; "
                            "use StreamPredict for long runs"
                        ),
                    )
                    item = result.ByteSize() + 8
                size += item
                self._count_frame(call, result)
                results.append(result)
        return bytes(await self._in_pool(pb.PredictSequenceResponse(results=results).SerializeToString))

    async def _stream(self, requests: Any, context: grpc.aio.ServicerContext, call: _Call) -> AsyncIterator[bytes]:
        stream = _FrameStream(self, call, pb.StreamPredictRequest, hold_results=False)
        async with stream.running(requests):
            async for _slot, result in stream.results():
                self._count_frame(call, result)
                yield bytes(await self._in_pool(pb.StreamPredictResponse(result=result).SerializeToString))
        if stream.drained:
            raise DrainingError(
                f"the server is draining: answered the {call.frames} frame(s) received; reconnect to continue"
            )

    def _count_frame(self, call: _Call, result: Any) -> None:
        if result.status == pb.FRAME_STATUS_OK:
            status = "OK"
        elif result.status == pb.FRAME_STATUS_SKIPPED:
            status = "SKIPPED"
        else:
            status = _CODE_NAMES.get(int(result.error.code), "UNKNOWN")
        self.metrics.stream_frames.labels(TRANSPORT, call.method, status).inc()


class _FrameStream:
    """The frames of one streaming call: read, windowed, answered in order (see the module doc)."""

    def __init__(self, front: GrpcFrontEnd, call: _Call, request_type: Any, hold_results: bool) -> None:
        self.front = front
        self.call = call
        self.request_type = request_type
        self.window = front.settings.grpc_stream_window
        #: PredictSequence holds every result until the end; StreamPredict bounds unsent ones.
        self.max_unanswered = None if hold_results else 4 * self.window
        self.pending: deque[_Slot] = deque()
        self.in_flight = 0
        self.unanswered = 0
        self.order: asyncio.Queue[_Slot | None] = asyncio.Queue()
        self.room = asyncio.Event()
        self.tasks: set[asyncio.Task[None]] = set()
        self.drained = False
        self.reader_error: BaseException | None = None
        self._indices = itertools.count()

    @contextlib.asynccontextmanager
    async def running(self, requests: Any) -> AsyncIterator[None]:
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
        await self.front._drain.wait()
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

    async def _read(self, requests: Any) -> None:
        try:
            async for data in requests:
                received_at = time.monotonic()
                index = next(self._indices)
                self.call.frames = index + 1
                try:
                    message = await self.front._parse(self.request_type, data)
                    error: ServiceError | None = None
                    if not message.HasField("frame"):
                        error = InvalidParameterError(f"{self.request_type.DESCRIPTOR.name}.frame is missing")
                except ServiceError as exc:
                    message, error = None, exc
                frame = None if message is None else message.frame
                skippable = getattr(message, "skip_policy", 0) == pb.SKIP_POLICY_SKIP_STALE
                slot = _Slot(index=index, received_at=received_at, frame=frame, skippable=skippable)
                self.unanswered += 1
                self.order.put_nowait(slot)
                if error is not None:
                    slot.answer.set_result(_error_result(slot.frame_id, index, error))
                else:
                    self._skip_stale(slot)
                    self.pending.append(slot)
                    self._pump()
                self._update_room()
                await self.room.wait()
        except asyncio.CancelledError:
            if not self.drained:
                raise
        except Exception as exc:
            self.reader_error = exc
        finally:
            self.order.put_nowait(None)

    def _skip_stale(self, newer: _Slot) -> None:
        kept: deque[_Slot] = deque()
        for slot in self.pending:
            if slot.skippable:
                reason = (
                    f"stale: frame {newer.index} ({newer.frame_id!r}) arrived while this frame waited for room "
                    f"in the stream's window of {self.window} frame(s) in flight"
                )
                slot.answer.set_result(_skipped_result(slot.frame_id, slot.index, reason))
                self.front.metrics.skipped_frames.labels(TRANSPORT, self.call.method, "stale").inc()
            else:
                kept.append(slot)
        self.pending = kept

    def _pump(self) -> None:
        while self.pending and self.in_flight < self.window:
            slot = self.pending.popleft()
            self.in_flight += 1
            task = asyncio.ensure_future(self._run(slot))
            self.tasks.add(task)
            task.add_done_callback(self.tasks.discard)
        self._update_room()

    async def _run(self, slot: _Slot) -> None:
        try:
            result = await self.front._answer(self.call, slot)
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
                    _error_result(slot.frame_id, slot.index, ServiceError(f"internal error ({type(exc).__name__})"))
                )
        finally:
            self.in_flight -= 1
            self._pump()

    async def results(self) -> AsyncIterator[tuple[_Slot, Any]]:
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


# ----------------------------------------------------------------------------- messages


#: gRPC status names by their numeric code.
_CODE_NAMES: dict[int, str] = {status.value[0]: status.name for status in grpc.StatusCode}


def _error_result(frame_id: str, index: int, error: ServiceError) -> Any:
    retry = error.retry_after_s if isinstance(error, OverloadedError) else None
    return pb.FrameResult(
        frame_id=frame_id,
        index=index,
        status=pb.FRAME_STATUS_ERROR,
        error=pb.FrameError(
            code=status_code(error).value[0],
            reason=error.code,
            message=error.detail,
            retry_after_s=float(max(1, math.ceil(retry))) if retry else 0.0,
        ),
    )


def _skipped_result(frame_id: str, index: int, reason: str) -> Any:
    return pb.FrameResult(frame_id=frame_id, index=index, status=pb.FRAME_STATUS_SKIPPED, skip_reason=reason)


def _frame_result(
    result: EngineResult, frame_id: str, index: int, request_id: str, height: int, width: int, received_at: float
) -> Any:
    """``pb.FrameResult`` of an engine result (copies the maps: run it in the pool)."""
    message = pb.FrameResult(
        frame_id=frame_id,
        index=index,
        status=pb.FRAME_STATUS_OK,
        disparity=map_message(result.disparity),
        uncertainty=map_message(result.uncertainty),
        metadata=pb.ResultMetadata(
            request_id=request_id,
            height=height,
            width=width,
            weights_id=result.weights_id,
            random_weights=result.random_weights,
            device=result.device,
            batch_size=result.batch_size,
            batch_id=result.batch_id,
            warning=RANDOM_WEIGHTS_WARNING if result.random_weights else "",
        ),
    )
    if result.depth is not None:
        message.depth.CopyFrom(map_message(result.depth))
    if result.valid is not None:
        message.valid.CopyFrom(mask_message(result.valid))
    timings = message.metadata.timings
    timings.queue_wait_s = result.queue_wait_s
    timings.inference_s = result.inference_s
    timings.ipc_s = result.ipc_s
    timings.total_s = time.monotonic() - received_at
    return message


def model_info_message(info: dict[str, Any], settings: Settings) -> Any:
    """``pb.GetModelInfoResponse`` of ``engine.model_info()`` (the GET /v1/model document)."""
    batching = info.get("batching", {})
    limits = info.get("limits", {})
    return pb.GetModelInfoResponse(
        architecture=str(info.get("architecture", "")),
        max_disparity=int(info.get("max_disparity") or 0),
        activation=str(info.get("activation") or ""),
        precision=str(info.get("precision") or ""),
        precision_requested=str(info.get("precision_requested") or ""),
        precision_note=str(info.get("precision_note") or ""),
        backend=str(info.get("backend") or ""),
        model_file=str(info.get("model_file") or ""),
        cuda_graphs=bool(info.get("cuda_graphs", False)),
        weights_id=str(info.get("weights_id") or ""),
        random_weights=bool(info.get("random_weights", False)),
        checkpoint=str(info.get("checkpoint") or ""),
        devices=[str(d) for d in info.get("devices", [])],
        ready=bool(info.get("ready", False)),
        draining=bool(info.get("draining", False)),
        workers=[
            pb.WorkerInfo(
                index=int(w.get("index", 0)),
                device=str(w.get("device", "")),
                state=str(w.get("state", "")),
                pid=int(w.get("pid") or 0),
                restarts=int(w.get("restarts", 0)),
                threads=int(w.get("threads", 0)),
                batches_in_flight=int(w.get("batches_in_flight", 0)),
                error=str(w.get("error", "")),
            )
            for w in info.get("workers", [])
        ],
        batching=pb.BatchingInfo(
            max_batch_size=int(batching.get("max_batch_size", 0)),
            max_wait_ms=float(batching.get("max_wait_ms", 0.0)),
            queue_size=int(batching.get("queue_size", 0)),
            batches_per_worker=int(batching.get("batches_per_worker", 0)),
            bucketing=str(batching.get("bucketing", "")),
        ),
        limits=pb.LimitsInfo(
            min_side_px=int(limits.get("min_side_px", 0)),
            max_image_pixels=int(limits.get("max_image_pixels", 0)),
            max_upload_bytes=int(limits.get("max_upload_bytes", 0)),
            default_timeout_s=float(limits.get("default_timeout_s", 0.0)),
            max_timeout_s=float(limits.get("max_timeout_s", 0.0)),
            max_message_bytes=settings.grpc_max_message_bytes,
            stream_window=settings.grpc_stream_window,
        ),
        warning=str(info.get("warning") or ""),
    )


async def create_grpc_server(
    engine: ListenableEngine, metrics: Metrics, settings: Settings
) -> tuple[GrpcFrontEnd, int]:
    """The gRPC front-end bound to ``settings.host:grpc_port`` (0: a free port) and its port.

    Call it inside the running event loop; then ``await front.start()``.
    """
    front = GrpcFrontEnd(engine, metrics, settings)
    port = front.bind()
    return front, port
