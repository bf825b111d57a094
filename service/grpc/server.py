"""The gRPC front-end: a thin ``grpc.aio`` adapter over the engine (``cfnet.v1.StereoDepthService``).

It runs in the front-end process and event loop, beside the FastAPI app, on its own port.
Each method parses its request itself (the handlers take raw bytes, so bytes that are not the
request message get INVALID_ARGUMENT rather than grpc's UNKNOWN), decodes the images in a
sized thread pool, awaits ``engine.infer`` and serialises the answer in the pool, so the
event loop never does more than bookkeeping. Every :class:`ServiceError` becomes a status code
in one place (the call scope of :mod:`service.grpc.edge`), from the class's ``grpc_code``.

Streams keep at most ``grpc_stream_window`` frames of a call in flight (:mod:`service.grpc.stream`).
Health (``grpc.health.v1``) follows the engine's readiness through its
listener; draining turns it NOT_SERVING for good, ends the bidirectional streams after their
received frames are answered (UNAVAILABLE, so robots reconnect elsewhere) and stops the server
within the grace period.

An inference call is admitted by the engine when it arrives, before its first message is read
(:mod:`service.grpc.admission`). The server keeps listening (refusing) until the admitted calls are
answered and only then stops, since grpc cancels calls that arrive once its stop began.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator, Awaitable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from service.engine import ListenableEngine
from service.errors import DrainingError, InvalidParameterError, PayloadTooLargeError
from service.grpc.admission import AdmitOnArrival
from service.grpc.builders import CODE_NAMES, error_result, model_info_message
from service.grpc.edge import TRANSPORT, Call, CallEdge
from service.grpc.frames import FrameRunner
from service.grpc.stream import FrameStream, StreamRequest
from service.metrics import Metrics
from service.settings import Settings
from service.wire.stubs import SERVICE_NAME, pb

logger = logging.getLogger(__name__)

#: Room kept in a PredictSequence response for its framing beyond the results' own sizes.
_RESPONSE_SLACK_BYTES = 4096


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


class GrpcFrontEnd:
    """The ``grpc.aio`` server with the StereoDepthService, health and reflection.

    Build it inside the running event loop, then :meth:`bind` (``settings.grpc_port`` 0: a free
    port) and ``await`` :meth:`start`.
    """

    def __init__(self, engine: ListenableEngine, metrics: Metrics, settings: Settings) -> None:
        self.engine = engine
        self.metrics = metrics
        self.settings = settings
        self.port = 0
        self._pool = ThreadPoolExecutor(max_workers=settings.decode_threads, thread_name_prefix="cfnet-grpc-codec")
        self._edge = CallEdge(engine, metrics)
        self._frames = FrameRunner(engine, metrics, settings, self._pool)
        #: Tasks of the admitted inference calls still running, from their arrival (see stop()).
        self._calls: set[asyncio.Task[Any]] = set()
        self._server = grpc.aio.server(
            options=server_options(settings), interceptors=(AdmitOnArrival(engine, self._calls),)
        )
        self.health = health.aio.HealthServicer()
        self._health_dirty = asyncio.Event()
        self._drain = asyncio.Event()
        self._background: set[asyncio.Task[Any]] = set()
        self._stop_task: asyncio.Task[None] | None = None
        self._stopped = False
        edge = self._edge
        handlers = {
            "Predict": grpc.unary_unary_rpc_method_handler(edge.unary("Predict", self._predict)),
            "PredictSequence": grpc.stream_unary_rpc_method_handler(
                edge.unary("PredictSequence", self._predict_sequence)
            ),
            "StreamPredict": grpc.stream_stream_rpc_method_handler(edge.streaming("StreamPredict", self._stream)),
            "GetModelInfo": grpc.unary_unary_rpc_method_handler(edge.unary("GetModelInfo", self._model_info)),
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
        """Listen on ``settings.host:grpc_port``; returns the port bound."""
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

    # ------------------------------------------------------------------ methods

    def _frame_stream(self, call: Call, request_type: type[StreamRequest], hold_results: bool) -> FrameStream:
        return FrameStream(
            self._frames, self.metrics, self.settings.grpc_stream_window, self._drain, call, request_type, hold_results
        )

    async def _predict(self, data: bytes, context: grpc.aio.ServicerContext, call: Call) -> bytes:
        request = await self._frames.parse(pb.PredictRequest, data)
        if not request.HasField("frame"):
            raise InvalidParameterError("PredictRequest.frame is missing")
        call.frames = 1
        result = await self._frames.run(call, request.frame, 0, call.started)
        return bytes(await self._frames.in_pool(pb.PredictResponse(result=result).SerializeToString))

    async def _model_info(self, data: bytes, context: grpc.aio.ServicerContext, call: Call) -> bytes:
        await self._frames.parse(pb.GetModelInfoRequest, data)
        message = model_info_message(self.engine.model_info(), self.settings)
        return bytes(message.SerializeToString())

    async def _predict_sequence(
        self, requests: AsyncIterator[bytes], context: grpc.aio.ServicerContext, call: Call
    ) -> bytes:
        stream = self._frame_stream(call, pb.PredictSequenceRequest, hold_results=True)
        budget = self.settings.grpc_max_message_bytes - _RESPONSE_SLACK_BYTES
        size = 0
        results: list[pb.FrameResult] = []
        async with stream.running(requests):
            async for slot, result in stream.results():
                item = result.ByteSize() + 8
                if result.status == pb.FRAME_STATUS_OK and size + item > budget:
                    result = error_result(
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
        return bytes(await self._frames.in_pool(pb.PredictSequenceResponse(results=results).SerializeToString))

    async def _stream(
        self, requests: AsyncIterator[bytes], context: grpc.aio.ServicerContext, call: Call
    ) -> AsyncIterator[bytes]:
        stream = self._frame_stream(call, pb.StreamPredictRequest, hold_results=False)
        async with stream.running(requests):
            async for _slot, result in stream.results():
                self._count_frame(call, result)
                yield bytes(await self._frames.in_pool(pb.StreamPredictResponse(result=result).SerializeToString))
        if stream.drained:
            raise DrainingError(
                f"the server is draining: answered the {call.frames} frame(s) received; reconnect to continue"
            )

    def _count_frame(self, call: Call, result: pb.FrameResult) -> None:
        if result.status == pb.FRAME_STATUS_OK:
            status = "OK"
        elif result.status == pb.FRAME_STATUS_SKIPPED:
            status = "SKIPPED"
        else:
            status = CODE_NAMES.get(int(result.error.code), "UNKNOWN")
        self.metrics.stream_frames.labels(TRANSPORT, call.method, status).inc()
