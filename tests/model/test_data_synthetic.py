"""The synthetic generator's ground truth is exact: warping the right view by it gives the left view."""

from __future__ import annotations

import time

import numpy as np
import pytest

from model.data.synthetic import SyntheticConfig, generate_scene


def _warp_right_to_left(right: np.ndarray, disp: np.ndarray) -> np.ndarray:
    """Sample right (H, W, 3) at (x - d, y), bilinear along the row."""
    h, w = disp.shape
    xs = np.arange(w)[None, :] - disp
    x0 = np.clip(np.floor(xs).astype(int), 0, w - 1)
    x1 = np.clip(x0 + 1, 0, w - 1)
    f = (xs - np.floor(xs))[..., None]
    rows = np.arange(h)[:, None]
    r = right.astype(np.float64)
    return r[rows, x0] * (1 - f) + r[rows, x1] * f


def _interior(layers: np.ndarray, radius: int = 2) -> np.ndarray:
    """Pixels whose (2r+1)-wide horizontal neighbourhood lies on one layer."""
    ok = np.ones(layers.shape, bool)
    for s in range(1, radius + 1):
        ok[:, s:] &= layers[:, s:] == layers[:, :-s]
        ok[:, :-s] &= layers[:, :-s] == layers[:, s:]
    return ok


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_warping_by_ground_truth_reproduces_left(seed: int) -> None:
    cfg = SyntheticConfig(height=96, width=160, max_disparity=48, photometric=False)
    s = generate_scene(cfg, np.random.default_rng(seed))
    xr = np.arange(cfg.width)[None, :] - s.disparity
    # where x - d lands (almost) on a right pixel the warp is a copy, not an interpolation of a rough
    # texture, so what remains is the geometry: exact GT leaves (almost) nothing
    on_grid = np.abs(xr - np.round(xr)) < 0.1
    sel = ~s.occlusion & s.textured & _interior(s.layers) & on_grid
    assert sel.sum() > 100
    err = np.abs(_warp_right_to_left(s.right, s.disparity) - s.left.astype(np.float64)).mean(-1)
    good = float(np.median(err[sel]))
    # the same test with a disparity off by 1.5 px fails clearly: the check is sensitive
    wrong = np.abs(_warp_right_to_left(s.right, s.disparity + 1.5) - s.left.astype(np.float64)).mean(-1)
    assert good < 2.0, good  # 8-bit units
    assert float(np.mean(err[sel])) < 0.3 * float(np.mean(wrong[sel]))


def test_ground_truth_range_occlusion_and_determinism() -> None:
    cfg = SyntheticConfig(height=64, width=128, max_disparity=40)
    a = generate_scene(cfg, np.random.default_rng(7))
    b = generate_scene(cfg, np.random.default_rng(7))
    c = generate_scene(cfg, np.random.default_rng(8))
    np.testing.assert_array_equal(a.left, b.left)
    np.testing.assert_array_equal(a.disparity, b.disparity)
    assert not np.array_equal(a.left, c.left)
    assert a.left.dtype == np.uint8 and a.left.shape == (64, 128, 3) and a.disparity.dtype == np.float32
    assert a.disparity.min() >= cfg.min_disparity - 1e-4 and a.disparity.max() < cfg.max_disparity
    # the left border (x < d) can never be seen by the right camera
    xs = np.arange(128)[None, :].repeat(64, 0)
    assert a.occlusion[xs < a.disparity].all()
    assert 0.0 < a.occlusion.mean() < 0.6


def test_scene_statistics_over_many_seeds() -> None:
    cfg = SyntheticConfig(height=64, width=128, max_disparity=64)
    scenes = [generate_scene(cfg, np.random.default_rng(i)) for i in range(30)]
    n_layers = [len(np.unique(s.layers)) for s in scenes]
    assert max(n_layers) >= 4  # occluding objects appear
    assert any(not s.textured.all() for s in scenes)  # some textureless surfaces
    # slanted planes: the background's disparity varies
    assert np.mean([np.ptp(s.disparity[s.layers == 0]) > 1 for s in scenes]) > 0.5
    # photometric differences: same scene statistics but the views differ in brightness
    diffs = [abs(float(s.left.mean()) - float(s.right.mean())) for s in scenes]
    assert max(diffs) > 5


def test_fast_enough_to_feed_training() -> None:
    cfg = SyntheticConfig(height=128, width=256, max_disparity=96)
    t = time.perf_counter()
    for i in range(5):
        generate_scene(cfg, np.random.default_rng(i))
    assert (time.perf_counter() - t) / 5 < 0.5  # a training step takes seconds


