"""The synthetic generator's ground truth is exact: warping the right view by it gives the left view.

And in "area" mode the two views are images of one continuous scene, formed the same way: the right
view is the left view shifted by the disparity, with the same sharpness whatever the disparity's
fractional part (the "point" renderer's right view is not, which is what these tests show).
Render times are measured by ``bench/bench_synthetic.py``, not here.
"""

from __future__ import annotations

import numpy as np
import pytest

from model.data import synthetic
from model.data.synthetic import SyntheticConfig, generate_scene

RENDERS = ("point", "area")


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


PHOTO_SCENES = dict(photo_prob=0.8, curved_prob=0.6, min_objects=3, max_objects=8)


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


# ----------------------------------------------------------------------------- sub-pixel rendering

H, W = 64, 256
FRACTIONS = (0.0, 0.25, 0.5, 0.75)


def _noise_texture(seed: int, width: int) -> np.ndarray:
    """Grey white-noise texels (mean 0.5, std 0.12), float32 (H, width, 3): detail up to the texel
    grid's Nyquist frequency, the hardest case for sub-pixel rendering (photographs have less)."""
    t = np.clip(0.5 + 0.12 * np.random.default_rng(seed).standard_normal((H, width)), 0.0, 1.0)
    return np.repeat(t[..., None], 3, axis=2).astype(np.float32)


def _surface(
    a: float, b: float = 0.0, c: float = 0.0, e: float = 0.0, seed: int = 0, canvas: int = W + 80
) -> synthetic._Layer:
    """One white-noise layer covering the view: d = a + b·x + c·y + e·x² (left px)."""
    return synthetic._Layer(
        synthetic._Everywhere(), a=a, b=b, c=c, texture=_noise_texture(seed, canvas), textured=True, e=e
    )


def _render(layer: synthetic._Layer, render: str, supersample: int = 4) -> synthetic._Views:
    cfg = SyntheticConfig(
        height=H, width=W, max_disparity=400, photometric=False, render=render, supersample=supersample
    )
    return synthetic._render_views([layer], cfg, layer.texture.shape[1])


def _hf(img: np.ndarray) -> float:
    """High-frequency energy: variance of 1-px horizontal differences of channel 0 (float units)."""
    return float(np.var(np.diff(img[..., 0].astype(np.float64), axis=1)))


def _band_limited_shift(row: np.ndarray, d: float, lobes: int = 16) -> np.ndarray:
    """row (W,) resampled at x + d by a 16-lobe Lanczos-windowed sinc: a band-limited shift."""
    x = np.arange(row.size) + d
    k0 = np.floor(x).astype(int)
    out = np.zeros(row.size)
    for t in range(-lobes + 1, lobes + 1):
        k = k0 + t
        u = x - k
        out += (
            np.where((k >= 0) & (k < row.size), np.sinc(u) * np.sinc(u / lobes), 0.0) * row[np.clip(k, 0, row.size - 1)]
        )
    return out


def test_render_modes_are_opt_in_and_validated() -> None:
    cfg = SyntheticConfig()
    assert (cfg.render, cfg.jpeg_mode) == ("point", "independent")  # what rounds one and two trained on
    for bad in ({"render": "bilinear"}, {"supersample": 0}, {"jpeg_mode": "both"}):
        with pytest.raises(ValueError):
            SyntheticConfig(**bad)
    # the same seed gives the same scene in both modes: only the pixels' formation differs
    kw = dict(height=64, width=128, max_disparity=40, photo_prob=0.5, curved_prob=0.5, jpeg_prob=0.5)
    p = generate_scene(SyntheticConfig(**kw), np.random.default_rng(3))  # type: ignore[arg-type]
    a = generate_scene(SyntheticConfig(render="area", **kw), np.random.default_rng(3))  # type: ignore[arg-type]
    np.testing.assert_array_equal(p.disparity, a.disparity)
    np.testing.assert_array_equal(p.occlusion, a.occlusion)
    np.testing.assert_array_equal(p.layers, a.layers)
    assert 1.0 < np.abs(p.left.astype(float) - a.left).mean() < 20.0  # same scene, other pixels


