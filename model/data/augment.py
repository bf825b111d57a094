"""Training augmentations, keeping the pair and GT consistent: the reference's (ARCHITECTURE.md
§14.1: asymmetric colour jitter, random crop, right-view occlusion) and, opt-in, RAFT-Stereo's
(saturation jitter, the image-and-disparity stretch, a small vertical misalignment of the right
view, several occlusion patches).

All functions take uint8 (H, W, 3) RGB images and a float32 (H, W) disparity (0 = invalid) and an
explicit ``numpy.random.Generator``, so a sample's augmentation is a pure function of its seed.
Every opt-in augmentation draws nothing when it is off, so a recipe without it gets the same
stream as before it existed.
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
    "saturation_jitter",
    "stretch",
    "vertical_shift",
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


def saturation_jitter(image: np.ndarray, factor: float) -> np.ndarray:
    """Blend a uint8 (H, W, 3) view with its grey (ITU-R 601-2 luma) image: 0 grey, 1 unchanged, >1 vivid.

    torchvision's ``adjust_saturation``, which RAFT-Stereo's jitter uses (factor 0-1.4).
    """
    img = image.astype(np.float32)
    grey = img[..., 0] * 0.299 + img[..., 1] * 0.587 + img[..., 2] * 0.114
    out = factor * img + (1.0 - factor) * grey[..., None]
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def stretch(sample: StereoSample, sx: float, sy: float) -> StereoSample:
    """Resize the pair by (sx, sy) and the disparity with it (nearest, values × sx).

    A disparity is a horizontal distance, so it scales with x only; nearest sampling keeps depth
    edges sharp and invalid pixels (0) invalid. Images are resized with area averaging where they
    shrink and bilinearly where they grow.
    """
    h, w = sample.left.shape[:2]
    size = (max(1, round(w * sx)), max(1, round(h * sy)))
    interp = cv2.INTER_AREA if sx * sy < 1.0 else cv2.INTER_LINEAR
    left = cv2.resize(sample.left, size, interpolation=interp)
    right = cv2.resize(sample.right, size, interpolation=interp)
    disp = None
    if sample.disparity is not None:
        disp = cv2.resize(sample.disparity, size, interpolation=cv2.INTER_NEAREST) * np.float32(size[0] / w)
    return StereoSample(left=left, right=right, disparity=disp, name=sample.name)


def vertical_shift(image: np.ndarray, dy: float) -> np.ndarray:
    """A uint8 view moved down by ``dy`` px (sub-pixel, bilinear; border rows repeated).

    A real rig is never rectified exactly: a fraction of a pixel of vertical error between the
    views is common, and a network trained on perfect rows has never seen it.
    """
    h, w = image.shape[:2]
    m = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, dy]], dtype=np.float64)
    return cv2.warpAffine(image, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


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
    """Which augmentations to apply. Order: chromatic (+ saturation), stretch, crop, vertical shift,
    occlusion; the first, third and last are the reference's (§14.1), in its order.

    Attributes:
        chromatic: asymmetric colour jitter (independent factors for left and right).
        crop: (height, width) of the random crop, or None for no crop.
        occlusion_prob: probability of the right-image occlusion (0.2 KITTI/ETH3D/Middlebury, 0.5 SceneFlow).
        occlusion_row_half, occlusion_col_half: ranges of the rectangle's half-sizes in pixels.
        occlusion_max_count: with probability ``occlusion_prob``, 1 to this many rectangles
            (RAFT-Stereo's eraser draws 1-2); 1 is the reference.
        saturation: (lo, hi) factor range of :func:`saturation_jitter` (RAFT-Stereo: 0-1.4), one
            factor for both views, or with probability ``saturation_asym_prob`` one per view;
            None: off.
        stretch: (lo, hi) range of log2 of the scale of :func:`stretch` (RAFT-Stereo: -0.2, 0.4),
            applied before the crop, which must be set; None: off.
        stretch_xy: log2 range of an extra, independent stretch of x and of y (RAFT-Stereo: 0.2).
            The scale is raised where needed so that the stretched pair still covers the crop.
        vertical_shift: the right view moves by dy ~ U(-s, s) px (:func:`vertical_shift`); 0: off.
    """

    chromatic: bool = True
    crop: tuple[int, int] | None = (256, 512)
    occlusion_prob: float = 0.5
    occlusion_row_half: tuple[float, float] = field(default=(35.0, 100.0))
    occlusion_col_half: tuple[float, float] = field(default=(25.0, 75.0))
    occlusion_max_count: int = 1
    saturation: tuple[float, float] | None = None
    saturation_asym_prob: float = 0.2
    stretch: tuple[float, float] | None = None
    stretch_xy: float = 0.0
    vertical_shift: float = 0.0

    def __post_init__(self) -> None:
        if self.stretch is not None and self.crop is None:
            raise ValueError("stretch needs a crop: the stretched pairs must be cut back to one size")
        if self.occlusion_max_count < 1:
            raise ValueError(f"occlusion_max_count must be >= 1, got {self.occlusion_max_count}")
        if not 0.0 <= self.vertical_shift <= 4.0:
            raise ValueError(f"vertical_shift must lie in [0, 4] px, got {self.vertical_shift}")
        if self.saturation is not None and not 0.0 <= self.saturation[0] <= self.saturation[1]:
            raise ValueError(f"saturation must be [lo, hi] with 0 <= lo <= hi, got {self.saturation}")
        if self.stretch is not None and not self.stretch[0] <= self.stretch[1]:
            raise ValueError(f"stretch must be [lo, hi] (log2 scales), got {self.stretch}")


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
        if cfg.saturation is not None:
            f_left = rng.uniform(*cfg.saturation)
            f_right = rng.uniform(*cfg.saturation) if rng.uniform() < cfg.saturation_asym_prob else f_left
            left, right = saturation_jitter(left, f_left), saturation_jitter(right, f_right)
        out = StereoSample(left=left, right=right, disparity=sample.disparity, name=sample.name)
        if cfg.stretch is not None:
            assert cfg.crop is not None  # __post_init__
            out = self._stretch(out, cfg.crop, rng)
        if cfg.crop is not None:
            out = random_crop(out, cfg.crop[0], cfg.crop[1], rng)
        if cfg.vertical_shift > 0:
            dy = rng.uniform(-cfg.vertical_shift, cfg.vertical_shift)
            out = StereoSample(out.left, vertical_shift(out.right, dy), out.disparity, out.name)
        if cfg.occlusion_prob > 0 and rng.uniform() < cfg.occlusion_prob:
            count = 1 if cfg.occlusion_max_count == 1 else int(rng.integers(1, cfg.occlusion_max_count + 1))
            occluded = out.right
            for _ in range(count):
                occluded = right_occlusion(occluded, rng, cfg.occlusion_row_half, cfg.occlusion_col_half)
            out = StereoSample(left=out.left, right=occluded, disparity=out.disparity, name=out.name)
        return out

    def _stretch(self, sample: StereoSample, crop: tuple[int, int], rng: np.random.Generator) -> StereoSample:
        """RAFT-Stereo's spatial jitter: scale 2^U(lo, hi), each axis stretched by 2^U(-xy, xy) more,
        both raised so the result still covers the crop."""
        assert self.cfg.stretch is not None
        h, w = sample.left.shape[:2]
        scale = 2.0 ** rng.uniform(*self.cfg.stretch)
        xy = self.cfg.stretch_xy
        sx = scale * (2.0 ** rng.uniform(-xy, xy) if xy > 0 else 1.0)
        sy = scale * (2.0 ** rng.uniform(-xy, xy) if xy > 0 else 1.0)
        sx = max(sx, (crop[1] + 1) / w)
        sy = max(sy, (crop[0] + 1) / h)
        return stretch(sample, sx, sy)
