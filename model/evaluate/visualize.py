"""Colour maps of evaluation results: the KITTI devkit's error colours, a disparity colouring, and
the panel of both under the left image that ``python -m model.evaluate --out`` writes per pair."""

from __future__ import annotations

import cv2
import numpy as np

from model.metrics import valid_pixels

__all__ = ["disparity_colors", "error_colors", "error_panel"]

# KITTI devkit error colours: bins of min(e / 3 px, 20 e / d) (log scale), RGB
_KITTI_ERROR_BINS = [
    (0.0, 0.0625, (49, 54, 149)),
    (0.0625, 0.125, (69, 117, 180)),
    (0.125, 0.25, (116, 173, 209)),
    (0.25, 0.5, (171, 217, 233)),
    (0.5, 1.0, (224, 243, 248)),
    (1.0, 2.0, (254, 224, 144)),
    (2.0, 4.0, (253, 174, 97)),
    (4.0, 8.0, (244, 109, 67)),
    (8.0, 16.0, (215, 48, 39)),
    (16.0, np.inf, (165, 0, 38)),
]


def error_colors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """uint8 (H, W, 3) RGB error map in the KITTI devkit's colours; invalid GT is black.

    Blue is an error well below 3 px / 5 %, red well above (the D1 outlier threshold is the boundary
    between the 5th and 6th colour).
    """
    valid = valid_pixels(gt)
    e = np.abs(pred - gt)
    with np.errstate(divide="ignore", invalid="ignore"):
        score = np.minimum(e / 3.0, 20.0 * e / np.where(valid, gt, 1.0))
    out = np.zeros((*gt.shape, 3), np.uint8)
    for lo, hi, rgb in _KITTI_ERROR_BINS:
        out[valid & (score >= lo) & (score < hi)] = rgb
    return out


def disparity_colors(disp: np.ndarray, max_disparity: float) -> np.ndarray:
    """uint8 (H, W, 3) RGB colouring of a disparity map (near = bright), 0..max_disparity."""
    x = np.clip(np.nan_to_num(disp) / max(max_disparity, 1e-6), 0.0, 1.0)
    bgr = cv2.applyColorMap(np.round(x * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    return np.ascontiguousarray(bgr[..., ::-1])


def error_panel(left: np.ndarray, pred: np.ndarray, gt: np.ndarray, max_disparity: float) -> np.ndarray:
    """uint8 (3·H, W, 3) RGB: the left image, the disparity colours and the error colours, stacked."""
    return np.concatenate([left, disparity_colors(pred, max_disparity), error_colors(pred, gt)], axis=0)
