"""The one error hierarchy of the service.

Every error the engine, the decoders or a transport can raise for a request derives from
:class:`ServiceError` and carries its HTTP status, its gRPC status code name and a short
machine-readable ``code``. Each transport maps them once, at its edge: the HTTP app to
``{"error": code, "detail": message}`` with ``status``, the gRPC server to ``context.abort``.
"""

from __future__ import annotations

from typing import ClassVar


class ServiceError(Exception):
    """Base class: an error that is reported to the client of one request."""

    code: ClassVar[str] = "internal"
    http_status: ClassVar[int] = 500
    grpc_code: ClassVar[str] = "INTERNAL"

    def __init__(self, detail: str, *, retry_after_s: float | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        self.retry_after_s = retry_after_s

    def to_body(self) -> dict[str, str]:
        """The JSON error body of the HTTP API."""
        return {"error": self.code, "detail": self.detail}


class BadImageError(ServiceError):
    """An image that cannot be decoded (not an image, truncated, corrupt)."""

    code = "bad_image"
    http_status = 400
    grpc_code = "INVALID_ARGUMENT"


class ImageSizeMismatchError(BadImageError):
    """Left and right images of different sizes."""

    code = "image_size_mismatch"


class ImageTooSmallError(BadImageError):
    """An image side below the network's minimum of 64 px."""

    code = "image_too_small"


class PayloadTooLargeError(ServiceError):
    """A request body over the byte limit or an image over the pixel limit."""

    code = "payload_too_large"
    http_status = 413
    grpc_code = "RESOURCE_EXHAUSTED"


class UnsupportedFormatError(ServiceError):
    """A recognised but unsupported image format (GIF, TIFF, ...)."""

    code = "unsupported_media_type"
    http_status = 415
    grpc_code = "INVALID_ARGUMENT"


class InvalidParameterError(ServiceError):
    """A missing, mistyped or out-of-range request parameter."""

    code = "invalid_parameter"
    http_status = 422
    grpc_code = "INVALID_ARGUMENT"


class OverloadedError(ServiceError):
    """The request queue is full; retry after ``retry_after_s``."""

    code = "overloaded"
    http_status = 429
    grpc_code = "RESOURCE_EXHAUSTED"


class UnavailableError(ServiceError):
    """No worker can take the request right now."""

    code = "unavailable"
    http_status = 503
    grpc_code = "UNAVAILABLE"


class NoWorkerReadyError(UnavailableError):
    """No worker has finished loading and warming up."""

    code = "no_worker_ready"


class DrainingError(UnavailableError):
    """The service is shutting down and accepts no new requests."""

    code = "draining"


class WorkerCrashedError(UnavailableError):
    """The worker process that held the request died."""

    code = "worker_crashed"


class DeadlineExceededError(ServiceError):
    """The request's deadline passed before its result was ready."""

    code = "deadline_exceeded"
    http_status = 504
    grpc_code = "DEADLINE_EXCEEDED"


class InferenceFailedError(ServiceError):
    """The model raised an error on a batch (reported by a live worker)."""

    code = "inference_failed"
    http_status = 500
    grpc_code = "INTERNAL"


#: Every concrete error class, for documentation (the OpenAPI responses, the README).
ALL_ERRORS: tuple[type[ServiceError], ...] = (
    BadImageError,
    ImageSizeMismatchError,
    ImageTooSmallError,
    PayloadTooLargeError,
    UnsupportedFormatError,
    InvalidParameterError,
    OverloadedError,
    NoWorkerReadyError,
    DrainingError,
    WorkerCrashedError,
    DeadlineExceededError,
    InferenceFailedError,
)
