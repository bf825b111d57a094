"""Benchmark metrics and sparsification against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from model.metrics import ErrorCounts, error_counts, mean_of_images, sparsification, valid_pixels


def test_metrics_by_hand() -> None:
    gt = np.array([[10.0, 100.0, 50.0, 0.0], [20.0, np.inf, 2.0, 40.0]])
    pred = np.array([[10.5, 104.0, 52.5, 7.0], [21.5, 3.0, 6.0, 40.0]])
    # valid: 10, 100, 50, 20, 2, 40 -> errors 0.5, 4, 2.5, 1.5, 4, 0
    c = error_counts(pred, gt)
    assert c.n == 6
    m = c.metrics()
    assert m["epe"] == pytest.approx(12.5 / 6)
    assert m["avg_error"] == m["epe"]
    assert m["bad1"] == pytest.approx(100 * 4 / 6)  # 4, 2.5, 1.5, 4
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
