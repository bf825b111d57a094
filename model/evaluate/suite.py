"""The held-out suite: several held-out sets scored at once, with the gross-error view that the
benchmark metrics hide.

``configs/suites/heldout.yaml`` names the sets (any :func:`model.data.build_dataset` specs) and the
network's search range. For every set and method it reports, pooled over the set's valid pixels:
EPE, bad-0.5/1/2/3, D1, the share of **gross errors** (above 20 px, the tail that moved when round
three regressed on a real pair), the **overshoot** (pixels predicted more than 3 px above the
largest ground truth of their image: disparities the scene does not have), the largest
prediction, and the EPE per ground-truth range (0-15-30-45-60-… px) with each range's share of the
pixels. The **suite score** of a method is the mean of its sets' EPE; the mean bad-3 and gross
share come beside it. The rule that picks a checkpoint or a lever is written in the suite's file
and in docs/training.md before the runs it judges.

    python -m model.evaluate.suite --suite configs/suites/heldout.yaml \\
        --method r3=weights/cfnet_synthetic.fp16.pt --method sgbm --out runs/eval/heldout

``--method NAME=PATH`` is a checkpoint (its recorded activation), ``sgbm`` OpenCV's StereoSGBM with
its holes filled from the background (the classical baseline); ``--sets camera,thin`` scores a
subset. With ``--out``: ``suite.json`` (every number) and ``suite.md`` (the tables).
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from model.data.datasets import build_dataset
from model.evaluate.baselines import SGBMMatcher
from model.evaluate.cli import cfnet_method
from model.evaluate.loop import Method
from model.metrics import ErrorCounts, error_counts, valid_pixels

__all__ = ["GROSS_PX", "OVERSHOOT_PX", "RANGE_EDGES", "SetScore", "Suite", "load_suite", "main", "score_set"]

logger = logging.getLogger(__name__)

#: an error above this is gross: not a sub-pixel or a matching-ambiguity error, but a wrong surface
GROSS_PX = 20.0
#: a prediction this far above the largest ground truth of its image is a disparity the scene lacks
OVERSHOOT_PX = 3.0
#: ground-truth ranges of the per-range EPE, px (the last is open)
RANGE_EDGES: tuple[float, ...] = (0.0, 15.0, 30.0, 45.0, 60.0)


@dataclass(frozen=True)
class Suite:
    """A suite file: the network's search range and the named dataset specs."""

    max_disparity: int
    sets: dict[str, dict[str, Any]]


def load_suite(path: str | Path) -> Suite:
    raw = yaml.safe_load(Path(path).read_text())
    if not isinstance(raw, dict) or not isinstance(raw.get("sets"), dict) or not raw["sets"]:
        raise ValueError(f"{path}: a suite is a mapping with max_disparity and a non-empty `sets` mapping")
    return Suite(
        max_disparity=int(raw.get("max_disparity", 192)), sets={str(k): dict(v) for k, v in raw["sets"].items()}
    )


@dataclass
class SetScore:
    """One method on one set, pooled over the set's valid pixels."""

    metrics: dict[str, float]
    gross: float  # % of pixels with error > GROSS_PX
    overshoot: float  # % of pixels predicted > OVERSHOOT_PX above their image's largest ground truth
    max_prediction: float  # px, over every pixel of every image
    max_ground_truth: float
    range_epe: list[float]  # EPE per RANGE_EDGES bin (NaN where empty)
    range_share: list[float]  # % of the valid pixels in each bin
    pairs: int
    seconds_per_pair: float
    per_image_epe: list[float] = field(default_factory=list)


def _range_bins(gt: np.ndarray) -> np.ndarray:
    return np.searchsorted(np.asarray(RANGE_EDGES[1:]), gt, side="right")


