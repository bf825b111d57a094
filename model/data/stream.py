"""The training sample stream: position k of a run → an augmented, collatable sample, a pure function
of (seed, k), so that resuming at any step continues the exact same stream with any number of
DataLoader workers. It wraps any reader of :mod:`model.data.datasets`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from model.data.augment import AugmentConfig, Augmenter
from model.data.types import StereoSample

__all__ = ["TrainStream", "collate_samples", "sample_to_tensors"]


class TrainStream(Dataset[dict[str, torch.Tensor]]):
    """The training sample stream: position k of the run -> an augmented, collatable sample.

    Position k (k = step·batch + b) reads base sample perm_e(k mod N) with e = k // N (a fresh
    permutation per pass when ``shuffle``), augmented with a generator seeded by (seed, k). The whole
    stream is therefore a function of the seed, which makes resuming at any step exact without saving
    DataLoader state, and independent of the number of workers.
    """

    def __init__(
        self,
        base: Dataset[StereoSample],
        augment: AugmentConfig | None,
        seed: int,
        shuffle: bool = True,
        num_samples: int = 2**62,
    ) -> None:
        self.base = base
        self.augment = Augmenter(augment) if augment is not None else None
        self.seed = seed
        self.shuffle = shuffle
        self.num_samples = num_samples
        self._perm_epoch = -1
        self._perm: np.ndarray | None = None

    def __len__(self) -> int:
        return self.num_samples

    def base_index(self, k: int) -> int:
        """Index into the base dataset of stream position ``k``."""
        n = len(self.base)  # type: ignore[arg-type]
        epoch, j = divmod(k, n)
        if not self.shuffle:
            return j
        if epoch != self._perm_epoch:
            self._perm = np.random.default_rng([self.seed, 1, epoch]).permutation(n)
            self._perm_epoch = epoch
        assert self._perm is not None
        return int(self._perm[j])

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        sample = self.base[self.base_index(k)]
        if self.augment is not None:
            sample = self.augment(sample, np.random.default_rng([self.seed, 2, k]))
        return sample_to_tensors(sample)


def sample_to_tensors(sample: StereoSample) -> dict[str, torch.Tensor]:
    """uint8 images -> uint8 tensors (H, W, 3); disparity -> float32 (H, W) with 0 where absent."""
    disp = sample.disparity if sample.disparity is not None else np.zeros(sample.left.shape[:2], np.float32)
    return {
        "left": torch.from_numpy(np.ascontiguousarray(sample.left)),
        "right": torch.from_numpy(np.ascontiguousarray(sample.right)),
        "disparity": torch.from_numpy(np.ascontiguousarray(disp, dtype=np.float32)),
    }


def collate_samples(items: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack equal-size samples: left/right uint8 (B, H, W, 3), disparity float32 (B, H, W)."""
    shapes = {tuple(it["left"].shape) for it in items}
    if len(shapes) != 1:
        raise ValueError(f"cannot batch samples of different sizes {sorted(shapes)}; crop them to one size")
    return {key: torch.stack([it[key] for it in items]) for key in items[0]}
