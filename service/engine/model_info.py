"""The model-info document: ``GET /v1/model``'s response model and, converted once, ``GetModelInfo``'s.

:func:`build_model_info` makes it from the settings and what the loaded workers reported (a
worker's :class:`~service.workers.messages.LoadedModel`); the HTTP route returns it as its
``response_model`` and the gRPC front-end turns it into ``pb.GetModelInfoResponse`` field by
field (:func:`service.grpc.builders.model_info_message`), so both transports say the same.
"""

from __future__ import annotations

from collections.abc import Sequence

from pydantic import BaseModel, Field

from cfnet_geometry import MIN_SIDE, PAD_MULTIPLE
from service.settings import Settings
from service.workers.handle import WorkerHandle
from service.workers.messages import WeightsLineage

RANDOM_WEIGHTS_WARNING = "RANDOM WEIGHTS: this service runs CFNet without a checkpoint; outputs are meaningless"


class WorkerInfo(BaseModel):
    """One worker process, as ``pb.WorkerInfo``."""

    index: int
    device: str
    state: str = Field(description="starting, ready, dead, stopped or failed (cannot build its predictor)")
    pid: int | None
    restarts: int
    threads: int
    batches_in_flight: int
    #: the document has an "error" key only for a worker that failed
    error: str | None = Field(
        None, description="why the worker cannot start (state failed only)", exclude_if=lambda v: v is None
    )


class BatchingInfo(BaseModel):
    max_batch_size: int
    max_wait_ms: float
    queue_size: int
    batches_per_worker: int
    bucketing: str


class LimitsInfo(BaseModel):
    min_side_px: int
    max_image_pixels: int
    max_upload_bytes: int
    default_timeout_s: float
    max_timeout_s: float


class ModelInfo(BaseModel):
    """What the service serves: the model, its weights and devices, the workers, batching and limits."""

    architecture: str = "CFNet"
    max_disparity: int | None
    activation: str | None
    precision: str | None = Field(description="what runs, as the first loaded worker reports it")
    precision_requested: str
    precision_note: str | None
    cuda_graphs: bool
    backend: str
    model_file: str | None
    weights_id: str | None
    random_weights: bool
    checkpoint: str | None
    devices: list[str]
    ready: bool
    draining: bool
    workers: list[WorkerInfo]
    batching: BatchingInfo
    limits: LimitsInfo
    #: the document has a "warning" key only on random weights
    warning: str | None = Field(
        None, description="set when the service runs on random weights", exclude_if=lambda v: v is None
    )
    lineage: WeightsLineage | None = Field(
        None,
        description="for adapted weights (python -m model.adapt): the parent weights id, the recordings' sha256, "
        "the pairs, steps and losses, the held-out scores before and after, the recipe; null for any other weights",
    )


def worker_info(worker: WorkerHandle) -> WorkerInfo:
    return WorkerInfo(
        index=worker.spec.index,
        device=worker.spec.device,
        state=worker.state.value,
        pid=worker.pid,
        restarts=worker.restarts,
        threads=worker.spec.num_threads,
        batches_in_flight=worker.batches_in_flight,
        error=worker.fatal_error,
    )


def build_model_info(settings: Settings, workers: Sequence[WorkerHandle], *, ready: bool, draining: bool) -> ModelInfo:
    """The document for ``settings`` and the workers now; the first loaded worker says what runs."""
    s = settings
    loaded = next((w.loaded for w in workers if w.loaded is not None), None)
    if loaded is not None:
        weights_id: str | None = loaded.weights_id
    else:
        weights_id = f"random-seed{s.seed}" if s.checkpoint is None else None
    random_weights = loaded.random_weights if loaded is not None else s.checkpoint is None
    return ModelInfo(
        max_disparity=loaded.max_disparity if loaded is not None else s.max_disparity,
        activation=loaded.activation if loaded is not None else s.activation,
        # what runs (auto resolved, bf16 fallen back), as the first loaded worker reports it
        precision=loaded.precision if loaded is not None else s.precision,
        precision_requested=s.precision,
        precision_note=loaded.precision_note if loaded is not None else None,
        cuda_graphs=s.cuda_graphs,
        backend=s.backend,
        model_file=None if s.model_file is None else str(s.model_file),
        weights_id=weights_id,
        # what a loaded worker reports (an exported model file says whether its weights are random)
        random_weights=random_weights,
        checkpoint=None if s.checkpoint is None or s.backend != "torch" else str(s.checkpoint),
        devices=list(s.devices),
        ready=ready,
        draining=draining,
        workers=[worker_info(w) for w in workers],
        batching=BatchingInfo(
            max_batch_size=s.max_batch_size,
            max_wait_ms=s.max_wait_ms,
            queue_size=s.queue_size,
            batches_per_worker=s.batches_per_worker,
            bucketing=f"padded shape (each side rounded up to a multiple of {PAD_MULTIPLE})",
        ),
        limits=LimitsInfo(
            min_side_px=MIN_SIDE,
            max_image_pixels=s.max_image_pixels,
            max_upload_bytes=s.max_upload_bytes,
            default_timeout_s=s.default_timeout_s,
            max_timeout_s=s.max_timeout_s,
        ),
        warning=RANDOM_WEIGHTS_WARNING if random_weights else None,
        lineage=loaded.lineage if loaded is not None else None,
    )
