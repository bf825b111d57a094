"""The rectified stereo camera of a pair, from its two ``sensor_msgs/CameraInfo`` messages.

image_pipeline's conventions (``image_geometry.StereoCameraModel``): the left camera is the
reference; its rectified projection ``P_left = [fx 0 cx 0; 0 fy cy 0; 0 0 1 0]`` and the right's
``P_right = [fx' 0 cx' -fx'·T; 0 fy cy 0; 0 0 1 0]``, so the baseline is
``T = -P_right[0,3] / P_right[0,0]`` (metres) and the focal length ``f = P_left[0,0]`` (px).

``stereo_msgs/DisparityImage`` stores disparities "pre-adjusted for any x-offset between the
principal points": ``d = x_l - x_r - (cx_l - cx_r)``, so that ``Z = f·T / d`` holds for every
pixel. The network answers ``x_l - x_r``; :attr:`StereoCamera.doffs` (``cx_l - cx_r``, px, 0
for the usual rig, Middlebury's ``-doffs``) is what the node subtracts. Everything here is numpy
on duck-typed messages (``.p``, ``.width``, ``.height``), so it runs without ROS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.client.disparity_image import adjusted_disparity as shifted_disparity
from service.client.disparity_image import disparity_range as shared_range


class CameraInfoError(ValueError):
    """The camera_info of a pair cannot give f and T; ``reason`` says why, for logs and diagnostics."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class StereoCamera:
    """The rectified pair's geometry: focal lengths and principal points in px, baseline in m.

    ``width``/``height``: the image size the calibration is for (0: the camera_info did not say).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    cx_right: float
    baseline_m: float
    width: int = 0
    height: int = 0

    @property
    def doffs(self) -> float:
        """``cx_left - cx_right`` (px): subtracted from the network's disparity for DisparityImage."""
        return self.cx - self.cx_right

    @property
    def focal_baseline(self) -> float:
        """``f·T`` (px·m): depth = f·T / d for the adjusted disparity d."""
        return self.fx * self.baseline_m

    def check_size(self, height: int, width: int) -> None:
        """Raise :class:`CameraInfoError` when the calibration is for another image size."""
        if self.width and self.height and (self.width, self.height) != (width, height):
            raise CameraInfoError(
                f"camera_info is for {self.width}x{self.height} images but the images are {width}x{height}"
            )


def projection(info: Any, side: str) -> np.ndarray:
    """float64 (3, 4) ``P`` of a CameraInfo; :class:`CameraInfoError` when it is missing or unusable."""
    p = np.asarray(getattr(info, "p", ()), dtype=np.float64).reshape(-1)
    if p.size != 12:
        raise CameraInfoError(f"{side} camera_info has no 3x4 projection P ({p.size} values)")
    if not np.isfinite(p).all():
        raise CameraInfoError(f"{side} camera_info P has non-finite values")
    P = p.reshape(3, 4)
    if P[0, 0] <= 0 or P[1, 1] <= 0:
        raise CameraInfoError(
            f"{side} camera_info P has no focal length (P[0,0] = {P[0, 0]:g}, P[1,1] = {P[1, 1]:g}): "
            "is the camera calibrated and its images rectified?"
        )
    return P


def stereo_camera(left_info: Any, right_info: Any) -> StereoCamera:
    """The :class:`StereoCamera` of a pair's two CameraInfo messages, or :class:`CameraInfoError`."""
    if left_info is None or right_info is None:
        missing = " and ".join(s for s, i in (("left", left_info), ("right", right_info)) if i is None)
        raise CameraInfoError(f"no {missing} camera_info received")
    left = projection(left_info, "left")
    right = projection(right_info, "right")
    if right[0, 3] == 0:
        raise CameraInfoError(
            "right camera_info P[0,3] is 0: no baseline (is it the left camera's info, or an unrectified one?)"
        )
    baseline = -right[0, 3] / right[0, 0]
    if baseline < 0:
        raise CameraInfoError(
            f"right camera_info P[0,3] = {right[0, 3]:g} gives a negative baseline ({baseline:g} m): "
            "are left and right swapped?"
        )
    sizes = {(int(i.width), int(i.height)) for i in (left_info, right_info)} - {(0, 0)}
    if len(sizes) > 1:
        raise CameraInfoError(f"left and right camera_info are for different image sizes: {sorted(sizes)}")
    width, height = sizes.pop() if sizes else (0, 0)
    return StereoCamera(
        fx=float(left[0, 0]),
        fy=float(left[1, 1]),
        cx=float(left[0, 2]),
        cy=float(left[1, 2]),
        cx_right=float(right[0, 2]),
        baseline_m=float(baseline),
        width=width,
        height=height,
    )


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
