"""What the engine answers for one pair, and its metadata, built once for every transport.

:class:`EngineResult` is the engine's answer (maps and how they were computed). A transport adds
what only it knows (the request id, the input size, the total time) and gets a
:class:`ResultMetadata`: the HTTP API's JSON body and ``X-CFNet-*`` headers
(:mod:`service.http.encoding`) and gRPC's ``pb.ResultMetadata`` (:mod:`service.grpc.builders`)
are all made from it, so they cannot disagree.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypedDict

import numpy as np
from pydantic import BaseModel, Field

from service.engine.model_info import RANDOM_WEIGHTS_WARNING


class RunFields(TypedDict):
    """How a pair ran, as both transports' access-log lines carry it (seconds, rounded)."""

    batch_size: int
    queue_wait_s: float
    inference_s: float
    ipc_s: float


@dataclass(frozen=True)
class EngineResult:
    """The answer to one pair: maps at the input's size plus how it was computed."""

    disparity: np.ndarray  # float32 (H, W), px
    uncertainty: np.ndarray  # float32 (H, W), px
    depth: np.ndarray | None  # float32 (H, W), m; when focal_px and baseline_m were given
    valid: np.ndarray | None  # bool (H, W); when max_uncertainty was given
    batch_id: int
    batch_size: int
    queue_wait_s: float
    inference_s: float
    ipc_s: float
    weights_id: str
    random_weights: bool
    device: str
    worker_index: int

    def log_fields(self) -> RunFields:
        """The batch and timings of this answer for an access-log line."""
        return RunFields(
            batch_size=self.batch_size,
            queue_wait_s=round(self.queue_wait_s, 4),
            inference_s=round(self.inference_s, 4),
            ipc_s=round(self.ipc_s, 5),
        )

    def arrays(self) -> dict[str, np.ndarray]:
        """The maps that are set, by name: disparity, uncertainty (+ depth, valid)."""
        arrays = {"disparity": self.disparity, "uncertainty": self.uncertainty}
        if self.depth is not None:
            arrays["depth"] = self.depth
        if self.valid is not None:
            arrays["valid"] = self.valid
        return arrays


class Timings(BaseModel):
    """Seconds."""

    queue_wait_s: float
    inference_s: float = Field(description="forward time of the whole batch in the worker")
    ipc_s: float = Field(description="inter-process cost of the batch (shared-memory copies, pipe)")
    total_s: float = Field(description="from receiving the request to having the response body")

    def rounded(self, digits: int) -> Timings:
        return Timings(
            queue_wait_s=round(self.queue_wait_s, digits),
            inference_s=round(self.inference_s, digits),
            ipc_s=round(self.ipc_s, digits),
            total_s=round(self.total_s, digits),
        )


class ResultMetadata(BaseModel):
    """How one pair was answered: the request, the input size, the weights, the batch, the timings."""

    request_id: str
    height: int
    width: int
    weights_id: str
    random_weights: bool
    device: str
    batch_size: int = Field(description="pairs in the batch this request ran in")
    batch_id: int
    timings: Timings
    #: the JSON body has a "warning" key only on random weights
    warning: str | None = Field(None, exclude_if=lambda v: v is None)

    @classmethod
    def of(cls, result: EngineResult, *, request_id: str, height: int, width: int, total_s: float) -> ResultMetadata:
        """The metadata of ``result`` for the request ``request_id`` of an ``height`` x ``width`` pair."""
        return cls(
            request_id=request_id,
            height=height,
            width=width,
            weights_id=result.weights_id,
            random_weights=result.random_weights,
            device=result.device,
            batch_size=result.batch_size,
            batch_id=result.batch_id,
            timings=Timings(
                queue_wait_s=result.queue_wait_s,
                inference_s=result.inference_s,
                ipc_s=result.ipc_s,
                total_s=total_s,
            ),
            warning=RANDOM_WEIGHTS_WARNING if result.random_weights else None,
        )
