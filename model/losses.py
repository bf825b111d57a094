"""Training losses: the reference loss (ARCHITECTURE.md §13, ``models/loss.py``) and an opt-in
sub-pixel distribution loss for the cascade stages (docs/training.md, "Sub-pixel rendering and
pixel locking").
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

__all__ = [
    "REFERENCE_WEIGHTS",
    "SUBPIXEL_MAX_SPREAD",
    "cfnet_loss",
    "cfnet_loss_terms",
    "stage_ground_truth",
    "subpixel_loss",
    "two_hot_target",
    "valid_mask",
    "within_span",
]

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


# ----------------------------------------------------------------------------- sub-pixel distribution loss

#: Ground-truth spread (max − min over the 2×2 full-resolution pixels a stage-grid sample reads, in
#: full-resolution px) beyond which the sample is a depth edge and gets no sub-pixel target: there the
#: interpolated value lies between two surfaces, on neither. 2 px is one s2 plane spacing. On the
#: photo_cpu_r3 scenes 1.5-2.7 % of 2×2 neighbourhoods span more than 1 px and at most 0.2 points
#: fewer more than 5 px (edges), while steep slopes span 0.5-1 px: the threshold keeps the slopes.
SUBPIXEL_MAX_SPREAD = 2.0


def _grid_taps(full: int, grid: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The two full-resolution indices and the weight of the second that align_corners=True reads.

    Grid index i sits at full-resolution position i·(full − 1)/(grid − 1), computed in integers
    (i·(full − 1) = q·(grid − 1) + r: position q + r/(grid − 1)) so that the ends land exactly on
    0 and full − 1. Returns (i0, i1, f), each (grid,): i1 = i0 + 1 where f > 0, else i0 (a tap of
    weight 0 must not make a sample invalid).
    """
    i = torch.arange(grid, device=device)
    if grid > 1:
        num = i * (full - 1)
        q = torch.div(num, grid - 1, rounding_mode="floor")
        f = (num - q * (grid - 1)).to(torch.float32) / (grid - 1)
    else:
        q, f = torch.zeros_like(i), torch.zeros(grid, device=device)
    i1 = torch.where(f > 0, torch.clamp(q + 1, max=full - 1), q)
    return q, i1, f


