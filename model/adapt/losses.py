"""The self-supervised losses of label-free adaptation, each a pure function with a known answer
(tests/model/adapt/test_losses.py checks every one on a case whose value is known).

* :func:`photometric_loss`: the left view rebuilt from the right one through the predicted
  disparity (:func:`warp_right_to_left`), scored with 0.85·(1 − SSIM)/2 + 0.15·L1 (MADNet, Poggi
  et al.), over the pixels that the right camera sees: neither out of its view (x − d < 0) nor
  hidden behind a nearer surface (:func:`occlusion_mask`);
* :func:`smoothness_loss`: the edge-aware first-order smoothness of Monodepth2 on the
  mean-normalised disparity, so that it cannot be lowered by shrinking the disparities;
* :func:`anchor_loss`: the squared distance of the weights from the starting weights (L2-SP), the
  pull that keeps the network from forgetting what it knew;
* :func:`uncertainty_gate`: the pixels whose own uncertainty is low enough to teach.

The sparse proxy labels (:mod:`model.adapt.proxy`) and the replayed synthetic batches are scored
with the reference loss itself (:func:`model.losses.cfnet_loss`, 0 = no label), not a copy of it.

Images here are RGB in [0, 1] (B×3×H×W float), not the network's normalised input; disparities
are left-view, full-resolution pixels (B×H×W).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import torch
import torch.nn.functional as F

__all__ = [
    "SSIM_ALPHA",
    "anchor_loss",
    "occlusion_mask",
    "photometric_error",
    "photometric_loss",
    "smoothness_loss",
    "ssim_distance",
    "uncertainty_gate",
    "visible_mask",
    "warp_right_to_left",
]

#: the SSIM share of the photometric error (MADNet, Monodepth, Poggi et al.: 0.85·SSIM + 0.15·L1)
SSIM_ALPHA = 0.85
# SSIM's stabilisers for values in [0, 1]: (0.01·1)², (0.03·1)² (Wang et al. 2004)
_C1 = 0.01**2
_C2 = 0.03**2


def warp_right_to_left(right: torch.Tensor, disparity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The right view sampled where each left pixel's match lies: ``right(y, x − d(y, x))``.

    Rectified views match along rows, so the sample is linear along x and exact along y
    (``grid_sample`` with align_corners=True lands on row centres). Differentiable in the disparity.

    Args:
        right: B×C×H×W image (any value range).
        disparity: B×H×W left-view disparity, px (≥ 0 for a match inside the view).

    Returns:
        (warped B×C×H×W, in_view B×H×W bool: 0 ≤ x − d ≤ W − 1). Out-of-view samples repeat the
        border column; mask them out with ``in_view``.
    """
    B, _, H, W = right.shape
    if disparity.shape != (B, H, W):
        raise ValueError(f"disparity {tuple(disparity.shape)} must be B×H×W of the image {tuple(right.shape)}")
    x = torch.arange(W, device=right.device, dtype=disparity.dtype).view(1, 1, W)
    src = x - disparity  # B×H×W, the right-view column of each left pixel's match
    gx = 2.0 * src / max(W - 1, 1) - 1.0
    gy = torch.linspace(-1.0, 1.0, H, device=right.device, dtype=disparity.dtype).view(1, H, 1).expand(B, H, W)
    grid = torch.stack((gx, gy), dim=-1)  # B×H×W×2, (x, y) in [-1, 1]
    warped = F.grid_sample(right, grid.to(right.dtype), mode="bilinear", padding_mode="border", align_corners=True)
    in_view = (src >= 0) & (src <= W - 1)
    return warped, in_view


@torch.no_grad()
def occlusion_mask(disparity: torch.Tensor) -> torch.Tensor:
    """Left pixels the right camera cannot see: a pixel further right lands at or left of their match.

    Left pixel x matches right column x − d(x). A nearer surface to its right (x' > x, larger
    disparity) covers that column when x' − d(x') ≤ x − d(x): then x is occluded. A step from
    disparity d_b to d_f > d_b at column c hides exactly the d_f − d_b pixels left of c.

    Args:
        disparity: B×H×W left-view disparity, px.

    Returns:
        B×H×W bool, True where occluded. No gradient.
    """
    W = disparity.shape[-1]
    x = torch.arange(W, device=disparity.device, dtype=disparity.dtype)
    target = x - disparity  # B×H×W right-view column of each left pixel
    # min over x' ≥ x, by a cumulative min from the right, then shifted one column: x' > x
    from_right = torch.flip(torch.cummin(torch.flip(target, [-1]), dim=-1).values, [-1])
    beyond = torch.cat((from_right[..., 1:], torch.full_like(from_right[..., :1], float("inf"))), dim=-1)
    return beyond <= target


def visible_mask(disparity: torch.Tensor) -> torch.Tensor:
    """B×H×W bool: left pixels whose match lies inside the right view and is not occluded (no gradient)."""
    d = disparity.detach()
    src = torch.arange(d.shape[-1], device=d.device, dtype=d.dtype) - d
    return (src >= 0) & (src <= d.shape[-1] - 1) & ~occlusion_mask(d)


