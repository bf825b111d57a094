"""Disparity error metrics as the stereo benchmarks define them, and uncertainty sparsification.

Per pixel the error is e = |d̂ − d| in pixels, over valid ground truth only (finite and > 0, and inside
an optional extra mask). Metrics:

* ``epe``: mean e ("end-point error"; for 1-D disparity this *is* Middlebury's and ETH3D's "avgerr",
  reported again as ``avg_error`` under that name);
* ``d1``: % of pixels with e > 3 px **and** e > 5 % of d (KITTI 2015's D1);
* ``bad0.5``, ``bad1``, ``bad2``, ``bad3``: % of pixels with e > 0.5, 1, 2, 3 px (Middlebury/ETH3D
  "bad 0.5", "bad 1.0" ...; the sub-pixel thresholds are where pixel locking shows).

Pixel locking (:func:`fraction_counts`): the histogram of the fractional part of the *predicted*
disparity. Ground truth of a real scene has uniform fractions; a network that snaps to integer
disparities piles its fractions up near 0 and 1, which bad-1 punishes even when the integer is right.

Aggregation over a dataset pools pixels (sums of counts over all images, then ratios), as the KITTI
devkit does; the mean of per-image values is available too (:func:`mean_of_images`).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields

import numpy as np

__all__ = [
    "DEFAULT_FRACTIONS",
    "UNIFORM_LOCKING",
    "ErrorCounts",
    "FractionCounts",
    "SparsificationCurve",
    "error_counts",
    "fraction_counts",
    "mean_of_images",
    "sparsification",
    "valid_pixels",
]

DEFAULT_FRACTIONS: tuple[float, ...] = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5)

#: share of pixels within 0.1 px of an integer when the fractional parts are uniform
UNIFORM_LOCKING = 0.2


def valid_pixels(gt: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """bool (H, W): finite, positive ground truth (and ``mask`` if given)."""
    valid = np.isfinite(gt) & (gt > 0)
    if mask is not None:
        valid &= mask.astype(bool)
    return valid


@dataclass
class ErrorCounts:
    """Sufficient statistics of one image or a pooled set: pixel counts and the error sum."""

    n: int = 0
    abs_sum: float = 0.0
    bad05: int = 0
    bad1: int = 0
    bad2: int = 0
    bad3: int = 0
    d1: int = 0

    def __add__(self, other: ErrorCounts) -> ErrorCounts:
        return ErrorCounts(**{f.name: getattr(self, f.name) + getattr(other, f.name) for f in fields(self)})

    def metrics(self) -> dict[str, float]:
        """epe and avg_error in px, d1 and bad* in %; NaN when there is no valid pixel."""
        if self.n == 0:
            nan = float("nan")
            return {"epe": nan, "d1": nan, "bad0.5": nan, "bad1": nan, "bad2": nan, "bad3": nan, "avg_error": nan}
        epe = self.abs_sum / self.n
        pct = 100.0 / self.n
        return {
            "epe": epe,
            "d1": self.d1 * pct,
            "bad0.5": self.bad05 * pct,
            "bad1": self.bad1 * pct,
            "bad2": self.bad2 * pct,
            "bad3": self.bad3 * pct,
            "avg_error": epe,
        }


def error_counts(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> ErrorCounts:
    """Counts for one image.

    Args:
        pred: (H, W) predicted disparity, pixels.
        gt: (H, W) ground truth, pixels; non-finite or <= 0 is invalid.
        mask: optional (H, W) bool, further restricting the evaluated pixels.
    """
    if pred.shape != gt.shape:
        raise ValueError(f"prediction shape {pred.shape} != ground truth shape {gt.shape}")
    valid = valid_pixels(gt, mask)
    d = gt[valid].astype(np.float64)
    e = np.abs(pred[valid].astype(np.float64) - d)
    e = np.where(np.isfinite(e), e, np.inf)  # a non-finite prediction counts as a large error
    return ErrorCounts(
        n=int(valid.sum()),
        abs_sum=float(e.sum()),
        bad05=int((e > 0.5).sum()),
        bad1=int((e > 1.0).sum()),
        bad2=int((e > 2.0).sum()),
        bad3=int((e > 3.0).sum()),
        d1=int(((e > 3.0) & (e > 0.05 * d)).sum()),
    )


@dataclass
class FractionCounts:
    """Pooled histograms of the fractional part of disparity: the pixel-locking statistics.

    ``full`` counts frac(d) in ``bins`` equal bins of [0, 1); ``half`` counts frac(d / 2), the
    fraction in units of 2 px. CFNet's last stage works at 1/2 resolution on integer planes, i.e.
    on *even* full-resolution disparities: a lock to those planes piles ``half`` up at 0 only, while
    a lock to full-resolution integers (a rendering cue) piles it up at 0 and at 0.5 alike.

    Attributes:
        full, half: (bins,) int64 counts.
        n: pixels counted (finite disparities inside the mask).
        near_integer: pixels with frac(d) in [0, 0.1) or [0.9, 1): within 0.1 px of an integer.
        near_even, near_odd: within 0.1 px of an even / an odd integer (d mod 2 near 0 / near 1).
    """

    full: np.ndarray
    half: np.ndarray
    n: int = 0
    near_integer: int = 0
    near_even: int = 0
    near_odd: int = 0

    @classmethod
    def empty(cls, bins: int = 10) -> FractionCounts:
        """No pixels yet: the start of a pooled sum."""
        return cls(np.zeros(bins, np.int64), np.zeros(bins, np.int64))

    def __add__(self, other: FractionCounts) -> FractionCounts:
        if self.full.shape != other.full.shape:
            raise ValueError(f"cannot pool {self.full.size}-bin and {other.full.size}-bin histograms")
        return FractionCounts(
            self.full + other.full,
            self.half + other.half,
            self.n + other.n,
            self.near_integer + other.near_integer,
            self.near_even + other.near_even,
            self.near_odd + other.near_odd,
        )

    def metrics(self) -> dict[str, float | list[float]]:
        """Shares (0-1): ``histogram`` and ``half_histogram`` (per bin), ``locking`` (within 0.1 px of
        an integer; :data:`UNIFORM_LOCKING` = 0.2 for uniform fractions), ``near_even`` and
        ``near_odd`` (0.1 each for uniform), and ``pixels``. NaN shares when there is no pixel.
        """
        if self.n == 0:
            nan = float("nan")
            bins = int(self.full.size)
            return {
                "histogram": [nan] * bins,
                "half_histogram": [nan] * bins,
                "locking": nan,
                "near_even": nan,
                "near_odd": nan,
                "pixels": 0.0,
            }
        return {
            "histogram": [float(c) / self.n for c in self.full],
            "half_histogram": [float(c) / self.n for c in self.half],
            "locking": self.near_integer / self.n,
            "near_even": self.near_even / self.n,
            "near_odd": self.near_odd / self.n,
            "pixels": float(self.n),
        }


def fraction_counts(disparity: np.ndarray, mask: np.ndarray | None = None, bins: int = 10) -> FractionCounts:
    """Histograms of frac(d) and frac(d / 2) over the masked, finite pixels of one disparity map.

    Args:
        disparity: (H, W) (or any shape) disparity, px: a prediction, or ground truth for reference.
        mask: optional bool array of the same shape: the pixels to count (e.g. valid ground truth).
        bins: number of equal bins over [0, 1).
    """
    d = np.asarray(disparity, dtype=np.float64)
    keep = np.isfinite(d)
    if mask is not None:
        if mask.shape != d.shape:
            raise ValueError(f"mask shape {mask.shape} != disparity shape {d.shape}")
        keep &= mask.astype(bool)
    d = d[keep]
    frac = d - np.floor(d)  # in [0, 1), also for negative values
    two = d - 2.0 * np.floor(d / 2.0)  # d mod 2, in [0, 2)
    # min(): a value a rounding step below 1.0 must not land in a bin past the last
    full = np.bincount(np.minimum((frac * bins).astype(np.int64), bins - 1), minlength=bins)
    half = np.bincount(np.minimum((two * (bins / 2.0)).astype(np.int64), bins - 1), minlength=bins)
    return FractionCounts(
        full=full.astype(np.int64),
        half=half.astype(np.int64),
        n=int(d.size),
        near_integer=int(((frac < 0.1) | (frac >= 0.9)).sum()),
        near_even=int(((two < 0.1) | (two >= 1.9)).sum()),
        near_odd=int(((two >= 0.9) & (two < 1.1)).sum()),
    )


def mean_of_images(per_image: Iterable[dict[str, float]]) -> dict[str, float]:
    """Average of per-image metric dicts (each image weighted equally; NaN images skipped)."""
    rows = list(per_image)
    if not rows:
        return {}
    keys = rows[0].keys()
    return {k: float(np.nanmean([r[k] for r in rows])) if rows else float("nan") for k in keys}


@dataclass
class SparsificationCurve:
    """Error after removing the most uncertain fraction of pixels, beside the oracle.

    Attributes:
        fractions: removed fractions in [0, 1).
        epe, bad3: by uncertainty (remove the highest-uncertainty pixels first).
        oracle_epe, oracle_bad3: by the true error (remove the largest errors first).
        ause_epe: area between the two EPE curves over ``fractions`` (trapezoid; 0 is perfect ranking).
    """

    fractions: list[float]
    epe: list[float]
    bad3: list[float]
    oracle_epe: list[float]
    oracle_bad3: list[float]
    ause_epe: float


def _curve(err: np.ndarray, order: np.ndarray, fractions: Sequence[float]) -> tuple[list[float], list[float]]:
    """EPE and bad-3 of ``err`` after dropping the first round(f·n) pixels of ``order``."""
    n = err.size
    ranked = err[order]
    # suffix sums give the kept set's statistics for every cut in O(n)
    suffix_sum = np.concatenate([np.cumsum(ranked[::-1])[::-1], [0.0]])
    suffix_bad = np.concatenate([np.cumsum((ranked > 3.0)[::-1])[::-1], [0]])
    epe, bad3 = [], []
    for f in fractions:
        cut = min(round(f * n), n - 1)
        kept = n - cut
        epe.append(float(suffix_sum[cut] / kept))
        bad3.append(float(100.0 * suffix_bad[cut] / kept))
    return epe, bad3


def sparsification(
    errors: np.ndarray, uncertainty: np.ndarray, fractions: Sequence[float] = DEFAULT_FRACTIONS
) -> SparsificationCurve:
    """Sparsification curve of pooled valid pixels.

    Args:
        errors: (N,) absolute disparity errors, px, of the valid pixels.
        uncertainty: (N,) the model's uncertainty of the same pixels (any monotone score; CFNet's std, px).
        fractions: fractions of pixels to remove, each in [0, 1).
    """
    err = np.asarray(errors, dtype=np.float64).ravel()
    unc = np.asarray(uncertainty, dtype=np.float64).ravel()
    if err.shape != unc.shape:
        raise ValueError(f"errors {err.shape} and uncertainty {unc.shape} differ in size")
    if err.size == 0:
        raise ValueError("sparsification needs at least one valid pixel")
    if any(not 0.0 <= f < 1.0 for f in fractions):
        raise ValueError(f"fractions must lie in [0, 1), got {list(fractions)}")
    by_unc = np.argsort(-unc, kind="stable")
    by_err = np.argsort(-err, kind="stable")
    epe, bad3 = _curve(err, by_unc, fractions)
    oepe, obad3 = _curve(err, by_err, fractions)
    gap = np.asarray(epe) - np.asarray(oepe)
    ause = float(np.trapezoid(gap, np.asarray(fractions))) if len(fractions) > 1 else 0.0
    return SparsificationCurve(list(fractions), epe, bad3, oepe, obad3, ause)
