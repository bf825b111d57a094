"""The HTTP front-end: a thin FastAPI adapter over the engine.

``POST /disparity`` is admitted by the engine the moment the request reaches the app, before
its body is read (so a drain finishes it; see :class:`service.engine.Admission`), decodes the
multipart pair in a sized thread pool, validates the parameters, awaits ``engine.infer``
(cancelling it if the client goes away), encodes the answer in the thread pool and returns it
with its metadata. Every :class:`ServiceError` is
mapped to ``{"error": code, "detail": message}`` in one exception handler, and so are
FastAPI's own validation errors and Starlette's HTTP errors.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import AsyncIterator, Callable, Coroutine
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import FastAPI, File, Form, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field
from starlette.datastructures import Headers, MutableHeaders
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service import codecs
from service.engine import RANDOM_WEIGHTS_WARNING, Admission, EngineResult, InferenceEngine
from service.errors import ALL_ERRORS, DrainingError, OverloadedError, PayloadTooLargeError, ServiceError
from service.metrics import METRICS_CONTENT_TYPE, Metrics
from service.options import InferenceOptions, resolve_deadline, resolve_request_id
from service.settings import Settings

logger = logging.getLogger(__name__)
access_logger = logging.getLogger("service.access")

OutputFormat = Literal["npz", "json", "png", "preview"]
MEDIA_TYPES: dict[str, str] = {
    "npz": "application/x-npz",
    "json": "application/json",
    "png": "image/png",
    "preview": "image/png",
}
_STATE_KEY = "cfnet"


# ----------------------------------------------------------------------------- schemas


class ErrorBody(BaseModel):
    """The body of every error response."""

    error: str = Field(description="machine-readable code, e.g. bad_image, overloaded, deadline_exceeded")
    detail: str = Field(description="what was wrong, naming the offending value")


class EncodedArray(BaseModel):
    shape: list[int] = Field(description="array shape, (H, W)")
    dtype: str = Field(description="numpy dtype name: float32, or bool for `valid`")
    data: str = Field(description="base64 of the little-endian, C-order bytes")


class Timings(BaseModel):
    queue_wait_s: float
    inference_s: float = Field(description="forward time of the whole batch in the worker")
    ipc_s: float = Field(description="inter-process cost of the batch (shared-memory copies, pipe)")
    total_s: float = Field(description="from receiving the request to having the response body")


class DisparityMetadata(BaseModel):
    request_id: str
    height: int
    width: int
    weights_id: str
    random_weights: bool
    device: str
    batch_size: int = Field(description="pairs in the batch this request ran in")
    batch_id: int
    timings: Timings
    warning: str | None = None


class DisparityJSON(DisparityMetadata):
    disparity: EncodedArray = Field(description="float32 disparity, px, at the input size")
    uncertainty: EncodedArray = Field(description="float32 uncertainty (std-dev of the final stage), px")
    depth: EncodedArray | None = Field(None, description="float32 depth, m (with focal_px and baseline_m)")
    valid: EncodedArray | None = Field(None, description="bool mask uncertainty <= max_uncertainty")


_ERROR_DESCRIPTIONS: dict[int, str] = {}
for _cls in ALL_ERRORS:
    _ERROR_DESCRIPTIONS.setdefault(_cls.http_status, "")
    _ERROR_DESCRIPTIONS[_cls.http_status] += ("" if not _ERROR_DESCRIPTIONS[_cls.http_status] else ", ") + (
        f"`{_cls.code}`"
    )
_ERROR_DESCRIPTIONS[422] += ", and FastAPI's own validation errors (missing fields, wrong types)"

_META_HEADERS: dict[str, dict[str, Any]] = {
    "X-Request-ID": {"description": "the request's X-Request-ID, or one made for it"},
    "X-CFNet-Image-Size": {"description": "input size, WIDTHxHEIGHT"},
    "X-CFNet-Weights-Id": {"description": "weights id (sha256 prefix of the checkpoint, or random-seedN)"},
    "X-CFNet-Random-Weights": {"description": "true when the service runs on random weights"},
    "X-CFNet-Batch-Size": {"description": "pairs in the batch this request ran in"},
    "X-CFNet-Batch-Id": {"description": "id of that batch"},
    "X-CFNet-Queue-Wait-S": {"description": "seconds spent queued"},
    "X-CFNet-Inference-S": {"description": "forward seconds of the batch"},
    "X-CFNet-IPC-S": {"description": "inter-process seconds of the batch"},
    "X-CFNet-Total-S": {"description": "seconds from request to response"},
}


def _error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    out: dict[int | str, dict[str, Any]] = {}
    for status in statuses:
        entry: dict[str, Any] = {"model": ErrorBody, "description": _ERROR_DESCRIPTIONS.get(status, "error")}
        if status == 429:
            entry["headers"] = {"Retry-After": {"description": "seconds to wait", "schema": {"type": "integer"}}}
        out[status] = entry
    return out


_DISPARITY_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "model": DisparityJSON,
        "description": (
            "`npz` (default): float32 `disparity`, `uncertainty` (+ `depth`, `valid`); "
            "`json`: metadata and base64 arrays; `png`: KITTI uint16 PNG of round(disparity*256), "
            "0 = invalid (d <= 0 or masked); `preview`: colour-mapped PNG of left | disparity | "
            "uncertainty. Metadata is in the X-CFNet-* headers (and in the body for json)."
        ),
        "content": {
            "application/x-npz": {"schema": {"type": "string", "format": "binary"}},
            "image/png": {"schema": {"type": "string", "format": "binary"}},
        },
        "headers": {k: {**v, "schema": {"type": "string"}} for k, v in _META_HEADERS.items()},
    },
    **_error_responses(400, 413, 415, 422, 429, 500, 503, 504),
}


# ----------------------------------------------------------------------------- edge middleware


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
    state = request.scope.get(_STATE_KEY)
    assert isinstance(state, RequestState), "EdgeMiddleware is not installed"
    return state


def _error_response(error: ServiceError, request_id: str | None = None) -> JSONResponse:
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
        scope[_STATE_KEY] = state
        status = 500
        over_limit = False
        replaced = False
        received = 0

        async def limited_receive() -> Message:
            nonlocal received, over_limit
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_upload_bytes:
                    over_limit = True
                    raise PayloadTooLargeError(f"request body exceeds the limit of {self.max_upload_bytes} bytes")
            return message

        async def send_with_id(message: Message) -> None:
            nonlocal status, replaced
            if replaced:
                return
            if message["type"] == "http.response.start":
                if over_limit:  # whatever the app made of the aborted body, the answer is 413
                    replaced = True
                    error = PayloadTooLargeError(f"request body exceeds the limit of {self.max_upload_bytes} bytes")
                    state.error = error.code
                    status = error.http_status
                    await _error_response(error, request_id)(scope, receive, send)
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
                await _error_response(refused, request_id)(scope, receive, send)
            elif declared is not None and declared.isdigit() and int(declared) > self.max_upload_bytes:
                error = PayloadTooLargeError(
                    f"request body of {declared} bytes exceeds the limit of {self.max_upload_bytes} bytes"
                )
                state.error = error.code
                status = error.http_status
                await _error_response(error, request_id)(scope, receive, send)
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


# ----------------------------------------------------------------------------- the app


async def _until_disconnected(request: Request) -> None:
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":
            return


async def _unless_disconnected(request: Request, work: Coroutine[Any, Any, EngineResult]) -> EngineResult | None:
    """Run ``work``; cancel it (dropping the queued request) if the client disconnects first."""
    task = asyncio.ensure_future(work)
    watcher = asyncio.ensure_future(_until_disconnected(request))
    try:
        await asyncio.wait({task, watcher}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        watcher.cancel()
        if not task.done():
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
    if task.cancelled():
        return None
    return task.result()


def _metadata(result: EngineResult, request_id: str, height: int, width: int, total_s: float) -> dict[str, Any]:
    meta: dict[str, Any] = {
        "request_id": request_id,
        "height": height,
        "width": width,
        "weights_id": result.weights_id,
        "random_weights": result.random_weights,
        "device": result.device,
        "batch_size": result.batch_size,
        "batch_id": result.batch_id,
        "timings": {
            "queue_wait_s": round(result.queue_wait_s, 6),
            "inference_s": round(result.inference_s, 6),
            "ipc_s": round(result.ipc_s, 6),
            "total_s": round(total_s, 6),
        },
    }
    if result.random_weights:
        meta["warning"] = RANDOM_WEIGHTS_WARNING
    return meta


def _arrays(result: EngineResult) -> dict[str, np.ndarray]:
    arrays = {"disparity": result.disparity, "uncertainty": result.uncertainty}
    if result.depth is not None:
        arrays["depth"] = result.depth
    if result.valid is not None:
        arrays["valid"] = result.valid
    return arrays


def _encode(fmt: str, result: EngineResult, left: np.ndarray, metadata: dict[str, Any]) -> bytes:
    if fmt == "npz":
        return codecs.encode_npz(_arrays(result))
    if fmt == "json":
        return codecs.encode_json(metadata, _arrays(result))
    if fmt == "png":
        return codecs.encode_png16(codecs.kitti_png_values(result.disparity, result.valid))
    return codecs.encode_preview(left, result.disparity, result.uncertainty, result.weights_id)


def _headers(meta: dict[str, Any]) -> dict[str, str]:
    t = meta["timings"]
    headers = {
        "X-CFNet-Image-Size": f"{meta['width']}x{meta['height']}",
        "X-CFNet-Weights-Id": meta["weights_id"],
        "X-CFNet-Random-Weights": "true" if meta["random_weights"] else "false",
        "X-CFNet-Device": meta["device"],
        "X-CFNet-Batch-Size": str(meta["batch_size"]),
        "X-CFNet-Batch-Id": str(meta["batch_id"]),
        "X-CFNet-Queue-Wait-S": f"{t['queue_wait_s']:.6f}",
        "X-CFNet-Inference-S": f"{t['inference_s']:.6f}",
        "X-CFNet-IPC-S": f"{t['ipc_s']:.6f}",
        "X-CFNet-Total-S": f"{t['total_s']:.6f}",
        "Server-Timing": (
            f"queue;dur={t['queue_wait_s'] * 1e3:.1f}, infer;dur={t['inference_s'] * 1e3:.1f}, "
            f"total;dur={t['total_s'] * 1e3:.1f}"
        ),
    }
    if meta.get("warning"):
        headers["X-CFNet-Warning"] = meta["warning"]
    return headers


def create_app(engine: InferenceEngine, metrics: Metrics, settings: Settings) -> FastAPI:
    """The FastAPI app over ``engine``; its lifespan owns the decode/encode thread pool."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        pool = ThreadPoolExecutor(max_workers=settings.decode_threads, thread_name_prefix="cfnet-codec")
        app.state.codec_pool = pool
        try:
            yield
        finally:
            pool.shutdown(wait=False, cancel_futures=True)

    app = FastAPI(
        title="CFNet stereo depth service",
        version="0.1.0",
        description=(
            "Disparity, uncertainty and depth from rectified stereo pairs (CFNet, CVPR 2021). "
            'Every error body is `{"error": code, "detail": message}`.'
        ),
        lifespan=lifespan,
    )

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, ServiceError)
        state = request_state(request)
        state.error = exc.code
        if exc.http_status >= 500:
            logger.warning("request %s failed: %s: %s", state.request_id, exc.code, exc.detail)
        return _error_response(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, RequestValidationError)
        parts = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err.get("loc", ()) if p not in ("body", "query", "form"))
            parts.append(f"{loc or 'request'}: {err.get('msg', 'invalid')}")
        request_state(request).error = "invalid_parameter"
        return JSONResponse({"error": "invalid_parameter", "detail": "; ".join(parts)}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, StarletteHTTPException)
        codes = {400: "bad_request", 404: "not_found", 405: "method_not_allowed", 413: "payload_too_large"}
        code = codes.get(exc.status_code, f"http_{exc.status_code}")
        request_state(request).error = code
        return JSONResponse(
            {"error": code, "detail": str(exc.detail)}, status_code=exc.status_code, headers=exc.headers
        )

    @app.exception_handler(Exception)
    async def _unexpected_error(request: Request, exc: Exception) -> Response:
        state = request.scope.get(_STATE_KEY)
        request_id = state.request_id if isinstance(state, RequestState) else "-"
        logger.error("request %s: unexpected %s", request_id, type(exc).__name__, exc_info=exc)
        return JSONResponse({"error": "internal", "detail": f"internal error ({type(exc).__name__})"}, 500)

    @app.post(
        "/disparity",
        response_class=Response,
        responses=_DISPARITY_RESPONSES,
        summary="Disparity, uncertainty (and depth) of a rectified stereo pair",
    )
    async def disparity(
        request: Request,
        left: Annotated[UploadFile, File(description="left image: PNG, JPEG, PPM or PGM; 8/16-bit; RGB/gray")],
        right: Annotated[UploadFile, File(description="right image, same size as left")],
        output_format: Annotated[
            OutputFormat, Form(alias="format", description="npz (default), json, png (KITTI uint16), preview")
        ] = "npz",
        focal_px: Annotated[
            float | None, Form(description="focal length in px; with baseline_m adds depth = f*B/d (m)")
        ] = None,
        baseline_m: Annotated[float | None, Form(description="stereo baseline in metres")] = None,
        max_uncertainty: Annotated[
            float | None, Form(description="adds `valid` = uncertainty <= this (px); zeroes masked depth")
        ] = None,
        timeout_s: Annotated[
            float | None,
            Form(description="deadline in seconds (default: the service's default_timeout_s, at most max_timeout_s)"),
        ] = None,
    ) -> Response:
        state = request_state(request)
        options = InferenceOptions.create(focal_px, baseline_m, max_uncertainty)
        deadline = resolve_deadline(timeout_s, settings, now=state.started)
        pool: ThreadPoolExecutor = request.app.state.codec_pool
        loop = asyncio.get_running_loop()
        left_bytes, right_bytes = await left.read(), await right.read()
        state.fields["bytes"] = len(left_bytes) + len(right_bytes)
        left_img, right_img = await loop.run_in_executor(
            pool, codecs.decode_pair, left_bytes, right_bytes, settings.max_image_pixels
        )
        height, width = int(left_img.shape[0]), int(left_img.shape[1])
        state.fields.update(height=height, width=width, format=output_format)
        result = await _unless_disconnected(
            request, engine.infer(left_img, right_img, options, deadline, state.request_id, state.admission)
        )
        if result is None:
            state.error = "client_disconnected"
            return Response(status_code=499)
        state.fields.update(
            batch_size=result.batch_size,
            queue_wait_s=round(result.queue_wait_s, 4),
            inference_s=round(result.inference_s, 4),
            ipc_s=round(result.ipc_s, 5),
        )
        meta = _metadata(result, state.request_id, height, width, time.monotonic() - state.started)
        body = await loop.run_in_executor(pool, _encode, output_format, result, left_img, meta)
        meta["timings"]["total_s"] = round(time.monotonic() - state.started, 6)
        return Response(body, media_type=MEDIA_TYPES[output_format], headers=_headers(meta))

    @app.get("/healthz", summary="Liveness: the process is up")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get(
        "/readyz",
        summary="Readiness: a worker is warm and the service is not draining",
        responses=_error_responses(503),
    )
    async def readyz() -> Response:
        if engine.ready:
            return JSONResponse({"status": "ready"})
        if engine.draining:
            reason = "draining"
        elif engine.leaving:
            reason = "shutting down: serving the last requests while load balancers update"
        else:
            reason = "no worker is ready (loading, warming up or restarting)"
        return JSONResponse({"error": "not_ready", "detail": reason}, status_code=503)

    @app.get("/v1/model", summary="The model served: architecture, weights, devices, batching")
    async def model() -> dict[str, Any]:
        return engine.model_info()

    @app.get(
        "/metrics",
        summary="Prometheus metrics",
        response_class=Response,
        responses={200: {"content": {METRICS_CONTENT_TYPE.split(";")[0]: {"schema": {"type": "string"}}}}},
    )
    async def prometheus_metrics() -> Response:
        return Response(metrics.render(), media_type=METRICS_CONTENT_TYPE)

    known = frozenset(str(getattr(route, "path", "")) for route in app.routes)
    app.add_middleware(
        EdgeMiddleware,
        metrics=metrics,
        max_upload_bytes=settings.max_upload_bytes,
        known_paths=known,
        admit=engine.admit,
    )
    return app
