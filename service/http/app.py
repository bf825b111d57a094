"""The HTTP front-end's app factory: a thin FastAPI adapter over the engine.

:func:`create_app` only assembles: the engine, metrics and settings on ``app.state`` (the routes'
dependencies read them there), a lifespan that owns the decode/encode thread pool, the routes of
:mod:`service.http.routes`, the error handlers and the edge middleware. Every
:class:`ServiceError` is mapped to ``{"error": code, "detail": message}`` in one exception
handler, and so are FastAPI's own validation errors and Starlette's HTTP errors.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.engine import InferenceEngine
from service.errors import ServiceError
from service.http.middleware import STATE_KEY, EdgeMiddleware, RequestState, error_response, request_state
from service.http.routes import router
from service.metrics import Metrics
from service.settings import Settings

logger = logging.getLogger(__name__)

_HTTP_ERROR_CODES = {400: "bad_request", 404: "not_found", 405: "method_not_allowed", 413: "payload_too_large"}


async def _service_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, ServiceError)
    state = request_state(request)
    state.error = exc.code
    if exc.http_status >= 500:
        logger.warning("request %s failed: %s: %s", state.request_id, exc.code, exc.detail)
    return error_response(exc)


async def _validation_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err.get("loc", ()) if p not in ("body", "query", "form"))
        parts.append(f"{loc or 'request'}: {err.get('msg', 'invalid')}")
    request_state(request).error = "invalid_parameter"
    return JSONResponse({"error": "invalid_parameter", "detail": "; ".join(parts)}, status_code=422)


async def _http_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    code = _HTTP_ERROR_CODES.get(exc.status_code, f"http_{exc.status_code}")
    request_state(request).error = code
    return JSONResponse({"error": code, "detail": str(exc.detail)}, status_code=exc.status_code, headers=exc.headers)


async def _unexpected_error(request: Request, exc: Exception) -> Response:
    state = request.scope.get(STATE_KEY)
    request_id = state.request_id if isinstance(state, RequestState) else "-"
    logger.error("request %s: unexpected %s", request_id, type(exc).__name__, exc_info=exc)
    return JSONResponse({"error": "internal", "detail": f"internal error ({type(exc).__name__})"}, 500)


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
    app.state.engine = engine
    app.state.metrics = metrics
    app.state.settings = settings
    app.add_exception_handler(ServiceError, _service_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _unexpected_error)
    app.include_router(router)
    # the app's own routes (docs, openapi.json) and the router's: the metrics' method label names only these
    known = frozenset(str(getattr(route, "path", "")) for route in (*app.routes, *router.routes))
    app.add_middleware(
        EdgeMiddleware,
        metrics=metrics,
        max_upload_bytes=settings.max_upload_bytes,
        known_paths=known,
        admit=engine.admit,
    )
    return app
