"""The client's protobuf messages: :class:`~service.client.types.Frame` into the serialised
``cfnet.v1`` requests, and answers into :class:`~service.client.types.StereoResult`.

Requests are serialised here rather than by protobuf (:func:`request_bytes`): the very bytes
``SerializeToString`` gives, with each image copied once into the result instead of three times
(into the message, into protobuf's growing buffer, into ``bytes``), which is about 1 ms of CPU a
640x480 pair. Answers' maps are read once (upb copies a bytes field on every read).
"""

from __future__ import annotations

from typing import Any

import grpc
import numpy as np

from service.client.types import Frame, ImageInput, StereoResult
from service.wire.messages import mask_array
from service.wire.stubs import pb

_STATUS = {
    pb.FRAME_STATUS_OK: "ok",
    pb.FRAME_STATUS_ERROR: "error",
    pb.FRAME_STATUS_SKIPPED: "skipped",
}
_CODE_NAMES: dict[int, str] = {status.value[0]: status.name for status in grpc.StatusCode}


def _raw_pixels(image: ImageInput) -> np.ndarray:
    """A raw input image as C-contiguous uint8 (H, W, C): gray (H, W) gets C = 1; other dtypes
    or ranks are a ValueError naming them (the one check of both request builders)."""
    array = np.asarray(image)
    if array.dtype != np.uint8:
        raise ValueError(f"raw images are uint8, got {array.dtype}")
    if array.ndim == 2:
        array = array[:, :, None]
    if array.ndim != 3:
        raise ValueError(f"a raw image is (H, W) or (H, W, C), got shape {array.shape}")
    return np.ascontiguousarray(array)


def _set_image(message: Any, image: ImageInput) -> None:
    """Write ``image`` into the ``pb.Image`` ``message`` in place: the message
    :func:`~service.wire.messages.image_message` makes, with the pixels copied once (a message
    handed to a constructor or to ``MergeFrom`` is copied by serialising and parsing it)."""
    if isinstance(image, bytes | bytearray | memoryview):
        message.encoded = bytes(image)
        return
    array = _raw_pixels(image)
    raw = message.raw
    raw.height, raw.width, raw.channels = (int(x) for x in array.shape)
    raw.data = array.tobytes()


def frame_message(frame: Frame, message: Any = None) -> Any:
    """``pb.StereoFrame`` of a :class:`Frame` (encoded images are sent as they are), or
    ``message`` (a request's ``frame`` field) filled in place: ``frame_message(f, request.frame)``
    builds a request without copying its images again, as ``Request(frame=...)`` would."""
    if message is None:
        message = pb.StereoFrame()
    message.frame_id = frame.frame_id
    _set_image(message.left, frame.left)
    _set_image(message.right, frame.right)
    for name in ("focal_px", "baseline_m", "max_uncertainty", "timeout_s"):
        value = getattr(frame, name)
        if value is not None:
            setattr(message, name, float(value))
    return message


def _varint(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _delimited(number: int, parts: list[Any]) -> list[Any]:
    """A length-delimited field ``number`` (an embedded message, bytes) whose payload is the
    concatenation of ``parts`` (bytes or buffers), as buffers to join."""
    length = sum(memoryview(part).nbytes for part in parts)
    return [_varint(number << 3 | 2) + _varint(length), *parts]


def _number(message: Any, field: str) -> int:
    return int(message.DESCRIPTOR.fields_by_name[field].number)


def _image_parts(image: ImageInput) -> list[Any]:
    """The serialised ``pb.Image`` of an input image (see :func:`_set_image`) as buffers to
    join: an encoded file or the raw pixels themselves, not copied."""
    if isinstance(image, bytes | bytearray | memoryview):
        return _delimited(_number(pb.Image, "encoded"), [image])
    array = _raw_pixels(image)
    height, width, channels = (int(x) for x in array.shape)
    parts: list[Any] = [pb.RawImage(height=height, width=width, channels=channels).SerializeToString()]
    pixels = array.reshape(-1).data  # uint8: a flat buffer of bytes
    if pixels.nbytes:  # proto3 leaves an empty bytes field out
        parts += _delimited(_number(pb.RawImage, "data"), [pixels])
    return _delimited(_number(pb.Image, "raw"), parts)


def request_bytes(cls: Any, frame: Frame, **fields: Any) -> bytes:
    """The serialised ``cls`` request (``pb.PredictRequest``, ``pb.PredictSequenceRequest``,
    ``pb.StreamPredictRequest``: ``frame`` and the scalar ``fields``) of ``frame``.

    The very bytes ``SerializeToString`` gives for the message :func:`frame_message` builds
    (fields in number order), but each image is copied once, into the result: through protobuf
    the pixels are copied into the message, encoded into a growing buffer and copied into
    ``bytes`` (with a page-faulting allocation each), ~1 ms of a 640x480 pair's CPU."""
    numbers = {f.name: f.number for f in pb.StereoFrame.DESCRIPTOR.fields}
    left, right = numbers["left"], numbers["right"]
    before: dict[str, Any] = {"frame_id": frame.frame_id}
    after: dict[str, Any] = {}
    for name in ("focal_px", "baseline_m", "max_uncertainty", "timeout_s"):
        value = getattr(frame, name)
        if value is not None:
            (before if numbers[name] < left else after)[name] = float(value)
    frame_parts = [
        pb.StereoFrame(**before).SerializeToString(),
        *_delimited(left, _image_parts(frame.left)),
        *_delimited(right, _image_parts(frame.right)),
        pb.StereoFrame(**after).SerializeToString(),
    ]
    frame_number = _number(cls, "frame")
    head = cls(**{k: v for k, v in fields.items() if _number(cls, k) < frame_number}).SerializeToString()
    tail = cls(**{k: v for k, v in fields.items() if _number(cls, k) > frame_number}).SerializeToString()
    return b"".join([head, *_delimited(frame_number, frame_parts), tail])


def _stream_request(frame: Frame) -> bytes:
    policy = pb.SKIP_POLICY_SKIP_STALE if frame.skip_stale else pb.SKIP_POLICY_NEVER
    return request_bytes(pb.StreamPredictRequest, frame, skip_policy=policy)


def _serialize(request: Any) -> bytes:
    """The request serializer of the stubs: :func:`request_bytes` output as it is."""
    return request if isinstance(request, bytes) else bytes(request.SerializeToString())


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


def _map_view(message: Any) -> np.ndarray:
    """:func:`~service.wire.messages.map_array` reading the map's bytes once: each read of a
    bytes field copies it (upb), and a 640x480 map is 1.2 MB."""
    data = message.data
    expected = 4 * message.height * message.width
    if len(data) != expected:
        raise ValueError(f"map of {message.height}x{message.width} needs {expected} bytes, got {len(data)}")
    return np.frombuffer(data, dtype="<f4").reshape(message.height, message.width)


def result_from_message(message: Any) -> StereoResult:
    """:class:`StereoResult` of a ``pb.FrameResult`` (maps as read-only float32 views)."""
    result = StereoResult(
        frame_id=message.frame_id, index=int(message.index), status=_STATUS.get(message.status, "error")
    )
    if message.status == pb.FRAME_STATUS_OK:
        result.disparity = _map_view(message.disparity)
        result.uncertainty = _map_view(message.uncertainty)
        if message.HasField("depth"):
            result.depth = _map_view(message.depth)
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
