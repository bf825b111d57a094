"""The images of a ``cfnet.v1`` frame, decoded under the HTTP API's limits.

Decoding an input image applies the same checks as the HTTP API (:mod:`service.validation`:
encoded bytes, pixel count before any decoding, minimum side, equal sizes); what is gRPC's own is
the layout of a raw image (channels, shape, byte count). The array/message conversions both sides
use are the wire's (:mod:`service.wire.messages`).
"""

from __future__ import annotations

import numpy as np

from service import uploads, validation
from service.errors import InvalidParameterError
from service.wire.stubs import pb

_RAW_CHANNELS = (1, 3, 4)


def _raw_to_rgb(raw: pb.RawImage, name: str, max_pixels: int) -> np.ndarray:
    height, width, channels = int(raw.height), int(raw.width), int(raw.channels)
    if channels not in _RAW_CHANNELS:
        raise InvalidParameterError(f"{name}.raw.channels must be 1, 3 or 4, got {channels}")
    if height <= 0 or width <= 0:
        raise InvalidParameterError(f"{name}.raw has shape {height}x{width}x{channels}; height and width must be > 0")
    validation.check_pixels(name, (width, height), max_pixels)
    expected = height * width * channels
    if len(raw.data) != expected:
        raise InvalidParameterError(
            f"{name}.raw.data has {len(raw.data)} bytes but {height}x{width}x{channels} needs {expected}"
        )
    validation.check_min_side(name, (width, height))
    pixels = np.frombuffer(raw.data, dtype=np.uint8).reshape(height, width, channels)
    if channels == 1:
        return np.ascontiguousarray(np.repeat(pixels, 3, axis=2))
    return np.ascontiguousarray(pixels[:, :, :3])


def _kind(image: pb.Image, name: str) -> str:
    kind = image.WhichOneof("data")
    if kind is None:
        raise InvalidParameterError(f"{name} has neither encoded nor raw data")
    if kind == "encoded" and not image.encoded:
        raise InvalidParameterError(f"{name}.encoded is empty")
    return str(kind)


def decode_frame_images(
    frame: pb.StereoFrame, max_pixels: int, max_encoded_bytes: int
) -> tuple[np.ndarray, np.ndarray]:
    """The pair of a ``pb.StereoFrame`` as ``H x W x 3`` uint8 RGB (CPU-bound: run in a thread).

    Raises the engine's errors: :class:`InvalidParameterError` (missing images, bad raw shape),
    :class:`PayloadTooLargeError`, and the decoders' image errors.
    """
    for name in ("left", "right"):
        if not frame.HasField(name):
            raise InvalidParameterError(f"frame.{name} is missing")
    left_kind, right_kind = _kind(frame.left, "left"), _kind(frame.right, "right")
    encoded = sum(len(img.encoded) for img in (frame.left, frame.right) if img.WhichOneof("data") == "encoded")
    validation.check_bytes("the encoded images", encoded, max_encoded_bytes)
    if left_kind == right_kind == "encoded":
        return uploads.decode_pair(frame.left.encoded, frame.right.encoded, max_pixels)
    if left_kind == "encoded":
        uploads.probe_image(frame.left.encoded, "left", max_pixels)
    if right_kind == "encoded":
        uploads.probe_image(frame.right.encoded, "right", max_pixels)
    images = []
    for name, image, kind in (("left", frame.left, left_kind), ("right", frame.right, right_kind)):
        if kind == "raw":
            images.append(_raw_to_rgb(image.raw, name, max_pixels))
        else:
            images.append(uploads.decode_image(image.encoded, name, max_pixels))
    left, right = images
    validation.check_pair((left.shape[1], left.shape[0]), (right.shape[1], right.shape[0]))
    return left, right
