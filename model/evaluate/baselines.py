"""Classical baselines a trained CFNet is compared with: OpenCV's StereoSGBM, hole-filled the way the
KITTI devkit interpolates the background.

A baseline is a :data:`model.evaluate.loop.Method`: (left, right uint8 (H, W, 3) RGB) → (float32
(H, W) disparity px, uncertainty or None).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["SGBMMatcher", "fill_invalid_background"]


def fill_invalid_background(disp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid pixels along each row with the smaller of the nearest valid values on either side.

    This is the KITTI devkit's background interpolation (holes are usually occlusions, which belong
    to the farther surface). Rows without any valid pixel become 0. Returns float32 (H, W).
    """
    h, w = disp.shape
    cols = np.arange(w)[None, :].repeat(h, 0)
    left_idx = np.maximum.accumulate(np.where(valid, cols, -1), axis=1)
    right_idx = np.minimum.accumulate(np.where(valid, cols, w)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    left_val = np.where(left_idx >= 0, disp[rows, np.clip(left_idx, 0, w - 1)], np.inf)
    right_val = np.where(right_idx < w, disp[rows, np.clip(right_idx, 0, w - 1)], np.inf)
    fill = np.minimum(left_val, right_val)
    fill = np.where(np.isfinite(fill), fill, 0.0)
    return np.where(valid, disp, fill).astype(np.float32)


@dataclass(frozen=True)
class SGBMMatcher:
    """OpenCV StereoSGBM with settings that work across KITTI/Middlebury-like images.

    Attributes:
        max_disparity: search range, px; rounded up to a multiple of 16 for ``numDisparities``.
        block_size: matching window (odd). P1 = 8·3·b² and P2 = 32·3·b² follow OpenCV's sample.
        fill: fill invalid output pixels by background interpolation (benchmarks score dense maps).
        uniqueness_ratio: OpenCV's own confidence test, in %: a pixel is kept only when its best
            cost beats every other disparity's by this margin (10: OpenCV's sample; higher keeps
            fewer, surer pixels, as :mod:`model.adapt.proxy` wants).
    """

    max_disparity: int = 128
    block_size: int = 5
    fill: bool = True
    uniqueness_ratio: int = 10

    def __call__(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """left, right: uint8 (H, W, 3) RGB -> (float32 (H, W) disparity px, None)."""
        num = math.ceil(self.max_disparity / 16.0) * 16
        b = self.block_size
        sgbm = cv2.StereoSGBM.create(
            minDisparity=0,
            numDisparities=num,
            blockSize=b,
            P1=8 * 3 * b * b,
            P2=32 * 3 * b * b,
            disp12MaxDiff=1,
            preFilterCap=63,
            uniquenessRatio=self.uniqueness_ratio,
            speckleWindowSize=100,
            speckleRange=2,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        )
        raw = sgbm.compute(
            cv2.cvtColor(left, cv2.COLOR_RGB2BGR), cv2.cvtColor(right, cv2.COLOR_RGB2BGR)
        )  # int16, 16·disparity, < 0 invalid
        disp = raw.astype(np.float32) / 16.0
        valid = raw >= 0
        disp = fill_invalid_background(disp, valid) if self.fill else np.where(valid, disp, 0.0).astype(np.float32)
        return disp, None
