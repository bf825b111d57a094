"""Training augmentations of the reference (ARCHITECTURE.md §14.1), keeping the pair and GT consistent.

All functions take uint8 (H, W, 3) RGB images and a float32 (H, W) disparity (0 = invalid) and an
explicit ``numpy.random.Generator``, so a sample's augmentation is a pure function of its seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from model.data.types import StereoSample

__all__ = [
    "AugmentConfig",
    "Augmenter",
    "chromatic_jitter",
    "half_resolution",
    "random_crop",
    "right_occlusion",
]


def chromatic_jitter(
    image: np.ndarray,
    rng: np.random.Generator,
    brightness: tuple[float, float] = (0.5, 2.0),
    gamma: tuple[float, float] = (0.8, 1.2),
    contrast: tuple[float, float] = (0.8, 1.2),
) -> np.ndarray:
    """Brightness, then gamma, then contrast, with factors drawn uniformly (torchvision semantics).

    Brightness multiplies and clips; gamma maps v -> 255·(v/255)^g; contrast blends with the mean of
    the grey-level image (ITU-R 601-2 luma), as ``torchvision.transforms.functional`` does on PIL images.

    Args:
        image: uint8 (H, W, 3).
        rng: random source (three draws).

    Returns:
        uint8 (H, W, 3).
    """
    b = rng.uniform(*brightness)
    g = rng.uniform(*gamma)
    c = rng.uniform(*contrast)
    img = np.clip(np.round(image.astype(np.float32) * b), 0, 255)
    img = np.clip(np.round(255.0 * (img / 255.0) ** g), 0, 255)
    grey = img[..., 0] * 0.299 + img[..., 1] * 0.587 + img[..., 2] * 0.114
    mean = float(np.round(grey.mean()))
    img = np.clip(np.round(c * img + (1.0 - c) * mean), 0, 255)
    return img.astype(np.uint8)


def half_resolution(sample: StereoSample) -> StereoSample:
    """Middlebury's half-resolution handling: images cubic ×0.5, disparity nearest ×0.5 and values ×0.5.

    Invalid disparity (0) stays 0 because nearest sampling never mixes values.
    """
    h, w = sample.left.shape[:2]
    size = (max(1, w // 2), max(1, h // 2))  # cv2 takes (width, height)
    left = cv2.resize(sample.left, size, interpolation=cv2.INTER_CUBIC)
    right = cv2.resize(sample.right, size, interpolation=cv2.INTER_CUBIC)
    disp = None
    if sample.disparity is not None:
        disp = cv2.resize(sample.disparity, size, interpolation=cv2.INTER_NEAREST) * np.float32(0.5)
    return StereoSample(left=left, right=right, disparity=disp, name=sample.name)


def random_crop(sample: StereoSample, height: int, width: int, rng: np.random.Generator) -> StereoSample:
    """Crop left, right and disparity at the same random window.

    If the image is smaller than the window in a direction, the window shrinks to the image there
    (the reference's behaviour).
    """
    h, w = sample.left.shape[:2]
    ch, cw = min(height, h), min(width, w)
    y0 = int(rng.integers(0, h - ch + 1))
    x0 = int(rng.integers(0, w - cw + 1))
    sl = (slice(y0, y0 + ch), slice(x0, x0 + cw))
    disp = None if sample.disparity is None else np.ascontiguousarray(sample.disparity[sl])
    return StereoSample(
        left=np.ascontiguousarray(sample.left[sl]),
        right=np.ascontiguousarray(sample.right[sl]),
        disparity=disp,
        name=sample.name,
    )


def right_occlusion(
    right: np.ndarray,
    rng: np.random.Generator,
    row_half: tuple[float, float] = (35.0, 100.0),
    col_half: tuple[float, float] = (25.0, 75.0),
) -> np.ndarray:
    """Fill a random rectangle of the right image with its mean RGB (HSMNet's asymmetric occlusion).

    Half-sizes are drawn uniformly from [row_half) and [col_half); the centre uniformly inside the
    image; the rectangle is clipped at the borders. Returns a new uint8 (H, W, 3) array.
    """
    h, w = right.shape[:2]
    sy = int(rng.uniform(*row_half))
    sx = int(rng.uniform(*col_half))
    cy = int(rng.uniform(0, h))
    cx = int(rng.uniform(0, w))
    out = right.copy()
    mean = right.reshape(-1, right.shape[2]).mean(axis=0)
    out[max(0, cy - sy) : cy + sy, max(0, cx - sx) : cx + sx] = np.round(mean).astype(np.uint8)
    return out


@dataclass(frozen=True)
class AugmentConfig:
    """Which §14.1 augmentations to apply, in the reference's order (chromatic, crop, occlusion).

    Attributes:
        chromatic: asymmetric colour jitter (independent factors for left and right).
        crop: (height, width) of the random crop, or None for no crop.
        occlusion_prob: probability of the right-image occlusion (0.2 KITTI/ETH3D/Middlebury, 0.5 SceneFlow).
        occlusion_row_half, occlusion_col_half: ranges of the rectangle's half-sizes in pixels.
    """

    chromatic: bool = True
    crop: tuple[int, int] | None = (256, 512)
    occlusion_prob: float = 0.5
    occlusion_row_half: tuple[float, float] = field(default=(35.0, 100.0))
    occlusion_col_half: tuple[float, float] = field(default=(25.0, 75.0))


class Augmenter:
    """Applies an :class:`AugmentConfig` to a :class:`StereoSample` with an explicit random source."""

    def __init__(self, cfg: AugmentConfig) -> None:
        self.cfg = cfg

    def __call__(self, sample: StereoSample, rng: np.random.Generator) -> StereoSample:
        cfg = self.cfg
        left, right = sample.left, sample.right
        if cfg.chromatic:
            left = chromatic_jitter(left, rng)
            right = chromatic_jitter(right, rng)
        out = StereoSample(left=left, right=right, disparity=sample.disparity, name=sample.name)
        if cfg.crop is not None:
            out = random_crop(out, cfg.crop[0], cfg.crop[1], rng)
        if cfg.occlusion_prob > 0 and rng.uniform() < cfg.occlusion_prob:
            out = StereoSample(
                left=out.left,
                right=right_occlusion(out.right, rng, cfg.occlusion_row_half, cfg.occlusion_col_half),
                disparity=out.disparity,
                name=out.name,
            )
        return out