def stage_ground_truth(
    gt: torch.Tensor,
    grid_size: tuple[int, int],
    scale: int,
    max_disparity: float,
    max_spread: float | None = SUBPIXEL_MAX_SPREAD,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Full-resolution ground truth → a cascade stage's grid, the inverse of the network's upsampling.

    The network turns a stage value v(i, j) into full-resolution pixels with ``_to_full``: ×scale,
    bilinear, align_corners=True, so grid point (i, j) *is* the full-resolution position
    (i·(H−1)/(h−1), j·(W−1)/(w−1)) (e.g. 2.0079·j for W = 256, w = 128; not 2j + 0.5). The target
    of (i, j) is therefore the ground truth bilinearly interpolated at that position, divided by
    ``scale``. A sample is valid when every full-resolution pixel it reads with a non-zero weight
    passes the reference mask (0 < gt < max_disparity) and, unless ``max_spread`` is None, those
    pixels' ground truth spans at most ``max_spread`` full-resolution px (no depth edge).

    Args:
        gt: (B, H, W) ground-truth disparity, full-resolution px, 0 (or anything outside the range,
            inf and NaN included) = invalid.
        grid_size: (h, w) of the stage grid (H/2×W/2 for s2, H/4×W/4 for s3).
        scale: full-resolution px per grid px (2 for s2, 4 for s3).
        max_disparity: the reference mask's upper bound, full-resolution px.
        max_spread: the depth-edge threshold, full-resolution px (None: no edge test).

    Returns:
        (target (B, h, w) in grid px, float32; valid (B, h, w) bool). Invalid samples hold finite
        values (never NaN), so masking them out leaves no NaN in a gradient.
    """
    h, w = grid_size
    H, W = gt.shape[-2], gt.shape[-1]
    gt = gt.float()
    ok = valid_mask(gt, max_disparity)
    g = torch.where(ok, gt, torch.zeros_like(gt))  # finite everywhere: inf/NaN GT must not reach the lerp
    y0, y1, fy = _grid_taps(H, h, gt.device)
    x0, x1, fx = _grid_taps(W, w, gt.device)
    fy, fx = fy.view(1, h, 1), fx.view(1, 1, w)
    # the four taps (B, h, w): rows y0/y1, then columns x0/x1
    taps = [g[:, y][:, :, x] for y in (y0, y1) for x in (x0, x1)]
    oks = [ok[:, y][:, :, x] for y in (y0, y1) for x in (x0, x1)]
    top = taps[0] + fx * (taps[1] - taps[0])
    bottom = taps[2] + fx * (taps[3] - taps[2])
    target = (top + fy * (bottom - top)) / scale
    valid = oks[0] & oks[1] & oks[2] & oks[3]
    if max_spread is not None:
        stacked = torch.stack(taps)  # 4×B×h×w
        valid = valid & (stacked.amax(0) - stacked.amin(0) <= max_spread)
    return target, valid


def within_span(planes: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
    """bool (B, h, w): min_n planes ≤ disparity ≤ max_n planes. planes (B, N, h, w), disparity (B, h, w)."""
    return (disparity >= planes.amin(1)) & (disparity <= planes.amax(1))


def two_hot_target(planes: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
    """The "two-hot" distribution over hypothesis planes whose expectation is ``disparity``.

    The mass is split linearly between the two adjacent plane *values* that bracket the disparity,
    lower = max{d_n ≤ t} and upper = min{d_n > t}: (upper − t)/(upper − lower) on lower, the rest on
    upper, so Σ_n T_n·d_n = t exactly; t on a plane puts all mass there. A value held by several
    (repeated) planes shares its mass equally among them. Outside the span t is clamped to it first
    (the caller masks those pixels out; the result stays a finite distribution).

    Args:
        planes: (B, N, h, w) non-decreasing hypothesis disparities, grid px.
        disparity: (B, h, w) target disparity t, grid px.

    Returns:
        (B, N, h, w) float32 weights, ≥ 0, summing to 1 along dim 1. No gradient is needed through it.
    """
    d = planes.float()
    lo_span, hi_span = d.amin(1, keepdim=True), d.amax(1, keepdim=True)
    t = torch.minimum(torch.maximum(disparity.float().unsqueeze(1), lo_span), hi_span)  # B×1×h×w
    inf = torch.full_like(d, float("inf"))
    lower = torch.where(d <= t, d, -inf).amax(1, keepdim=True)  # finite: t ≥ min plane
    upper = torch.where(d > t, d, inf).amin(1, keepdim=True)  # inf when t is the top plane
    has_upper = torch.isfinite(upper)
    upper = torch.where(has_upper, upper, lower)
    gap = torch.where(has_upper, upper - lower, torch.ones_like(lower))  # > 0 where used
    w_hi = torch.where(has_upper, (t - lower) / gap, torch.zeros_like(t))
    is_lo = (d == lower).float()
    is_hi = ((d == upper) & has_upper).float()
    # each value's mass divided among the planes that hold it (counts ≥ 1 where the mask is set)
    lo_part = is_lo * ((1.0 - w_hi) / is_lo.sum(1, keepdim=True).clamp(min=1.0))
    hi_part = is_hi * (w_hi / is_hi.sum(1, keepdim=True).clamp(min=1.0))
    return lo_part + hi_part


def _value_log_prob(logits: torch.Tensor, planes: torch.Tensor) -> torch.Tensor:
    """log P(value of plane n) = log Σ_{m: d_m = d_n} softmax(logits)_m. (B, N, h, w) → (B, N, h, w).

    Repeated planes are one disparity: the loss must not care how the network splits a value's
    mass among its copies (the soft-argmin does not). Without repeats this is log_softmax.
    """
    same = planes.unsqueeze(2) == planes.unsqueeze(1)  # B×N×N×h×w: [n, m] = (d_n == d_m)
    masked = torch.where(same, logits.unsqueeze(1), float("-inf"))  # B×N×N×h×w
    return masked.logsumexp(2) - logits.logsumexp(1, keepdim=True)


def subpixel_loss(
    logits: torch.Tensor,
    planes: torch.Tensor,
    gt: torch.Tensor,
    scale: int,
    max_disparity: float,
    max_spread: float | None = SUBPIXEL_MAX_SPREAD,
) -> torch.Tensor:
    """Cross-entropy of a cascade stage's distribution against the two-hot target of the ground truth.

    Per valid sample: −Σ_n T_n·log P(d_n), with T = :func:`two_hot_target` of the ground truth on the
    stage grid (:func:`stage_ground_truth`) and P the softmax of ``logits`` pooled over repeated
    plane values. This is KL(T‖P) + H(T): it is minimal, equal to the entropy H(T), exactly at P = T,
    a distribution whose mean is the ground truth; a distribution peaked at the nearest plane (what
    a pixel-locked stage outputs) costs more. Samples whose ground truth is invalid, on a depth edge
    or outside the planes' span [min d_n, max d_n] are excluded.

    Args:
        logits: (B, N, h, w) the stage head's scores (any float dtype; computed in float32).
        planes: (B, N, h, w) the stage's hypothesis disparities, grid px (``StageDistribution.planes``).
        gt: (B, H, W) ground-truth disparity, full-resolution px, 0 = invalid.
        scale: full-resolution px per grid px (2 for s2, 4 for s3).
        max_disparity: the reference mask's bound, full-resolution px.
        max_spread: the depth-edge threshold of :func:`stage_ground_truth`, full-resolution px.

    Returns:
        scalar float32: the mean over valid samples, in nats. With no valid sample 0, kept attached to
        the graph (as :func:`cfnet_loss_terms` does).
    """
    if logits.shape != planes.shape or logits.dim() != 4:
        raise ValueError(f"logits {tuple(logits.shape)} and planes {tuple(planes.shape)} must be equal B×N×h×w")
    grid = (int(logits.shape[2]), int(logits.shape[3]))
    target, valid = stage_ground_truth(gt, grid, scale, max_disparity, max_spread)
    planes = planes.float().detach()
    valid = valid & within_span(planes, target)
    logits = logits.float()
    if not bool(valid.any()):
        return logits.sum() * 0.0
    with torch.no_grad():
        soft = two_hot_target(planes, target)  # B×N×h×w
    ce = -(soft * _value_log_prob(logits, planes)).sum(1)  # B×h×w nats
    return ce[valid].mean()
