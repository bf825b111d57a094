"""The per-call edge of the gRPC front-end: one call scope for every method, unary or streaming.

:meth:`CallEdge.scope` is the only place a call's outcome is decided: it opens the call (request
id from ``x-request-id`` or a new one, the deadline), gives an inference call its admission,
maps a :class:`ServiceError` to its status (``context.abort`` with the ``cfnet-error`` trailer,
``retry-after-s`` on overload), turns anything unexpected into INTERNAL, and closes the call once:
admission released, ``cfnet_requests_total`` and the duration counted, one access-log line.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import NoReturn, TypeVar

import grpc

from service.engine import Admission, ListenableEngine
from service.errors import OverloadedError, ServiceError
from service.grpc.admission import INFERENCE_METHODS, take_arrival
from service.grpc.builders import status_code
from service.metrics import Metrics
from service.options import resolve_request_id

logger = logging.getLogger(__name__)
access_logger = logging.getLogger("service.access")

TRANSPORT = "grpc"

#: What a handler gets: the request's bytes (unary requests) or their stream (client streaming);
#: the handlers parse the bytes themselves (no deserializer is registered).
Request = TypeVar("Request", bytes, AsyncIterator[bytes])


@dataclass
class Call:
    """One RPC: its method, request id, start and (monotonic) deadline, and its admission."""

    method: str
    request_id: str
    started: float
    deadline: float | None
    frames: int = 0
    admission: Admission | None = None
    closed: bool = False


class CallEdge:
    """Opens, scopes and closes calls for one front-end (its engine and metrics)."""

    def __init__(self, engine: ListenableEngine, metrics: Metrics) -> None:
        self.engine = engine
        self.metrics = metrics

    def open(self, method: str, context: grpc.aio.ServicerContext) -> Call:
        started = time.monotonic()
        given = ""
        for key, value in context.invocation_metadata() or ():
            if key == "x-request-id" and isinstance(value, str):
                given = value
        remaining = context.time_remaining()
        deadline = None if remaining is None else started + max(0.0, float(remaining))
        return Call(method=method, request_id=resolve_request_id(given), started=started, deadline=deadline)

    def admit(self, call: Call) -> None:
        """Give an inference call the admission its arrival took; raise the refusal if there was one."""
        arrival = take_arrival()
        if isinstance(arrival, ServiceError):
            raise arrival
        # No arrival (the interceptor did not run for this task): admit now.
        call.admission = arrival if arrival is not None else self.engine.admit()

    def close(self, call: Call, status: str) -> None:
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

    async def abort(self, context: grpc.aio.ServicerContext, error: ServiceError, request_id: str) -> NoReturn:
        trailers: list[tuple[str, str]] = [("cfnet-error", error.code), ("x-request-id", request_id)]
        if isinstance(error, OverloadedError):
            retry = max(1.0, math.ceil(error.retry_after_s or 1.0))
            trailers += [("retry-after-s", str(int(retry))), ("grpc-retry-pushback-ms", str(int(retry * 1000)))]
        if error.http_status >= 500:
            logger.warning("gRPC call failed: %s: %s", error.code, error.detail)
        await context.abort(status_code(error), error.detail, trailing_metadata=tuple(trailers))
        raise AssertionError("context.abort returned")  # pragma: no cover - abort always raises

    @contextlib.asynccontextmanager
    async def scope(self, method: str, context: grpc.aio.ServicerContext) -> AsyncIterator[Call]:
        """The call from its opening to its status (see the module docstring)."""
        call = self.open(method, context)
        status = "UNKNOWN"
        try:
            if method in INFERENCE_METHODS:
                self.admit(call)
            yield call
            status = "OK"
        except ServiceError as error:
            status = error.grpc_code
            self.close(call, status)  # before abort sends the status: metrics match what clients saw
            await self.abort(context, error, call.request_id)
        except (asyncio.CancelledError, GeneratorExit):
            status = "CANCELLED"
            raise
        except grpc.aio.AbortError:
            status = context.code().name if context.code() is not None else "UNKNOWN"
            raise
        except Exception as exc:
            status = "INTERNAL"
            logger.exception("gRPC %s %s: unexpected error", method, call.request_id)
            self.close(call, status)
            await context.abort(grpc.StatusCode.INTERNAL, f"internal error ({type(exc).__name__})")
            raise  # pragma: no cover - abort raises
        finally:
            self.close(call, status)

    def unary(
        self, method: str, body: Callable[[Request, grpc.aio.ServicerContext, Call], Awaitable[bytes]]
    ) -> Callable[[Request, grpc.aio.ServicerContext], Awaitable[bytes]]:
        """The handler of a unary-response method (``Predict``, ``PredictSequence``, ``GetModelInfo``)."""

        async def behavior(request: Request, context: grpc.aio.ServicerContext) -> bytes:
            async with self.scope(method, context) as call:
                response = await body(request, context, call)
                # Headers go out with the answer, not before the work: a proxy that has relayed no
                # response headers can still resend the call to another replica, or answer
                # UNAVAILABLE, when this one dies mid-call; after headers it can only reset the
                # stream, which clients see as INTERNAL and do not retry.
                await context.send_initial_metadata((("x-request-id", call.request_id),))
                return response
            raise AssertionError("unreachable: the scope re-raises or aborts")  # pragma: no cover

        return behavior

    def streaming(
        self,
        method: str,
        body: Callable[[AsyncIterator[bytes], grpc.aio.ServicerContext, Call], AsyncIterator[bytes]],
    ) -> Callable[[AsyncIterator[bytes], grpc.aio.ServicerContext], AsyncIterator[bytes]]:
        """The handler of a response-streaming method (``StreamPredict``)."""

        async def behavior(requests: AsyncIterator[bytes], context: grpc.aio.ServicerContext) -> AsyncIterator[bytes]:
            async with self.scope(method, context) as call:
                headers_sent = False
                async for response in body(requests, context, call):
                    if not headers_sent:  # with the first answer (see unary)
                        await context.send_initial_metadata((("x-request-id", call.request_id),))
                        headers_sent = True
                    yield response

        return behavior
