"""The synthetic generator's ground truth is exact: warping the right view by it gives the left view,
in both render modes, on plain and on photo-textured curved scenes; scenes are deterministic per seed."""

from __future__ import annotations

import numpy as np
import pytest

from model.data.synthetic import SyntheticConfig, generate_scene
from tests.model.data.synthetic.fakes import PHOTO_SCENES, RENDERS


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


@pytest.mark.parametrize("render", RENDERS)
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_warping_by_ground_truth_reproduces_left(seed: int, render: str) -> None:
    # Area mode, same bounds: where x - d lands on a right pixel, that pixel integrates the same
    # surface over a footprint 1/(1 - ∂d/∂x) times the left pixel's (|∂d/∂x| < 1/2 here), and the
    # column kernel mixes in neighbouring rows (other layers near horizontal edges, where the two
    # views differ); measured medians 0.33-1.15 (point 0.21-1.41) and mean ratios 0.03-0.07
    # (point 0.03-0.08) on these seeds.
    cfg = SyntheticConfig(height=96, width=160, max_disparity=48, photometric=False, render=render)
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


@pytest.mark.parametrize("render", RENDERS)
@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_photo_textured_curved_scenes_keep_exact_ground_truth(seed: int, render: str) -> None:
    # the same geometric check as above, on FlyingThings-style scenes: photographs on curved surfaces
    # (area mode: medians 0.00-0.61, mean ratios 0.05-0.13 measured; point 0.00-1.44, 0.04-0.08)
    cfg = SyntheticConfig(height=96, width=160, max_disparity=48, photometric=False, render=render, **PHOTO_SCENES)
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
