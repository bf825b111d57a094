"""What the clients send and get back, independent of the transport."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.wire.messages import ImageInput


@dataclass
class Frame:
    """One stereo pair and what to compute for it."""

    left: ImageInput
    right: ImageInput
    frame_id: str = ""
    focal_px: float | None = None
    baseline_m: float | None = None
    max_uncertainty: float | None = None
    timeout_s: float | None = None
    #: StreamPredict only: the server may skip this frame when a newer one arrives while it waits.
    skip_stale: bool = False


@dataclass(frozen=True)
class Timings:
    """Where a frame's time went on the service, s."""

    queue_wait_s: float = 0.0
    #: forward time of the whole batch the frame ran in
    inference_s: float = 0.0
    #: inter-process cost of that batch (shared-memory copies, pipe)
    ipc_s: float = 0.0
    #: from the service receiving the request to its answer
    total_s: float = 0.0


@dataclass(frozen=True)
class ResultMetadata:
    """How the service answered a frame: gRPC's ``ResultMetadata``, or HTTP's ``X-CFNet-*`` headers.

    Empty (the defaults) for a frame that was not answered with maps.
    """

    request_id: str = ""
    #: the input's size, px
    height: int = 0
    width: int = 0
    #: the weights that ran (a sha256 prefix of the checkpoint, or random-seedN) and whether they are random
    weights_id: str = ""
    random_weights: bool = False
    device: str = ""
    #: pairs in the batch the frame ran in, and that batch's id
    batch_size: int = 0
    batch_id: int = 0
    timings: Timings = field(default_factory=Timings)
    #: set when the service runs on random weights
    warning: str = ""


@dataclass
class StereoResult:
    """The answer for one frame: maps when ``status == "ok"``, else why not."""

    frame_id: str
    index: int
    status: str  # "ok", "error" or "skipped"
    disparity: np.ndarray | None = None
    uncertainty: np.ndarray | None = None
    depth: np.ndarray | None = None
    valid: np.ndarray | None = None
    metadata: ResultMetadata = field(default_factory=ResultMetadata)
    #: gRPC status name (INVALID_ARGUMENT, ...) or HTTP status, with the machine-readable reason.
    error_code: str = ""
    error_reason: str = ""
    error_message: str = ""
    retry_after_s: float = 0.0
    skip_reason: str = ""

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def arrays(self) -> dict[str, np.ndarray]:
        """The maps that are set, by name (the npz layout of the HTTP API)."""
        out = {}
        for name in ("disparity", "uncertainty", "depth", "valid"):
            value = getattr(self, name)
            if value is not None:
                out[name] = value
        return out


class StereoClientError(Exception):
    """A call failed as a whole (a gRPC status or an HTTP error status)."""

    def __init__(self, code: str, reason: str, message: str, retry_after_s: float = 0.0) -> None:
        super().__init__(f"{code} ({reason}): {message}" if reason else f"{code}: {message}")
        self.code = code
        self.reason = reason
        self.message = message
        self.retry_after_s = retry_after_s


class StereoTlsError(StereoClientError):
    """The TLS connection, or the edge's check of the client certificate, failed.

    ``reason`` names the cause (one of :data:`TLS_REASONS`); ``code`` is the gRPC status name
    (``UNAVAILABLE`` for a failed handshake, ``UNAUTHENTICATED`` for a refused client
    certificate) or ``HTTP 403`` / ``TLS`` over HTTP.
    """


#: The ``reason`` values of :class:`StereoTlsError`.
TLS_REASONS = (
    "unknown_ca",
    "hostname_mismatch",
    "server_certificate_expired",
    "server_certificate_not_yet_valid",
    "server_certificate_rejected",
    "not_tls",
    "client_certificate_required",
    "client_certificate_expired",
    "client_certificate_not_yet_valid",
    "client_certificate_rejected",
    "tls_handshake_failed",
)


class TlsConfigError(StereoClientError, ValueError):
    """The TLS settings cannot work (raised when a client is made, before any connection)."""

    def __init__(self, message: str) -> None:
        super().__init__("TLS_CONFIG", "tls_config", message)
