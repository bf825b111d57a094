"""The rectified stereo camera of a pair, from its two ``sensor_msgs/CameraInfo`` messages.

image_pipeline's conventions (``image_geometry.StereoCameraModel``): the left camera is the
reference; its rectified projection ``P_left = [fx 0 cx 0; 0 fy cy 0; 0 0 1 0]`` and the right's
``P_right = [fx' 0 cx' -fx'·T; 0 fy cy 0; 0 0 1 0]``, so the baseline is
``T = -P_right[0,3] / P_right[0,0]`` (metres) and the focal length ``f = P_left[0,0]`` (px).

**The one rule** (the robot's node and the bag reader both use it, so a recording gives the same
camera live and offline): the camera comes from the rectified projections ``P`` and nothing else.

* A missing, non-finite or zero ``P`` is an error. There is no fallback to ``K``: ``K`` is the
  *unrectified* camera, and a focal length or principal point from it is wrong for rectified
  images by as much as the rectification changed them (stereo_image_proc does not fall back
  either).
* ``P_right[0,3] = 0`` (no baseline: often the left camera's info published twice, or an
  unrectified one) and a negative baseline (left and right swapped) are errors: a depth from them
  would be infinite or behind the camera.
* The two infos must be for one image size, and the images must be that size
  (:meth:`StereoCamera.check_size`).

Errors are :class:`CameraInfoError` (a ValueError) with the reason, for logs and diagnostics.
Everything is duck-typed on the messages' fields (``.p``, ``.width``, ``.height``), so rclpy's
messages, rosbags' and plain namespaces all work; numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


class CameraInfoError(ValueError):
    """The camera_info of a pair cannot give f and T; ``reason`` says why. ``kind``: the same
    reason without what changes from frame to frame (stamps), for logging each kind once."""

    def __init__(self, reason: str, kind: str | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.kind = reason if kind is None else kind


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
    """The :class:`StereoCamera` of a pair's two CameraInfo messages, or :class:`CameraInfoError`
    (the module's rule). None for a side: that side has no camera_info."""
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
