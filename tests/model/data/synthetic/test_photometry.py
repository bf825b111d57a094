"""Each camera's photometry: its own illumination field, and JPEG on both views or neither (paired)."""

from __future__ import annotations

import numpy as np
import pytest

from model.data.synthetic import SyntheticConfig, generate_scene, photometry
from tests.model.data.synthetic.fakes import PHOTO_SCENES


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

    monkeypatch.setattr(photometry, "jpeg", record)
    rng = np.random.default_rng(0)
    img = np.zeros((8, 8, 3), np.uint8)
    for _ in range(200):
        photometry.maybe_jpeg_pair(rng, img, img, 1.0)
    q = np.array(qualities).reshape(-1, 2)
    assert q.min() >= 55 and q.max() <= 95 and np.abs(q[:, 0] - q[:, 1]).max() <= 5
    assert np.abs(q[:, 0] - q[:, 1]).max() >= 4  # not one setting for both: encoders differ a little


def test_default_camera_draws_rounds_one_to_three_numbers() -> None:
    """gain_gamma_noise with its defaults is the old formula, draw for draw (the training streams
    of earlier rounds stay reproducible)."""
    img = np.random.default_rng(0).uniform(0, 1, (16, 24, 3)).astype(np.float32)
    got = photometry.gain_gamma_noise(np.random.default_rng(5), img)
    rng = np.random.default_rng(5)
    gain = rng.uniform(0.75, 1.25) * rng.uniform(0.93, 1.07, size=3)
    gamma = float(np.exp(rng.uniform(np.log(0.8), np.log(1.25))))
    out = np.clip(img * gain[None, None, :].astype(np.float32), 0.0, 1.0) ** gamma
    sigma = rng.uniform(0.0, 0.02)
    out = out + rng.standard_normal(out.shape).astype(np.float32) * np.float32(sigma)
    assert np.array_equal(got, out)


def test_shot_noise_grows_with_the_signal() -> None:
    """σ² = k·v: on flat patches at v = 0.1 and 0.8 (no gain jitter matters for the ratio) the
    measured variance ratio is the ratio of the levels after gain and gamma."""
    k = 0.01
    rng = np.random.default_rng(1)
    ratios = []
    for _ in range(4):
        img = np.concatenate([np.full((64, 64, 3), 0.1, np.float32), np.full((64, 64, 3), 0.8, np.float32)], 1)
        out = photometry.gain_gamma_noise(rng, img, gamma_range=(1.0, 1.0), noise_range=(0.0, 0.0), shot_noise=(k, k))
        dark, bright = out[:, :64], out[:, 64:]
        var_d, var_b = dark.var(axis=(0, 1)), bright.var(axis=(0, 1))
        assert np.allclose(var_d, k * dark.mean(axis=(0, 1)), rtol=0.15)
        assert np.allclose(var_b, k * bright.mean(axis=(0, 1)), rtol=0.15)
        ratios.append(float(np.mean(var_b / var_d)))
    assert 6.0 < np.mean(ratios) < 10.0  # 0.8 / 0.1 = 8


def test_lens_vignetting_falls_off_to_the_corners() -> None:
    v = photometry.lens_vignetting(65, 129, 0.4)
    assert v[32, 64] == pytest.approx(1.0)
    for corner in (v[0, 0], v[0, -1], v[-1, 0], v[-1, -1]):
        assert corner == pytest.approx(0.6, abs=1e-6)
    assert v[32, 0] == pytest.approx(1 - 0.4 * 0.25, abs=1e-6)  # r² = 1/2 at the middle of a side


def test_bayer_demosaic_keeps_flat_colour_and_fringes_edges() -> None:
    flat = np.empty((32, 32, 3), np.uint8)
    flat[:] = (200, 120, 40)
    out = photometry.bayer_demosaic(flat)
    assert np.abs(out[2:-2, 2:-2].astype(int) - flat[2:-2, 2:-2].astype(int)).max() <= 1
    # a grey vertical edge: the mosaic sees it through different colours on either side
    edge = np.zeros((32, 32, 3), np.uint8)
    edge[:, 15:] = 255
    fringed = photometry.bayer_demosaic(edge).astype(int)
    chroma = np.abs(fringed - fringed.mean(axis=2, keepdims=True)).max(axis=2)
    assert chroma[4:-4, 14:17].max() > 20 and chroma[4:-4, :10].max() == 0 and chroma[4:-4, 22:].max() == 0


def test_a_new_camera_domain_differs_from_training() -> None:
    """The held-out camera's keys change the views (gamma, noise, blur, vignetting, Bayer) but not the
    scene: same seed, same geometry and disparity."""
    base = dict(height=64, width=128, max_disparity=48, render="area")
    train = SyntheticConfig(**base)
    new = SyntheticConfig(
        **base, gamma_range=(1.3, 1.8), noise_range=(0.004, 0.012), shot_noise=(0.002, 0.01),
        blur_prob=1.0, blur_range=(0.6, 1.3), vignetting=0.4, bayer_prob=1.0,
    )  # fmt: skip
    a, b = generate_scene(train, np.random.default_rng(3)), generate_scene(new, np.random.default_rng(3))
    assert np.array_equal(a.disparity, b.disparity) and np.array_equal(a.layers, b.layers)
    assert np.abs(a.left.astype(int) - b.left.astype(int)).mean() > 3
    with pytest.raises(ValueError, match="gamma_range"):
        SyntheticConfig(gamma_range=(1.5, 1.2))
    with pytest.raises(ValueError, match="vignetting"):
        SyntheticConfig(vignetting=1.0)
