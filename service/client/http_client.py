"""HTTP clients of ``POST /disparity`` returning the same :class:`StereoResult` as the gRPC ones."""

from __future__ import annotations

import io
from typing import Any

import httpx
import numpy as np

from service.client.types import Frame, ImageInput, StereoClientError, StereoResult


def _file(image: ImageInput, name: str) -> tuple[str, bytes, str]:
    if isinstance(image, bytes | bytearray | memoryview):
        return (name, bytes(image), "application/octet-stream")
    array = np.asarray(image, dtype=np.uint8)
    return (f"{name}.png", _png(array), "image/png")


def _png(array: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(array.squeeze() if array.ndim == 3 and array.shape[2] == 1 else array).save(buffer, format="PNG")
    return buffer.getvalue()


def _form(frame: Frame) -> tuple[dict[str, tuple[str, bytes, str]], dict[str, str]]:
    files = {"left": _file(frame.left, "left"), "right": _file(frame.right, "right")}
    data = {"format": "npz"}
    for name in ("focal_px", "baseline_m", "max_uncertainty", "timeout_s"):
        value = getattr(frame, name)
        if value is not None:
            data[name] = repr(float(value))
    return files, data


def _result(frame: Frame, response: httpx.Response) -> StereoResult:
    if response.status_code != 200:
        try:
            body = response.json()
        except ValueError:
            body = {"error": "", "detail": response.text[:200]}
        retry = response.headers.get("retry-after")
        raise StereoClientError(
            code=f"HTTP {response.status_code}",
            reason=str(body.get("error", "")),
            message=str(body.get("detail", "")),
            retry_after_s=float(retry) if retry else 0.0,
        )
    with np.load(io.BytesIO(response.content)) as npz:
        arrays = {k: npz[k] for k in npz.files}
    h = response.headers
    metadata: dict[str, Any] = {
        "request_id": h.get("x-request-id", ""),
        "weights_id": h.get("x-cfnet-weights-id", ""),
        "random_weights": h.get("x-cfnet-random-weights") == "true",
        "device": h.get("x-cfnet-device", ""),
        "batch_size": int(h.get("x-cfnet-batch-size", "0")),
        "batch_id": int(h.get("x-cfnet-batch-id", "0")),
        "timings": {
            key: float(h.get(f"x-cfnet-{key.replace('_', '-')}", "0"))
            for key in ("queue_wait_s", "inference_s", "ipc_s", "total_s")
        },
    }
    width, _, height = h.get("x-cfnet-image-size", "0x0").partition("x")
    metadata.update(width=int(width or 0), height=int(height or 0))
    return StereoResult(
        frame_id=frame.frame_id,
        index=0,
        status="ok",
        disparity=arrays["disparity"],
        uncertainty=arrays["uncertainty"],
        depth=arrays.get("depth"),
        valid=arrays.get("valid"),
        metadata=metadata,
    )


class HttpStereoClient:
    """Blocking HTTP client (httpx); ``url`` like ``http://127.0.0.1:8080``."""

    def __init__(self, url: str, *, timeout_s: float = 120.0) -> None:
        self.client = httpx.Client(base_url=url, timeout=timeout_s)

    def __enter__(self) -> HttpStereoClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.client.close()

    def predict(self, frame: Frame) -> StereoResult:
        files, data = _form(frame)
        return _result(frame, self.client.post("/disparity", files=files, data=data))

    def model_info(self) -> dict[str, Any]:
        response = self.client.get("/v1/model")
        response.raise_for_status()
        return dict(response.json())


class AsyncHttpStereoClient:
    """asyncio HTTP client (httpx)."""

    def __init__(self, url: str, *, timeout_s: float = 120.0) -> None:
        self.client = httpx.AsyncClient(base_url=url, timeout=timeout_s)

    async def __aenter__(self) -> AsyncHttpStereoClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        await self.client.aclose()

    async def predict(self, frame: Frame) -> StereoResult:
        files, data = _form(frame)
        return _result(frame, await self.client.post("/disparity", files=files, data=data))

    async def model_info(self) -> dict[str, Any]:
        response = await self.client.get("/v1/model")
        response.raise_for_status()
        return dict(response.json())
