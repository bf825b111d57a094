"""The files both sides write for a result (CPU-bound: run these in a thread pool on a server).

* :func:`encode_npz` - uncompressed ``.npz`` of the maps (lossless, ``np.load`` reads it);
* :func:`encode_json` / :func:`array_to_json` / :func:`array_from_json` - arrays as
  ``{"shape", "dtype", "data"}`` with little-endian bytes in base64 (the HTTP API's ``json``);
* :func:`kitti_png_values` + :func:`encode_png16` - the KITTI convention, uint16 round(d·256),
  0 = invalid;
* :func:`encode_preview` - the left image, the disparity and the uncertainty side by side
  (Turbo), for people.

The server's HTTP responses and the client's output files are made by these same functions.
"""

from __future__ import annotations

import base64
import io
import json
from collections.abc import Mapping
from typing import Any

import numpy as np
from PIL import Image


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
