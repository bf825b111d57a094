"""Camera images of ``sensor_msgs`` as the uint8 pixels the service takes, with the checks a
topic or a recording needs.

No cv_bridge (it is not on PyPI): numpy on the message's fields, duck-typed, so that the same
function reads rclpy's messages on a live topic and rosbags' from a recording, and both send the
service the same arrays. ``sensor_msgs/Image`` gives uint8 (H, W, 3) RGB or (H, W) gray;
16-bit images keep their top 8 bits. ``CompressedImage`` is kept as its encoded bytes (the
service decodes PNG and JPEG); only its header is read for its size, and the pixels are decoded
only when asked for (:meth:`CameraImage.array`).
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
from PIL import Image as PILImage

#: encoding -> (channels, bytes per channel) of the ``sensor_msgs/Image`` encodings taken.
ENCODINGS: dict[str, tuple[int, int]] = {
    "rgb8": (3, 1),
    "bgr8": (3, 1),
    "rgba8": (4, 1),
    "bgra8": (4, 1),
    "mono8": (1, 1),
    "8UC1": (1, 1),
    "8UC3": (3, 1),
    "mono16": (1, 2),
    "16UC1": (1, 2),
}


class UnusableEncodingError(ValueError):
    """An image encoding the service cannot take (Bayer, YUV, float, depth, ...)."""


class BadImageError(ValueError):
    """An image whose fields do not describe its data (wrong ``step``, truncated data, undecodable)."""


@dataclass(frozen=True)
class CameraImage:
    """One camera image ready for the service.

    ``pixels``: uint8 (H, W, 3) RGB or (H, W) gray, or ``encoded``: the PNG/JPEG bytes of a
    CompressedImage as they came (then ``pixels`` is None and :meth:`array` decodes them).
    """

    height: int
    width: int
    pixels: np.ndarray | None = None
    encoded: bytes | None = None

    @property
    def payload(self) -> np.ndarray | bytes:
        """What the service is sent: the raw pixels, or the encoded bytes as they came."""
        if self.pixels is not None:
            return self.pixels
        assert self.encoded is not None
        return self.encoded

    def array(self) -> np.ndarray:
        """uint8 (H, W, 3) RGB or (H, W) gray: the pixels, or the compressed image decoded."""
        return self.pixels if self.pixels is not None else decode(self.encoded or b"")

    def rgb(self) -> np.ndarray:
        """uint8 (H, W, 3) RGB (gray replicated), decoding a compressed image."""
        pixels = self.array()
        if pixels.ndim == 2:
            return np.repeat(pixels[:, :, None], 3, axis=2)
        return pixels


def _data(msg: Any) -> np.ndarray:
    """The message's ``data`` as a uint8 array (a view where the field exposes a buffer)."""
    data = msg.data
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except TypeError:  # a list of ints (a hand-made message)
        return np.asarray(data, dtype=np.uint8)


def image_array(msg: Any) -> np.ndarray:
    """uint8 (H, W, 3) RGB or (H, W) gray pixels of a ``sensor_msgs/Image``.

    16-bit images keep their top 8 bits (``>> 8``). Raises :class:`UnusableEncodingError` for
    other encodings and :class:`BadImageError` when ``height``, ``width``, ``step`` and the
    data's length do not fit together.
    """
    encoding = str(msg.encoding)
    if encoding not in ENCODINGS:
        raise UnusableEncodingError(
            f"image encoding {encoding!r} is not one the service takes (use {', '.join(sorted(ENCODINGS))})"
        )
    channels, depth = ENCODINGS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise BadImageError(f"empty image: {width}x{height}")
    row = width * channels * depth
    if step < row:
        raise BadImageError(f"{encoding} step {step} is less than width x channels x bytes = {row}")
    data = _data(msg)
    if data.size != step * height:
        raise BadImageError(
            f"{encoding} data has {data.size} bytes, but height x step = {height} x {step} = {step * height}"
        )
    rows = data.reshape(height, step)[:, :row]
    if depth == 2:
        wide = np.ascontiguousarray(rows).view(">u2" if msg.is_bigendian else "<u2").reshape(height, width)
        return (wide >> 8).astype(np.uint8)
    pixels = rows.reshape(height, width, channels)
    if channels == 1:
        return np.ascontiguousarray(pixels[:, :, 0])
    if encoding.startswith("bgr"):
        return pixels[:, :, 2::-1].copy()  # BGR(A) -> RGB in one copy
    return np.ascontiguousarray(pixels[:, :, :3])


def raw_image(msg: Any) -> CameraImage:
    """A :class:`CameraImage` of a ``sensor_msgs/Image`` (see :func:`image_array`)."""
    pixels = image_array(msg)
    return CameraImage(height=int(pixels.shape[0]), width=int(pixels.shape[1]), pixels=pixels)


def compressed_image(msg: Any) -> CameraImage:
    """A :class:`CameraImage` of a ``sensor_msgs/CompressedImage`` (PNG or JPEG, its size from
    the header without decoding). ``compressedDepth`` (16-bit depth maps) is refused."""
    fmt = str(getattr(msg, "format", ""))
    if "compressedDepth" in fmt:
        raise UnusableEncodingError(f"compressed format {fmt!r} is a depth map, not a camera image")
    data = _data(msg).tobytes()
    if not data:
        raise BadImageError("compressed image with no data")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with PILImage.open(io.BytesIO(data)) as image:
                width, height = image.size
                kind = image.format
    except Exception as exc:  # PIL raises several types for undecodable bytes
        raise BadImageError(f"compressed image ({fmt or 'no format'}) is not a readable PNG/JPEG: {exc}") from exc
    if kind not in ("PNG", "JPEG"):
        raise UnusableEncodingError(f"compressed image is {kind}, the service takes PNG or JPEG")
    return CameraImage(height=int(height), width=int(width), encoded=data)


def decode(data: bytes) -> np.ndarray:
    """uint8 (H, W, 3) RGB or (H, W) gray of PNG/JPEG bytes."""
    with PILImage.open(io.BytesIO(data)) as image:
        if image.mode in ("L", "I;16", "I"):
            return np.asarray(image.convert("L"))
        return np.asarray(image.convert("RGB"))
