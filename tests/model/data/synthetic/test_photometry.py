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
