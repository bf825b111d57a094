"""The baselines: StereoSGBM's hole filling by hand, and SGBM's sanity on synthetic scenes."""

from __future__ import annotations

import numpy as np

from model.data import SyntheticConfig, SyntheticDataset
from model.evaluate import SGBMMatcher, evaluate, fill_invalid_background


def test_fill_invalid_background_by_hand() -> None:
    d = np.array([[5.0, 0.0, 0.0, 2.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0]], np.float32)
    valid = d > 0
    out = fill_invalid_background(d, valid)
    np.testing.assert_array_equal(out, [[5, 2, 2, 2, 2], [0, 0, 0, 0, 0]])


def test_sgbm_matches_synthetic_scenes() -> None:
    ds = SyntheticDataset(SyntheticConfig(height=128, width=256, max_disparity=48), length=3, seed=1000)
    (res,) = evaluate(ds, {"sgbm": SGBMMatcher(max_disparity=48)})
    assert len(res.per_image) == 3
    assert res.pooled["bad3"] < 50.0, res.pooled  # classical matching works on the generated pairs
    assert res.sparsification is None  # SGBM has no uncertainty
