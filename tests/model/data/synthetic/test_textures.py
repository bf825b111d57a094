"""The layers' textures: photographs without the test pair, with the statistics of photographs, from
the configured sources."""

from __future__ import annotations

import numpy as np
import pytest

from model.data.synthetic import SyntheticConfig, generate_scene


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

    from model.data.synthetic.textures import make_texture

    def gradient_kurtosis(photo_prob: float) -> float:
        cfg = SyntheticConfig(photo_prob=photo_prob, textureless_prob=0.0, repetitive_prob=0.0)
        textures = [make_texture(np.random.default_rng(i), 96, 192, cfg)[0] for i in range(20)]
        return float(np.median([kurtosis(np.diff(t.mean(-1), axis=1).ravel()) for t in textures]))

    # natural images have heavy-tailed gradients (flat regions and sharp edges); Gaussian 1/f noise
    # has near-Gaussian ones (excess kurtosis ~0): measured 7.3 against 0.3
    assert gradient_kurtosis(1.0) > 3.0
    assert gradient_kurtosis(0.0) < 1.5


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
        from tests.fakes import require_system

        require_system(False, f"mate-backgrounds is not installed ({e})")
        return
    # another bank, another stream (textures are drawn between the layers' geometry): a valid scene
    assert not np.array_equal(more.left, default.left)
    assert float(more.disparity.min()) >= 0.5 and float(more.disparity.max()) < 64.0
