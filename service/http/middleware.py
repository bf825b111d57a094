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
from dataclasses import dataclass

from fastapi import Request
from fastapi.responses import JSONResponse
from starlette.datastructures import Headers, MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service import validation
from service.engine import Admission, RunFields
from service.errors import DrainingError, OverloadedError, PayloadTooLargeError, ServiceError
from service.metrics import Metrics
from service.options import resolve_request_id

access_logger = logging.getLogger("service.access")

#: Where the middleware keeps each request's :class:`RequestState` in the ASGI scope.
STATE_KEY = "cfnet"


@dataclass
class RequestState:
    """Per-request facts collected for the access log and the metrics.

    The edge sets the id, the start and the admission; the route what it learns (the upload's
    bytes, the pair's size, the answer's format, how the pair ran); an error handler the code.
    """

    request_id: str
    started: float
    error: str | None = None
    #: The engine's admission of an inference request, taken before its body is read.
    admission: Admission | None = None
    #: both images' bytes as uploaded
    upload_bytes: int | None = None
    #: the pair's size, px
    height: int | None = None
    width: int | None = None
    output_format: str | None = None
    run: RunFields | None = None

    def log_fields(self) -> dict[str, object]:
        """What the access log line carries beyond id, status and time (only what is known)."""
        fields: dict[str, object] = {
            "bytes": self.upload_bytes, "height": self.height, "width": self.width, "format": self.output_format,
        }  # fmt: skip
        out = {k: v for k, v in fields.items() if v is not None}
        if self.run is not None:
            out.update(self.run)
        return out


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
    ``draining``, without reading its body. Each HTTP request is one :class:`_Exchange`.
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
        await _Exchange(self, scope, receive, send).run()


class _Exchange:
    """One HTTP request through the edge, from its arrival to its access-log line.

    Its state is explicit: the status sent, the body bytes received, the limit error once the
    body went over it, and whether the app's answer was replaced by that error's.
    """

    def __init__(self, edge: EdgeMiddleware, scope: Scope, receive: Receive, send: Send) -> None:
        self.edge = edge
        self.scope = scope
        self._receive = receive
        self._send = send
        self.headers = Headers(scope=scope)
        started = time.monotonic()
        self.state = RequestState(request_id=resolve_request_id(self.headers.get("x-request-id", "")), started=started)
        scope[STATE_KEY] = self.state
        self.is_inference = scope.get("path") == "/disparity"
        #: the HTTP status sent (500 until a response starts)
        self.status = 500
        #: body bytes received so far
        self.received = 0
        #: the limit error, once the body went over the limit
        self.too_large: PayloadTooLargeError | None = None
        #: the app's answer was replaced by the limit error's (nothing more of it is sent)
        self.replaced = False

    async def run(self) -> None:
        # Admission first, before any await: see EdgeMiddleware's docstring and service.server's drain.
        refused = self._admit()
        if self.is_inference:
            self.edge.metrics.in_flight.inc()
        try:
            if refused is None:
                refused = self._declared_too_large()
            if refused is not None:
                await self._answer_error(refused)
            else:
                await self.edge.app(self.scope, self.receive, self.send)
        finally:
            self._close()

    def _admit(self) -> ServiceError | None:
        """Take an inference request's admission; the refusal when the engine is draining."""
        if not self.is_inference or self.edge.admit is None:
            return None
        try:
            self.state.admission = self.edge.admit()
        except DrainingError as draining:
            return draining
        return None

    def _declared_too_large(self) -> PayloadTooLargeError | None:
        """The limit error of a body whose Content-Length is over the limit (refused unread)."""
        declared = self.headers.get("content-length")
        if declared is None or not declared.isdigit():
            return None
        try:
            validation.check_bytes("the request body", int(declared), self.edge.max_upload_bytes)
        except PayloadTooLargeError as error:
            return error
        return None

    async def receive(self) -> Message:
        """The app's receive: counts the body and raises the limit error once it is over."""
        message = await self._receive()
        if message["type"] == "http.request":
            self.received += len(message.get("body", b""))
            try:
                validation.check_bytes("the request body", self.received, self.edge.max_upload_bytes)
            except PayloadTooLargeError as error:
                self.too_large = error
                raise
        return message

    async def send(self, message: Message) -> None:
        """The app's send: stamps the request id; a body over the limit is answered 413 instead."""
        if self.replaced:
            return
        if message["type"] == "http.response.start":
            if self.too_large is not None:  # whatever the app made of the aborted body, the answer is 413
                self.replaced = True
                await self._answer_error(self.too_large)
                return
            self.status = message["status"]
            MutableHeaders(scope=message)["X-Request-ID"] = self.state.request_id
        await self._send(message)

    async def _answer_error(self, error: ServiceError) -> None:
        self.state.error = error.code
        self.status = error.http_status
        await error_response(error, self.state.request_id)(self.scope, self._receive, self._send)

    def _close(self) -> None:
        """Release the admission, count and time the request, write its access-log line."""
        state, scope, metrics = self.state, self.scope, self.edge.metrics
        if state.admission is not None:
            state.admission.release()
        if self.is_inference:
            metrics.in_flight.dec()
        elapsed = time.monotonic() - state.started
        path = getattr(scope.get("route"), "path", None) or scope.get("path", "")
        method = f"{scope.get('method', '')} {path if path in self.edge.known_paths else 'other'}"
        metrics.request_duration.labels("http", method, str(self.status)).observe(elapsed)
        metrics.requests.labels("http", method, str(self.status)).inc()
        access_logger.log(
            logging.INFO if self.is_inference else logging.DEBUG,
            "%s %s %d %.3fs",
            scope.get("method", ""),
            scope.get("path", ""),
            self.status,
            elapsed,
            extra={
                "request_id": state.request_id,
                "status": self.status,
                "total_s": round(elapsed, 4),
                **({"error": state.error} if state.error else {}),
                **state.log_fields(),
            },
        )
