"""Conversions between numpy arrays and the messages of ``cfnet.v1``, the same on both sides.

Maps travel as little-endian float32, row-major (``Map``: ``data`` = 4·H·W bytes); masks as one
byte per pixel, 1 = valid (``Mask``); raw input images as uint8 ``(height, width, channels)``
(``RawImage``). The server's checks of an uploaded image (limits, minimum side, equal sizes) are
the server's own (:mod:`service.grpc.images`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service.wire.stubs import pb

_LE_F32 = np.dtype("<f4")


def map_message(array: np.ndarray) -> Any:
    """``pb.Map`` of a 2-D (H, W) array (as float32 little-endian, row-major)."""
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
    """``pb.Mask`` of a boolean (H, W) array (one byte per pixel, 1 = valid)."""
    data = np.ascontiguousarray(mask, dtype=np.uint8).tobytes()
    return pb.Mask(height=int(mask.shape[0]), width=int(mask.shape[1]), data=data)


def mask_array(message: Any) -> np.ndarray:
    """bool ``(height, width)`` array of a ``pb.Mask``."""
    expected = message.height * message.width
    if len(message.data) != expected:
        raise ValueError(f"mask of {message.height}x{message.width} needs {expected} bytes, got {len(message.data)}")
    return np.frombuffer(message.data, dtype=np.uint8).reshape(message.height, message.width).astype(bool)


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
