"""Organised point clouds from a depth map and the left image, packed for ``sensor_msgs/PointCloud2``.

sensor_msgs_py is not on PyPI, so the packing is numpy: one point per pixel (``height`` rows of
``width`` points, image order), four float32 fields ``x, y, z, rgb`` (16 bytes a point), ``rgb``
being the PCL convention (``0x00RRGGBB`` as uint32 bits in a float32 field, what RViz's RGB8
colour transformer reads). Coordinates in metres in the left camera's optical frame (REP 103:
x right, y down, z forward): ``X = (u - cx)·Z / fx``, ``Y = (v - cy)·Z / fy``. Invalid points
are NaN in x, y and z (their colour stays), so the cloud is never dense.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from service.ros2.camera import StereoCamera

#: (name, byte offset) of the float32 fields of each point.
FIELDS: tuple[tuple[str, int], ...] = (("x", 0), ("y", 4), ("z", 8), ("rgb", 12))
POINT_STEP = 16


@lru_cache(maxsize=2)
def _rays(camera: StereoCamera, height: int, width: int) -> np.ndarray:
    """complex64 (H, W): ``(u - cx) / fx + i·(v - cy) / fy`` of each pixel.

    ``Z · ray`` is then ``x + i·y``, which a complex64 view of the points writes in one pass
    (a third less time than two strided float passes; float32 products, the same bits, since
    the imaginary part of ``Z`` is 0). Cached per camera and size (2.4 MB at 640x480): a rig
    keeps its calibration, so each frame only multiplies."""
    u = ((np.arange(width, dtype=np.float64) - camera.cx) / camera.fx).astype(np.float32)
    v = ((np.arange(height, dtype=np.float64) - camera.cy) / camera.fy).astype(np.float32)
    rays = np.empty((height, width), dtype=np.complex64)
    rays.real, rays.imag = u[None, :], v[:, None]
    return rays


def pack_rgb(image: np.ndarray) -> np.ndarray:
    """float32 (H, W) whose bits are ``0x00RRGGBB`` of a uint8 (H, W, 3) RGB or (H, W) gray image."""
    if image.ndim == 2:
        gray = image.astype(np.uint32)
        packed = (gray << 16) | (gray << 8) | gray
    else:
        rgb = image[:, :, :3].astype(np.uint32)
        packed = (rgb[:, :, 0] << 16) | (rgb[:, :, 1] << 8) | rgb[:, :, 2]
    return packed.view(np.float32)


def organised_points(
    depth: np.ndarray, camera: StereoCamera, image: np.ndarray | None, out: np.ndarray | None = None
) -> np.ndarray:
    """float32 (H, W, 4) points ``x, y, z, rgb`` (m, m, m, packed colour) of a depth map.

    ``depth``: float32 (H, W) metres, NaN where invalid (NaN propagates to x and y).
    ``image``: the left image, uint8 (H, W, 3) or (H, W), for the colours; None: black.
    ``out``: a C-contiguous float32 (H, W, 4) array to write into (the message buffer), else a new one.
    """
    height, width = depth.shape
    points = np.empty((height, width, 4), dtype=np.float32) if out is None else out
    if not points.flags.c_contiguous or points.shape != (height, width, 4):
        raise ValueError(f"points must be a C-contiguous ({height}, {width}, 4) array, got {points.shape}")
    np.multiply(depth, _rays(camera, height, width), out=points.view(np.complex64)[:, :, 0])  # x + i·y
    points[:, :, 2] = depth
    _write_colours(points, image)
    return points


def _write_colours(points: np.ndarray, image: np.ndarray | None) -> None:
    """The ``rgb`` field of each point: the bits of :func:`pack_rgb` in one pass, no temporaries.

    Read as a big-endian uint32, the 4 bytes from a pixel's red are ``R G B R'`` (the next
    pixel's red): shifted right by 8 they are ``0x00RRGGBB``. A view with a 3-byte stride reads
    them for every pixel but the last (whose 4th byte lies past the image), done by hand."""
    height, width = points.shape[:2]
    n = height * width
    bits = points.view(np.uint32).reshape(n, 4)[:, 3]
    if image is None or n == 0:
        bits[:] = 0
        return
    if image.ndim == 2:
        np.multiply(image.reshape(n), np.uint32(0x010101), out=bits)
        return
    flat = np.ascontiguousarray(image[:, :, :3]).reshape(3 * n)
    shifted = np.ndarray((n - 1,), dtype=">u4", buffer=flat, strides=(3,))
    np.right_shift(shifted, 8, out=bits[: n - 1])
    red, green, blue = (int(x) for x in flat[-3:])
    bits[n - 1] = (red << 16) | (green << 8) | blue


def unpack_points(data: bytes | memoryview, height: int, width: int) -> dict[str, np.ndarray]:
    """The fields of a cloud packed like :func:`organised_points` (for tests and tools):
    ``x, y, z`` float32 (H, W) and ``r, g, b`` uint8 (H, W)."""
    points = np.frombuffer(data, dtype="<f4").reshape(height, width, 4)
    bits = points[:, :, 3].copy().view(np.uint32)
    return {
        "x": points[:, :, 0],
        "y": points[:, :, 1],
        "z": points[:, :, 2],
        "r": ((bits >> 16) & 0xFF).astype(np.uint8),
        "g": ((bits >> 8) & 0xFF).astype(np.uint8),
        "b": (bits & 0xFF).astype(np.uint8),
    }
