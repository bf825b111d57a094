"""The client's protobuf messages: :class:`~service.client.types.Frame` into the serialised
``cfnet.v1`` requests (the wire's :func:`~service.wire.messages.request_bytes`), and answers into
:class:`~service.client.types.StereoResult` (the wire's map and mask conversions)."""

from __future__ import annotations

from typing import Any

import grpc
from google.protobuf.message import Message

from service.client.types import Frame, ResultMetadata, StereoResult, Timings
from service.wire.messages import map_array, mask_array, request_bytes
from service.wire.stubs import pb

_STATUS = {
    pb.FRAME_STATUS_OK: "ok",
    pb.FRAME_STATUS_ERROR: "error",
    pb.FRAME_STATUS_SKIPPED: "skipped",
}
_CODE_NAMES: dict[int, str] = {status.value[0]: status.name for status in grpc.StatusCode}


def stream_request(frame: Frame) -> bytes:
    """The serialised ``pb.StreamPredictRequest`` of ``frame`` (its skip policy from ``skip_stale``)."""
    policy = pb.SKIP_POLICY_SKIP_STALE if frame.skip_stale else pb.SKIP_POLICY_NEVER
    return request_bytes(pb.StreamPredictRequest(skip_policy=policy), frame)


def serialize(request: bytes | Message) -> bytes:
    """The request serializer of the stubs: :func:`~service.wire.messages.request_bytes` output as it is."""
    return request if isinstance(request, bytes) else bytes(request.SerializeToString())


def message_dict(message: Message) -> dict[str, Any]:
    """Every field of a message as plain Python values (ints stay ints, unlike MessageToDict)."""
    out: dict[str, Any] = {}
    for fd in message.DESCRIPTOR.fields:
        value = getattr(message, fd.name)
        if fd.message_type is not None:
            if fd.is_repeated:
                out[fd.name] = [message_dict(v) for v in value]
            else:
                out[fd.name] = message_dict(value)
        elif fd.is_repeated:
            out[fd.name] = list(value)
        else:
            out[fd.name] = value
    return out


def metadata_from_message(message: pb.ResultMetadata) -> ResultMetadata:
    """:class:`ResultMetadata` of a ``pb.ResultMetadata``."""
    t = message.timings
    return ResultMetadata(
        request_id=message.request_id,
        height=int(message.height),
        width=int(message.width),
        weights_id=message.weights_id,
        random_weights=bool(message.random_weights),
        device=message.device,
        batch_size=int(message.batch_size),
        batch_id=int(message.batch_id),
        timings=Timings(
            queue_wait_s=float(t.queue_wait_s),
            inference_s=float(t.inference_s),
            ipc_s=float(t.ipc_s),
            total_s=float(t.total_s),
        ),
        warning=message.warning,
    )


def result_from_message(message: pb.FrameResult) -> StereoResult:
    """:class:`StereoResult` of a ``pb.FrameResult`` (maps as read-only float32 views)."""
    result = StereoResult(
        frame_id=message.frame_id, index=int(message.index), status=_STATUS.get(message.status, "error")
    )
    if message.status == pb.FRAME_STATUS_OK:
        result.disparity = map_array(message.disparity)
        result.uncertainty = map_array(message.uncertainty)
        if message.HasField("depth"):
            result.depth = map_array(message.depth)
        if message.HasField("valid"):
            result.valid = mask_array(message.valid)
        result.metadata = metadata_from_message(message.metadata)
    elif message.status == pb.FRAME_STATUS_SKIPPED:
        result.skip_reason = message.skip_reason
    else:
        result.error_code = _CODE_NAMES.get(int(message.error.code), "UNKNOWN")
        result.error_reason = message.error.reason
        result.error_message = message.error.message
        result.retry_after_s = float(message.error.retry_after_s)
    return result