def test_area_right_view_is_the_left_view_shifted_by_a_fractional_disparity() -> None:
    # A fronto-parallel plane at d = 10.37 px: right(x) must be the continuous left image at x + d.
    # The area views are band-limited, so the left view's samples determine that image and a long
    # windowed sinc resamples it. What remains is the filter's own error: the kernel's spectrum
    # leaks a little past 0.5 cycles/px (Lanczos window), which the samples alias, plus the 16-lobe
    # truncation of the reference and positions rounded to 1/256 px: measured 1.1 % of the left
    # view's std (0.0008 in [0, 1], a fifth of an 8-bit level), bound 3 %. The point renderer's
    # right view is a bilinear blur of the texels at fraction 0.37: 40 % measured.
    d = 10.37

    def shift_error(render: str) -> float:
        v = _render(_surface(d), render)
        left, right = v.left[..., 0].astype(np.float64), v.right[..., 0].astype(np.float64)
        ref = np.stack([_band_limited_shift(row, d) for row in left])
        cols = slice(20, W - 32)  # the reference's 16 lobes stay inside the left view
        return float(np.sqrt(np.mean((right - ref)[:, cols] ** 2)) / left[:, cols].std())

    assert shift_error("area") < 0.03
    assert shift_error("point") > 0.3


def test_area_right_view_sharpness_does_not_depend_on_the_fraction() -> None:
    # HF(right) / HF(left) on a fronto-parallel plane at 10 + f px. Area: 0.983-0.987 measured (the
    # two views see texels 10 px apart: ~1.5 % sampling noise, the same at every f); point: 1.00 at
    # f = 0, 0.44 at 0.25, 0.25 at 0.5 (bilinear weights (1-f, f) keep (1-f)² + f² of each texel's
    # energy in a sample, and less of its differences): a factor 4 the network can read f from.
    def ratios(render: str) -> np.ndarray:
        out = []
        for f in FRACTIONS:
            v = _render(_surface(10.0 + f, seed=3), render)
            out.append(_hf(v.right[:, 8:-8]) / _hf(v.left[:, 8:-8]))
        return np.array(out)

    area, point = ratios("area"), ratios("point")
    assert np.all(np.abs(area - 1.0) < 0.04), area
    assert area.max() / area.min() < 1.02, area
    assert point.max() / point.min() > 3.0, point


def _hf_by_fraction(layer: synthetic._Layer, render: str) -> np.ndarray:
    """(4,) HF energy of the right view, in bins of frac(d) centred on 0, 1/4, 1/2, 3/4, over the mean."""
    v = _render(layer, render)
    right = v.right[..., 0].astype(np.float64)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    xl, ok = layer.left_x(xx, yy)
    ok &= (xl > 12) & (xl < layer.texture.shape[1] - 12)  # the right pixel sees the texture's interior
    ok[:, :8] = ok[:, -9:] = False
    frac = np.mod(xl - xx, 1.0)[:, :-1]  # frac(d) at the first pixel of each difference
    sq = np.diff(right, axis=1) ** 2
    bins = np.floor(np.mod(frac + 0.125, 1.0) * 4).astype(int)
    sel = ok[:, :-1] & ok[:, 1:]
    e = np.array([sq[sel & (bins == i)].mean() for i in range(4)])
    return e / e.mean()


SURFACES = {
    "slanted b=+0.2 (right view compressed)": dict(a=20.0, b=0.2),
    "slanted b=-0.2 (right view stretched)": dict(a=60.0, b=-0.2),
    "slanted in x and y": dict(a=20.0, b=0.1, c=0.05),
    "curved": dict(a=20.0 - 0.3 * 128 + 0.0015 * 128 * 128, b=0.3 - 2 * 0.0015 * 128, e=0.0015),
}


