"""The label-free score of a network on held-out pairs, and the rule that refuses worse weights.

No ground truth exists on a fleet's recordings, so the held-out pairs are scored by what can be
checked without it, each lower-is-better:

* ``photometric``: the photometric error of the left view rebuilt from the right one through the
  predicted disparity (:func:`model.adapt.losses.photometric_error`, the training loss's own
  formula), averaged over the pixels the right camera sees;
* ``lr_inconsistent``: the share (%) of those pixels whose left-view disparity and the right
  view's disparity at the match (the network on the mirrored pair) differ by more than
  :data:`LR_MAX_PX`: a consistent network agrees with itself from both sides;
* ``sgbm_disagree``: the share (%) of StereoSGBM's confident pixels (:mod:`model.adapt.proxy`)
  the network misses by more than :data:`SGBM_MAX_PX`.

:func:`worse_reasons` compares two scores: the weights are refused when any of the three is worse
than the start's by more than its tolerance, and the reasons name each such metric and both values.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch

from model.adapt.losses import photometric_error, visible_mask, warp_right_to_left
from model.adapt.proxy import ProxyLabeler
from model.data.types import StereoSample
from model.fast import optimize_for_inference
from model.preprocess import crop_top_right, pad_top_right, to_normalized_tensor

__all__ = ["LR_MAX_PX", "SGBM_MAX_PX", "HeldoutScore", "Tolerances", "score_heldout", "worse_reasons"]

#: a left-right disagreement above this is an inconsistency, px
LR_MAX_PX = 1.0
#: a confident SGBM pixel missed by more than this is a disagreement, px
SGBM_MAX_PX = 2.0


@dataclass(frozen=True)
class HeldoutScore:
    """A network's label-free score on the held-out pairs (pooled over pixels; lower is better).

    Attributes:
        photometric: mean photometric error (0.85·(1 − SSIM)/2 + 0.15·L1, images in [0, 1]).
        lr_inconsistent: % of visible pixels whose two views' disparities differ by > LR_MAX_PX.
        sgbm_disagree: % of confident SGBM pixels missed by > SGBM_MAX_PX.
        sgbm_pixels: how many confident SGBM pixels there were.
        pairs: how many held-out pairs were scored.
    """

    photometric: float
    lr_inconsistent: float
    sgbm_disagree: float
    sgbm_pixels: int
    pairs: int

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Tolerances:
    """How much worse than the start each metric may be and still pass (absolute, in its unit)."""

    photometric: float = 0.0
    lr_inconsistent: float = 0.0
    sgbm_disagree: float = 0.0


def _disparity(net: torch.nn.Module, left: np.ndarray, right: np.ndarray) -> torch.Tensor:
    """(H, W) px of one uint8 pair, padded to /32 and cropped back."""
    lp, pad = pad_top_right(to_normalized_tensor(left))
    rp, _ = pad_top_right(to_normalized_tensor(right))
    return crop_top_right(net.infer(lp, rp).disparity, pad)[0].float()  # type: ignore[operator]


def score_heldout(
    net: torch.nn.Module, pairs: Sequence[StereoSample], labeler: ProxyLabeler, sgbm: Sequence[np.ndarray] | None = None
) -> HeldoutScore:
    """Score ``net`` (a CFNet, any mode: an optimised eval copy runs) on ``pairs`` without labels.

    Args:
        net: the network; it is copied and optimised for inference, never changed.
        pairs: held-out pairs, uint8 (H, W, 3) views of any size.
        labeler: finds the confident SGBM pixels.
        sgbm: the labeler's output per pair, when already computed (before and after share it).
    """
    was_training = net.training
    net.eval()
    try:
        fast = optimize_for_inference(net, torch.float32)  # type: ignore[arg-type]
    finally:
        net.train(was_training)
    photo_sum = 0.0
    visible_n = lr_bad = sgbm_n = sgbm_bad = 0
    with torch.inference_mode():
        for i, s in enumerate(pairs):
            d_left = _disparity(fast, s.left, s.right)
            # the right view's disparity: the network on the mirrored pair, mirrored back
            d_right = torch.flip(_disparity(fast, s.right[:, ::-1].copy(), s.left[:, ::-1].copy()), [-1])
            left_t = torch.from_numpy(s.left).permute(2, 0, 1).float().div(255).unsqueeze(0)
            right_t = torch.from_numpy(s.right).permute(2, 0, 1).float().div(255).unsqueeze(0)
            rebuilt, _ = warp_right_to_left(right_t, d_left.unsqueeze(0))
            visible = visible_mask(d_left.unsqueeze(0))[0]
            err = photometric_error(left_t, rebuilt)[0]
            photo_sum += float(err[visible].sum())
            visible_n += int(visible.sum())
            # the right view's disparity at each left pixel's match, sampled as the image is
            at_match, _ = warp_right_to_left(d_right.view(1, 1, *d_right.shape), d_left.unsqueeze(0))
            lr_bad += int(((d_left - at_match[0, 0]).abs() > LR_MAX_PX)[visible].sum())
            dl = d_left.numpy()
            labels = sgbm[i] if sgbm is not None else labeler(s.left, s.right)
            confident = labels > 0
            sgbm_n += int(confident.sum())
            sgbm_bad += int((np.abs(dl[confident] - labels[confident]) > SGBM_MAX_PX).sum())
    return HeldoutScore(
        photometric=photo_sum / max(visible_n, 1),
        lr_inconsistent=100.0 * lr_bad / max(visible_n, 1),
        sgbm_disagree=100.0 * sgbm_bad / max(sgbm_n, 1),
        sgbm_pixels=sgbm_n,
        pairs=len(pairs),
    )


def worse_reasons(before: HeldoutScore, after: HeldoutScore, tolerances: Tolerances) -> list[str]:
    """One sentence per metric on which ``after`` is worse than ``before`` beyond its tolerance."""
    reasons = []
    for name, unit in (("photometric", ""), ("lr_inconsistent", " %"), ("sgbm_disagree", " %")):
        b, a, tol = getattr(before, name), getattr(after, name), getattr(tolerances, name)
        if a > b + tol:
            reasons.append(f"held-out {name} rose from {b:.4f}{unit} to {a:.4f}{unit} (tolerance {tol:g})")
    return reasons
