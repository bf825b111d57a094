"""The HTTP edge: one pure-ASGI middleware around every request (request id, admission, limits, logs).

An inference request (``POST /disparity``) is admitted by the engine when it reaches the app,
before a byte of its body is read (see :class:`service.engine.Admission`); the upload byte limit
is checked from the header and while the body streams; every request is counted, timed and
logged once, on the ``service.access`` logger.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from fastapi import Request
from fastapi.responses import JSONResponse
from starlette.datastructures import Headers, MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service import validation
from service.engine import Admission
from service.errors import DrainingError, OverloadedError, PayloadTooLargeError, ServiceError
from service.metrics import Metrics
from service.options import resolve_request_id

access_logger = logging.getLogger("service.access")

#: Where the middleware keeps each request's :class:`RequestState` in the ASGI scope.
STATE_KEY = "cfnet"


@dataclass
class RequestState:
    """Per-request facts collected for the access log and the metrics."""

    request_id: str
    started: float
    fields: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    #: The engine's admission of an inference request, taken before its body is read.
    admission: Admission | None = None


def request_state(request: Request) -> RequestState:
    state = request.scope.get(STATE_KEY)
    assert isinstance(state, RequestState), "EdgeMiddleware is not installed"
    return state


def error_response(error: ServiceError, request_id: str | None = None) -> JSONResponse:
    headers: dict[str, str] = {}
    if isinstance(error, OverloadedError):
        headers["Retry-After"] = str(max(1, math.ceil(error.retry_after_s or 1.0)))
    if request_id:
        headers["X-Request-ID"] = request_id
    return JSONResponse(error.to_body(), status_code=error.http_status, headers=headers)


class EdgeMiddleware:
    """Pure ASGI: request id, admission, upload byte limit, in-flight gauge, duration metric, access log.

    An inference request is admitted (``admit()``) when it reaches the app, before a byte of its
    body is read: a drain that begins while the body is still arriving or being decoded lets it
    finish, and a request that arrives after the drain began is refused at once with 503
    ``draining``, without reading its body.
    """

    def __init__(
        self,
        app: ASGIApp,
        metrics: Metrics,
        max_upload_bytes: int,
        known_paths: frozenset[str] = frozenset(),
        admit: Callable[[], Admission] | None = None,
    ) -> None:
        self.app = app
        self.metrics = metrics
        self.max_upload_bytes = max_upload_bytes
        self.known_paths = known_paths
        self.admit = admit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.monotonic()
        headers = Headers(scope=scope)
        given = headers.get("x-request-id", "")
        request_id = resolve_request_id(given)
        state = RequestState(request_id=request_id, started=started)
        scope[STATE_KEY] = state
        status = 500
        too_large: list[PayloadTooLargeError] = []
        replaced = False
        received = 0

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                try:
                    validation.check_bytes("the request body", received, self.max_upload_bytes)
                except PayloadTooLargeError as error:
                    too_large.append(error)
                    raise
            return message

        async def send_with_id(message: Message) -> None:
            nonlocal status, replaced
            if replaced:
                return
            if message["type"] == "http.response.start":
                if too_large:  # whatever the app made of the aborted body, the answer is 413
                    replaced = True
                    error = too_large[0]
                    state.error = error.code
                    status = error.http_status
                    await error_response(error, request_id)(scope, receive, send)
                    return
                status = message["status"]
                MutableHeaders(scope=message)["X-Request-ID"] = request_id
            await send(message)

        is_inference = scope.get("path") == "/disparity"
        refused: ServiceError | None = None
        if is_inference and self.admit is not None:
            # First, before any await: see EdgeMiddleware's docstring and service.server's drain.
            try:
                state.admission = self.admit()
            except DrainingError as draining:
                refused = draining
        if is_inference:
            self.metrics.in_flight.inc()
        try:
            declared = headers.get("content-length")
            if refused is not None:
                state.error = refused.code
                status = refused.http_status
                await error_response(refused, request_id)(scope, receive, send)
            elif declared is not None and declared.isdigit() and int(declared) > self.max_upload_bytes:
                try:
                    validation.check_bytes("the request body", int(declared), self.max_upload_bytes)
                except PayloadTooLargeError as error:
                    state.error = error.code
                    status = error.http_status
                    await error_response(error, request_id)(scope, receive, send)
            else:
                await self.app(scope, limited_receive, send_with_id)
        finally:
            if state.admission is not None:
                state.admission.release()
            if is_inference:
                self.metrics.in_flight.dec()
            elapsed = time.monotonic() - started
            path = getattr(scope.get("route"), "path", None) or scope.get("path", "")
            method = f"{scope.get('method', '')} {path if path in self.known_paths else 'other'}"
            self.metrics.request_duration.labels("http", method, str(status)).observe(elapsed)
            self.metrics.requests.labels("http", method, str(status)).inc()
            level = logging.INFO if is_inference else logging.DEBUG
            access_logger.log(
                level,
                "%s %s %d %.3fs",
                scope.get("method", ""),
                scope.get("path", ""),
                status,
                elapsed,
                extra={
                    "request_id": request_id,
                    "status": status,
                    "total_s": round(elapsed, 4),
                    **({"error": state.error} if state.error else {}),
                    **state.fields,
                },
            )