@pytest.mark.parametrize("surface", list(SURFACES))
def test_area_sharpness_on_slanted_and_curved_surfaces_ignores_the_fraction(surface: str) -> None:
    # On a slanted or curved surface the disparity's fraction sweeps along each row; bin the right
    # view's 1-px squared differences by it. Four texture seeds pooled (one seed's bins carry ~3 %
    # sampling noise). Measured: area within 1.7 % of the mean in every bin; point max/min 1.6 (curved)
    # to 3.6 (stretched), the fraction-0 bin 1.3-1.6x the mean.
    def pooled(render: str) -> np.ndarray:
        return np.mean([_hf_by_fraction(_surface(**SURFACES[surface], seed=s), render) for s in range(4)], axis=0)

    area, point = pooled("area"), pooled("point")
    assert np.all(np.abs(area - 1.0) < 0.04), area
    assert point.max() / point.min() > 1.4, point


def test_area_minified_surface_does_not_alias() -> None:
    # A surface slanted by ∂d/∂x = 0.45 is compressed 1.82x in the right view. Reference: the same
    # render with 32 sub-samples per pixel (the area integral to 1 %). The texels' detail above the
    # right view's Nyquist frequency must be averaged away, not folded down: HF energy over the
    # reference's, measured 1.04 (S = 4; rms difference 1.8 % of the std), 1.18 at S = 2, 2.2 at
    # S = 1 and 2.5 for the point renderer (aliasing: every sample a sharp texel).
    layer = _surface(5.0, b=0.45, seed=9, canvas=2 * W + 40)
    ref = _render(layer, "area", supersample=32).right[:, 8:-8]
    area = _render(layer, "area", supersample=4).right[:, 8:-8]
    point = _render(layer, "point").right[:, 8:-8]
    assert 0.98 < _hf(area) / _hf(ref) < 1.08
    assert np.sqrt(np.mean((area - ref) ** 2)) < 0.04 * ref.std()
    assert _hf(_render(layer, "area", supersample=1).right[:, 8:-8]) / _hf(ref) > 1.8  # supersampling is what helps
    assert _hf(point) / _hf(ref) > 2.0


def test_area_occlusion_edges_are_mixed_pixels_in_both_views() -> None:
    # Flat grey background (0.2) at d = 5 and a flat foreground (0.8) at d = 15.3 covering x >= 100.3
    # in the left view, i.e. x_r >= 85.0 in the right view. A camera pixel straddling the edge
    # averages the two: left pixel 100 has 1 of its 4 sub-samples (100.375) on the foreground, right
    # pixel 85 has 2 (85.125, 85.375). Point sampling gives no mixed pixel in either view.
    flat = np.full((H, W + 80, 3), 0.2, np.float32)
    # vertices counter-clockwise in image axes (y down), as _ConvexPolygon.contains expects
    fg = synthetic._ConvexPolygon(np.array([[100.3, -10.0], [2.0 * W, -10.0], [2.0 * W, H + 10.0], [100.3, H + 10.0]]))
    layers = [
        synthetic._Layer(synthetic._Everywhere(), a=5.0, b=0.0, c=0.0, texture=flat, textured=False),
        synthetic._Layer(fg, a=15.3, b=0.0, c=0.0, texture=np.full_like(flat, 0.8), textured=False),
    ]
    cfg = SyntheticConfig(height=H, width=W, max_disparity=64, photometric=False, render="area")
    v = synthetic._render_views(layers, cfg, W + 80)
    np.testing.assert_allclose(v.left[:, 98:103, 0], np.tile([0.2, 0.2, 0.35, 0.8, 0.8], (H, 1)), atol=1e-5)
    np.testing.assert_allclose(v.right[:, 83:88, 0], np.tile([0.2, 0.2, 0.5, 0.8, 0.8], (H, 1)), atol=1e-5)
    pv = synthetic._render_views(
        layers, SyntheticConfig(height=H, width=W, max_disparity=64, photometric=False), W + 80
    )
    assert set(np.unique(pv.left)) == set(np.unique(pv.right)) == {np.float32(0.2), np.float32(0.8)}
    # the ground truth is the pixel centre's, as in point mode: pixel 100 is background
    np.testing.assert_array_equal(v.disparity, pv.disparity)
    assert v.disparity[0, 100] == np.float32(5.0) and v.disparity[0, 101] == np.float32(15.3)


