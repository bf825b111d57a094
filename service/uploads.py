"""Decoding of uploaded images, the server's side of both transports (CPU-bound: run it in a thread pool).

Decoding reads each image's header first and checks format, size and pixel count before
any pixel buffer is allocated, so a decompression bomb is refused at the cost of a header.
Images become ``H x W x 3`` uint8 RGB: grayscale is replicated to three channels, alpha is
dropped, and 16-bit samples keep their high byte (as Pillow does for 16-bit RGB files). The
encoders of the answers are the wire's (:mod:`service.wire.encoders`), shared with the client.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass

import numpy as np
from PIL import Image, UnidentifiedImageError

from cfnet_geometry import MIN_SIDE
from service.errors import (
    BadImageError,
    ImageSizeMismatchError,
    ImageTooSmallError,
    PayloadTooLargeError,
    UnsupportedFormatError,
)

#: Pillow format names accepted as input (the PPM plugin reads PPM, PGM and PBM).
ACCEPTED_FORMATS = ("PNG", "JPEG", "PPM")
#: Pillow modes that convert losslessly (up to the 16->8 bit step) to RGB.
_EIGHT_BIT_MODES = {"L", "RGB", "RGBA", "LA", "P", "PA", "1", "CMYK", "YCbCr", "RGBX", "La", "RGBa"}
_SIXTEEN_BIT_MODES = {"I;16", "I;16L", "I;16B", "I;16N", "I"}


@dataclass(frozen=True)
class ImageInfo:
    """What the header of an image says."""

    format: str
    mode: str
    width: int
    height: int


def _open(data: bytes, name: str, max_pixels: int) -> tuple[Image.Image, ImageInfo]:
    """Open ``data`` lazily (header only) and check format and pixel count."""
    if not data:
        raise BadImageError(f"{name}: empty file")
    with warnings.catch_warnings():
        # Pillow warns (and beyond twice its limit raises) on huge images; we apply our own limit.
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            image = Image.open(io.BytesIO(data), formats=list(ACCEPTED_FORMATS))
        except Image.DecompressionBombError as exc:
            raise PayloadTooLargeError(f"{name}: {exc}") from exc
        except UnidentifiedImageError:
            _raise_unsupported_or_bad(data, name)
            raise  # unreachable: the line above always raises
        except (OSError, SyntaxError, ValueError) as exc:
            raise BadImageError(f"{name}: not a readable image header ({exc})") from exc
    width, height = image.size
    info = ImageInfo(format=image.format or "?", mode=image.mode, width=width, height=height)
    if width * height > max_pixels:
        image.close()
        raise PayloadTooLargeError(
            f"{name}: {width}x{height} = {width * height} pixels exceeds the limit of {max_pixels}"
        )
    if info.mode not in _EIGHT_BIT_MODES and info.mode not in _SIXTEEN_BIT_MODES:
        image.close()
        raise UnsupportedFormatError(f"{name}: {info.format} image mode {info.mode!r} is not supported")
    return image, info


def _raise_unsupported_or_bad(data: bytes, name: str) -> None:
    """Tell a recognised-but-unsupported format (415) from bytes that are no image (400)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            other = Image.open(io.BytesIO(data))
        except Exception:
            raise BadImageError(f"{name}: not an image (PNG, JPEG, PPM or PGM expected)") from None
    fmt = other.format or "unknown"
    other.close()
    raise UnsupportedFormatError(f"{name}: {fmt} images are not supported (use PNG, JPEG, PPM or PGM)")


def probe_image(data: bytes, name: str, max_pixels: int) -> ImageInfo:
    """Header facts of an image, after the format and pixel-limit checks (no pixel decoding)."""
    image, info = _open(data, name, max_pixels)
    image.close()
    return info


def _to_rgb8(image: Image.Image, name: str) -> np.ndarray:
    try:
        image.load()
    except Exception as exc:  # Pillow raises OSError, SyntaxError, ValueError, zlib.error, ...
        raise BadImageError(f"{name}: cannot decode ({exc}); the file may be truncated or corrupt") from exc
    if image.mode in _SIXTEEN_BIT_MODES:
        wide = np.asarray(image).astype(np.int64, copy=False)
        gray = (np.clip(wide, 0, 65535) >> 8).astype(np.uint8)
        return np.ascontiguousarray(np.repeat(gray[:, :, None], 3, axis=2))
    if image.mode == "L":
        gray = np.asarray(image, dtype=np.uint8)
        return np.ascontiguousarray(np.repeat(gray[:, :, None], 3, axis=2))
    if image.mode != "RGB":
        image = image.convert("RGB")
    return np.ascontiguousarray(np.asarray(image, dtype=np.uint8))


def decode_image(data: bytes, name: str, max_pixels: int) -> np.ndarray:
    """Decode one image to ``H x W x 3`` uint8 RGB, refusing oversized images before decoding."""
    image, info = _open(data, name, max_pixels)
    try:
        if min(info.width, info.height) < MIN_SIDE:
            raise ImageTooSmallError(f"{name}: {info.width}x{info.height} is smaller than {MIN_SIDE} px on a side")
        return _to_rgb8(image, name)
    finally:
        image.close()


def decode_pair(left: bytes, right: bytes, max_pixels: int) -> tuple[np.ndarray, np.ndarray]:
    """Decode a stereo pair after checking both headers (formats, limits, equal sizes)."""
    left_info = probe_image(left, "left", max_pixels)
    right_info = probe_image(right, "right", max_pixels)
    for name, info in (("left", left_info), ("right", right_info)):
        if min(info.width, info.height) < MIN_SIDE:
            raise ImageTooSmallError(f"{name}: {info.width}x{info.height} is smaller than {MIN_SIDE} px on a side")
    if (left_info.width, left_info.height) != (right_info.width, right_info.height):
        raise ImageSizeMismatchError(
            f"left is {left_info.width}x{left_info.height} but right is "
            f"{right_info.width}x{right_info.height}; a rectified pair has equal sizes"
        )
    return decode_image(left, "left", max_pixels), decode_image(right, "right", max_pixels)
