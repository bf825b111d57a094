"""Augmentations keep left, right and disparity consistent (ARCHITECTURE.md §14.1)."""

from __future__ import annotations

import numpy as np
import pytest

from model.data import (
    AugmentConfig,
    Augmenter,
    StereoSample,
    chromatic_jitter,
    half_resolution,
    random_crop,
    right_occlusion,
)


def _sample(h: int = 40, w: int = 60) -> StereoSample:
    rng = np.random.default_rng(0)
    return StereoSample(
        left=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        right=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        disparity=rng.uniform(1, 30, (h, w)).astype(np.float32),
        name="t",
    )


def _find(big: np.ndarray, small: np.ndarray) -> tuple[int, int]:
    hs, ws = small.shape[:2]
    for y in range(big.shape[0] - hs + 1):
        for x in range(big.shape[1] - ws + 1):
            if np.array_equal(big[y : y + hs, x : x + ws], small):
                return y, x
    raise AssertionError("crop not found")


@pytest.mark.parametrize("seed", range(4))
def test_crop_crops_all_three_alike(seed: int) -> None:
    s = _sample()
    c = random_crop(s, 16, 24, np.random.default_rng(seed))
    assert c.left.shape == (16, 24, 3) and c.disparity is not None and c.disparity.shape == (16, 24)
    y, x = _find(s.left, c.left)
    np.testing.assert_array_equal(c.right, s.right[y : y + 16, x : x + 24])
    assert s.disparity is not None
    np.testing.assert_array_equal(c.disparity, s.disparity[y : y + 16, x : x + 24])


def test_crop_shrinks_to_small_images() -> None:
    c = random_crop(_sample(20, 30), 64, 24, np.random.default_rng(0))
    assert c.left.shape == (20, 24, 3)


def test_occlusion_touches_only_the_right_image_with_its_mean() -> None:
    s = _sample()
    rng = np.random.default_rng(3)
    out = right_occlusion(s.right, rng, row_half=(5, 10), col_half=(5, 10))
    changed = np.any(out != s.right, axis=-1)
    assert changed.any()
    mean = np.round(s.right.reshape(-1, 3).mean(0)).astype(np.uint8)
    assert (out[changed] == mean).all()
    ys, xs = np.nonzero(changed)
    assert ys.max() - ys.min() < 20 and xs.max() - xs.min() < 20  # one rectangle within the half-sizes
    # through the Augmenter: left and disparity are untouched
    aug = Augmenter(
        AugmentConfig(
            chromatic=False, crop=None, occlusion_prob=1.0, occlusion_row_half=(5, 10), occlusion_col_half=(5, 10)
        )
    )
    a = aug(s, np.random.default_rng(1))
    np.testing.assert_array_equal(a.left, s.left)
    np.testing.assert_array_equal(a.disparity, s.disparity)
    assert not np.array_equal(a.right, s.right)


def test_chromatic_is_asymmetric_and_geometric_content_kept() -> None:
    s = _sample()
    aug = Augmenter(AugmentConfig(chromatic=True, crop=None, occlusion_prob=0.0))
    a = aug(s, np.random.default_rng(5))
    np.testing.assert_array_equal(a.disparity, s.disparity)
    gain_l = a.left.astype(float).mean() / s.left.astype(float).mean()
    gain_r = a.right.astype(float).mean() / s.right.astype(float).mean()
    assert abs(gain_l - gain_r) > 1e-3  # independent factors per view
    # brightness 1, gamma 1, contrast 1 is the identity
    ident = chromatic_jitter(s.left, np.random.default_rng(0), (1, 1), (1, 1), (1, 1))
    np.testing.assert_array_equal(ident, s.left)
    bright = chromatic_jitter(np.full((2, 2, 3), 100, np.uint8), np.random.default_rng(0), (2, 2), (1, 1), (1, 1))
    assert (bright == 200).all()


def test_half_resolution_scales_values_and_size() -> None:
    s = _sample(40, 60)
    assert s.disparity is not None
    s.disparity[:] = 10.0
    s.disparity[0:2, 0:2] = 0.0
    h = half_resolution(s)
    assert h.left.shape == (20, 30, 3) and h.disparity is not None
    assert set(np.unique(h.disparity)) <= {0.0, 5.0}
    assert h.disparity[0, 0] == 0.0


