"""gRPC clients of ``cfnet.v1.StereoDepthService``: :class:`AsyncStereoClient` (grpc.aio) and
:class:`StereoClient` (blocking), with the message limits and keepalive robots need."""

from __future__ import annotations

import json
from collections.abc import AsyncIterable, AsyncIterator, Iterable, Iterator, Sequence
from typing import Any

import grpc

from service.client.types import Frame, StereoClientError, StereoResult
from service.grpc_messages import image_message, map_array, mask_array
from service.stubs import SERVICE_NAME, pb

DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
_STATUS = {
    pb.FRAME_STATUS_OK: "ok",
    pb.FRAME_STATUS_ERROR: "error",
    pb.FRAME_STATUS_SKIPPED: "skipped",
}
_CODE_NAMES: dict[int, str] = {status.value[0]: status.name for status in grpc.StatusCode}


def channel_options(
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    keepalive_time_s: float = 20.0,
    keepalive_timeout_s: float = 10.0,
    max_attempts: int = 1,
) -> list[tuple[str, Any]]:
    """Channel arguments: message limits, keepalive pings that detect a dead Wi-Fi link within
    ``keepalive_time_s + keepalive_timeout_s``, and (``max_attempts`` > 1) retries of
    UNAVAILABLE for the unary methods."""
    options: list[tuple[str, Any]] = [
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.keepalive_time_ms", int(keepalive_time_s * 1000)),
        ("grpc.keepalive_timeout_ms", int(keepalive_timeout_s * 1000)),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.max_pings_without_data", 0),
    ]
    if max_attempts > 1:
        config = {
            "methodConfig": [
                {
                    "name": [{"service": SERVICE_NAME, "method": m} for m in ("Predict", "GetModelInfo")],
                    "retryPolicy": {
                        "maxAttempts": min(max_attempts, 5),
                        "initialBackoff": "0.5s",
                        "maxBackoff": "10s",
                        "backoffMultiplier": 2,
                        "retryableStatusCodes": ["UNAVAILABLE"],
                    },
                }
            ]
        }
        options += [("grpc.enable_retries", 1), ("grpc.service_config", json.dumps(config))]
    return options


def frame_message(frame: Frame) -> Any:
    """``pb.StereoFrame`` of a :class:`Frame` (encoded images are sent as they are)."""
    message = pb.StereoFrame(frame_id=frame.frame_id, left=image_message(frame.left), right=image_message(frame.right))
    for name in ("focal_px", "baseline_m", "max_uncertainty", "timeout_s"):
        value = getattr(frame, name)
        if value is not None:
            setattr(message, name, float(value))
    return message


def message_dict(message: Any) -> dict[str, Any]:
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


_metadata = message_dict


def result_from_message(message: Any) -> StereoResult:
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
        result.metadata = _metadata(message.metadata)
    elif message.status == pb.FRAME_STATUS_SKIPPED:
        result.skip_reason = message.skip_reason
    else:
        result.error_code = _CODE_NAMES.get(int(message.error.code), "UNKNOWN")
        result.error_reason = message.error.reason
        result.error_message = message.error.message
        result.retry_after_s = float(message.error.retry_after_s)
    return result


def client_error(error: grpc.RpcError) -> StereoClientError:
    """:class:`StereoClientError` of a failed call (status, ``cfnet-error``, ``retry-after-s``)."""
    code = error.code() if hasattr(error, "code") else None
    trailers = dict(error.trailing_metadata() or ()) if hasattr(error, "trailing_metadata") else {}
    retry = trailers.get("retry-after-s")
    return StereoClientError(
        code=code.name if code is not None else "UNKNOWN",
        reason=str(trailers.get("cfnet-error", "")),
        message=str(error.details() if hasattr(error, "details") else error),
        retry_after_s=float(retry) if retry else 0.0,
    )


def _call_metadata(request_id: str | None) -> Sequence[tuple[str, str]] | None:
    return None if not request_id else (("x-request-id", request_id),)


def _method(name: str) -> str:
    return f"/{SERVICE_NAME}/{name}"


def _bind(c: Any) -> tuple[Any, Any, Any, Any]:
    """The four RPCs of ``cfnet.v1.StereoDepthService`` on a sync or asyncio channel (same API)."""
    return (
        c.unary_unary(
            _method("Predict"), request_serializer=pb.PredictRequest.SerializeToString,
            response_deserializer=pb.PredictResponse.FromString,
        ),
        c.stream_unary(
            _method("PredictSequence"), request_serializer=pb.PredictSequenceRequest.SerializeToString,
            response_deserializer=pb.PredictSequenceResponse.FromString,
        ),
        c.stream_stream(
            _method("StreamPredict"), request_serializer=pb.StreamPredictRequest.SerializeToString,
            response_deserializer=pb.StreamPredictResponse.FromString,
        ),
        c.unary_unary(
            _method("GetModelInfo"), request_serializer=pb.GetModelInfoRequest.SerializeToString,
            response_deserializer=pb.GetModelInfoResponse.FromString,
        ),
    )  # fmt: skip


