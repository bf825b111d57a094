"""Cheap validation during training: a network's pooled metrics on a few held-out pairs.

The trainer scores its ``val`` set every ``val_every`` steps and its ``monitor`` set (e.g. the real
motorcycle pair, only logged) every ``monitor_every`` steps with :func:`validate`. The benchmark
evaluation with baselines, error maps and sparsification curves is :mod:`model.evaluate`.
"""

from __future__ import annotations

import torch

from model.data.datasets import StereoDataset
from model.metrics import ErrorCounts, FractionCounts, error_counts, fraction_counts
from model.preprocess import pad_top_right, to_normalized_tensor

__all__ = ["validate"]


def validate(
    net: torch.nn.Module, dataset: StereoDataset, device: torch.device, max_pairs: int, max_disparity: float
) -> dict[str, float]:
    """EPE / bad-1 / bad-3 / D1 and pixel locking of ``net`` (eval mode) over up to ``max_pairs``
    pairs, pooled over pixels.

    Pairs are padded to /32 at the top and right and the prediction cropped back. Ground truth at or
    beyond ``max_disparity`` is excluded, as in training.
    """
    was_training = net.training
    net.eval()
    total = ErrorCounts()
    fractions = FractionCounts.empty()
    try:
        with torch.inference_mode():
            for i in range(min(max_pairs, len(dataset))):
                s = dataset[i]
                if s.disparity is None:
                    continue
                left = to_normalized_tensor(s.left, device)
                right = to_normalized_tensor(s.right, device)
                h, w = s.left.shape[:2]
                lp, _ = pad_top_right(left)
                rp, pad = pad_top_right(right)
                out = net.infer(lp, rp)  # type: ignore[operator]
                disp = out.disparity[0, pad.top : pad.top + h, :w].float().cpu().numpy()
                mask = s.disparity < max_disparity
                total = total + error_counts(disp, s.disparity, mask)
                fractions = fractions + fraction_counts(disp, mask & (s.disparity > 0))
    finally:
        net.train(was_training)
    m = total.metrics()
    locking = fractions.metrics()["locking"]
    assert isinstance(locking, float)
    return {
        "epe": m["epe"],
        "bad1": m["bad1"],
        "bad3": m["bad3"],
        "d1": m["d1"],
        # share of predictions within 0.1 px of an integer (0.2 when fractions are uniform)
        "locking": locking,
        "pixels": float(total.n),
    }
