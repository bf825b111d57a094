"""The reference loss against hand-computed values; the sub-pixel distribution loss against its claims."""

from __future__ import annotations

import math

import pytest
import torch

from model.losses import (
    REFERENCE_WEIGHTS,
    cfnet_loss,
    cfnet_loss_terms,
    stage_ground_truth,
    subpixel_loss,
    two_hot_target,
    valid_mask,
    within_span,
)


def test_reference_weights() -> None:
    expected = (
        [0.5 * w for w in (0.5, 0.7, 1.0)] + [1.0 * w for w in (0.5, 0.7, 1.0)] + [2.0 * w for w in (0.5, 0.7, 1.0)]
    )
    assert pytest.approx(expected) == REFERENCE_WEIGHTS


def test_smooth_l1_by_hand() -> None:
    gt = torch.tensor([[[1.0, 2.0, 0.0, 10.0]]])  # 0 invalid, 10 >= maxdisp 8 ignored
    pred = torch.tensor([[[1.5, 5.0, 3.0, 0.0]]])
    # valid pixels: |0.5| -> 0.5*0.25 = 0.125 ; |3| -> 3 - 0.5 = 2.5 ; mean = 1.3125
    terms = cfnet_loss_terms([pred], gt, max_disparity=8)
    assert terms.tolist() == pytest.approx([1.3125])
    assert valid_mask(gt, 8).tolist() == [[[True, True, False, False]]]


def test_weighted_sum_over_nine_outputs() -> None:
    gt = torch.full((1, 2, 2), 4.0)
    outs = [gt + 0.1 * (i + 1) for i in range(9)]  # |e| = 0.1 (i+1) < 1 -> 0.5 e^2
    expected = sum(w * 0.5 * (0.1 * (i + 1)) ** 2 for i, w in enumerate(REFERENCE_WEIGHTS))
    assert float(cfnet_loss(outs, gt, 192)) == pytest.approx(expected, rel=1e-5)


def test_gradient_flows_and_empty_mask_is_zero() -> None:
    pred = torch.zeros(1, 2, 2, requires_grad=True)
    loss = cfnet_loss([pred] * 9, torch.zeros(1, 2, 2), 192)
    assert float(loss.detach()) == 0.0
    loss.backward()
    assert pred.grad is not None and float(pred.grad.abs().sum()) == 0.0
    p2 = torch.zeros(1, 1, 2, requires_grad=True)
    cfnet_loss_terms([p2], torch.tensor([[[2.0, 0.0]]]), 8).sum().backward()
    assert p2.grad is not None and p2.grad.tolist() == [[[-1.0, 0.0]]]  # d/dp of |p - 2| - 0.5 at p=0


def test_shape_and_count_checks() -> None:
    with pytest.raises(ValueError, match="shape"):
        cfnet_loss_terms([torch.zeros(1, 2, 3)], torch.zeros(1, 2, 2), 8)
    with pytest.raises(ValueError, match="weights"):
        cfnet_loss([torch.zeros(1, 2, 2)] * 3, torch.zeros(1, 2, 2), 8)


# ----------------------------------------------------------------------------- sub-pixel distribution loss


def _uniform_planes(lo: float, n: int, h: int, w: int) -> torch.Tensor:
    """(1, n, h, w): the integer planes lo, lo+1, …, lo+n−1 at every pixel (grid px)."""
    return (lo + torch.arange(n, dtype=torch.float32)).view(1, n, 1, 1).expand(1, n, h, w).clone()


