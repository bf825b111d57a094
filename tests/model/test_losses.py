"""The reference loss against hand-computed values."""

from __future__ import annotations

import pytest
import torch

from model.losses import REFERENCE_WEIGHTS, cfnet_loss, cfnet_loss_terms, valid_mask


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
