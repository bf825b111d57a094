"""Disparity, validity and depth of the node's outputs, from the pair's camera.

The camera itself (f, T, ``cx_l - cx_r`` from the two CameraInfo messages, and the one rule for
what makes it unusable) is :mod:`cfnet_recordings.camera`, shared with the bag reader.

``stereo_msgs/DisparityImage`` stores disparities "pre-adjusted for any x-offset between the
principal points": ``d = x_l - x_r - (cx_l - cx_r)``, so that ``Z = f·T / d`` holds for every
pixel. The network answers ``x_l - x_r``; :attr:`StereoCamera.doffs` (``cx_l - cx_r``, px, 0
for the usual rig, Middlebury's ``-doffs``) is what the node subtracts. numpy only: it runs without ROS.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cfnet_recordings.camera import StereoCamera
from service.client.disparity_image import adjusted_disparity as shifted_disparity
from service.client.disparity_image import disparity_range as shared_range
from service.client.disparity_image import measured


def adjusted_disparity(disparity: np.ndarray, camera: StereoCamera | None, out: np.ndarray | None = None) -> np.ndarray:
    """float32 (H, W) disparity of DisparityImage: the network's minus ``cx_l - cx_r`` (px).

    Unknown camera: the network's map as it is (the same array when it needs no change).
    ``out``: a float32 (H, W) array to write it into (the message buffer), returned. The
    convention is the client's (:mod:`service.client.disparity_image`), which its bags follow."""
    return shifted_disparity(disparity, 0.0 if camera is None else camera.doffs, out)


@dataclass(frozen=True)
class Validity:
    """Where each output holds a measurement (bool (H, W)): ``depth`` for depth,
    depth_uncertainty and points2 (None without a camera: no depth is made), ``disparity`` for
    the DisparityImage (the same mask when ``mask_disparity`` is set or no limit is)."""

    disparity: np.ndarray
    depth: np.ndarray | None


def validity(
    disparity: np.ndarray,
    adjusted: np.ndarray,
    uncertainty: np.ndarray,
    camera: StereoCamera | None,
    max_uncertainty: float | None,
    mask_disparity: bool,
) -> Validity:
    """The one rule for every output's invalid pixels.

    A pixel is a measurement by :func:`service.client.disparity_image.measured` (disparities
    > 0, a finite depth with a camera), the rule the client's output bags follow too. Depth and
    points also need the uncertainty (px) at most ``max_uncertainty`` when one is set; the
    DisparityImage does with ``mask_disparity``."""
    positive = measured(disparity, adjusted, None if camera is None else camera.focal_baseline)
    if max_uncertainty is None:
        return Validity(positive, positive if camera is not None else None)
    certain = positive & (uncertainty <= np.float32(max_uncertainty))
    return Validity(certain if mask_disparity else positive, certain if camera is not None else None)


def depth_map(
    adjusted: np.ndarray, camera: StereoCamera, valid: np.ndarray, out: np.ndarray | None = None
) -> np.ndarray:
    """float32 (H, W) depth in metres, ``Z = f·T / d`` (REP 118); NaN where not ``valid``
    (:func:`validity`'s ``depth``, which leaves out disparities whose depth would overflow).

    ``np.float32(f·T) / d`` in float32: the same operation as the service's own depth map, so
    the two agree bit for bit where the principal points coincide.
    ``out``: a float32 (H, W) array to write into (the message buffer), else a new one."""
    depth = np.empty(adjusted.shape, dtype=np.float32) if out is None else out
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        np.divide(np.float32(camera.focal_baseline), adjusted, out=depth)  # the whole map: SIMD, no mask
    set_nan(depth, ~valid)
    return depth


def depth_uncertainty(
    depth: np.ndarray, uncertainty: np.ndarray, camera: StereoCamera, out: np.ndarray | None = None
) -> np.ndarray:
    """float32 (H, W) standard deviation of the depth, metres: ``σ_Z = Z²·σ_d / (f·T)``.

    From ``Z = f·T / d``: ``|dZ/dd| = f·T / d² = Z² / (f·T)``, so a disparity uncertain by
    ``σ_d`` px (the network's ``uncertainty``) gives ``σ_Z`` to first order. NaN where the depth
    is NaN; +Inf where ``Z²·σ_d`` overflows float32 (a point so far that its depth says nothing).
    ``out``: a float32 (H, W) array to write into (the message buffer), else a new one."""
    sigma = np.empty(depth.shape, dtype=np.float32) if out is None else out
    # (Z / f·T)·σ_d·Z: every partial product is at most the result (Z >= 1 where it could
    # overflow), so it is +Inf only where σ_Z itself exceeds float32
    with np.errstate(over="ignore", invalid="ignore"):
        np.divide(depth, np.float32(camera.focal_baseline), out=sigma)
        np.multiply(sigma, uncertainty, out=sigma)
        np.multiply(sigma, depth, out=sigma)
    return sigma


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
    range ``[0, max_disparity]`` shifted like its disparities, and the step consumers may count
    levels by (:func:`service.client.disparity_image.disparity_range`)."""
    return shared_range(max_disparity, 0.0 if camera is None else camera.doffs)