def test_saturation_jitter_blends_with_grey() -> None:
    from model.data.augment import saturation_jitter

    img = _sample().left
    assert np.array_equal(saturation_jitter(img, 1.0), img)
    grey = saturation_jitter(img, 0.0)
    assert np.abs(grey.astype(int) - grey[..., :1].astype(int)).max() <= 1  # three equal channels
    vivid = saturation_jitter(img, 1.4).astype(float)
    base = img.astype(float)
    # more colourful: the channels spread further from their mean wherever nothing clipped
    ok = (vivid > 0) & (vivid < 255)
    spread = lambda a: np.abs(a - a.mean(axis=2, keepdims=True))  # noqa: E731
    assert (spread(vivid)[ok.all(axis=2)] >= spread(base)[ok.all(axis=2)] - 1).all()


def test_stretch_scales_disparity_with_x_only() -> None:
    from model.data.augment import stretch

    s = _sample(40, 60)
    out = stretch(s, 1.5, 0.8)
    assert out.left.shape == (32, 90, 3) and out.right.shape == (32, 90, 3) and out.disparity is not None
    # nearest sampling: every value is an input value times 1.5, none invented between neighbours
    nearest = np.abs(out.disparity.ravel()[:, None] / 1.5 - s.disparity.ravel()[None, :]).min(axis=1)
    assert nearest.max() < 1e-4
    invalid = StereoSample(s.left, s.right, np.zeros_like(s.disparity), "z")
    assert not stretch(invalid, 1.3, 1.3).disparity.any()  # invalid stays invalid


def test_vertical_shift_moves_rows_of_the_right_view() -> None:
    from model.data.augment import vertical_shift

    img = _sample().right
    moved = vertical_shift(img, 1.0)
    assert np.array_equal(moved[1:], img[:-1]) and np.array_equal(moved[0], img[0])
    half = vertical_shift(img, 0.5).astype(int)
    expected = (img[1:].astype(int) + img[:-1].astype(int)) / 2
    assert np.abs(half[1:] - expected).max() <= 1


def test_stretch_needs_a_crop_and_keeps_the_crop_size() -> None:
    with pytest.raises(ValueError, match="crop"):
        AugmentConfig(crop=None, stretch=(-0.2, 0.4))
    cfg = AugmentConfig(chromatic=False, crop=(32, 48), occlusion_prob=0, stretch=(-0.2, 0.4), stretch_xy=0.2)
    aug = Augmenter(cfg)
    for seed in range(6):
        out = aug(_sample(40, 60), np.random.default_rng(seed))
        assert out.left.shape == (32, 48, 3) and out.disparity is not None and out.disparity.shape == (32, 48)


def test_opt_in_augmentations_draw_nothing_when_off() -> None:
    """The defaults give the stream the reference augmentations gave before the RAFT-style ones
    existed: same draws, same output."""
    cfg = AugmentConfig(crop=(32, 48), occlusion_row_half=(3, 8), occlusion_col_half=(3, 8))
    s = _sample()
    got = Augmenter(cfg)(s, np.random.default_rng(7))
    rng = np.random.default_rng(7)
    left, right = chromatic_jitter(s.left, rng), chromatic_jitter(s.right, rng)
    ref = random_crop(StereoSample(left, right, s.disparity, s.name), 32, 48, rng)
    if rng.uniform() < cfg.occlusion_prob:
        ref = StereoSample(ref.left, right_occlusion(ref.right, rng, (3, 8), (3, 8)), ref.disparity, ref.name)
    assert np.array_equal(got.left, ref.left) and np.array_equal(got.right, ref.right)
    assert np.array_equal(got.disparity, ref.disparity)


def test_several_occlusion_patches() -> None:
    s = _sample(80, 120)
    cfg = AugmentConfig(chromatic=False, crop=None, occlusion_prob=1.0, occlusion_max_count=3,
                        occlusion_row_half=(4, 6), occlusion_col_half=(4, 6))  # fmt: skip
    counts = set()
    for seed in range(12):
        out = Augmenter(cfg)(s, np.random.default_rng(seed))
        changed = (out.right != s.right).any(axis=2)
        from scipy import ndimage

        counts.add(ndimage.label(changed)[1])
        assert np.array_equal(out.left, s.left)
    assert max(counts) >= 2 and min(counts) >= 1
