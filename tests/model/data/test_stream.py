"""The training stream (model/data/stream.py): a function of the seed and the position, batches that stack."""

from __future__ import annotations

import numpy as np

from model.data import AugmentConfig, SyntheticConfig, SyntheticDataset, TrainStream, collate_samples


def test_train_stream_is_a_function_of_seed_and_position() -> None:
    base = SyntheticDataset(SyntheticConfig(height=32, width=64, max_disparity=16), length=5, seed=0)
    aug = AugmentConfig(crop=(32, 64), occlusion_prob=0.5, occlusion_row_half=(4, 8), occlusion_col_half=(4, 8))
    a = TrainStream(base, aug, seed=3)
    b = TrainStream(base, aug, seed=3)
    for k in (0, 4, 7, 12):
        for key in ("left", "right", "disparity"):
            assert np.array_equal(a[k][key].numpy(), b[k][key].numpy())
    # each pass over the base set visits every sample once, in a fresh order
    first = [a.base_index(k) for k in range(5)]
    second = [a.base_index(k) for k in range(5, 10)]
    assert sorted(first) == sorted(second) == list(range(5)) and first != second
    batch = collate_samples([a[0], a[1]])
    assert batch["left"].shape == (2, 32, 64, 3) and batch["disparity"].shape == (2, 32, 64)
