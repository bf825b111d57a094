"""Readers and writers for the disparity and image formats of the stereo benchmarks.

Conventions used throughout ``model.data``:

* images are ``np.uint8`` arrays of shape (H, W, 3), RGB; grayscale files are replicated to 3
  channels (as the reference does by opening every image with PIL and converting to RGB);
* disparities are ``np.float32`` arrays of shape (H, W), in pixels of that array's resolution,
  with **0 marking an invalid pixel** (KITTI's convention, which the reference loaders also apply
  to Middlebury and ETH3D by setting inf to 0).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from PIL import Image

__all__ = [
    "read_disparity",
    "read_image",
    "read_kitti_disparity",
    "read_pfm",
    "sanitize_disparity",
    "write_kitti_disparity",
    "write_pfm",
]

_PFM_HEADER = re.compile(rb"^(\d+)\s+(\d+)\s*$")


def read_pfm(path: str | Path) -> np.ndarray:
    """Read a PFM file (Portable Float Map).

    The file stores rows bottom-to-top; the returned array is top-to-bottom (flipped on read).
    The sign of the scale line gives the byte order: negative is little-endian.

    Args:
        path: file to read.

    Returns:
        float32 array, (H, W) for a "Pf" file or (H, W, 3) for a "PF" file. Values as stored
        (inf and nan are kept; use :func:`sanitize_disparity` to turn them into 0 = invalid).

    Raises:
        ValueError: the file is not a PFM file or is truncated.
    """
    with open(path, "rb") as f:
        kind = f.readline().rstrip()
        if kind == b"PF":
            channels = 3
        elif kind == b"Pf":
            channels = 1
        else:
            raise ValueError(f"{path}: not a PFM file (header {kind[:16]!r})")
        line = f.readline()
        while line.startswith(b"#"):  # comments are not in the spec, but tolerate them
            line = f.readline()
        match = _PFM_HEADER.match(line.strip())
        if match is None:
            raise ValueError(f"{path}: malformed PFM size line {line[:32]!r}")
        width, height = int(match.group(1)), int(match.group(2))
        scale = float(f.readline().strip())
        endian = "<" if scale < 0 else ">"
        count = width * height * channels
        data = np.frombuffer(f.read(count * 4), dtype=f"{endian}f4")
    if data.size != count:
        raise ValueError(f"{path}: PFM truncated: {data.size} of {count} values")
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(np.flipud(data.reshape(shape))).astype(np.float32, copy=False)


def write_pfm(path: str | Path, array: np.ndarray, little_endian: bool = True) -> None:
    """Write a float array as PFM, bottom row first as the format requires.

    Args:
        path: file to write.
        array: (H, W) or (H, W, 3) array, converted to float32.
        little_endian: byte order; written as the sign of the scale (-1.0 little, 1.0 big).
    """
    arr = np.asarray(array, dtype=np.float32)
    if arr.ndim == 2:
        kind = b"Pf"
    elif arr.ndim == 3 and arr.shape[2] == 3:
        kind = b"PF"
    else:
        raise ValueError(f"PFM needs an (H, W) or (H, W, 3) array, got shape {arr.shape}")
    height, width = arr.shape[:2]
    dtype = "<f4" if little_endian else ">f4"
    scale = -1.0 if little_endian else 1.0
    with open(path, "wb") as f:
        f.write(kind + b"\n")
        f.write(f"{width} {height}\n".encode())
        f.write(f"{scale}\n".encode())
        f.write(np.ascontiguousarray(np.flipud(arr)).astype(dtype).tobytes())


def read_kitti_disparity(path: str | Path) -> np.ndarray:
    """Read a KITTI disparity PNG: uint16, disparity = value / 256, value 0 = invalid.

    Returns:
        float32 (H, W) disparity in pixels, 0 where invalid.
    """
    with Image.open(path) as img:
        raw = np.asarray(img)
    if raw.dtype not in (np.uint16, np.int32, np.uint8) or raw.ndim != 2:
        raise ValueError(f"{path}: expected a 16-bit single-channel PNG, got {raw.dtype} {raw.shape}")
    return (raw.astype(np.float32) / 256.0).astype(np.float32)


def write_kitti_disparity(path: str | Path, disparity: np.ndarray) -> None:
    """Write a disparity as a KITTI uint16 PNG (round(d * 256), invalid and negative as 0).

    Args:
        path: output file (.png).
        disparity: (H, W) float disparity in pixels; non-finite or <= 0 is written as 0 (invalid).
            Values are clipped to the format's maximum of 65535 / 256 ≈ 256 px.
    """
    d = np.asarray(disparity, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"disparity must be (H, W), got shape {d.shape}")
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0)
    raw = np.clip(np.round(d * 256.0), 0, 65535).astype(np.uint16)
    Image.fromarray(raw).save(path)


def sanitize_disparity(disparity: np.ndarray) -> np.ndarray:
    """Return a float32 copy with non-finite and negative values set to 0 (invalid)."""
    d = np.asarray(disparity, dtype=np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, np.float32(0.0)).astype(np.float32)


def read_disparity(path: str | Path) -> np.ndarray:
    """Read a ground-truth disparity by extension: ``.pfm`` or a KITTI ``.png``.

    Returns:
        float32 (H, W) disparity in pixels, 0 where invalid (inf, nan, negative, or PNG 0).
    """
    suffix = Path(path).suffix.lower()
    if suffix == ".pfm":
        d = read_pfm(path)
        if d.ndim == 3:
            d = d[..., 0]
        return sanitize_disparity(d)
    if suffix == ".png":
        return read_kitti_disparity(path)
    if suffix == ".npy":
        return sanitize_disparity(np.load(path))
    raise ValueError(f"{path}: unknown disparity format {suffix!r} (expected .pfm, .png or .npy)")


def read_image(path: str | Path) -> np.ndarray:
    """Read an image as uint8 RGB (H, W, 3); grayscale and palette images become 3 equal channels."""
    with Image.open(path) as img:
        rgb = img.convert("RGB")
        return np.asarray(rgb, dtype=np.uint8).copy()
