"""Image decoding and response encoding (CPU-bound: run these in a thread pool).

Decoding reads each image's header first and checks format, size and pixel count before
any pixel buffer is allocated, so a decompression bomb is refused at the cost of a header.
Images become ``H x W x 3`` uint8 RGB: grayscale is replicated to three channels, alpha is
dropped, and 16-bit samples keep their high byte (as Pillow does for 16-bit RGB files).
"""

from __future__ import annotations

import base64
import io
import json
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

from service.errors import (
    BadImageError,
    ImageSizeMismatchError,
    ImageTooSmallError,
    PayloadTooLargeError,
    UnsupportedFormatError,
)
from service.shapes import MIN_SIDE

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


# ----------------------------------------------------------------------------- encoders


def encode_npz(arrays: Mapping[str, np.ndarray]) -> bytes:
    """Uncompressed ``.npz`` of the arrays (lossless, ``np.load`` reads it)."""
    buffer = io.BytesIO()
    np.savez(buffer, **dict(arrays))  # type: ignore[arg-type]
    return buffer.getvalue()


def array_to_json(array: np.ndarray) -> dict[str, Any]:
    """``{"shape", "dtype", "data"}`` with the little-endian bytes in base64."""
    little = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return {
        "shape": list(array.shape),
        "dtype": array.dtype.name,
        "data": base64.b64encode(little.tobytes()).decode("ascii"),
    }


def array_from_json(obj: Mapping[str, Any]) -> np.ndarray:
    """Inverse of :func:`array_to_json`."""
    dtype = np.dtype(obj["dtype"]).newbyteorder("<")
    return np.frombuffer(base64.b64decode(obj["data"]), dtype=dtype).reshape(obj["shape"])


def encode_json(metadata: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> bytes:
    body: dict[str, Any] = dict(metadata)
    for key, value in arrays.items():
        body[key] = array_to_json(value)
    return json.dumps(body, separators=(",", ":")).encode()


def kitti_png_values(disparity: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    """uint16 ``round(d * 256)``; 0 (invalid) where ``d <= 0`` or ``valid`` is false."""
    finite = np.nan_to_num(disparity, nan=0.0, posinf=65535.0 / 256.0, neginf=0.0)
    scaled = np.rint(np.clip(finite, 0.0, 65535.0 / 256.0) * 256.0).astype(np.uint16)
    scaled[~(disparity > 0)] = 0  # also catches NaN
    if valid is not None:
        scaled[~valid] = 0
    return scaled


def encode_png16(values: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(values, dtype=np.uint16)).save(buffer, format="PNG")
    return buffer.getvalue()


def _turbo(x: np.ndarray) -> np.ndarray:
    """Google's Turbo colour map (polynomial fit), ``x`` in [0, 1] -> uint8 RGB."""
    x = np.clip(x, 0.0, 1.0)[..., None]
    r = np.array([0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943])
    g = np.array([0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604])
    b = np.array([0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973])
    powers = np.concatenate([x**k for k in range(6)], axis=-1)
    rgb = np.stack([powers @ r, powers @ g, powers @ b], axis=-1)
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _colour_range(values: np.ndarray) -> float:
    """Top of the colour scale: the 99th percentile of the finite values (a few outliers do not
    wash out the map), at least 1e-6."""
    finite = values[np.isfinite(values)]
    return max(float(np.percentile(finite, 99)) if finite.size else 1.0, 1e-6)


def _normalise(values: np.ndarray, top: float) -> np.ndarray:
    return np.nan_to_num(values / top, nan=0.0, posinf=1.0, neginf=0.0)


def _font(size: int) -> Any:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)  # a scalable font where Pillow has FreeType
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def _ticks(top: float) -> list[float]:
    """About five round values from 0 to ``top`` (1, 2 or 5 times a power of ten apart)."""
    raw = top / 4.0
    mag = 10.0 ** np.floor(np.log10(raw)) if raw > 0 else 1.0
    step = next(m * mag for m in (1.0, 2.0, 5.0, 10.0) if m * mag >= raw)
    return [k * step for k in range(int(top / step + 1e-9) + 1)]


def _footer(width: int, height: int, title: str, top: float | None, font: Any) -> np.ndarray:
    """A white strip with ``title`` and, when ``top`` is given, a Turbo colour bar from 0 to
    ``top`` px with its tick values."""
    from PIL import ImageDraw

    strip = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(strip)
    pad = max(2, width // 60)
    line = height // 3
    while title and draw.textlength(title, font=font) > width - pad:  # narrow panels: cut the title
        title = title[:-1]
    draw.text((pad, 1), title, fill=(0, 0, 0), font=font)
    if top is not None:
        bar_w = width - 2 * pad
        ramp = _turbo(np.linspace(0.0, 1.0, bar_w))[None].repeat(max(2, line - 2), axis=0)
        strip.paste(Image.fromarray(ramp), (pad, line))
        # as many round ticks as fit: labels about 4 characters wide, at least one gap apart
        ticks = _ticks(top)
        if len(ticks) * 5 * font.size * 0.6 > bar_w:
            ticks = [0.0, float(f"{top:.2g}")]
        for value in ticks:
            x = pad + round(min(value / top, 1.0) * (bar_w - 1))
            draw.line([(x, line + ramp.shape[0]), (x, line + ramp.shape[0] + 2)], fill=(0, 0, 0))
            label = f"{value:g}"
            tw = draw.textlength(label, font=font)
            draw.text((min(max(0, x - tw / 2), width - tw), 2 * line + 2), label, fill=(0, 0, 0), font=font)
    return np.asarray(strip)


def encode_preview(
    left: np.ndarray, disparity: np.ndarray, uncertainty: np.ndarray, weights_id: str | None = None
) -> bytes:
    """A PNG for people: the left image, the disparity and the uncertainty side by side (Turbo).

    Under each map a colour bar reads the colours in pixels (0 to the map's 99th percentile, above
    it saturated); under the left image, the weights id the maps came from.
    """
    w = disparity.shape[1]
    d_top, u_top = _colour_range(disparity), _colour_range(uncertainty)
    size = int(np.clip(w // 22, 8, 18))
    font = _font(size)
    foot_h = 3 * size + 12
    panels = [left, _turbo(_normalise(disparity, d_top)), _turbo(_normalise(uncertainty, u_top))]
    footers = [
        _footer(w, foot_h, f"weights {weights_id}" if weights_id else "left", None, font),
        _footer(w, foot_h, "disparity (px)", d_top, font),
        _footer(w, foot_h, "uncertainty (px)", u_top, font),
    ]
    image = np.concatenate([np.concatenate(panels, axis=1), np.concatenate(footers, axis=1)], axis=0)
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG", compress_level=1)
    return buffer.getvalue()
