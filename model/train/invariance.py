"""A feature-invariance term in the spirit of ITSA (Chuah et al., CVPR 2022), opt-in
(``invariance_weight`` > 0 in a recipe).

ITSA's observation: a stereo network trained on synthetic data learns *shortcuts*, features that
depend on artefacts of the renderer (colour statistics, local contrast) rather than on the scene,
and those do not transfer. Its remedy, for CFNet as its authors' code computes it:

1. the shortcut-perturbed copy of each input view (their "SCP"): with the network in eval mode,
   the gradient g of Σ gw4(x) (the 1/8 group-correlation features) with respect to the normalised
   image x; per pixel the perturbation is ε·(g / ‖g‖₂ over the colour channels)², so every pixel
   moves by ε in total, along the colours the features are most sensitive to; clipped to the range
   of a normalised uint8 image;
2. the invariance loss: the mean squared difference between gw4 of the clean and of the perturbed
   view (the authors call it the Fisher loss), averaged over both views, weighted by λ.

The disparity loss still sees the clean views only. The perturbation costs one feature forward and
one backward to the input per view; the perturbed features one forward and backward more. The
authors' defaults for their scripts are λ = 0.1, ε = 0.5.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import nn

from model.preprocess import IMAGENET_MEAN, IMAGENET_STD

__all__ = ["FEATURE", "capture_features", "feature_invariance_loss", "shortcut_perturbed"]

#: the features the term keeps invariant: the 1/8 group-correlation features, as ITSA's CFNet does
FEATURE = "gw4"


def _image_bounds(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised values of a uint8 image's 0 and 255, 1×3×1×1 each."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (0.0 - mean) / std, (1.0 - mean) / std


def shortcut_perturbed(features: nn.Module, x: torch.Tensor, eps: float) -> torch.Tensor:
    """ITSA's shortcut-perturbed copy of a normalised view, detached.

    Args:
        features: the network's feature extractor (returns a dict with :data:`FEATURE`).
        x: B×3×H×W normalised image (:func:`model.preprocess.to_normalized_tensor`).
        eps: the perturbation's size per pixel, in normalised units (summed over the channels).

    Returns:
        B×3×H×W, x + ε·(g/‖g‖)², clipped to the normalised range of a uint8 image.
    """
    was_training = features.training
    features.eval()
    try:
        probe = x.detach().clone().requires_grad_(True)
        with torch.enable_grad():
            out = features(probe)[FEATURE]
            (grad,) = torch.autograd.grad(out, probe, grad_outputs=torch.ones_like(out))
    finally:
        features.train(was_training)
    delta = eps * F.normalize(grad, p=2, dim=1).pow(2)
    lo, hi = _image_bounds(x)
    return torch.maximum(torch.minimum(x.detach() + delta, hi), lo).detach()


def feature_invariance_loss(clean: list[torch.Tensor], perturbed: list[torch.Tensor]) -> torch.Tensor:
    """Mean over the views of the mean squared difference of their features (ITSA's "Fisher loss")."""
    if not clean or len(clean) != len(perturbed):
        raise ValueError(f"need as many clean as perturbed feature maps, got {len(clean)} and {len(perturbed)}")
    return torch.stack([F.mse_loss(c, p) for c, p in zip(clean, perturbed, strict=True)]).mean()


@contextmanager
def capture_features(features: nn.Module) -> Iterator[list[torch.Tensor]]:
    """Collect :data:`FEATURE` of every call of ``features`` inside the block, in call order.

    The training forward runs the extractor once per view (left, then right), so the clean
    features come from the very graph the disparity loss backpropagates through: no extra forward.
    """
    seen: list[torch.Tensor] = []

    def hook(module: nn.Module, args: object, output: dict[str, torch.Tensor]) -> None:
        seen.append(output[FEATURE])

    handle = features.register_forward_hook(hook)
    try:
        yield seen
    finally:
        handle.remove()
