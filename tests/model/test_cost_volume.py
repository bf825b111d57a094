"""The pure cost-volume functions against small hand-computed cases."""

from __future__ import annotations

import torch

from model import cost_volume as cv


def test_groupwise_correlation_is_group_mean_of_products() -> None:
    a = torch.arange(8, dtype=torch.float32).view(1, 4, 1, 2)  # channels (0,1),(2,3),(4,5),(6,7)
    b = torch.ones(1, 4, 1, 2) * 2
    out = cv.groupwise_correlation(a, b, 2)
    # group 0 = channels 0,1: mean(2*[0,2]) = 2 at x=0 and mean(2*[1,3]) = 4 at x=1
    assert out.shape == (1, 2, 1, 2)
    assert torch.equal(out[0, 0, 0], torch.tensor([2.0, 4.0]))
    assert torch.equal(out[0, 1, 0], torch.tensor([10.0, 12.0]))


def test_gwc_volume_shifts_right_and_zeros_invalid_columns() -> None:
    left = torch.tensor([[[[1.0, 2.0, 3.0, 4.0]]]])  # B1 C1 H1 W4
    right = torch.tensor([[[[10.0, 20.0, 30.0, 40.0]]]])
    vol = cv.build_gwc_volume(left, right, 3, 1)
    assert vol.shape == (1, 1, 3, 1, 4)
    assert vol[0, 0, 0, 0].tolist() == [10.0, 40.0, 90.0, 160.0]
    assert vol[0, 0, 1, 0].tolist() == [0.0, 20.0, 60.0, 120.0]  # left(x)·right(x−1)
    assert vol[0, 0, 2, 0].tolist() == [0.0, 0.0, 30.0, 80.0]


def test_concat_volume_zeroes_both_halves_where_x_below_d() -> None:
    left = torch.tensor([[[[1.0, 2.0, 3.0]]]])
    right = torch.tensor([[[[7.0, 8.0, 9.0]]]])
    vol = cv.build_concat_volume(left, right, 2)
    assert vol.shape == (1, 2, 2, 1, 3)
    assert vol[0, 0, 1, 0].tolist() == [0.0, 2.0, 3.0]
    assert vol[0, 1, 1, 0].tolist() == [0.0, 7.0, 8.0]
    assert vol[0, :, 0, 0].tolist() == [[1.0, 2.0, 3.0], [7.0, 8.0, 9.0]]


def test_warp_is_integer_gather_with_right_masked_only() -> None:
    left = torch.tensor([[[[1.0, 2.0, 3.0, 4.0]]]])
    right = torch.tensor([[[[10.0, 20.0, 30.0, 40.0]]]])
    samples = torch.tensor([[[[0.0, 1.0, 2.0, 5.0]], [[3.0, 3.0, 3.0, 3.0]]]])  # B1 N2 H1 W4
    warped, left_exp = cv.warp_right(left, right, samples)
    assert warped.shape == (1, 1, 2, 1, 4)
    assert warped[0, 0, 0, 0].tolist() == [10.0, 10.0, 10.0, 0.0]  # x−d = 0,0,0,−2
    assert warped[0, 0, 1, 0].tolist() == [0.0, 0.0, 0.0, 10.0]
    assert left_exp[0, 0, 1, 0].tolist() == [1.0, 2.0, 3.0, 4.0]  # never masked


def test_cascade_volume_channel_order() -> None:
    torch.manual_seed(0)
    lg, rg = torch.randn(1, 8, 2, 5), torch.randn(1, 8, 2, 5)
    lc, rc = torch.randn(1, 3, 2, 5), torch.randn(1, 3, 2, 5)
    samples = torch.tensor([0.0, 1.0, 2.0]).view(1, 3, 1, 1).expand(1, 3, 2, 5).contiguous()
    vol = cv.build_cascade_volume(lg, rg, lc, rc, samples, 4)
    assert vol.shape == (1, 4 + 3 + 3 + 1, 3, 2, 5)
    # plane d=1 at x=3: gwc group 0 = mean(lg[0:2,x=3]*rg[0:2,x=2])
    assert torch.allclose(vol[0, 0, 1, :, 3], (lg[0, 0:2, :, 3] * rg[0, 0:2, :, 2]).mean(0))
    assert torch.equal(vol[0, 4:7, 1, :, 3], lc[0, :, :, 3])
    assert torch.equal(vol[0, 7:10, 1, :, 3], rc[0, :, :, 2])
    assert torch.equal(vol[0, 7:10, 2, :, 1], torch.zeros(3, 2))  # x−d < 0
    assert torch.equal(vol[0, 10], samples[0])


