"""The evaluation loop: every method on every pair with ground truth, the benchmark metrics pooled
over pixels (as the KITTI devkit aggregates) and per image, pixel locking, and, for methods with an
uncertainty, the sparsification curve. Writing the results is :mod:`model.evaluate.report`."""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from model.data.datasets import StereoDataset
from model.evaluate.visualize import error_panel
from model.metrics import (
    DEFAULT_FRACTIONS,
    ErrorCounts,
    FractionCounts,
    SparsificationCurve,
    error_counts,
    fraction_counts,
    mean_of_images,
    sparsification,
    valid_pixels,
)

__all__ = ["Method", "MethodResult", "evaluate"]

logger = logging.getLogger(__name__)

# (predicted disparity, uncertainty or None) for a pair of uint8 RGB images
Method = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray | None]]


@dataclass
class MethodResult:
    """Results of one method over a dataset."""

    method: str
    pooled: dict[str, float]
    mean_of_images: dict[str, float]
    per_image: list[dict[str, Any]]
    seconds_per_pair: float
    sparsification: SparsificationCurve | None = None
    notes: dict[str, Any] = field(default_factory=dict)
    #: FractionCounts.metrics() of the predictions over valid pixels: frac(d) histograms, locking share
    pixel_locking: dict[str, Any] = field(default_factory=dict)


def _safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "pair"


def evaluate(
    dataset: StereoDataset,
    methods: dict[str, Method],
    max_pairs: int | None = None,
    out_dir: Path | None = None,
    max_disparity_vis: float = 128.0,
    fractions: Sequence[float] = DEFAULT_FRACTIONS,
) -> list[MethodResult]:
    """Run every method on every pair with ground truth and compute the benchmark metrics.

    Args:
        dataset: any reader; pairs without ground truth are skipped (with a warning).
        methods: name -> callable (left, right uint8 (H, W, 3)) -> (disparity (H, W) px, uncertainty or None).
        max_pairs: evaluate at most this many pairs.
        out_dir: if given, error maps go to ``out_dir/error_maps/<method>/``.
        max_disparity_vis: colour scale of the disparity panel, px.
        fractions: sparsification fractions.
    """
    n_pairs = len(dataset) if max_pairs is None else min(max_pairs, len(dataset))
    results = []
    for mname, fn in methods.items():
        total = ErrorCounts()
        locking = FractionCounts.empty()  # pixel locking: frac(predicted d) over valid pixels, pooled
        per_image: list[dict[str, Any]] = []
        errs: list[np.ndarray] = []
        uncs: list[np.ndarray] = []
        seconds = 0.0
        for i in range(n_pairs):
            s = dataset[i]
            if s.disparity is None:
                logger.warning("%s: no ground truth, skipped", s.name)
                continue
            t0 = time.perf_counter()
            disp, unc = fn(s.left, s.right)
            seconds += time.perf_counter() - t0
            counts = error_counts(disp, s.disparity)
            total = total + counts
            per_image.append({"method": mname, "pair": s.name, "pixels": counts.n, **counts.metrics()})
            valid = valid_pixels(s.disparity)
            locking = locking + fraction_counts(disp, valid)
            if unc is not None:
                errs.append(np.abs(disp[valid] - s.disparity[valid]))
                uncs.append(unc[valid])
            if out_dir is not None:
                panel = error_panel(s.left, disp, s.disparity, max_disparity_vis)
                path = out_dir / "error_maps" / _safe_name(mname) / f"{_safe_name(s.name)}.png"
                path.parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(path), panel[..., ::-1])
        curve = None
        if errs and sum(e.size for e in errs) > 0:
            curve = sparsification(np.concatenate(errs), np.concatenate(uncs), fractions)
        results.append(
            MethodResult(
                method=mname,
                pooled=total.metrics() | {"pixels": float(total.n)},
                mean_of_images=mean_of_images({k: v for k, v in r.items() if isinstance(v, float)} for r in per_image),
                per_image=per_image,
                seconds_per_pair=seconds / max(len(per_image), 1),
                sparsification=curve,
                pixel_locking=locking.metrics(),
            )
        )
    return results
