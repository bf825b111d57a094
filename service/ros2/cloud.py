"""Organised point clouds from a depth map and the left image, packed for ``sensor_msgs/PointCloud2``.

sensor_msgs_py is not on PyPI, so the packing is numpy: one point per pixel (``height`` rows of
``width`` points, image order), four float32 fields ``x, y, z, rgb`` (16 bytes a point), ``rgb``
being the PCL convention (``0x00RRGGBB`` as uint32 bits in a float32 field, what RViz's RGB8
colour transformer reads). Coordinates in metres in the left camera's optical frame (REP 103:
x right, y down, z forward): ``X = (u - cx)·Z / fx``, ``Y = (v - cy)·Z / fy``. Invalid points
are NaN in x, y and z (their colour stays), so the cloud is never dense.
"""

from __future__ import annotations

import sys
from functools import lru_cache

import numpy as np

from service.ros2.camera import StereoCamera

#: (name, byte offset) of the float32 fields of each point.
FIELDS: tuple[tuple[str, int], ...] = (("x", 0), ("y", 4), ("z", 8), ("rgb", 12))
POINT_STEP = 16


@lru_cache(maxsize=8)
def _rays(camera: StereoCamera, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """float32 ``(u - cx) / fx`` of each column (W,) and ``(v - cy) / fy`` of each row (H, 1).

    Cached per camera and size: a rig keeps its calibration, so each frame only multiplies."""
    u = (np.arange(width, dtype=np.float64) - camera.cx) / camera.fx
    v = (np.arange(height, dtype=np.float64) - camera.cy) / camera.fy
    return u.astype(np.float32), v.astype(np.float32)[:, None]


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
    ``out``: a float32 (H, W, 4) array to write into (the message buffer), else a new one.
    """
    height, width = depth.shape
    u, v = _rays(camera, height, width)
    points = np.empty((height, width, 4), dtype=np.float32) if out is None else out
    np.multiply(depth, u, out=points[:, :, 0])
    np.multiply(depth, v, out=points[:, :, 1])
    points[:, :, 2] = depth
    _write_colours(points, image)
    return points


def _write_colours(points: np.ndarray, image: np.ndarray | None) -> None:
    """The ``rgb`` field of each point, written byte by byte into the points' memory: the same
    bits as :func:`pack_rgb` (``0x00RRGGBB`` in the host's order), without uint32 temporaries
    (a third of the time at 640x480)."""
    height, width = points.shape[:2]
    field = points.view(np.uint8).reshape(height, width, 16)[:, :, 12:16]
    red, green, blue, pad = (2, 1, 0, 3) if sys.byteorder == "little" else (1, 2, 3, 0)
    field[:, :, pad] = 0
    if image is None:
        field[:, :, :] = 0
    elif image.ndim == 2:
        for i in (red, green, blue):
            field[:, :, i] = image
    else:
        field[:, :, red], field[:, :, green], field[:, :, blue] = image[:, :, 0], image[:, :, 1], image[:, :, 2]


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
