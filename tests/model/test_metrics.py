"""Benchmark metrics and sparsification against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from model.metrics import (
    UNIFORM_LOCKING,
    ErrorCounts,
    FractionCounts,
    error_counts,
    fraction_counts,
    mean_of_images,
    sparsification,
    valid_pixels,
)


def test_metrics_by_hand() -> None:
    gt = np.array([[10.0, 100.0, 50.0, 0.0], [20.0, np.inf, 2.0, 40.0]])
    pred = np.array([[10.5, 104.0, 52.5, 7.0], [21.5, 3.0, 6.0, 40.0]])
    # valid: 10, 100, 50, 20, 2, 40 -> errors 0.5, 4, 2.5, 1.5, 4, 0
    c = error_counts(pred, gt)
    assert c.n == 6
    m = c.metrics()
    assert m["epe"] == pytest.approx(12.5 / 6)
    assert m["avg_error"] == m["epe"]
    assert m["bad0.5"] == pytest.approx(100 * 4 / 6)  # strictly above 0.5: the 0.5 error is not bad
    assert m["bad1"] == pytest.approx(100 * 4 / 6)  # 4, 2.5, 1.5, 4
    # the sub-pixel threshold apart from bad-1: errors 0.25, 0.75, 1.25 of 3 pixels
    sub = error_counts(np.array([[10.25, 20.75, 31.25]]), np.array([[10.0, 20.0, 30.0]])).metrics()
    assert sub["bad0.5"] == pytest.approx(100 * 2 / 3) and sub["bad1"] == pytest.approx(100 / 3)
    assert m["bad2"] == pytest.approx(100 * 3 / 6)  # 4, 2.5, 4
    assert m["bad3"] == pytest.approx(100 * 2 / 6)  # 4, 4
    # D1: > 3 px AND > 5 %: 4 on 100 is 4 % (no), 4 on 2 is 200 % (yes)
    assert m["d1"] == pytest.approx(100 * 1 / 6)


def test_mask_and_non_finite_prediction() -> None:
    gt = np.array([[5.0, 5.0]])
    c = error_counts(np.array([[np.nan, 5.0]]), gt)
    assert c.n == 2 and c.bad3 == 1 and not np.isfinite(c.metrics()["epe"])
    c2 = error_counts(np.array([[0.0, 5.0]]), gt, mask=np.array([[False, True]]))
    assert c2.n == 1 and c2.metrics()["epe"] == 0.0
    assert valid_pixels(np.array([0.0, -1.0, np.nan, 3.0])).tolist() == [False, False, False, True]
    assert np.isnan(ErrorCounts().metrics()["epe"])


def test_pooled_versus_mean_of_images() -> None:
    a = error_counts(np.array([[1.0, 1.0, 1.0]]), np.array([[2.0, 2.0, 2.0]]))  # epe 1 on 3 px
    b = error_counts(np.array([[5.0]]), np.array([[1.0]]))  # epe 4 on 1 px
    assert (a + b).metrics()["epe"] == pytest.approx(7 / 4)  # pooled over pixels
    assert mean_of_images([a.metrics(), b.metrics()])["epe"] == pytest.approx(2.5)


def test_sparsification_by_hand_and_oracle() -> None:
    err = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 10.0, 0.5, 0.5, 0.5, 0.5])
    perfect = sparsification(err, err, fractions=(0.0, 0.1, 0.5))
    assert perfect.epe == pytest.approx(perfect.oracle_epe)
    assert perfect.epe[0] == pytest.approx(22 / 10)
    assert perfect.epe[1] == pytest.approx(12 / 9)  # the 10 px pixel removed
    assert perfect.oracle_bad3[1] == pytest.approx(100 * 1 / 9)  # 4 is left
    assert perfect.ause_epe == pytest.approx(0.0)
    inverse = sparsification(err, -err, fractions=(0.0, 0.1, 0.5))
    assert inverse.epe[1] == pytest.approx(22 / 9)  # removing a 0-error pixel
    assert inverse.ause_epe > 0
    with pytest.raises(ValueError, match="fractions"):
        sparsification(err, err, fractions=(0.0, 1.0))


def test_fraction_counts_by_hand() -> None:
    # frac: 0.05 (bin 0, near 10), 0.95 (bin 9, near 12), 0.5 (bin 5), 0.25 (bin 2), 0.12 (bin 1);
    # mod 2: 0.05 (near even), 1.95 (near even), 1.5, 0.25, 1.12; NaN and masked-out values ignored
    d = np.array([[10.05, 11.95, 7.5, np.nan], [-0.75, 3.12, 99.0, 4.0]])
    mask = np.array([[True, True, True, True], [True, True, False, True]])
    c = fraction_counts(d, mask)
    assert c.n == 6 and c.near_integer == 3 and c.near_even == 3 and c.near_odd == 0
    np.testing.assert_array_equal(c.full, [2, 1, 1, 0, 0, 1, 0, 0, 0, 1])  # 4.0 and 10.05 in bin 0
    # frac(d/2): 0.025, 0.975, 0.75, 0.625 (-0.75 mod 2 = 1.25), 0.56, 0.0
    np.testing.assert_array_equal(c.half, [2, 0, 0, 0, 0, 1, 1, 1, 0, 1])
    m = c.metrics()
    assert m["locking"] == pytest.approx(0.5) and m["histogram"][0] == pytest.approx(2 / 6)
    assert sum(m["half_histogram"]) == pytest.approx(1.0)
    assert np.isnan(FractionCounts.empty().metrics()["locking"])


def test_fraction_counts_tell_locking_apart() -> None:
    rng = np.random.default_rng(0)
    uniform = fraction_counts(rng.uniform(0.0, 90.0, 200_000))
    assert uniform.metrics()["locking"] == pytest.approx(UNIFORM_LOCKING, abs=0.005)
    assert np.allclose(uniform.metrics()["histogram"], 0.1, atol=0.005)
    # snapped to full-resolution integers (± 0.05 px): frac(d/2) peaks at 0 and 0.5 alike
    full_lock = fraction_counts(np.round(rng.uniform(0.0, 90.0, 200_000)) + rng.uniform(-0.05, 0.05, 200_000))
    fm = full_lock.metrics()
    assert fm["locking"] == pytest.approx(1.0)
    assert fm["near_even"] == pytest.approx(0.5, abs=0.01) and fm["near_odd"] == pytest.approx(0.5, abs=0.01)
    # snapped to even integers (integer planes of a half-resolution stage, times 2): 0 only
    half_lock = fraction_counts(2.0 * np.round(rng.uniform(0.0, 45.0, 200_000)) + rng.uniform(-0.05, 0.05, 200_000))
    hm = half_lock.metrics()
    assert hm["near_even"] == pytest.approx(1.0) and hm["near_odd"] == 0.0
    assert hm["half_histogram"][4] + hm["half_histogram"][5] == 0.0
    # pooling adds counts, as the benchmarks pool pixels
    pooled = uniform + half_lock
    assert pooled.n == 400_000 and pooled.near_even == uniform.near_even + half_lock.near_even
