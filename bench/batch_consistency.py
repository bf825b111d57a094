"""Measure how far batched predictions are from one-by-one ones (float rounding + plane flips).

    python bench/batch_consistency.py --size 128x256 --batch 4 --threads 2

Uses the deterministic fixture weights of ../shared/cfnet (activations in a realistic range)
when present, else random weights, on random-texture pairs with a known shift. Prints the mean
absolute difference and the fraction of pixels that move by more than 1 px, for the optimised
predictor and for the reference op order.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from model.cfnet import CFNet
from model.predictor import Predictor, PredictorConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="128x256")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared" / "cfnet"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    h, w = (int(v) for v in args.size.split("x"))
    rng = np.random.default_rng(0)
    pairs = []
    for i in range(args.batch):
        shift = 4 + 3 * i
        base = rng.integers(0, 256, (h, w + shift, 3), dtype=np.uint8)
        pairs.append((np.ascontiguousarray(base[:, shift:]), np.ascontiguousarray(base[:, :w])))
    for optimize in (True, False):
        net = CFNet()
        if Path(args.shared, "fixture_weights.py").is_file():
            sys.path.insert(0, args.shared)
            from check_fixture import fill_model

            fill_model(net)
        p = Predictor(PredictorConfig(allow_random_weights=True, optimize=optimize), model=net)
        batch = p.predict_batch([a for a, _ in pairs], [b for _, b in pairs])
        d = np.stack([np.abs(b.disparity - p.predict(*pr).disparity) for b, pr in zip(batch, pairs, strict=True)])
        print(
            f"optimize={optimize}: batch {args.batch} vs 1 at {args.size}: mean |diff| {d.mean():.4f} px, "
            f"max {d.max():.2f} px, {100 * (d > 1).mean():.3f} % of pixels off by > 1 px"
        )


if __name__ == "__main__":
    main()