def score_set(dataset: Any, method: Method, max_pairs: int | None = None) -> SetScore:
    """Run ``method`` on every pair of ``dataset`` (its first ``max_pairs``) and pool the errors."""
    n = len(dataset) if max_pairs is None else min(max_pairs, len(dataset))
    counts = ErrorCounts()
    gross = over = total = 0
    bins = len(RANGE_EDGES)
    range_sum, range_n = np.zeros(bins), np.zeros(bins, dtype=np.int64)
    max_pred = max_gt = 0.0
    per_image: list[float] = []
    seconds = 0.0
    for i in range(n):
        sample = dataset[i]
        if sample.disparity is None:
            raise ValueError(f"{dataset.name}[{i}] has no ground truth: a held-out set needs it")
        t0 = time.perf_counter()
        pred, _ = method(sample.left, sample.right)
        seconds += time.perf_counter() - t0
        gt = sample.disparity
        valid = valid_pixels(gt)
        c = error_counts(pred, gt)
        counts = counts + c
        per_image.append(c.metrics()["epe"])
        g, p = gt[valid].astype(np.float64), pred[valid].astype(np.float64)
        err = np.abs(p - g)
        gross += int((err > GROSS_PX).sum())
        top = float(g.max()) if g.size else 0.0
        over += int((p > top + OVERSHOOT_PX).sum())
        total += int(valid.sum())
        b = _range_bins(g)
        range_sum += np.bincount(b, weights=err, minlength=bins)
        range_n += np.bincount(b, minlength=bins)
        max_pred = max(max_pred, float(np.nanmax(pred)))
        max_gt = max(max_gt, top)
    pct = 100.0 / max(total, 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        range_epe = np.where(range_n > 0, range_sum / np.maximum(range_n, 1), np.nan)
    return SetScore(
        metrics=counts.metrics(),
        gross=gross * pct,
        overshoot=over * pct,
        max_prediction=max_pred,
        max_ground_truth=max_gt,
        range_epe=[float(v) for v in range_epe],
        range_share=[float(v) * pct for v in range_n],
        pairs=n,
        seconds_per_pair=seconds / max(n, 1),
        per_image_epe=per_image,
    )


def suite_summary(scores: Mapping[str, SetScore]) -> dict[str, float]:
    """The suite score (mean of the sets' EPE) with the mean bad-3 and gross share beside it."""
    sets = list(scores.values())
    return {
        "epe": float(np.mean([s.metrics["epe"] for s in sets])),
        "bad3": float(np.mean([s.metrics["bad3"] for s in sets])),
        "bad1": float(np.mean([s.metrics["bad1"] for s in sets])),
        "gross": float(np.mean([s.gross for s in sets])),
    }


def _range_labels() -> list[str]:
    edges = list(RANGE_EDGES)
    return [f"{a:g}-{b:g}" for a, b in itertools.pairwise(edges)] + [f">{edges[-1]:g}"]


def format_tables(results: Mapping[str, Mapping[str, SetScore]]) -> str:
    """Markdown: one row per (set, method) with the pooled metrics, then the suite scores."""
    head = (
        "| set | method | EPE px | bad-0.5 % | bad-1 % | bad-2 % | bad-3 % | > 20 px % | overshoot % "
        "| max pred / GT px |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    methods = list(results)
    set_names = list(next(iter(results.values()))) if results else []
    for set_name in set_names:
        for m in methods:
            s = results[m][set_name]
            k = s.metrics
            lines.append(
                f"| {set_name} | {m} | {k['epe']:.3f} | {k['bad0.5']:.2f} | {k['bad1']:.2f} | {k['bad2']:.2f} | "
                f"{k['bad3']:.2f} | {s.gross:.2f} | {s.overshoot:.2f} | "
                f"{s.max_prediction:.1f} / {s.max_ground_truth:.1f} |"
            )
    labels = _range_labels()
    lines += ["", "EPE px by ground-truth range (share of the set's pixels):", ""]
    lines.append("| set | method | " + " | ".join(labels) + " |")
    lines.append("|" + "---|" * (len(labels) + 2))
    for set_name in set_names:
        for m in methods:
            s = results[m][set_name]
            cells = [
                "—" if math.isnan(e) else f"{e:.2f} ({sh:.0f} %)"
                for e, sh in zip(s.range_epe, s.range_share, strict=True)
            ]
            lines.append(f"| {set_name} | {m} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "| method | suite EPE px (mean of sets) | mean bad-1 % | mean bad-3 % | mean > 20 px % |",
        "|---|---|---|---|---|",
    ]
    for m in methods:
        sm = suite_summary(results[m])
        lines.append(f"| {m} | {sm['epe']:.3f} | {sm['bad1']:.2f} | {sm['bad3']:.2f} | {sm['gross']:.2f} |")
    return "\n".join(lines)


def _methods(specs: Sequence[str], max_disparity: int, threads: int | None, device: str) -> dict[str, Method]:
    methods: dict[str, Method] = {}
    for spec in specs:
        if spec == "sgbm":
            methods["sgbm"] = SGBMMatcher(max_disparity=max_disparity)
            continue
        if "=" not in spec:
            raise ValueError(f"--method {spec!r}: use NAME=CHECKPOINT or sgbm")
        name, path = spec.split("=", 1)
        if name in methods:
            raise ValueError(f"--method name {name!r} given twice")
        methods[name], _ = cfnet_method(path, max_disparity, None, device, threads, 0)
    return methods


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m model.evaluate.suite``."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    p = argparse.ArgumentParser(prog="python -m model.evaluate.suite", description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", type=Path, default=Path("configs/suites/heldout.yaml"))
    p.add_argument("--method", action="append", required=True, help="NAME=CHECKPOINT or sgbm (repeatable)")
    p.add_argument("--sets", help="comma-separated subset of the suite's sets")
    p.add_argument("--max-pairs", type=int, default=None, help="score only each set's first N pairs")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", type=Path, help="folder for suite.json and suite.md")
    a = p.parse_args(argv)
    suite = load_suite(a.suite)
    names = list(suite.sets) if not a.sets else [s.strip() for s in a.sets.split(",") if s.strip()]
    unknown = [n for n in names if n not in suite.sets]
    if unknown:
        p.error(f"unknown set(s) {unknown}; the suite has {list(suite.sets)}")
    try:
        methods = _methods(a.method, suite.max_disparity, a.threads, a.device)
    except ValueError as e:
        p.error(str(e))
    results: dict[str, dict[str, SetScore]] = {m: {} for m in methods}
    for set_name in names:
        dataset = build_dataset(suite.sets[set_name])
        for m, fn in methods.items():
            results[m][set_name] = score_set(dataset, fn, a.max_pairs)
            logger.info("%s on %s: EPE %.3f px", m, set_name, results[m][set_name].metrics["epe"])
    table = format_tables(results)
    sys.stdout.write(table + "\n")
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        doc = {
            "suite": str(a.suite),
            "methods": a.method,
            "sets": {n: suite.sets[n] for n in names},
            "results": {m: {s: asdict(v) for s, v in r.items()} for m, r in results.items()},
            "summary": {m: suite_summary(r) for m, r in results.items()},
        }
        (a.out / "suite.json").write_text(json.dumps(doc, indent=1))
        (a.out / "suite.md").write_text(table + "\n")
        sys.stdout.write(f"results written to {a.out}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
