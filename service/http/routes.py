"""The HTTP API's routes, on one :class:`APIRouter`, with the engine and its companions as dependencies.

Each route is thin: decode and validate, ``await engine.infer(...)``, encode. The app factory
(:func:`service.http.app.create_app`) puts the engine, the metrics, the settings and the codec
thread pool on ``app.state``; the dependencies below read them from there, so no route closes
over anything and a test can build the router's app around a fake engine.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Coroutine
from concurrent.futures import Executor
from typing import Annotated, Any

from fastapi import APIRouter, Depends, File, Form, Request, UploadFile
from fastapi.responses import JSONResponse, Response

from service import uploads
from service.engine import EngineResult, InferenceEngine, ModelInfo, ResultMetadata
from service.http.encoding import MEDIA_TYPES, OutputFormat, encode_body, metadata_headers
from service.http.middleware import request_state
from service.http.schemas import DISPARITY_RESPONSES, error_responses
from service.metrics import METRICS_CONTENT_TYPE, Metrics
from service.options import InferenceOptions, resolve_deadline
from service.settings import Settings

router = APIRouter()


def get_engine(request: Request) -> InferenceEngine:
    engine: InferenceEngine = request.app.state.engine
    return engine


def get_metrics(request: Request) -> Metrics:
    metrics: Metrics = request.app.state.metrics
    return metrics


def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def get_codec_pool(request: Request) -> Executor:
    """The thread pool that decodes and encodes images (made by the app's lifespan)."""
    pool: Executor = request.app.state.codec_pool
    return pool


EngineDep = Annotated[InferenceEngine, Depends(get_engine)]
SettingsDep = Annotated[Settings, Depends(get_settings)]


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


@router.post(
    "/disparity",
    response_class=Response,
    responses=DISPARITY_RESPONSES,
    summary="Disparity, uncertainty (and depth) of a rectified stereo pair",
)
async def disparity(
    request: Request,
    engine: EngineDep,
    settings: SettingsDep,
    pool: Annotated[Executor, Depends(get_codec_pool)],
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
    loop = asyncio.get_running_loop()
    left_bytes, right_bytes = await left.read(), await right.read()
    state.upload_bytes = len(left_bytes) + len(right_bytes)
    left_img, right_img = await loop.run_in_executor(
        pool, uploads.decode_pair, left_bytes, right_bytes, settings.max_image_pixels
    )
    height, width = int(left_img.shape[0]), int(left_img.shape[1])
    state.height, state.width, state.output_format = height, width, output_format
    result = await _unless_disconnected(
        request, engine.infer(left_img, right_img, options, deadline, state.request_id, state.admission)
    )
    if result is None:
        state.error = "client_disconnected"
        return Response(status_code=499)
    state.run = result.log_fields()
    meta = ResultMetadata.of(
        result, request_id=state.request_id, height=height, width=width, total_s=time.monotonic() - state.started
    )
    body = await loop.run_in_executor(pool, encode_body, output_format, result, left_img, meta)
    # the headers' total includes the encoding (the JSON body's cannot include itself)
    total_s = time.monotonic() - state.started
    meta = meta.model_copy(update={"timings": meta.timings.model_copy(update={"total_s": total_s})})
    return Response(body, media_type=MEDIA_TYPES[output_format], headers=metadata_headers(meta))


@router.get("/healthz", summary="Liveness: the process is up")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get(
    "/readyz",
    summary="Readiness: a worker is warm and the service is not draining",
    responses=error_responses(503),
)
async def readyz(engine: EngineDep) -> Response:
    if engine.ready:
        return JSONResponse({"status": "ready"})
    if engine.draining:
        reason = "draining"
    elif engine.leaving:
        reason = "shutting down: serving the last requests while load balancers update"
    else:
        reason = "no worker is ready (loading, warming up or restarting)"
    return JSONResponse({"error": "not_ready", "detail": reason}, status_code=503)


@router.get("/v1/model", summary="The model served: architecture, weights, devices, batching", response_model=ModelInfo)
async def model(engine: EngineDep) -> ModelInfo:
    return engine.model_info()


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {METRICS_CONTENT_TYPE.split(";")[0]: {"schema": {"type": "string"}}}}},
)
async def prometheus_metrics(metrics: Annotated[Metrics, Depends(get_metrics)]) -> Response:
    return Response(metrics.render(), media_type=METRICS_CONTENT_TYPE)