def test_soft_argmin_and_variance() -> None:
    p = torch.tensor([0.25, 0.5, 0.25, 0.0]).view(1, 4, 1, 1)
    d = cv.disparity_regression(p, 4)
    assert torch.allclose(d, torch.tensor([[[1.0]]]))
    v = cv.disparity_variance(p, 4, d.unsqueeze(1))
    assert torch.allclose(v, torch.tensor(0.5).view(1, 1, 1, 1))  # 0.25·1 + 0 + 0.25·1
    onehot = torch.tensor([0.0, 0.0, 1.0, 0.0]).view(1, 4, 1, 1)
    assert cv.disparity_variance(onehot, 4, cv.disparity_regression(onehot, 4).unsqueeze(1)).item() == 0.0


def test_regression_and_variance_over_samples() -> None:
    samples = torch.tensor([3.0, 4.0, 7.0]).view(1, 3, 1, 1)
    p = torch.tensor([0.5, 0.0, 0.5]).view(1, 3, 1, 1)
    d = cv.regression_over_samples(p, samples)
    assert d.item() == 5.0
    assert cv.variance_over_samples(p, samples, d).item() == 4.0
    onehot = torch.tensor([0.0, 1.0, 0.0]).view(1, 3, 1, 1)
    assert cv.variance_over_samples(onehot, samples, cv.regression_over_samples(onehot, samples)).item() == 0.0


def test_search_range_widening_and_clamping() -> None:
    lo = torch.tensor([10.3, 60.0, 20.0]).view(1, 1, 1, 3)
    hi = torch.tensor([12.1, 61.0, 50.0]).view(1, 1, 1, 3)
    lo2, hi2 = cv.generate_search_range(15, lo, hi, 63)
    # width 1.8 < 15 → widened by 6.6 each side; [60,61] → [53,68] clamped to 63; wide range kept
    assert torch.allclose(lo2.flatten(), torch.tensor([3.7, 53.0, 20.0]))
    assert torch.allclose(hi2.flatten(), torch.tensor([18.7, 63.0, 50.0]))
    lo3, hi3 = torch.full((1, 1, 1, 1), 30.0), torch.full((1, 1, 1, 1), 28.0)
    inverted_lo, inverted_hi = cv.generate_search_range(15, lo3, hi3, 63)
    assert inverted_lo.item() == 21.5 and inverted_hi.item() == 36.5  # widened to exactly 15


def test_hypothesis_planes_match_reference_examples() -> None:
    # ARCHITECTURE.md §5.4: [10.3, 12.1] → [3.7, 18.7] → planes 3,4,…,17,19; [60,61] → clamped.
    lo = torch.tensor([10.3, 60.0]).view(1, 1, 1, 2)
    hi = torch.tensor([12.1, 61.0]).view(1, 1, 1, 2)
    lo2, hi2 = cv.generate_search_range(15, lo, hi, 63)
    planes = cv.disparity_samples(lo2, hi2, 14)
    assert planes.shape == (1, 16, 1, 2)
    assert planes[0, :, 0, 0].tolist() == [3.0, *range(4, 18), 19.0]
    assert planes[0, :, 0, 1].tolist() == [53, 53, 54, 55, 55, 56, 57, 57, 58, 59, 59, 60, 61, 61, 62, 63]
    assert torch.all(planes[:, 1:] >= planes[:, :-1])


def test_uniform_samples_interior_spacing() -> None:
    s = cv.uniform_samples(torch.zeros(1, 1, 1, 1), torch.full((1, 1, 1, 1), 11.0), 10)
    assert s.flatten().tolist() == [float(i) for i in range(1, 11)]


def test_search_bounds_apply_learned_scalars() -> None:
    d, s = torch.full((1, 1, 1, 1), 10.0), torch.full((1, 1, 1, 1), 2.0)
    lo, hi = cv.search_bounds(d, s, torch.tensor([0.5]), torch.tensor([1.0]))
    assert lo.item() == 10 - 1.5 * 2 - 1 and hi.item() == 10 + 1.5 * 2 + 1