def test_two_hot_target_has_the_ground_truth_as_its_mean() -> None:
    gen = torch.Generator().manual_seed(0)
    # non-decreasing integer planes with repeats and gaps, as the cascade makes them
    steps = torch.randint(0, 3, (2, 12, 5, 7), generator=gen).float()
    planes = 3.0 + torch.cumsum(steps, 1)
    lo, hi = planes.amin(1), planes.amax(1)
    t = lo + torch.rand(2, 5, 7, generator=gen) * (hi - lo)
    t[0, 0, 0] = lo[0, 0, 0]  # both ends of the span and a value on a plane are in span
    t[0, 0, 1] = hi[0, 0, 1]
    t[0, 0, 2] = planes[0, 4, 0, 2]
    target = two_hot_target(planes, t)
    assert torch.allclose((target * planes).sum(1), t, atol=1e-5)
    assert torch.allclose(target.sum(1), torch.ones_like(t), atol=1e-6) and bool((target >= 0).all())
    # the mass sits on the two plane values that bracket t: nothing below the lower, nothing above the upper
    below = torch.where(planes <= t.unsqueeze(1), planes, torch.full_like(planes, -1e9)).amax(1, keepdim=True)
    above = torch.where(planes > t.unsqueeze(1), planes, torch.full_like(planes, 1e9)).amin(1, keepdim=True)
    assert float(target[(planes < below) | (planes > above)].abs().max()) == 0.0
    assert target[0, :, 0, 2][planes[0, :, 0, 2] == planes[0, 4, 0, 2]].sum().item() == pytest.approx(1.0)
    # by hand: planes 3, 4, 5, 5, 6, 8; t = 5.5 → 0.5 on 5 (shared by its two planes), 0.5 on 6
    p = torch.tensor([3.0, 4, 5, 5, 6, 8]).view(1, 6, 1, 1)
    assert two_hot_target(p, torch.tensor([[[5.5]]])).flatten().tolist() == pytest.approx([0, 0, 0.25, 0.25, 0.5, 0])
    assert two_hot_target(p, torch.tensor([[[7.0]]])).flatten().tolist() == pytest.approx([0, 0, 0, 0, 0.5, 0.5])