def ssim_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(1 − SSIM)/2 per pixel and channel on 3×3 windows (reflection-padded), in [0, 1].

    x, y: B×C×H×W in [0, 1]. Returns B×C×H×W. Two constant images a and b give
    1/2 − (2ab + C1)/(2(a² + b² + C1)) (no variance, so only the luminance term is left).
    """
    xp, yp = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(xp, 3, 1), F.avg_pool2d(yp, 3, 1)
    sigma_x = F.avg_pool2d(xp * xp, 3, 1) - mu_x * mu_x
    sigma_y = F.avg_pool2d(yp * yp, 3, 1) - mu_y * mu_y
    sigma_xy = F.avg_pool2d(xp * yp, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + _C1) * (2 * sigma_xy + _C2)
    den = (mu_x * mu_x + mu_y * mu_y + _C1) * (sigma_x + sigma_y + _C2)
    return torch.clamp((1 - num / den) / 2, 0.0, 1.0)


def photometric_error(left: torch.Tensor, rebuilt: torch.Tensor, alpha: float = SSIM_ALPHA) -> torch.Tensor:
    """α·(1 − SSIM)/2 + (1 − α)·|left − rebuilt|, each averaged over channels: B×3×H×W → B×H×W."""
    l1 = (left - rebuilt).abs().mean(1)
    return alpha * ssim_distance(left, rebuilt).mean(1) + (1 - alpha) * l1


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` where ``mask``; 0 (attached to the graph) where nothing is left."""
    if not bool(mask.any()):
        return values.sum() * 0.0
    return values[mask].mean()


def photometric_loss(
    left: torch.Tensor,
    right: torch.Tensor,
    disparity: torch.Tensor,
    weight_mask: torch.Tensor | None = None,
    alpha: float = SSIM_ALPHA,
) -> torch.Tensor:
    """The photometric reconstruction loss of the left view from the right through ``disparity``.

    Args:
        left, right: B×3×H×W RGB in [0, 1].
        disparity: B×H×W predicted left-view disparity, px (the gradient flows through the warp).
        weight_mask: B×H×W bool, the pixels allowed to teach (e.g. :func:`uncertainty_gate`);
            None: all. Out-of-view and occluded pixels (of this disparity) are excluded always.
        alpha: the SSIM share.

    Returns:
        scalar: the mean error over the kept pixels (0, attached, when none is kept).
    """
    rebuilt, _ = warp_right_to_left(right, disparity)
    keep = visible_mask(disparity)
    if weight_mask is not None:
        keep = keep & weight_mask
    return _masked_mean(photometric_error(left, rebuilt, alpha), keep)


def smoothness_loss(
    disparity: torch.Tensor, image: torch.Tensor, weight_mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Edge-aware smoothness: mean |∂d*|·exp(−|∂I|) along x plus the same along y.

    d* is the disparity divided by its image's mean (Monodepth2), so the term has no pull towards
    small disparities; |∂I| is the mean over channels of the image's forward difference. A
    disparity ramp d = a + s·x over a flat image costs s/mean(d); a step at an image edge costs
    less by exp(−edge contrast).

    Args:
        disparity: B×H×W px. image: B×3×H×W in [0, 1] (the left view).
        weight_mask: B×H×W bool; a difference counts where both its pixels are kept. None: all.

    Returns:
        scalar.
    """
    d = disparity / (disparity.mean(dim=(1, 2), keepdim=True) + 1e-7)
    dx = (d[:, :, 1:] - d[:, :, :-1]).abs()  # B×H×(W−1)
    dy = (d[:, 1:, :] - d[:, :-1, :]).abs()  # B×(H−1)×W
    ix = (image[:, :, :, 1:] - image[:, :, :, :-1]).abs().mean(1)
    iy = (image[:, :, 1:, :] - image[:, :, :-1, :]).abs().mean(1)
    cost_x, cost_y = dx * torch.exp(-ix), dy * torch.exp(-iy)
    if weight_mask is None:
        return cost_x.mean() + cost_y.mean()
    mx = weight_mask[:, :, 1:] & weight_mask[:, :, :-1]
    my = weight_mask[:, 1:, :] & weight_mask[:, :-1, :]
    return _masked_mean(cost_x, mx) + _masked_mean(cost_y, my)


def anchor_loss(
    named_parameters: Iterable[tuple[str, torch.Tensor]], start: Mapping[str, torch.Tensor]
) -> torch.Tensor:
    """Squared distance of the parameters from the starting weights, summed over every element (L2-SP).

    A sum, as Li et al. (ICML 2018) write it, so that each parameter's pull (2·weight·δ) does not
    depend on the size of the network.

    Args:
        named_parameters: the network's ``named_parameters()`` (those that train).
        start: name → the starting value (same shape, no gradient).

    Returns:
        scalar: Σ‖θ − θ₀‖²; n elements each moved by δ give n·δ².
    """
    total: torch.Tensor | None = None
    for name, p in named_parameters:
        sq = ((p - start[name].to(p.dtype)) ** 2).sum()
        total = sq if total is None else total + sq
    if total is None:
        raise ValueError("anchor_loss: no parameters")
    return total


@torch.no_grad()
def uncertainty_gate(uncertainty: torch.Tensor, max_px: float) -> torch.Tensor:
    """B×H×W bool: pixels whose predicted uncertainty (std, px) is at most ``max_px``; no gradient."""
    return uncertainty <= max_px
