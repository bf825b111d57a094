"""The HTTP API's documented shapes: the error body, the JSON answer, and the OpenAPI text.

The JSON answer's metadata is the engine's :class:`~service.engine.ResultMetadata` (the same the
headers and gRPC carry); :class:`DisparityJSON` adds the arrays.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field

from service.engine import ResultMetadata
from service.errors import ALL_ERRORS


class ErrorBody(BaseModel):
    """The body of every error response."""

    error: str = Field(description="machine-readable code, e.g. bad_image, overloaded, deadline_exceeded")
    detail: str = Field(description="what was wrong, naming the offending value")


class EncodedArray(BaseModel):
    shape: list[int] = Field(description="array shape, (H, W)")
    dtype: str = Field(description="numpy dtype name: float32, or bool for `valid`")
    data: str = Field(description="base64 of the little-endian, C-order bytes")


class DisparityJSON(ResultMetadata):
    """The ``format=json`` answer: the metadata and each map (the body is made by the wire's encoder)."""

    disparity: EncodedArray = Field(description="float32 disparity, px, at the input size")
    uncertainty: EncodedArray = Field(description="float32 uncertainty (std-dev of the final stage), px")
    depth: EncodedArray | None = Field(None, description="float32 depth, m (with focal_px and baseline_m)")
    valid: EncodedArray | None = Field(None, description="bool mask uncertainty <= max_uncertainty")


def _error_descriptions() -> dict[int, str]:
    """Per HTTP status, the error codes that answer with it (from the one error hierarchy)."""
    out: dict[int, list[str]] = {}
    for cls in ALL_ERRORS:
        out.setdefault(cls.http_status, []).append(f"`{cls.code}`")
    text = {status: ", ".join(codes) for status, codes in out.items()}
    text[422] += ", and FastAPI's own validation errors (missing fields, wrong types)"
    return text


ERROR_DESCRIPTIONS = _error_descriptions()

#: Every header of an answer (service.http.encoding.metadata_headers, and the edge's X-Request-ID).
META_HEADERS: dict[str, dict[str, Any]] = {
    "X-Request-ID": {"description": "the request's X-Request-ID, or one made for it"},
    "X-CFNet-Image-Size": {"description": "input size, WIDTHxHEIGHT"},
    "X-CFNet-Weights-Id": {"description": "weights id (sha256 prefix of the checkpoint, or random-seedN)"},
    "X-CFNet-Random-Weights": {"description": "true when the service runs on random weights"},
    "X-CFNet-Device": {"description": "the device that ran the pair (cpu, cuda:N)"},
    "X-CFNet-Batch-Size": {"description": "pairs in the batch this request ran in"},
    "X-CFNet-Batch-Id": {"description": "id of that batch"},
    "X-CFNet-Queue-Wait-S": {"description": "seconds spent queued"},
    "X-CFNet-Inference-S": {"description": "forward seconds of the batch"},
    "X-CFNet-IPC-S": {"description": "inter-process seconds of the batch"},
    "X-CFNet-Total-S": {"description": "seconds from request to response"},
    "X-CFNet-Warning": {"description": "sent only on random weights: the outputs are meaningless"},
    "Server-Timing": {"description": "queue, infer and total durations in ms (the W3C Server-Timing format)"},
}


def error_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for error statuses, each with the :class:`ErrorBody` schema."""
    out: dict[int | str, dict[str, Any]] = {}
    for status in statuses:
        entry: dict[str, Any] = {"model": ErrorBody, "description": ERROR_DESCRIPTIONS.get(status, "error")}
        if status == 429:
            entry["headers"] = {"Retry-After": {"description": "seconds to wait", "schema": {"type": "integer"}}}
        out[status] = entry
    return out


DISPARITY_RESPONSES: dict[int | str, dict[str, Any]] = {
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
        "headers": {k: {**v, "schema": {"type": "string"}} for k, v in META_HEADERS.items()},
    },
    **error_responses(400, 413, 415, 422, 429, 500, 503, 504),
}
