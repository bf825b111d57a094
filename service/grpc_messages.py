"""Conversions between numpy arrays and the messages of ``cfnet.v1`` (server and client side).

Maps travel as little-endian float32, row-major; masks as one byte per pixel; raw images as
uint8 ``(height, width, channels)``. Decoding an input image applies the same limits as the
HTTP API (pixel count before any decoding, minimum side, equal sizes).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service import codecs
from service.errors import (
    ImageSizeMismatchError,
    ImageTooSmallError,
    InvalidParameterError,
    PayloadTooLargeError,
)
from service.shapes import MIN_SIDE
from service.stubs import pb

_RAW_CHANNELS = (1, 3, 4)
_LE_F32 = np.dtype("<f4")


# ----------------------------------------------------------------------------- maps


def map_message(array: np.ndarray) -> Any:
    """``pb.Map`` of a 2-D array (float32 little-endian, row-major)."""
    if array.ndim != 2:
        raise ValueError(f"a map is 2-D, got shape {array.shape}")
    data = np.ascontiguousarray(array, dtype=_LE_F32).tobytes()
    return pb.Map(height=int(array.shape[0]), width=int(array.shape[1]), data=data)


def map_array(message: Any) -> np.ndarray:
    """float32 ``(height, width)`` array of a ``pb.Map`` (a read-only view of its bytes)."""
    expected = 4 * message.height * message.width
    if len(message.data) != expected:
        raise ValueError(f"map of {message.height}x{message.width} needs {expected} bytes, got {len(message.data)}")
    return np.frombuffer(message.data, dtype=_LE_F32).reshape(message.height, message.width)


def mask_message(mask: np.ndarray) -> Any:
    """``pb.Mask`` of a boolean 2-D array (one byte per pixel, 1 = valid)."""
    data = np.ascontiguousarray(mask, dtype=np.uint8).tobytes()
    return pb.Mask(height=int(mask.shape[0]), width=int(mask.shape[1]), data=data)


def mask_array(message: Any) -> np.ndarray:
    """bool ``(height, width)`` array of a ``pb.Mask``."""
    expected = message.height * message.width
    if len(message.data) != expected:
        raise ValueError(f"mask of {message.height}x{message.width} needs {expected} bytes, got {len(message.data)}")
    return np.frombuffer(message.data, dtype=np.uint8).reshape(message.height, message.width).astype(bool)


# ----------------------------------------------------------------------------- input images


def image_message(image: np.ndarray | bytes) -> Any:
    """``pb.Image``: encoded file bytes as they are, or a uint8 (H, W) / (H, W, C) array as raw."""
    if isinstance(image, bytes | bytearray | memoryview):
        return pb.Image(encoded=bytes(image))
    array = np.asarray(image)
    if array.dtype != np.uint8:
        raise ValueError(f"raw images are uint8, got {array.dtype}")
    if array.ndim == 2:
        array = array[:, :, None]
    if array.ndim != 3:
        raise ValueError(f"a raw image is (H, W) or (H, W, C), got shape {array.shape}")
    height, width, channels = (int(x) for x in array.shape)
    raw = pb.RawImage(height=height, width=width, channels=channels, data=np.ascontiguousarray(array).tobytes())
    return pb.Image(raw=raw)


def _raw_to_rgb(raw: Any, name: str, max_pixels: int) -> np.ndarray:
    height, width, channels = int(raw.height), int(raw.width), int(raw.channels)
    if channels not in _RAW_CHANNELS:
        raise InvalidParameterError(f"{name}.raw.channels must be 1, 3 or 4, got {channels}")
    if height <= 0 or width <= 0:
        raise InvalidParameterError(f"{name}.raw has shape {height}x{width}x{channels}; height and width must be > 0")
    if height * width > max_pixels:
        raise PayloadTooLargeError(
            f"{name}: {width}x{height} = {width * height} pixels exceeds the limit of {max_pixels}"
        )
    expected = height * width * channels
    if len(raw.data) != expected:
        raise InvalidParameterError(
            f"{name}.raw.data has {len(raw.data)} bytes but {height}x{width}x{channels} needs {expected}"
        )
    if min(height, width) < MIN_SIDE:
        raise ImageTooSmallError(f"{name}: {width}x{height} is smaller than {MIN_SIDE} px on a side")
    pixels = np.frombuffer(raw.data, dtype=np.uint8).reshape(height, width, channels)
    if channels == 1:
        return np.ascontiguousarray(np.repeat(pixels, 3, axis=2))
    return np.ascontiguousarray(pixels[:, :, :3])


def _kind(image: Any, name: str) -> str:
    kind = image.WhichOneof("data")
    if kind is None:
        raise InvalidParameterError(f"{name} has neither encoded nor raw data")
    if kind == "encoded" and not image.encoded:
        raise InvalidParameterError(f"{name}.encoded is empty")
    return str(kind)


def decode_frame_images(frame: Any, max_pixels: int, max_encoded_bytes: int) -> tuple[np.ndarray, np.ndarray]:
    """The pair of a ``pb.StereoFrame`` as ``H x W x 3`` uint8 RGB (CPU-bound: run in a thread).

    Raises the engine's errors: :class:`InvalidParameterError` (missing images, bad raw shape),
    :class:`PayloadTooLargeError`, and the codecs' image errors.
    """
    for name in ("left", "right"):
        if not frame.HasField(name):
            raise InvalidParameterError(f"frame.{name} is missing")
    left_kind, right_kind = _kind(frame.left, "left"), _kind(frame.right, "right")
    encoded = sum(len(img.encoded) for img in (frame.left, frame.right) if img.WhichOneof("data") == "encoded")
    if encoded > max_encoded_bytes:
        raise PayloadTooLargeError(f"the encoded images have {encoded} bytes, over the limit of {max_encoded_bytes}")
    if left_kind == right_kind == "encoded":
        return codecs.decode_pair(frame.left.encoded, frame.right.encoded, max_pixels)
    if left_kind == "encoded":
        codecs.probe_image(frame.left.encoded, "left", max_pixels)
    if right_kind == "encoded":
        codecs.probe_image(frame.right.encoded, "right", max_pixels)
    images = []
    for name, image, kind in (("left", frame.left, left_kind), ("right", frame.right, right_kind)):
        if kind == "raw":
            images.append(_raw_to_rgb(image.raw, name, max_pixels))
        else:
            images.append(codecs.decode_image(image.encoded, name, max_pixels))
    left, right = images
    if left.shape != right.shape:
        raise ImageSizeMismatchError(
            f"left is {left.shape[1]}x{left.shape[0]} but right is {right.shape[1]}x{right.shape[0]}; "
            "a rectified pair has equal sizes"
        )
    return left, right
