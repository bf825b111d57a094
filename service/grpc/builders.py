"""The protobuf answers of the gRPC front-end, each built in one place.

Error and skipped frame results, a frame's OK result from the engine's :class:`EngineResult` and
its :class:`ResultMetadata` (the same metadata the HTTP API sends), and ``GetModelInfoResponse``
from the :class:`ModelInfo` document of ``GET /v1/model`` (adapted weights' lineage included).
Building an OK result copies the maps: run it in the front-end's thread pool.
"""

from __future__ import annotations

import json
import math
import time

import grpc

from service.engine import EngineResult, ModelInfo, ResultMetadata
from service.errors import OverloadedError, ServiceError
from service.settings import Settings
from service.wire.messages import map_message, mask_message
from service.wire.stubs import pb
from service.workers.messages import HeldoutScore, WeightsLineage

#: gRPC status names by their numeric code.
CODE_NAMES: dict[int, str] = {status.value[0]: status.name for status in grpc.StatusCode}


def status_code(error: ServiceError) -> grpc.StatusCode:
    """The gRPC status of an engine error (its class's ``grpc_code``)."""
    return grpc.StatusCode[error.grpc_code]


def error_result(frame_id: str, index: int, error: ServiceError) -> pb.FrameResult:
    """``pb.FrameResult`` of a frame that failed: status, reason, message, retry hint (s)."""
    retry = error.retry_after_s if isinstance(error, OverloadedError) else None
    return pb.FrameResult(
        frame_id=frame_id,
        index=index,
        status=pb.FRAME_STATUS_ERROR,
        error=pb.FrameError(
            code=status_code(error).value[0],
            reason=error.code,
            message=error.detail,
            retry_after_s=float(max(1, math.ceil(retry))) if retry else 0.0,
        ),
    )


def skipped_result(frame_id: str, index: int, reason: str) -> pb.FrameResult:
    """``pb.FrameResult`` of a stale frame skipped in its stream."""
    return pb.FrameResult(frame_id=frame_id, index=index, status=pb.FRAME_STATUS_SKIPPED, skip_reason=reason)


def metadata_message(meta: ResultMetadata) -> pb.ResultMetadata:
    """``pb.ResultMetadata`` of the metadata both transports send."""
    t = meta.timings
    return pb.ResultMetadata(
        request_id=meta.request_id,
        height=meta.height,
        width=meta.width,
        weights_id=meta.weights_id,
        random_weights=meta.random_weights,
        device=meta.device,
        batch_size=meta.batch_size,
        batch_id=meta.batch_id,
        timings=pb.Timings(queue_wait_s=t.queue_wait_s, inference_s=t.inference_s, ipc_s=t.ipc_s, total_s=t.total_s),
        warning=meta.warning or "",
    )


def frame_result(
    result: EngineResult, frame_id: str, index: int, request_id: str, height: int, width: int, received_at: float
) -> pb.FrameResult:
    """``pb.FrameResult`` of an engine result (copies the maps: run it in the pool).

    ``received_at`` is the frame's arrival (``time.monotonic()``): the total time runs until the
    maps are in the message.
    """
    message = pb.FrameResult(
        frame_id=frame_id,
        index=index,
        status=pb.FRAME_STATUS_OK,
        disparity=map_message(result.disparity),
        uncertainty=map_message(result.uncertainty),
    )
    if result.depth is not None:
        message.depth.CopyFrom(map_message(result.depth))
    if result.valid is not None:
        message.valid.CopyFrom(mask_message(result.valid))
    meta = ResultMetadata.of(
        result, request_id=request_id, height=height, width=width, total_s=time.monotonic() - received_at
    )
    message.metadata.CopyFrom(metadata_message(meta))
    return message


def model_info_message(info: ModelInfo, settings: Settings) -> pb.GetModelInfoResponse:
    """``pb.GetModelInfoResponse`` of the ``GET /v1/model`` document, plus the gRPC limits."""
    return pb.GetModelInfoResponse(
        architecture=info.architecture,
        max_disparity=info.max_disparity or 0,
        activation=info.activation or "",
        precision=info.precision or "",
        precision_requested=info.precision_requested,
        precision_note=info.precision_note or "",
        backend=info.backend,
        model_file=info.model_file or "",
        cuda_graphs=info.cuda_graphs,
        weights_id=info.weights_id or "",
        random_weights=info.random_weights,
        checkpoint=info.checkpoint or "",
        devices=info.devices,
        ready=info.ready,
        draining=info.draining,
        workers=[
            pb.WorkerInfo(
                index=w.index,
                device=w.device,
                state=w.state,
                pid=w.pid or 0,
                restarts=w.restarts,
                threads=w.threads,
                batches_in_flight=w.batches_in_flight,
                error=w.error or "",
            )
            for w in info.workers
        ],
        batching=pb.BatchingInfo(**info.batching.model_dump()),
        limits=pb.LimitsInfo(
            **info.limits.model_dump(),
            max_message_bytes=settings.grpc_max_message_bytes,
            stream_window=settings.grpc_stream_window,
        ),
        warning=info.warning or "",
        lineage=None if info.lineage is None else lineage_message(info.lineage),
    )


def lineage_message(lineage: WeightsLineage) -> pb.WeightsLineage:
    """``pb.WeightsLineage`` of adapted weights' lineage (the recipe as JSON text)."""

    def score(s: HeldoutScore) -> pb.HeldoutScore:
        return pb.HeldoutScore(
            photometric=s.photometric,
            lr_inconsistent=s.lr_inconsistent,
            sgbm_disagree=s.sgbm_disagree,
            sgbm_pixels=s.sgbm_pixels,
            pairs=s.pairs,
        )

    return pb.WeightsLineage(
        parent_weights_id=lineage.parent_weights_id,
        recordings_sha256=lineage.recordings_sha256,
        recordings=lineage.recordings,
        pairs=lineage.pairs,
        heldout_pairs=lineage.heldout_pairs,
        steps=lineage.steps,
        losses=[pb.AdaptationLoss(name=x.name, weight=x.weight, first=x.first, last=x.last) for x in lineage.losses],
        heldout_before=score(lineage.heldout_before),
        heldout_after=score(lineage.heldout_after),
        settings_json=json.dumps(lineage.settings, sort_keys=True),
    )