def test_paired_jpeg_compresses_both_views_or_neither(monkeypatch: pytest.MonkeyPatch) -> None:
    # "independent" (rounds one and two): 2p(1-p) = half of the pairs at p = 0.5 have one JPEG view
    # and one clean view, which no robot sends; "paired": both or neither, qualities within 5.
    kw = dict(height=64, width=128, max_disparity=40, photo_prob=0.5)
    clean = [generate_scene(SyntheticConfig(**kw), np.random.default_rng(i)) for i in range(16)]  # type: ignore[arg-type]

    def compressed(mode: str) -> list[tuple[bool, bool]]:
        cfg = SyntheticConfig(jpeg_prob=0.5, jpeg_mode=mode, **kw)  # type: ignore[arg-type]
        out = []
        for i, c in enumerate(clean):  # JPEG is the last step: all else is the clean scene's
            s = generate_scene(cfg, np.random.default_rng(i))
            out.append((not np.array_equal(s.left, c.left), not np.array_equal(s.right, c.right)))
        return out

    paired, independent = compressed("paired"), compressed("independent")
    assert all(lt == rt for lt, rt in paired) and 3 <= sum(lt for lt, _ in paired) <= 13
    assert sum(lt != rt for lt, rt in independent) >= 3
    qualities: list[int] = []

    def record(img: np.ndarray, quality: int) -> np.ndarray:
        qualities.append(quality)
        return img

    monkeypatch.setattr(synthetic, "_jpeg", record)
    rng = np.random.default_rng(0)
    img = np.zeros((8, 8, 3), np.uint8)
    for _ in range(200):
        synthetic._maybe_jpeg_pair(rng, img, img, 1.0)
    q = np.array(qualities).reshape(-1, 2)
    assert q.min() >= 55 and q.max() <= 95 and np.abs(q[:, 0] - q[:, 1]).max() <= 5
    assert np.abs(q[:, 0] - q[:, 1]).max() >= 4  # not one setting for both: encoders differ a little


def test_photo_sources_reach_the_texture_bank() -> None:
    """The config's photo sources (a YAML list) are validated when the config is built; the default
    bank's scenes are unchanged by naming it, and a larger bank paints other photographs."""
    from model.data.photos import PhotoSourceMissingError

    cfg = SyntheticConfig(height=32, width=64, photo_prob=1.0, photo_sources=["skimage"])  # type: ignore[arg-type]
    assert cfg.photo_sources == ("skimage",)
    with pytest.raises(ValueError, match="unknown photo source"):
        SyntheticConfig(photo_sources=("skimage", "nowhere"))
    default = generate_scene(SyntheticConfig(height=32, width=64, photo_prob=1.0), np.random.default_rng(3))
    same = generate_scene(cfg, np.random.default_rng(3))
    assert np.array_equal(default.left, same.left) and np.array_equal(default.disparity, same.disparity)
    try:
        more = generate_scene(
            SyntheticConfig(height=32, width=64, photo_prob=1.0, photo_sources=("skimage", "mate")),
            np.random.default_rng(3),
        )
    except PhotoSourceMissingError as e:
        from tests.conftest import require_system

        require_system(False, f"mate-backgrounds is not installed ({e})")
        return
    # another bank, another stream (textures are drawn between the layers' geometry): a valid scene
    assert not np.array_equal(more.left, default.left)
    assert float(more.disparity.min()) >= 0.5 and float(more.disparity.max()) < 64.0
