"""Disparity, validity and depth of the node's outputs, from the pair's camera.

The camera itself (f, T, ``cx_l - cx_r`` from the two CameraInfo messages, and the one rule for
what makes it unusable) is :mod:`cfnet_recordings.camera`, shared with the bag reader.

``stereo_msgs/DisparityImage`` stores disparities "pre-adjusted for any x-offset between the
principal points": ``d = x_l - x_r - (cx_l - cx_r)``, so that ``Z = f·T / d`` holds for every
pixel. The network answers ``x_l - x_r``; :attr:`StereoCamera.doffs` (``cx_l - cx_r``, px, 0
for the usual rig, Middlebury's ``-doffs``) is what the node subtracts. numpy only: it runs without ROS.
"""

from __future__ import annotations

import math

import numpy as np

from cfnet_recordings.camera import StereoCamera
from service.client.disparity_image import adjusted_disparity as shifted_disparity
from service.client.disparity_image import disparity_range as shared_range


def adjusted_disparity(disparity: np.ndarray, camera: StereoCamera | None, out: np.ndarray | None = None) -> np.ndarray:
    """float32 (H, W) disparity of DisparityImage: the network's minus ``cx_l - cx_r`` (px).

    Unknown camera: the network's map as it is (the same array when it needs no change).
    ``out``: a float32 (H, W) array to write it into (the message buffer), returned. The
    convention is the client's (:mod:`service.client.disparity_image`), which its bags follow."""
    return shifted_disparity(disparity, 0.0 if camera is None else camera.doffs, out)


def valid_mask(
    disparity: np.ndarray, adjusted: np.ndarray, uncertainty: np.ndarray, max_uncertainty: float | None
) -> np.ndarray:
    """bool (H, W): where depth and points are defined.

    The network's disparity (px) and the adjusted one must both be > 0 (a finite depth in front of
    the camera), and the uncertainty (px) at most ``max_uncertainty`` when one is set.
    NaN compares false, so non-finite values are invalid too."""
    valid = disparity > 0
    if adjusted is not disparity:
        valid &= adjusted > 0
    if max_uncertainty is not None:
        valid &= uncertainty <= np.float32(max_uncertainty)
    return valid


def depth_map(
    adjusted: np.ndarray, camera: StereoCamera, valid: np.ndarray, out: np.ndarray | None = None
) -> np.ndarray:
    """float32 (H, W) depth in metres, ``Z = f·T / d`` (REP 118); NaN where not ``valid``.

    ``np.float32(f·T) / d`` in float32: the same operation as the service's own depth map, so
    the two agree bit for bit where the principal points coincide. A disparity so close to 0
    that the depth overflows float32 (a network can answer 1e-45 px) is NaN too, not +Inf:
    it is no measurement, and the point cloud must not get infinite coordinates.
    ``out``: a float32 (H, W) array to write into (the message buffer), else a new one."""
    depth = np.empty(adjusted.shape, dtype=np.float32) if out is None else out
    focal_baseline = np.float32(camera.focal_baseline)
    # Below this disparity f·T/d overflows float32 (rounded up: every d above it stays finite).
    floor = np.nextafter(np.float32(focal_baseline / np.finfo(np.float32).max), np.float32(np.inf))
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        np.divide(focal_baseline, adjusted, out=depth)  # the whole map: SIMD, no mask
    set_nan(depth, ~(valid & (adjusted > floor)))
    return depth


#: The bits that make any float32 a quiet NaN when OR-ed into it.
_NAN_BITS = np.uint32(0x7FC00000)


def set_nan(values: np.ndarray, where: np.ndarray) -> None:
    """``values[where] = NaN`` for a float32 array, branch-free: OR-ing the NaN bits into the
    selected values is ~6x faster than a masked assignment when the mask is irregular (as a
    validity mask is), 0.2 ms instead of 1.4 ms at 640x480."""
    bits = values.view(np.uint32)
    np.bitwise_or(bits, np.multiply(where, _NAN_BITS, dtype=np.uint32), out=bits)


def disparity_range(max_disparity: float, camera: StereoCamera | None) -> tuple[float, float, float]:
    """``(min_disparity, max_disparity, delta_d)`` of DisparityImage, px: the network's search
    range ``[0, max_disparity]`` shifted like its disparities, and the float32 step over it
    (:func:`service.client.disparity_image.disparity_range`)."""
    return shared_range(max_disparity, 0.0 if camera is None else camera.doffs)


def nan_if_unknown(value: float | None) -> float:
    """A camera parameter for a message: NaN when unknown, never a 0 that reads as a value."""
    return math.nan if value is None else float(value)
