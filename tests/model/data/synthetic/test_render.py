"""Sub-pixel rendering: in "area" mode the two views are images of one continuous scene, formed the same
way: the right view is the left view shifted by the disparity, with the same sharpness whatever the
disparity's fractional part (the "point" renderer's right view is not, which is what these tests
show). Render times are measured by ``bench/bench_synthetic.py``, not here.
"""

from __future__ import annotations

import numpy as np
import pytest

from model.data.synthetic import SyntheticConfig, generate_scene
from model.data.synthetic.geometry import ConvexPolygon, Everywhere, Layer
from model.data.synthetic.render import Views, render_views

H, W = 64, 256
FRACTIONS = (0.0, 0.25, 0.5, 0.75)


def _noise_texture(seed: int, width: int) -> np.ndarray:
    """Grey white-noise texels (mean 0.5, std 0.12), float32 (H, width, 3): detail up to the texel
    grid's Nyquist frequency, the hardest case for sub-pixel rendering (photographs have less)."""
    t = np.clip(0.5 + 0.12 * np.random.default_rng(seed).standard_normal((H, width)), 0.0, 1.0)
    return np.repeat(t[..., None], 3, axis=2).astype(np.float32)


def _surface(a: float, b: float = 0.0, c: float = 0.0, e: float = 0.0, seed: int = 0, canvas: int = W + 80) -> Layer:
    """One white-noise layer covering the view: d = a + b·x + c·y + e·x² (left px)."""
    return Layer(Everywhere(), a=a, b=b, c=c, texture=_noise_texture(seed, canvas), textured=True, e=e)


def _render(layer: Layer, render: str, supersample: int = 4) -> Views:
    cfg = SyntheticConfig(
        height=H, width=W, max_disparity=400, photometric=False, render=render, supersample=supersample
    )
    return render_views([layer], cfg, layer.texture.shape[1])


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


def _hf_by_fraction(layer: Layer, render: str) -> np.ndarray:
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
    # vertices counter-clockwise in image axes (y down), as ConvexPolygon.contains expects
    fg = ConvexPolygon(np.array([[100.3, -10.0], [2.0 * W, -10.0], [2.0 * W, H + 10.0], [100.3, H + 10.0]]))
    layers = [
        Layer(Everywhere(), a=5.0, b=0.0, c=0.0, texture=flat, textured=False),
        Layer(fg, a=15.3, b=0.0, c=0.0, texture=np.full_like(flat, 0.8), textured=False),
    ]
    cfg = SyntheticConfig(height=H, width=W, max_disparity=64, photometric=False, render="area")
    v = render_views(layers, cfg, W + 80)
    np.testing.assert_allclose(v.left[:, 98:103, 0], np.tile([0.2, 0.2, 0.35, 0.8, 0.8], (H, 1)), atol=1e-5)
    np.testing.assert_allclose(v.right[:, 83:88, 0], np.tile([0.2, 0.2, 0.5, 0.8, 0.8], (H, 1)), atol=1e-5)
    pv = render_views(layers, SyntheticConfig(height=H, width=W, max_disparity=64, photometric=False), W + 80)
    assert set(np.unique(pv.left)) == set(np.unique(pv.right)) == {np.float32(0.2), np.float32(0.8)}
    # the ground truth is the pixel centre's, as in point mode: pixel 100 is background
    np.testing.assert_array_equal(v.disparity, pv.disparity)
    assert v.disparity[0, 100] == np.float32(5.0) and v.disparity[0, 101] == np.float32(15.3)
