"""Decoding of uploaded images, the server's side of both transports (CPU-bound: run it in a thread pool).

Decoding reads each image's header first and checks format, size and pixel count before
any pixel buffer is allocated, so a decompression bomb is refused at the cost of a header (the
limits and their messages are :mod:`service.validation`'s, shared with gRPC's raw images).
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

from service import validation
from service.errors import BadImageError, PayloadTooLargeError, UnsupportedFormatError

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

    @property
    def size(self) -> validation.Size:
        """(width, height), px."""
        return self.width, self.height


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
    try:
        validation.check_pixels(name, info.size, max_pixels)
    except PayloadTooLargeError:
        image.close()
        raise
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
        validation.check_min_side(name, info.size)
        return _to_rgb8(image, name)
    finally:
        image.close()


def decode_pair(left: bytes, right: bytes, max_pixels: int) -> tuple[np.ndarray, np.ndarray]:
    """Decode a stereo pair after checking both headers (formats, limits, equal sizes)."""
    validation.check_pair(probe_image(left, "left", max_pixels).size, probe_image(right, "right", max_pixels).size)
    return decode_image(left, "left", max_pixels), decode_image(right, "right", max_pixels)