PHOTO_SCENES = dict(photo_prob=0.8, curved_prob=0.6, min_objects=3, max_objects=8)


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_photo_textured_curved_scenes_keep_exact_ground_truth(seed: int) -> None:
    # the same geometric check as above, on FlyingThings-style scenes: photographs on curved surfaces
    cfg = SyntheticConfig(height=96, width=160, max_disparity=48, photometric=False, **PHOTO_SCENES)
    s = generate_scene(cfg, np.random.default_rng([seed, 7]))
    xr = np.arange(cfg.width)[None, :] - s.disparity
    on_grid = np.abs(xr - np.round(xr)) < 0.1
    sel = ~s.occlusion & s.textured & _interior(s.layers) & on_grid
    assert sel.sum() > 100
    err = np.abs(_warp_right_to_left(s.right, s.disparity) - s.left.astype(np.float64)).mean(-1)
    wrong = np.abs(_warp_right_to_left(s.right, s.disparity + 1.5) - s.left.astype(np.float64)).mean(-1)
    assert float(np.median(err[sel])) < 2.0
    assert float(np.mean(err[sel])) < 0.3 * float(np.mean(wrong[sel]))
    assert s.disparity.min() >= cfg.min_disparity - 1e-4 and s.disparity.max() < cfg.max_disparity


def test_curved_layers_invert_the_warp_exactly() -> None:
    from model.data.synthetic import _curve, _Everywhere, _Layer

    cfg = SyntheticConfig(height=64, width=128, max_disparity=64, curved_prob=1.0)
    tex = np.zeros((64, 200, 3), np.float32)
    plane = _Layer(_Everywhere(), a=20.0, b=0.05, c=0.1, texture=tex, textured=True)
    bent = [_curve(np.random.default_rng(i), plane, 100.0, 32.0, 100.0, cfg, 200) for i in range(20)]
    curved = [layer for layer in bent if layer.curved]
    assert len(curved) >= 15  # proposals are only rarely rejected for this plane
    ys, xs = np.mgrid[0:64, 0:200].astype(np.float64)
    for layer in curved:
        d = layer.disparity(xs, ys)
        assert d.min() >= cfg.min_disparity and d.max() < cfg.max_disparity
        assert np.abs(layer.slope_x(xs, ys)).max() < 0.45
        # x_r = x - d(x, y) maps back to x through the closed-form inverse
        back, ok = layer.left_x(xs - d, ys)
        assert ok.all()
        np.testing.assert_allclose(back, xs, atol=1e-9)
    # the surfaces really bend: the second difference along x is 2e, not 0
    assert max(abs(layer.e) for layer in curved) > 1e-4


def test_photo_bank_leaves_out_the_test_pair() -> None:
    from skimage.data import stereo_motorcycle

    from model.data.photos import PHOTO_FILES, load_photo_bank

    assert not any("motorcycle" in name for name in PHOTO_FILES)
    bank = load_photo_bank()
    assert len(bank) == len(PHOTO_FILES) >= 15
    left, right, _ = stereo_motorcycle()
    for photo in bank:
        assert photo.dtype == np.float32 and photo.ndim == 3 and photo.shape[2] == 3
        assert photo.min() >= 0.0 and photo.max() <= 1.0
        if photo.shape[:2] == left.shape[:2]:  # no view of the test pair, under any other name
            assert not np.allclose(photo, left / 255.0, atol=0.02)
            assert not np.allclose(photo, right / 255.0, atol=0.02)


def test_photo_textures_have_the_statistics_of_photographs() -> None:
    from scipy.stats import kurtosis

    from model.data.synthetic import _make_texture

    def gradient_kurtosis(photo_prob: float) -> float:
        cfg = SyntheticConfig(photo_prob=photo_prob, textureless_prob=0.0, repetitive_prob=0.0)
        textures = [_make_texture(np.random.default_rng(i), 96, 192, cfg)[0] for i in range(20)]
        return float(np.median([kurtosis(np.diff(t.mean(-1), axis=1).ravel()) for t in textures]))

    # natural images have heavy-tailed gradients (flat regions and sharp edges); Gaussian 1/f noise
    # has near-Gaussian ones (excess kurtosis ~0): measured 7.3 against 0.3
    assert gradient_kurtosis(1.0) > 3.0
    assert gradient_kurtosis(0.0) < 1.5


def test_views_get_their_own_illumination() -> None:
    cfg = SyntheticConfig(height=96, width=192, max_disparity=64, view_light=0.15, **PHOTO_SCENES)
    off = SyntheticConfig(height=96, width=192, max_disparity=64, view_light=0.0, **PHOTO_SCENES)

    def half_ratio_gap(c: SyntheticConfig, i: int) -> float:
        # how differently the two views' brightness changes from the left half to the right half
        s = generate_scene(c, np.random.default_rng(100 + i))
        lf, rt = s.left.astype(np.float32), s.right.astype(np.float32)
        left_ratio = lf[:, 96:].mean() / max(lf[:, :96].mean(), 1.0)
        right_ratio = rt[:, 96:].mean() / max(rt[:, :96].mean(), 1.0)
        return abs(float(left_ratio - right_ratio))

    with_light = np.median([half_ratio_gap(cfg, i) for i in range(16)])
    without = np.median([half_ratio_gap(off, i) for i in range(16)])
    assert with_light > 1.5 * without, (with_light, without)