class AsyncStereoClient:
    """asyncio client over one long-lived channel; use ``async with`` or :meth:`close`."""

    def __init__(self, target: str, *, max_attempts: int = 1, **options: Any) -> None:
        self.channel = grpc.aio.insecure_channel(target, options=channel_options(max_attempts=max_attempts, **options))
        self._predict, self._sequence, self._stream, self._model = _bind(self.channel)

    async def __aenter__(self) -> AsyncStereoClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        await self.channel.close()

    async def predict(
        self, frame: Frame, *, timeout: float | None = None, request_id: str | None = None
    ) -> StereoResult:
        """One pair; raises :class:`StereoClientError` with the call's status on failure."""
        try:
            response = await self._predict(
                pb.PredictRequest(frame=frame_message(frame)), timeout=timeout, metadata=_call_metadata(request_id)
            )
        except grpc.RpcError as exc:
            raise client_error(exc) from exc
        return result_from_message(response.result)

    async def predict_sequence(
        self, frames: Iterable[Frame] | AsyncIterable[Frame], *, timeout: float | None = None
    ) -> list[StereoResult]:
        """Upload every frame; one result per frame, in order (failed frames as error results)."""

        async def requests() -> AsyncIterator[Any]:
            async for frame in _aiter(frames):
                yield pb.PredictSequenceRequest(frame=frame_message(frame))

        try:
            response = await self._sequence(requests(), timeout=timeout)
        except grpc.RpcError as exc:
            raise client_error(exc) from exc
        return [result_from_message(r) for r in response.results]

    async def stream_predict(
        self, frames: Iterable[Frame] | AsyncIterable[Frame], *, timeout: float | None = None
    ) -> AsyncIterator[StereoResult]:
        """Stream frames and yield one result per frame, in order, as they come."""

        async def requests() -> AsyncIterator[Any]:
            async for frame in _aiter(frames):
                policy = pb.SKIP_POLICY_SKIP_STALE if frame.skip_stale else pb.SKIP_POLICY_NEVER
                yield pb.StreamPredictRequest(frame=frame_message(frame), skip_policy=policy)

        call = self._stream(requests(), timeout=timeout)
        try:
            async for response in call:
                yield result_from_message(response.result)
        except grpc.RpcError as exc:
            raise client_error(exc) from exc
        finally:
            call.cancel()

    async def model_info(self, *, timeout: float | None = 10.0) -> dict[str, Any]:
        """The GetModelInfo document as a dict (the fields of GET /v1/model)."""
        try:
            response = await self._model(pb.GetModelInfoRequest(), timeout=timeout)
        except grpc.RpcError as exc:
            raise client_error(exc) from exc
        return _metadata(response)


class StereoClient:
    """Blocking client over one long-lived channel; use ``with`` or :meth:`close`."""

    def __init__(self, target: str, *, max_attempts: int = 1, **options: Any) -> None:
        self.channel = grpc.insecure_channel(target, options=channel_options(max_attempts=max_attempts, **options))
        self._predict, self._sequence, self._stream, self._model = _bind(self.channel)

    def __enter__(self) -> StereoClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.channel.close()

    def predict(self, frame: Frame, *, timeout: float | None = None, request_id: str | None = None) -> StereoResult:
        try:
            response = self._predict(
                pb.PredictRequest(frame=frame_message(frame)), timeout=timeout, metadata=_call_metadata(request_id)
            )
        except grpc.RpcError as exc:
            raise client_error(exc) from exc
        return result_from_message(response.result)

    def predict_sequence(self, frames: Iterable[Frame], *, timeout: float | None = None) -> list[StereoResult]:
        requests = (pb.PredictSequenceRequest(frame=frame_message(f)) for f in frames)
        try:
            response = self._sequence(requests, timeout=timeout)
        except grpc.RpcError as exc:
            raise client_error(exc) from exc
        return [result_from_message(r) for r in response.results]

    def stream_predict(self, frames: Iterable[Frame], *, timeout: float | None = None) -> Iterator[StereoResult]:
        requests = (
            pb.StreamPredictRequest(
                frame=frame_message(f),
                skip_policy=pb.SKIP_POLICY_SKIP_STALE if f.skip_stale else pb.SKIP_POLICY_NEVER,
            )
            for f in frames
        )
        call = self._stream(requests, timeout=timeout)
        try:
            for response in call:
                yield result_from_message(response.result)
        except grpc.RpcError as exc:
            raise client_error(exc) from exc
        finally:
            call.cancel()

    def model_info(self, *, timeout: float | None = 10.0) -> dict[str, Any]:
        try:
            response = self._model(pb.GetModelInfoRequest(), timeout=timeout)
        except grpc.RpcError as exc:
            raise client_error(exc) from exc
        return _metadata(response)


async def _aiter(frames: Iterable[Frame] | AsyncIterable[Frame]) -> AsyncIterator[Frame]:
    if isinstance(frames, AsyncIterable):
        async for frame in frames:
            yield frame
    else:
        for frame in frames:
            yield frame
