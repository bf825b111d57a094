"""Conversions between numpy arrays and the messages of ``cfnet.v1``, the same on both sides.

Maps travel as little-endian float32, row-major (``Map``: ``data`` = 4·H·W bytes); masks as one
byte per pixel, 1 = valid (``Mask``); raw input images as uint8 ``(height, width, channels)``
(``RawImage``). The server's checks of an uploaded image (limits, minimum side, equal sizes) are
the server's own (:mod:`service.grpc.images`).

Requests are serialised here too (:func:`request_bytes`): the very bytes ``SerializeToString``
gives, with each image copied once into the result instead of three times (into the message,
into protobuf's growing buffer, into ``bytes``), which is about 1 ms of CPU a 640x480 pair. A
bytes field is read once per conversion: upb copies it on every read, and a 640x480 map is 1.2 MB.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from service.wire.stubs import pb

_LE_F32 = np.dtype("<f4")

#: An input image: an encoded file (PNG, JPEG, PPM/PGM) or uint8 pixels (H, W) or (H, W, C).
ImageInput = bytes | bytearray | memoryview | np.ndarray
#: The requests that carry a ``frame`` (field 1 of each; their own fields follow it).
FrameRequest = pb.PredictRequest | pb.PredictSequenceRequest | pb.StreamPredictRequest


class FrameInput(Protocol):
    """What a ``StereoFrame`` is made of (the client's :class:`~service.client.types.Frame`): two
    images, an id, and the optional focal length (px), baseline (m), validity threshold (px) and
    deadline (s)."""

    @property
    def left(self) -> ImageInput: ...

    @property
    def right(self) -> ImageInput: ...

    @property
    def frame_id(self) -> str: ...

    @property
    def focal_px(self) -> float | None: ...

    @property
    def baseline_m(self) -> float | None: ...

    @property
    def max_uncertainty(self) -> float | None: ...

    @property
    def timeout_s(self) -> float | None: ...


def map_message(array: np.ndarray) -> pb.Map:
    """``pb.Map`` of a 2-D (H, W) array (as float32 little-endian, row-major)."""
    if array.ndim != 2:
        raise ValueError(f"a map is 2-D, got shape {array.shape}")
    data = np.ascontiguousarray(array, dtype=_LE_F32).tobytes()
    return pb.Map(height=int(array.shape[0]), width=int(array.shape[1]), data=data)


def map_array(message: pb.Map) -> np.ndarray:
    """float32 ``(height, width)`` array of a ``pb.Map`` (a read-only view of its bytes, read once)."""
    data = message.data
    expected = 4 * message.height * message.width
    if len(data) != expected:
        raise ValueError(f"map of {message.height}x{message.width} needs {expected} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=_LE_F32).reshape(message.height, message.width)


def mask_message(mask: np.ndarray) -> pb.Mask:
    """``pb.Mask`` of a boolean (H, W) array (one byte per pixel, 1 = valid)."""
    data = np.ascontiguousarray(mask, dtype=np.uint8).tobytes()
    return pb.Mask(height=int(mask.shape[0]), width=int(mask.shape[1]), data=data)


def mask_array(message: pb.Mask) -> np.ndarray:
    """bool ``(height, width)`` array of a ``pb.Mask``."""
    data = message.data
    expected = message.height * message.width
    if len(data) != expected:
        raise ValueError(f"mask of {message.height}x{message.width} needs {expected} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=np.uint8).reshape(message.height, message.width).astype(bool)


def raw_pixels(image: np.ndarray) -> np.ndarray:
    """A raw input image as C-contiguous uint8 (H, W, C): gray (H, W) gets C = 1; other dtypes or
    ranks are a ValueError naming them."""
    array = np.asarray(image)
    if array.dtype != np.uint8:
        raise ValueError(f"raw images are uint8, got {array.dtype}")
    if array.ndim == 2:
        array = array[:, :, None]
    if array.ndim != 3:
        raise ValueError(f"a raw image is (H, W) or (H, W, C), got shape {array.shape}")
    return np.ascontiguousarray(array)


def image_message(image: ImageInput, message: pb.Image | None = None) -> pb.Image:
    """``pb.Image``: encoded file bytes as they are, or a uint8 (H, W) / (H, W, C) array as raw.

    Written into ``message`` in place when one is given (a request's image field), so the pixels
    are copied once: a message handed to a constructor or to ``MergeFrom`` is copied again.
    """
    message = pb.Image() if message is None else message
    if isinstance(image, bytes | bytearray | memoryview):
        message.encoded = bytes(image)
        return message
    array = raw_pixels(image)
    raw = message.raw
    raw.height, raw.width, raw.channels = (int(x) for x in array.shape)
    raw.data = array.tobytes()
    return message


def _options(frame: FrameInput) -> pb.StereoFrame:
    """The frame's optional numbers alone (fields 4-7, after the images)."""
    return pb.StereoFrame(
        focal_px=frame.focal_px,
        baseline_m=frame.baseline_m,
        max_uncertainty=frame.max_uncertainty,
        timeout_s=frame.timeout_s,
    )


def frame_message(frame: FrameInput, message: pb.StereoFrame | None = None) -> pb.StereoFrame:
    """``pb.StereoFrame`` of ``frame`` (encoded images are sent as they are), or ``message`` (a
    request's ``frame`` field) filled in place: ``frame_message(f, request.frame)`` builds a
    request without copying its images again, as ``Request(frame=...)`` would."""
    message = pb.StereoFrame() if message is None else message
    message.frame_id = frame.frame_id
    image_message(frame.left, message.left)
    image_message(frame.right, message.right)
    message.MergeFrom(_options(frame))
    return message


def _varint(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _delimited(number: int, parts: list[bytes | memoryview]) -> list[bytes | memoryview]:
    """A length-delimited field ``number`` (an embedded message, bytes) whose payload is the
    concatenation of ``parts``, as buffers to join."""
    length = sum(memoryview(part).nbytes for part in parts)
    return [_varint(number << 3 | 2) + _varint(length), *parts]


def _image_parts(image: ImageInput) -> list[bytes | memoryview]:
    """The serialised ``pb.Image`` of an input image (see :func:`image_message`) as buffers to
    join: an encoded file or the raw pixels themselves, not copied."""
    if isinstance(image, bytes | bytearray | memoryview):
        return _delimited(pb.Image.ENCODED_FIELD_NUMBER, [memoryview(image)])
    array = raw_pixels(image)
    height, width, channels = (int(x) for x in array.shape)
    parts: list[bytes | memoryview] = [pb.RawImage(height=height, width=width, channels=channels).SerializeToString()]
    pixels = array.reshape(-1).data  # uint8: a flat buffer of bytes
    if pixels.nbytes:  # proto3 leaves an empty bytes field out
        parts += _delimited(pb.RawImage.DATA_FIELD_NUMBER, [pixels])
    return _delimited(pb.Image.RAW_FIELD_NUMBER, parts)


def request_bytes(request: FrameRequest, frame: FrameInput) -> bytes:
    """The serialised ``request`` (its own fields set, no ``frame``) with ``frame`` as its frame.

    The very bytes ``SerializeToString`` gives for the request with :func:`frame_message`'s frame
    (fields in number order: the frame, field 1, then the request's own; in the frame the id, the
    images, the options), but each image is copied once, into the result: through protobuf the
    pixels are copied into the message, encoded into a growing buffer and copied into ``bytes``
    (with a page-faulting allocation each), ~1 ms of a 640x480 pair's CPU.
    """
    frame_parts = [
        pb.StereoFrame(frame_id=frame.frame_id).SerializeToString(),
        *_delimited(pb.StereoFrame.LEFT_FIELD_NUMBER, _image_parts(frame.left)),
        *_delimited(pb.StereoFrame.RIGHT_FIELD_NUMBER, _image_parts(frame.right)),
        _options(frame).SerializeToString(),
    ]
    return b"".join([*_delimited(type(request).FRAME_FIELD_NUMBER, frame_parts), request.SerializeToString()])
