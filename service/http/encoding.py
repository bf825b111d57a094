"""The HTTP answer of one pair: its body in the asked format and its ``X-CFNet-*`` headers.

Both come from the engine's :class:`EngineResult` and the one :class:`ResultMetadata` built for
it; the bodies are the wire's encoders (:mod:`service.wire.encoders`), the client's too. Encoding
is CPU-bound: run :func:`encode_body` in the app's thread pool.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from service.engine import EngineResult, ResultMetadata
from service.wire import encoders

OutputFormat = Literal["npz", "json", "png", "preview"]
MEDIA_TYPES: dict[str, str] = {
    "npz": "application/x-npz",
    "json": "application/json",
    "png": "image/png",
    "preview": "image/png",
}
#: Decimal places of the JSON body's timings (seconds: microseconds).
TIMING_DIGITS = 6


def json_metadata(meta: ResultMetadata) -> dict[str, object]:
    """The metadata part of the JSON body (timings rounded to microseconds)."""
    rounded = meta.model_copy(update={"timings": meta.timings.rounded(TIMING_DIGITS)})
    return rounded.model_dump(mode="json")


def encode_body(fmt: str, result: EngineResult, left: np.ndarray, meta: ResultMetadata) -> bytes:
    """The response body of ``result`` in ``fmt`` (``left``: the H×W×3 uint8 input, for the preview)."""
    if fmt == "npz":
        return encoders.encode_npz(result.arrays())
    if fmt == "json":
        return encoders.encode_json(json_metadata(meta), result.arrays())
    if fmt == "png":
        return encoders.encode_png16(encoders.kitti_png_values(result.disparity, result.valid))
    return encoders.encode_preview(left, result.disparity, result.uncertainty, result.weights_id)


def metadata_headers(meta: ResultMetadata) -> dict[str, str]:
    """The ``X-CFNet-*`` and ``Server-Timing`` headers of every answer (seconds to microseconds)."""
    t = meta.timings.rounded(TIMING_DIGITS)
    headers = {
        "X-CFNet-Image-Size": f"{meta.width}x{meta.height}",
        "X-CFNet-Weights-Id": meta.weights_id,
        "X-CFNet-Random-Weights": "true" if meta.random_weights else "false",
        "X-CFNet-Device": meta.device,
        "X-CFNet-Batch-Size": str(meta.batch_size),
        "X-CFNet-Batch-Id": str(meta.batch_id),
        "X-CFNet-Queue-Wait-S": f"{t.queue_wait_s:.6f}",
        "X-CFNet-Inference-S": f"{t.inference_s:.6f}",
        "X-CFNet-IPC-S": f"{t.ipc_s:.6f}",
        "X-CFNet-Total-S": f"{t.total_s:.6f}",
        "Server-Timing": (
            f"queue;dur={t.queue_wait_s * 1e3:.1f}, infer;dur={t.inference_s * 1e3:.1f}, "
            f"total;dur={t.total_s * 1e3:.1f}"
        ),
    }
    if meta.warning:
        headers["X-CFNet-Warning"] = meta.warning
    return headers