def test_stage_ground_truth_inverts_the_networks_upsampling() -> None:
    """A planar surface sampled at the align_corners=True positions and upsampled back by the network's
    own ``_to_full`` is the ground truth again: the mapping is i·(W−1)/(w−1), not 2i or 2i + 1/2."""
    from model.cfnet import _to_full

    H, W = 64, 128
    y = torch.arange(H, dtype=torch.float32).view(H, 1)
    x = torch.arange(W, dtype=torch.float32).view(1, W)
    gt = (20.0 + 0.15 * x - 0.1 * y).unsqueeze(0)  # (1, H, W), px, slanted in x and y
    for scale in (2, 4):
        t, valid = stage_ground_truth(gt, (H // scale, W // scale), scale, 96)
        assert bool(valid.all())
        back = _to_full(t.unsqueeze(1), scale, (H, W))
        assert float((back - gt).abs().max()) < 1e-4, scale
    # by hand on the 1/2 grid: j = 1 sits at x = 127/63 = 2.016 px, i = 1 at y = 63/31 = 2.032 px
    t, _ = stage_ground_truth(gt, (32, 64), 2, 96)
    assert float(t[0, 1, 1]) == pytest.approx((20.0 + 0.15 * 127 / 63 - 0.1 * 63 / 31) / 2, abs=1e-5)
    assert float(t[0, 1, 1]) != pytest.approx((20.0 + 0.15 * 2.5 - 0.1 * 2.5) / 2, abs=1e-3)


def test_stage_ground_truth_masks_invalid_taps_and_depth_edges() -> None:
    cols = torch.arange(64) * 127 / 63  # full-resolution x of each 1/2-grid column (W = 128)
    rows = torch.arange(32) * 63 / 31

    def reads(pos: torch.Tensor, p: int) -> torch.Tensor:
        """bool: which grid samples read full-resolution index p with a non-zero weight."""
        return (pos.floor() == p) | ((pos.ceil() == p) & (pos != pos.floor()))

    gt = torch.full((1, 64, 128), 30.0)
    gt[0, 10, 40] = 0.0  # invalid (0)
    gt[0, 30, 80] = float("inf")  # invalid (>= max disparity), must not turn into NaN
    gt[0, 21, 61] = 0.0  # read by grid sample (10, 30) as its lower-right tap (rows 20-21, columns 60-61)
    c = int(cols[50].floor()) + 1  # grid column 50 reads full columns c − 1 and c
    gt[0, :, c:] = 60.0  # a depth edge of 30 px between full columns c − 1 and c
    t, valid = stage_ground_truth(gt, (32, 64), 2, 96)
    assert bool(torch.isfinite(t).all())
    expected = torch.zeros(32, 64, dtype=torch.bool)
    expected |= reads(rows, 10).view(32, 1) & reads(cols, 40).view(1, 64)
    expected |= reads(rows, 30).view(32, 1) & reads(cols, 80).view(1, 64)
    expected |= reads(rows, 21).view(32, 1) & reads(cols, 61).view(1, 64)
    assert bool(expected[10, 30])
    expected |= (reads(cols, c - 1) & reads(cols, c)).view(1, 64)
    assert 2 < int(expected.sum()) < 40
    assert torch.equal(~valid[0], expected)
    assert bool(torch.isfinite(t[valid]).all()) and set(t[valid].tolist()) <= {15.0, 30.0}
    # without the edge test only the invalid pixels' samples go
    _, no_edge_test = stage_ground_truth(gt, (32, 64), 2, 96, max_spread=None)
    assert int((~no_edge_test).sum()) == 3 and bool(no_edge_test[0, :, 50].all())


def _logits_of(prob: torch.Tensor) -> torch.Tensor:
    return torch.log(prob.clamp(min=1e-30))


def test_subpixel_loss_is_minimal_at_the_two_hot_distribution() -> None:
    h, w = 4, 6
    planes = _uniform_planes(0.0, 12, h, w)
    gt = torch.full((1, 2 * h, 2 * w), 2 * 5.3)  # fronto-parallel: 5.3 on the 1/2 grid everywhere
    target = two_hot_target(planes, torch.full((1, h, w), 5.3))
    entropy = -(0.7 * math.log(0.7) + 0.3 * math.log(0.3))
    at_target = subpixel_loss(_logits_of(target), planes, gt, 2, 96)
    assert float(at_target) == pytest.approx(entropy, abs=1e-5)
    # a pixel-locked distribution: 99 % on the nearest plane (5), the rest spread
    locked = torch.full((1, 12, h, w), 0.01 / 11)
    locked[:, 5] = 0.99
    assert float(subpixel_loss(_logits_of(locked), planes, gt, 2, 96)) > entropy + 0.5
    # its mean is 5.0x, close to 5.3, yet the loss tells it apart from the calibrated two-hot
    gen = torch.Generator().manual_seed(1)
    for _ in range(5):  # Gibbs: every other distribution costs more
        other = torch.randn(1, 12, h, w, generator=gen) * 3
        assert float(subpixel_loss(other, planes, gt, 2, 96)) > entropy
    # a near-target perturbation costs more too, by about its KL
    nudged = target * 0.98 + 0.02 / 12
    kl = float((target * (target.clamp(min=1e-30) / nudged).log()).sum(1).mean())
    assert float(subpixel_loss(_logits_of(nudged), planes, gt, 2, 96)) == pytest.approx(entropy + kl, abs=1e-5)


def test_subpixel_loss_pools_repeated_planes() -> None:
    planes = torch.tensor([3.0, 4, 5, 5, 6, 7]).view(1, 6, 1, 1).expand(1, 6, 2, 2).clone()
    gt = torch.full((1, 4, 4), 2 * 5.25)
    a = torch.tensor([0.0, 0.1, 0.3, 0.3, 0.2, 0.1]).view(1, 6, 1, 1).expand(1, 6, 2, 2)
    b = torch.tensor([0.0, 0.1, 0.55, 0.05, 0.2, 0.1]).view(1, 6, 1, 1).expand(1, 6, 2, 2)
    la, lb = subpixel_loss(_logits_of(a), planes, gt, 2, 96), subpixel_loss(_logits_of(b), planes, gt, 2, 96)
    # the soft-argmin sees the same distribution of values; so does the loss: −(0.75 ln 0.6 + 0.25 ln 0.2)
    assert float(la) == pytest.approx(float(lb), abs=1e-6)
    assert float(la) == pytest.approx(-(0.75 * math.log(0.6) + 0.25 * math.log(0.2)), abs=1e-5)


def test_subpixel_loss_excludes_invalid_and_out_of_span_pixels() -> None:
    h, w = 4, 6
    planes = _uniform_planes(10.0, 12, h, w)  # span [10, 21] grid px = [20, 42] full-resolution px
    gt = torch.full((1, 2 * h, 2 * w), 2 * 15.5)
    gt[0, :, :4] = 0.0  # invalid: grid columns 0 and 1 read them
    gt[0, :2, 6:] = 2 * 25.0  # out of span above (rows 0..1 of the full grid: grid row 0)
    t, valid = stage_ground_truth(gt, (h, w), 2, 96)
    keep = valid & within_span(planes, t)
    assert 0 < int(keep.sum()) < h * w and not bool(keep[0, :, :2].any()) and not bool(keep[0, 0, 3:].any())
    logits = torch.randn(1, 12, h, w, generator=torch.Generator().manual_seed(2), requires_grad=True)
    loss = subpixel_loss(logits, planes, gt, 2, 96)
    soft = two_hot_target(planes, t)
    by_hand = -(soft * torch.log_softmax(logits.detach(), 1)).sum(1)[keep].mean()
    assert float(loss.detach()) == pytest.approx(float(by_hand), abs=1e-5)
    loss.backward()
    assert logits.grad is not None
    assert float(logits.grad[0, :, ~keep[0]].abs().max()) == 0.0  # excluded pixels get no gradient
    assert float(logits.grad[0, :, keep[0]].abs().max()) > 0.0
    # nothing valid: zero, still attached
    empty = subpixel_loss(logits, planes, torch.zeros_like(gt), 2, 96)
    assert float(empty.detach()) == 0.0 and empty.requires_grad
    with pytest.raises(ValueError, match="B×N×h×w"):
        subpixel_loss(logits[:, :5], planes, gt, 2, 96)


def test_subpixel_loss_reaches_the_networks_parameters() -> None:
    from model.cfnet import CFNet
    from model.config import CFNetConfig

    torch.manual_seed(0)
    net = CFNet(CFNetConfig(max_disparity=64, activation="relu")).train()
    left, right = torch.randn(1, 3, 64, 128), torch.randn(1, 3, 64, 128)
    out = net.forward_train_with_distributions(left, right)
    assert out.s2.logits.shape == out.s2.planes.shape == (1, 12, 32, 64) and out.s2.scale == 2
    assert out.s3.logits.shape == out.s3.planes.shape == (1, 16, 16, 32) and out.s3.scale == 4
    assert torch.allclose(out.s2.prob.sum(1), torch.ones(1, 32, 64), atol=1e-5)
    # the same nine outputs as forward_train, and the final one is the s2 distribution's mean
    d2 = (out.s2.prob * out.s2.planes).sum(1, keepdim=True)
    from model.cfnet import _to_full

    assert torch.equal(_to_full(d2, 2, (64, 128)), out.disparities[8])
    # ... and the uncertainty is that distribution's std, at full resolution, as infer gives it
    std = ((out.s2.prob * (out.s2.planes - d2.detach()) ** 2).sum(1, keepdim=True)).sqrt()
    assert torch.allclose(_to_full(std, 2, (64, 128)), out.uncertainty, atol=1e-4)
    with torch.no_grad():
        net.eval()
        assert torch.allclose(
            net.forward_train_with_distributions(left, right).uncertainty, net.infer(left, right).uncertainty, atol=1e-5
        )
        net.train()
    # GT on the planes' span, so pixels are used whatever the random network chose
    gt = 2 * (out.s2.planes[:, 3:4] + 0.37)
    gt = torch.nn.functional.interpolate(gt, [64, 128], mode="bilinear", align_corners=True).squeeze(1).detach()
    loss = subpixel_loss(out.s2.logits, out.s2.planes, gt, 2, 64)
    loss.backward()
    grads = {n: p.grad for n, p in net.named_parameters()}
    for name in ("confidence_classif1_s2.2.weight", "confidence0_s2.0.0.weight", "feature_extraction.gw2.2.weight"):
        g = grads[name]
        assert g is not None and float(g.abs().sum()) > 0, name
    # planes are integers without a gradient: the term reaches the final stage and the features only
    for name in ("confidence_classif1_s3.2.weight", "classif2.2.weight", "confidence_classif0_s2.2.weight"):
        assert grads[name] is None, name
