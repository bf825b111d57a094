"""The adaptation losses, each on a case whose answer is known in closed form."""

from __future__ import annotations

import math

import pytest
import torch

from model.adapt.losses import (
    anchor_loss,
    occlusion_mask,
    photometric_error,
    photometric_loss,
    smoothness_loss,
    ssim_distance,
    uncertainty_gate,
    visible_mask,
    warp_right_to_left,
)


def _texture(h: int, w: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(1, 3, h, w, generator=g)


def _shifted_right(left: torch.Tensor, d: int) -> torch.Tensor:
    """The right view of a fronto-parallel plane at disparity d: right(x) = left(x + d)."""
    right = torch.zeros_like(left)
    right[..., : left.shape[-1] - d] = left[..., d:]
    return right


def test_warp_rebuilds_the_left_view_of_a_shifted_plane() -> None:
    left = _texture(8, 40)
    right = _shifted_right(left, 5)
    warped, in_view = warp_right_to_left(right, torch.full((1, 8, 40), 5.0))
    assert torch.equal(in_view[0, 0], torch.arange(40) >= 5)
    assert torch.allclose(warped[..., 5:], left[..., 5:], atol=1e-6)


def test_warp_interpolates_linearly_along_rows() -> None:
    # a linear ramp is rebuilt exactly at a fractional disparity: right(x) = x/10 → right(x − 2.25)
    ramp = (torch.arange(32, dtype=torch.float32) / 10).view(1, 1, 1, 32).expand(1, 3, 4, 32).contiguous()
    warped, in_view = warp_right_to_left(ramp, torch.full((1, 4, 32), 2.25))
    expected = ((torch.arange(32) - 2.25) / 10).view(1, 1, 1, 32).expand(1, 3, 4, 32)
    assert torch.allclose(warped[..., 3:], expected[..., 3:], atol=1e-5)
    assert not bool(in_view[..., :2].any()) and bool(in_view[..., 3:].all())
    # and the gradient reaches the disparity (the slope is -1/10 per px along x)
    d = torch.full((1, 4, 32), 2.25, requires_grad=True)
    warp_right_to_left(ramp, d)[0][..., 3:].sum().backward()
    assert d.grad is not None
    assert torch.allclose(d.grad[..., 3:], torch.full((1, 4, 29), -3 / 10), atol=1e-5)
    with pytest.raises(ValueError, match="B×H×W"):
        warp_right_to_left(ramp, torch.zeros(1, 32))


def test_occlusion_of_a_step_is_the_disparity_jump_wide() -> None:
    # background 2 px left of column 20, a nearer surface at 6 px from there on: 4 pixels hidden
    d = torch.where(torch.arange(40) < 20, 2.0, 6.0).view(1, 1, 40).expand(1, 3, 40)
    occ = occlusion_mask(d)
    assert torch.equal(occ[0, 0].nonzero().flatten(), torch.arange(16, 20))
    # slanted surfaces (|slope| < 1 px per px) hide nothing
    assert not bool(occlusion_mask((torch.arange(40) * 0.6).view(1, 1, 40)).any())
    assert not bool(occlusion_mask((30 - torch.arange(40) * 0.6).view(1, 1, 40)).any())
    vis = visible_mask(d)
    assert torch.equal(vis[0, 0], (torch.arange(40) >= 2) & ~((torch.arange(40) >= 16) & (torch.arange(40) < 20)))


def test_ssim_distance_of_constants_and_of_an_image_with_itself() -> None:
    a, b = 0.5, 0.6
    # in float64: float32's E[x²] − μ² of a constant is 6e-8, not 0, which moves SSIM by 3e-5
    f64 = torch.float64
    got = ssim_distance(torch.full((1, 3, 6, 6), a, dtype=f64), torch.full((1, 3, 6, 6), b, dtype=f64))
    c1 = 0.01**2
    expected = 0.5 - (2 * a * b + c1) / (2 * (a * a + b * b + c1))
    assert torch.allclose(got, torch.full_like(got, expected), atol=1e-10)
    x = _texture(16, 16)
    assert float(ssim_distance(x, x).abs().max()) < 1e-5
    # independent noise images are far from each other (SSIM near 0: distance near 1/2)
    assert 0.35 < float(ssim_distance(x, _texture(16, 16, seed=1)).mean()) < 0.65


def test_photometric_error_of_constants_is_the_weighted_formula() -> None:
    a, b = 0.5, 0.6
    f64 = torch.float64
    err = photometric_error(torch.full((1, 3, 6, 6), a, dtype=f64), torch.full((1, 3, 6, 6), b, dtype=f64))
    c1 = 0.01**2
    ssim_part = 0.5 - (2 * a * b + c1) / (2 * (a * a + b * b + c1))
    assert torch.allclose(err, torch.full((1, 6, 6), 0.85 * ssim_part + 0.15 * (b - a), dtype=f64), atol=1e-10)


def test_photometric_loss_is_zero_at_the_true_disparity_and_ignores_hidden_pixels() -> None:
    h, w = 12, 48
    left = _texture(h, w)
    right = _shifted_right(left, 4)
    d = torch.full((1, h, w), 4.0, requires_grad=True)
    # the first 4 columns have no match in the right view: garbage there must not count
    left_garbage = left.clone()
    left_garbage[..., :4] = 1.0 - left_garbage[..., :4]
    loss = photometric_loss(left_garbage, right, d)
    rebuilt, _ = warp_right_to_left(right, d.detach())
    err = photometric_error(left_garbage, rebuilt)
    assert float(err[..., :4].mean()) > 0.1
    # the loss is the mean over the visible pixels (columns 4 on), where the rebuilt view is exact
    # but for SSIM's 3×3 window at column 4, which reaches the garbage
    assert float(loss.detach()) == pytest.approx(float(err[..., 4:].mean()), rel=1e-6)
    assert float(err[..., 5:].abs().max()) < 1e-5
    assert float(loss.detach()) < 0.1 * float(err[..., :4].mean())
    # a wrong disparity costs (a random texture decorrelates within a pixel)
    wrong = photometric_loss(left, right, torch.full((1, h, w), 7.0))
    assert float(wrong) > 0.2
    # the mask keeps exactly what it says: one kept pixel's error is the loss
    keep = torch.zeros(1, h, w, dtype=torch.bool)
    keep[0, 6, 30] = True
    one = photometric_loss(left, right, torch.full((1, h, w), 7.0), weight_mask=keep)
    rebuilt, _ = warp_right_to_left(right, torch.full((1, h, w), 7.0))
    assert float(one) == pytest.approx(float(photometric_error(left, rebuilt)[0, 6, 30]), abs=1e-6)
    # nothing kept: 0, still attached to the graph
    none = photometric_loss(left, right, d, weight_mask=torch.zeros(1, h, w, dtype=torch.bool))
    assert float(none.detach()) == 0.0 and none.requires_grad


def test_photometric_loss_masks_the_occluded_band_of_a_step() -> None:
    # a nearer square (6 px) over a background at 2 px: the 4 columns left of it are not in the
    # right view; where they are replaced with garbage the loss at the true disparity stays ~0
    h, w = 16, 64
    bg, fg = _texture(h, w, 1), _texture(h, w, 2)
    d = torch.full((1, h, w), 2.0)
    d[:, :, 32:48] = 6.0
    right = torch.zeros(1, 3, h, w)
    for x in range(w):  # render the right view pixel by pixel, nearer surface last
        if x + 2 < w:
            right[..., x] = bg[..., x + 2]
    for x in range(32, 48):
        right[..., x - 6] = fg[..., x]
    left = bg.clone()
    left[..., 32:48] = fg[..., 32:48]
    occ = occlusion_mask(d)
    assert torch.equal(occ[0, 0].nonzero().flatten(), torch.arange(28, 32))
    rebuilt, _ = warp_right_to_left(right, d)
    err = photometric_error(left, rebuilt)
    kept = visible_mask(d)
    # away from SSIM's window at the mask's edges, the kept pixels are rebuilt exactly
    inner = kept.clone()
    inner[..., 26:34] = False
    inner[..., 46:50] = False
    inner[..., :4] = False
    assert float(err[inner].abs().max()) < 1e-5
    assert float(err[occ].mean()) > 0.1  # the hidden band is not the background: it would teach wrong


def test_smoothness_of_a_ramp_and_of_a_step_at_an_edge() -> None:
    h, w, s, a = 6, 20, 0.5, 10.0
    ramp = (a + s * torch.arange(w, dtype=torch.float32)).view(1, 1, w).expand(1, h, w)
    flat = torch.full((1, 3, h, w), 0.3)
    mean = a + s * (w - 1) / 2
    assert float(smoothness_loss(ramp, flat)) == pytest.approx(s / mean, rel=1e-5)
    # a step of disparity 10 → 20 at column 10: one difference per row, exp(−1) cheaper at an edge
    step = torch.where(torch.arange(w) < 10, 10.0, 20.0).view(1, 1, w).expand(1, h, w)
    edge = torch.where(torch.arange(w) < 10, 0.0, 1.0).view(1, 1, 1, w).expand(1, 3, h, w)
    plain = float(smoothness_loss(step, flat))
    assert plain == pytest.approx((10 / 15) / (w - 1), rel=1e-5)  # one jump of 10/mean in each row's 19
    assert float(smoothness_loss(step, edge)) == pytest.approx(plain * math.exp(-1.0), rel=1e-5)
    # mean-normalised: scaling the disparity changes nothing, so shrinking it is no way out
    assert float(smoothness_loss(3 * ramp, flat)) == pytest.approx(float(smoothness_loss(ramp, flat)), rel=1e-5)
    # masked: only differences between two kept pixels count (here: none across the step)
    keep = torch.ones(1, h, w, dtype=torch.bool)
    keep[..., 10] = False
    assert float(smoothness_loss(step, flat, keep)) == pytest.approx(0.0, abs=1e-7)


def test_anchor_is_the_summed_squared_move() -> None:
    net = torch.nn.Linear(3, 2)
    start = {n: p.detach().clone() for n, p in net.named_parameters()}
    assert float(anchor_loss(net.named_parameters(), start).detach()) == 0.0
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.1)
    loss = anchor_loss(net.named_parameters(), start)
    assert float(loss.detach()) == pytest.approx(8 * 0.01, rel=1e-5)  # 6 weights + 2 biases
    loss.backward()
    assert net.weight.grad is not None
    assert torch.allclose(net.weight.grad, torch.full((2, 3), 2 * 0.1), atol=1e-6)
    with pytest.raises(ValueError, match="no parameters"):
        anchor_loss([], start)


def test_uncertainty_gate_keeps_the_confident_pixels() -> None:
    std = torch.tensor([[[0.2, 0.9, 1.5], [3.0, 0.5, 1.0]]])
    assert torch.equal(uncertainty_gate(std, 1.0), torch.tensor([[[True, True, False], [False, True, True]]]))
