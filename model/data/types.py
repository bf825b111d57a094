"""The sample type shared by readers, the synthetic generator and augmentations."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["StereoSample"]


@dataclass
class StereoSample:
    """One rectified stereo pair.

    Attributes:
        left, right: uint8 (H, W, 3) RGB.
        disparity: float32 (H, W) left-view disparity in pixels, 0 = invalid; None when the set has no GT.
        name: identifier used in per-image results (e.g. a relative path or "synthetic/000012").
    """

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray | None
    name: str

    def __post_init__(self) -> None:
        if self.left.dtype != np.uint8 or self.right.dtype != np.uint8:
            raise ValueError(f"{self.name}: images must be uint8, got {self.left.dtype}/{self.right.dtype}")
        if self.left.ndim != 3 or self.left.shape[2] != 3 or self.left.shape != self.right.shape:
            raise ValueError(f"{self.name}: need equal (H, W, 3) images, got {self.left.shape}, {self.right.shape}")
        if self.disparity is not None and self.disparity.shape != self.left.shape[:2]:
            raise ValueError(
                f"{self.name}: disparity shape {self.disparity.shape} != image shape {self.left.shape[:2]}"
            )

    @property
    def valid(self) -> np.ndarray:
        """bool (H, W): pixels with a usable ground truth (finite and > 0)."""
        if self.disparity is None:
            return np.zeros(self.left.shape[:2], dtype=bool)
        d = self.disparity
        return np.isfinite(d) & (d > 0)
