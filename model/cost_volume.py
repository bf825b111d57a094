"""Pure, device-agnostic cost-volume math of CFNet (ARCHITECTURE.md §4, §5).

Every function takes its device and dtype from its inputs. The order of floating-point
operations follows the reference on purpose: the cascade casts hypotheses to integers, so a
last-bit difference in a bound can move a plane (§16.11).

Notation: B batch, C channels, G groups, D dense planes, N hypothesis planes, H×W the grid of
the stage. Disparities are in pixels of that grid.
"""

from __future__ import annotations

import torch


def groupwise_correlation(fea1: torch.Tensor, fea2: torch.Tensor, num_groups: int) -> torch.Tensor:
    """Group-wise correlation: mean over each group's channels of fea1·fea2.

    fea1, fea2: B×C×H×W (C divisible by num_groups) → B×G×H×W.
    """
    B, C, H, W = fea1.shape
    if C % num_groups != 0:
        raise ValueError(f"{C} channels do not split into {num_groups} groups")
    return (fea1 * fea2).view([B, num_groups, C // num_groups, H, W]).mean(dim=2)


def build_gwc_volume(left: torch.Tensor, right: torch.Tensor, num_disp: int, num_groups: int) -> torch.Tensor:
    """Dense group-wise correlation volume over planes d = 0 … num_disp−1.

    left, right: B×C×H×W → B×G×D×H×W; columns x < d are zero (no right pixel to match).
    """
    B, _, H, W = left.shape
    volume = left.new_zeros([B, num_groups, num_disp, H, W])
    for i in range(num_disp):
        if i >= W:
            break
        if i > 0:
            volume[:, :, i, :, i:] = groupwise_correlation(left[:, :, :, i:], right[:, :, :, :-i], num_groups)
        else:
            volume[:, :, i, :, :] = groupwise_correlation(left, right, num_groups)
    return volume.contiguous()


def build_concat_volume(left: torch.Tensor, right: torch.Tensor, num_disp: int) -> torch.Tensor:
    """Dense concatenation volume [left | right shifted by d].

    left, right: B×C×H×W → B×2C×D×H×W; both halves are zero where x < d (unlike the cascade).
    """
    B, C, H, W = left.shape
    volume = left.new_zeros([B, 2 * C, num_disp, H, W])
    for i in range(num_disp):
        if i >= W:
            break
        if i > 0:
            volume[:, :C, i, :, i:] = left[:, :, :, i:]
            volume[:, C:, i, :, i:] = right[:, :, :, :-i]
        else:
            volume[:, :C, i, :, :] = left
            volume[:, C:, i, :, :] = right
    return volume.contiguous()


def disparity_regression(prob: torch.Tensor, num_disp: int) -> torch.Tensor:
    """Soft-argmin over dense planes: Σ_d p_d·d. prob: B×D×H×W → B×H×W."""
    values = torch.arange(0, num_disp, dtype=prob.dtype, device=prob.device).view(1, num_disp, 1, 1)
    return torch.sum(prob * values, 1, keepdim=False)


def disparity_variance(prob: torch.Tensor, num_disp: int, disparity: torch.Tensor) -> torch.Tensor:
    """Variance Σ_d p_d·(d − d̂)² over dense planes. prob B×D×H×W, disparity B×1×H×W → B×1×H×W."""
    values = torch.arange(0, num_disp, dtype=prob.dtype, device=prob.device).view(1, num_disp, 1, 1)
    values = (values - disparity) ** 2
    return torch.sum(prob * values, 1, keepdim=True)


def regression_over_samples(prob: torch.Tensor, samples: torch.Tensor) -> torch.Tensor:
    """Σ_n p_n·d_n over hypothesis planes. prob, samples: B×N×H×W → B×1×H×W."""
    return torch.sum(prob * samples, dim=1, keepdim=True)


def variance_over_samples(prob: torch.Tensor, samples: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
    """Σ_n p_n·(d̂ − d_n)². prob, samples B×N×H×W, disparity B×1×H×W → B×1×H×W."""
    values = (disparity - samples) ** 2
    return torch.sum(prob * values, 1, keepdim=True)


def search_bounds(
    disparity: torch.Tensor, std: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw bounds d̂ ∓ ((1+γ)·σ + β) on the coarse grid (§5.1); nothing clamps γ or β."""
    lo = disparity - (gamma + 1) * std - beta
    hi = disparity + (gamma + 1) * std + beta
    return lo, hi


def generate_search_range(
    sample_count: int, lo: torch.Tensor, hi: torch.Tensor, max_plane: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Widen ranges narrower than ``sample_count`` symmetrically, then clamp to [0, max_plane] (§5.3).

    lo, hi: B×1×H×W → (lo', hi') of the same shape. ``max_plane`` is maxdisp/2^s − 1.
    """
    lo_out = torch.clamp(lo - torch.clamp(sample_count - hi + lo, min=0) / 2.0, min=0, max=max_plane)
    hi_out = torch.clamp(hi + torch.clamp(sample_count - hi + lo, min=0) / 2.0, min=0, max=max_plane)
    return lo_out, hi_out


def uniform_samples(lo: torch.Tensor, hi: torch.Tensor, count: int) -> torch.Tensor:
    """``count`` interior samples lo + k·(hi − lo)/(count+1), k = 1…count. B×1×H×W → B×count×H×W."""
    multiplier = (hi - lo) / (count + 1)
    steps = torch.arange(1.0, count + 1, 1, device=lo.device, dtype=lo.dtype).view(count, 1, 1)
    return lo + multiplier * steps


def disparity_samples(lo: torch.Tensor, hi: torch.Tensor, count: int) -> torch.Tensor:
    """Integer hypothesis planes: [floor(lo), interior…, ceil(hi)], truncated to integers (§5.4).

    lo, hi: B×1×H×W → B×(count+2)×H×W float tensor holding non-decreasing integer values.
    """
    samples = uniform_samples(lo, hi, count)
    return torch.cat((torch.floor(lo), samples, torch.ceil(hi)), dim=1).long().to(lo.dtype)


def warp_right(left: torch.Tensor, right: torch.Tensor, samples: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Integer warp of the right features to each hypothesis (§5.5).

    left, right: B×C×H×W; samples: B×N×H×W integer-valued.
    Returns (warped_right, left_expanded), both B×C×N×H×W. warped_right[b,c,n,y,x] =
    right[b,c,y,x−d] where 0 ≤ x−d ≤ W−1, else 0; the left features are never masked.
    """
    B, C, H, W = right.shape
    N = samples.shape[1]
    x = torch.arange(0.0, W, device=left.device, dtype=samples.dtype).view(1, 1, 1, W)
    src = x - samples  # B×N×H×W
    index = torch.clamp(src, min=0, max=W - 1).long().unsqueeze(1).expand(B, C, N, H, W)
    right_exp = right.unsqueeze(2).expand(B, C, N, H, W)
    left_exp = left.unsqueeze(2).expand(B, C, N, H, W)
    warped = torch.gather(right_exp, dim=4, index=index)
    invalid = ((src < 0) | (src > W - 1)).unsqueeze(1)
    warped.masked_fill_(invalid, 0.0)  # in place: gather's result is ours, and a copy is the warp's largest cost
    return warped, left_exp


def groupwise_correlation_5d(fea1: torch.Tensor, fea2: torch.Tensor, num_groups: int) -> torch.Tensor:
    """Group-wise correlation per plane. fea1, fea2: B×C×N×H×W → B×G×N×H×W."""
    B, C, N, H, W = fea1.shape
    if C % num_groups != 0:
        raise ValueError(f"{C} channels do not split into {num_groups} groups")
    # contiguous() is a no-op for the reference warp; the gather warp gives a permuted view, and the
    # group mean must sum the channels in the same order either way.
    return (fea1 * fea2).contiguous().view([B, num_groups, C // num_groups, N, H, W]).mean(dim=2)


def build_cascade_volume(
    left_gw: torch.Tensor,
    right_gw: torch.Tensor,
    left_cat: torch.Tensor,
    right_cat: torch.Tensor,
    samples: torch.Tensor,
    num_groups: int,
    gather: bool = False,
) -> torch.Tensor:
    """Cascade volume [gwc (G) | left concat | warped right concat | d_n] (§5.6).

    left_gw, right_gw: B×Cg×H×W; left_cat, right_cat: B×Cc×H×W; samples: B×N×H×W.
    Returns B×(G + 2·Cc + 1)×N×H×W. ``gather`` warps with :func:`warp_right_gather` (same values).
    """
    warp = warp_right_gather if gather else warp_right
    warped_cat, left_cat_exp = warp(left_cat, right_cat, samples)
    concat = torch.cat((left_cat_exp, warped_cat), dim=1)
    warped_gw, left_gw_exp = warp(left_gw, right_gw, samples)
    gwc = groupwise_correlation_5d(left_gw_exp, warped_gw, num_groups)
    return torch.cat((gwc, concat, samples.unsqueeze(1)), dim=1)


# --------------------------------------------------------------------------- exporter-friendly forms
#
# The functions below compute the same volumes as the ones above with operations whose shapes follow
# the input symbolically: no Python loop that stops at the map width, no in-place slice assignment,
# no gather index expanded over the channels. ``torch.export`` (and so ``torch.onnx.export``) can
# trace them with a dynamic batch, height and width; ONNX runtimes get one Gather per volume
# instead of an int64 index the size of the whole volume. CFNet uses them when its
# ``export_friendly`` flag is set (model.export sets it); tests/model/test_cost_volume.py checks
# them against the reference forms above.


def gather_columns(features: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
    """Read ``features`` at integer columns: out[b,c,n,y,x] = features[b,c,y,source[b,n,y,x]].

    features: B×C×H×W; source: B×N×H×W integer-valued, already clamped into [0, W−1].
    Returns B×C×N×H×W (a permuted view, channels innermost in memory).
    The read is one row gather on a (B·H·W)×C table, so the index is B×N×H×W, not B×C×N×H×W.
    """
    B, C, H, W = features.shape
    N = source.shape[1]
    rows = torch.arange(B, device=features.device).view(B, 1, 1, 1) * H + torch.arange(H, device=features.device).view(
        1, 1, H, 1
    )  # B×1×H×1: index of the row (b, y)
    flat_index = (rows * W + source.long()).reshape(-1)  # B·N·H·W
    table = features.permute(0, 2, 3, 1).reshape(B * H * W, C)
    return table.index_select(0, flat_index).reshape(B, N, H, W, C).permute(0, 4, 1, 2, 3)


def warp_right_gather(
    left: torch.Tensor, right: torch.Tensor, samples: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`warp_right` as a row gather: the same values (pure copies), exporter-friendly.

    left, right: B×C×H×W; samples: B×N×H×W integer-valued and ≥ 0 (as the cascade's planes are).
    Returns (warped_right, left_expanded), both B×C×N×H×W.
    """
    B, C, H, W = right.shape
    N = samples.shape[1]
    x = torch.arange(W, device=left.device).to(samples.dtype).view(1, 1, 1, W)
    src = x - samples  # B×N×H×W
    # x − d ≤ x ≤ W−1 for d ≥ 0, so the reference's upper clamp is a no-op; the lower one is not.
    index = torch.clamp(src, min=0)
    warped = gather_columns(right, index)
    warped = warped.masked_fill((src < 0).unsqueeze(1), 0.0)
    return warped, left.unsqueeze(2).expand(B, C, N, H, W)


def _dense_planes(left: torch.Tensor, num_disp: int) -> torch.Tensor:
    """Planes d = 0 … num_disp−1 as a B×num_disp×H×W float tensor (the dense volumes' 'samples')."""
    B, _, H, W = left.shape
    d = torch.arange(num_disp, device=left.device).to(left.dtype).view(1, num_disp, 1, 1)
    return d.expand(B, num_disp, H, W)


def build_gwc_volume_gather(left: torch.Tensor, right: torch.Tensor, num_disp: int, num_groups: int) -> torch.Tensor:
    """:func:`build_gwc_volume` from one column gather. left, right: B×C×H×W → B×G×D×H×W.

    The right features read at x − d are zero where x < d, so the products (and the group means)
    are zero there as in the reference; planes d ≥ W are all zero.
    """
    warped, left_exp = warp_right_gather(left, right, _dense_planes(left, num_disp))
    B, C, D, H, W = warped.shape
    # contiguous in the reference layout first, so the group mean sums its channels in the same order
    prod = (left_exp * warped).contiguous()
    return prod.view(B, num_groups, C // num_groups, D, H, W).mean(dim=2)


def build_concat_volume_gather(left: torch.Tensor, right: torch.Tensor, num_disp: int) -> torch.Tensor:
    """:func:`build_concat_volume` from one column gather. left, right: B×C×H×W → B×2C×D×H×W.

    Both halves are zero where x < d (the right half because the gather reads outside the map).
    """
    planes = _dense_planes(left, num_disp)
    warped, left_exp = warp_right_gather(left, right, planes)
    W = left.shape[3]
    x = torch.arange(W, device=left.device).to(left.dtype).view(1, 1, 1, 1, W)
    left_masked = left_exp.masked_fill(x < planes.unsqueeze(1), 0.0)
    return torch.cat((left_masked, warped), dim=1).contiguous()
