"""How a recipe's training stream covers the disparity range: the histogram of its ground truth
against the network's max disparity, beside the held-out suite's sets (issue 23).

    python bench/disparity_coverage.py --config configs/photo_cpu_r3.yaml --samples 200
    python bench/disparity_coverage.py --config configs/r4_control.yaml --override train.fill_prob=0.5

Draws ``--samples`` samples of the recipe's training stream exactly as the trainer does (the
generator, then the recipe's augmentations, positions 0..N-1 of its seed), and the first pairs of
each set of ``--suite``; prints, per 5 % of the max disparity, the share of valid ground-truth
pixels, the share of pixels at or beyond half the range and the 99th percentile. Pixels the loss
masks (gt >= max disparity, e.g. after a stretch) are counted in their own column.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from model.data.datasets import build_dataset  # noqa: E402
from model.data.stream import TrainStream  # noqa: E402
from model.evaluate.suite import load_suite  # noqa: E402
from model.train.config import load_config  # noqa: E402

BINS = 20


def histogram(values: list[np.ndarray], max_disparity: float) -> tuple[np.ndarray, float, float, float]:
    """(share per bin of [0, max) in %, share >= max in %, share >= max/2 in %, 99th percentile px)."""
    d = np.concatenate([v[v > 0].ravel() for v in values])
    inside = d[d < max_disparity]
    counts = np.histogram(inside, bins=BINS, range=(0.0, max_disparity))[0]
    n = max(d.size, 1)
    return (
        100.0 * counts / n,
        100.0 * (d >= max_disparity).sum() / n,
        100.0 * (d >= max_disparity / 2).sum() / n,
        float(np.percentile(d, 99)),
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="configs/r4_control.yaml")
    p.add_argument("--override", action="append", default=[], help="key=value on the recipe (repeatable)")
    p.add_argument("--samples", type=int, default=200)
    p.add_argument("--suite", default="configs/suites/heldout.yaml")
    p.add_argument("--suite-pairs", type=int, default=12)
    a = p.parse_args()
    cfg = load_config(a.config, a.override)
    stream = TrainStream(build_dataset(cfg.train), cfg.augment_config(), seed=cfg.seed, shuffle=True)
    rows = {f"train {Path(a.config).stem}": [stream[k]["disparity"].numpy() for k in range(a.samples)]}
    suite = load_suite(a.suite)
    for name, spec in suite.sets.items():
        ds = build_dataset(spec)
        rows[f"held-out {name}"] = [ds[i].disparity for i in range(min(a.suite_pairs, len(ds)))]
    top = float(cfg.max_disparity)
    edges = np.linspace(0, top, BINS + 1)
    print(f"max disparity {top:g} px; % of valid ground-truth pixels per {top / BINS:g} px")
    print("| set | " + " | ".join(f"{e:.0f}" for e in edges[:-1]) + " | >= max | >= max/2 | p99 px |")
    print("|" + "---|" * (BINS + 4))
    for name, values in rows.items():
        hist, beyond, upper, p99 = histogram(values, top)
        print(f"| {name} | " + " | ".join(f"{h:.1f}" for h in hist) + f" | {beyond:.2f} | {upper:.1f} | {p99:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
