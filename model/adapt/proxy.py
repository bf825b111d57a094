"""Sparse proxy labels from OpenCV's StereoSGBM (Tonioni et al., ICCV 2017), and the confident
SGBM pixels that the label-free held-out score compares with (:mod:`model.adapt.scoring`).

A classical matcher is wrong in textureless areas and at occlusions but, where it is sure, it is
right far more often than a network is on images it was not trained for. :class:`ProxyLabeler`
keeps an SGBM disparity only where both of these hold:

* SGBM's own confidence test passes: its uniqueness ratio (the best matching cost beats every
  other disparity's by ``uniqueness_ratio`` %), stricter than OpenCV's sample's 10 %;
* its left-right check agrees: the right view's disparity (SGBM on the mirrored pair) at the
  matched column is within ``lr_max_px`` of the left view's, which removes occluded pixels, whose
  match is a different surface.

OpenCV leaves the leftmost ``numDisparities`` columns unmatched; they get no label.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.evaluate.baselines import SGBMMatcher

__all__ = ["ProxyLabeler", "left_right_agreement"]


def left_right_agreement(left_disp: np.ndarray, right_disp: np.ndarray, max_px: float) -> np.ndarray:
    """bool (H, W): left pixels whose match's right-view disparity is within ``max_px`` of their own.

    Args:
        left_disp: float32 (H, W) left-view disparity, px, > 0 where known.
        right_disp: float32 (H, W) right-view disparity (right pixel x matches left x + d), > 0 where known.
        max_px: the largest disagreement kept.
    """
    h, w = left_disp.shape
    cols = np.arange(w)[None, :] - np.rint(left_disp).astype(np.int64)  # matched right column
    inside = (cols >= 0) & (left_disp > 0)
    rows = np.arange(h)[:, None].repeat(w, 1)
    other = right_disp[rows, np.clip(cols, 0, w - 1)]
    return inside & (other > 0) & (np.abs(left_disp - other) <= max_px)


@dataclass(frozen=True)
class ProxyLabeler:
    """SGBM disparities where SGBM is confident and consistent; 0 elsewhere.

    Attributes:
        max_disparity: SGBM's search range, px (rounded up to a multiple of 16).
        block_size: its matching window (odd).
        uniqueness_ratio: its confidence test, % (see the module docstring).
        lr_max_px: the left-right check's tolerance, px.
    """

    max_disparity: int = 96
    block_size: int = 5
    uniqueness_ratio: int = 15
    lr_max_px: float = 1.0

    def __post_init__(self) -> None:
        if self.max_disparity < 16 or self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(
                f"need max_disparity >= 16 and an odd block_size, got {self.max_disparity}, {self.block_size}"
            )
        if not 0 <= self.uniqueness_ratio <= 100 or self.lr_max_px < 0:
            raise ValueError(f"uniqueness_ratio must be in [0, 100] and lr_max_px >= 0, got {self}")

    def __call__(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """left, right: uint8 (H, W, 3) RGB → float32 (H, W) proxy disparity, px; 0 = no label."""
        sgbm = SGBMMatcher(
            max_disparity=self.max_disparity,
            block_size=self.block_size,
            fill=False,
            uniqueness_ratio=self.uniqueness_ratio,
        )
        d_left, _ = sgbm(left, right)
        # the right view's disparity: SGBM on the mirrored pair (mirrored right as its left view)
        mirrored, _ = sgbm(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]))
        d_right = np.ascontiguousarray(mirrored[:, ::-1])
        keep = left_right_agreement(d_left, d_right, self.lr_max_px)
        return np.where(keep, d_left, 0.0).astype(np.float32)
