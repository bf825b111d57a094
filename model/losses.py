"""The reference training loss (ARCHITECTURE.md §13, ``models/loss.py``)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

__all__ = ["REFERENCE_WEIGHTS", "cfnet_loss", "cfnet_loss_terms", "valid_mask"]

# 0.5·{0.5, 0.7, 1.0} (1/8 stage), 1·{...} (1/4), 2·{...} (1/2): the order of forward_train's outputs.
REFERENCE_WEIGHTS: tuple[float, ...] = (0.25, 0.35, 0.5, 0.5, 0.7, 1.0, 1.0, 1.4, 2.0)


def valid_mask(gt: torch.Tensor, max_disparity: float) -> torch.Tensor:
    """bool, same shape as ``gt``: 0 < gt < max_disparity (zero = invalid, beyond range ignored)."""
    return (gt > 0) & (gt < max_disparity)


def cfnet_loss_terms(outputs: Sequence[torch.Tensor], gt: torch.Tensor, max_disparity: float) -> torch.Tensor:
    """Unweighted smooth-L1 (β = 1, mean over valid pixels) of each output.

    Args:
        outputs: K tensors (B, H, W), predicted disparity in full-resolution pixels.
        gt: (B, H, W) ground-truth disparity in pixels, 0 = invalid.
        max_disparity: pixels with gt >= this are ignored.

    Returns:
        (K,) float32 tensor of per-output losses. With no valid pixel every term is 0 (kept attached to
        the graph so ``backward`` still works), where the reference would return NaN.
    """
    mask = valid_mask(gt, max_disparity)
    terms = []
    for pred in outputs:
        if pred.shape != gt.shape:
            raise ValueError(f"prediction shape {tuple(pred.shape)} != ground truth shape {tuple(gt.shape)}")
        if bool(mask.any()):
            terms.append(F.smooth_l1_loss(pred[mask].float(), gt[mask].float(), reduction="mean", beta=1.0))
        else:
            terms.append(pred.float().sum() * 0.0)
    return torch.stack(terms)


def cfnet_loss(
    outputs: Sequence[torch.Tensor],
    gt: torch.Tensor,
    max_disparity: float,
    weights: Sequence[float] = REFERENCE_WEIGHTS,
) -> torch.Tensor:
    """Σ_i w_i · SmoothL1(pred_i[mask], gt[mask]) with mask = 0 < gt < max_disparity.

    Args:
        outputs: the nine training outputs of ``CFNet.forward_train`` (B, H, W each), coarse to fine.
        gt: (B, H, W) ground-truth disparity, pixels, 0 = invalid.
        max_disparity: the network's search range in pixels.
        weights: one weight per output (default: the reference's nine).

    Returns:
        scalar float32 loss.
    """
    if len(outputs) != len(weights):
        raise ValueError(f"{len(outputs)} outputs but {len(weights)} weights")
    terms = cfnet_loss_terms(outputs, gt, max_disparity)
    w = torch.as_tensor(list(weights), dtype=terms.dtype, device=terms.device)
    return (terms * w).sum()
