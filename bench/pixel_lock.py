"""Pixel locking of a CFNet checkpoint: histograms of the fractional part of its disparities.

Issue 20 ("fix the sub-pixel gap"). For the Middlebury motorcycle pair (full size, all finite-GT
pixels) and N held-out synthetic scenes (seed 2000 by default, which training never uses; the
README's photo128 distribution), prints the 10-bin histograms of frac(d) and of frac(d / 2) and the
share of pixels within 0.1 px of an integer (0.2 for uniform fractions; of an even / odd integer,
0.1 each) for:

* the ground truth (the reference: real and synthetic GT have uniform fractions);
* the final disparity (what the service returns), the 1/4 stage (``disparity_s3``) and the 1/8
  stage, all at full resolution;
* the last stage's raw output on its own 1/2-resolution grid (2·d̂, before the ×2 bilinear
  upsampling that makes the final disparity), to see whether the ×2 upsampling makes or hides
  locking. The last stage regresses over *integer* planes of the 1/2 grid, i.e. even full-resolution
  disparities: a lock to those planes shows as a peak at 0 of frac(d / 2) only, a lock to
  full-resolution integers (a rendering cue) as peaks at 0 and 0.5 alike.

Beside them: EPE and bad 1/2/3 of the final disparity, and its EPE in bins of the ground truth's
frac(d / 2) (does the network do better where the true disparity is an even integer?).
``--fp16-roundtrip`` also runs the same weights rounded to fp16 (``model.train export``), to
measure what fp16 storage costs (useful with an fp32 training checkpoint; the shipped file is fp16
already).

    python bench/pixel_lock.py                                   # shipped weights, 20 scenes
    python bench/pixel_lock.py --scenes 8 --render area          # the same on area-rendered scenes
    python bench/pixel_lock.py --checkpoint /tmp/ck.ckpt --fp16-roundtrip --no-synthetic

Runs the fp32 CPU fast path with 2 threads (``--threads``), max disparity 96, ReLU (the shipped
weights' settings).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from model.cfnet import _to_full  # noqa: E402
from model.data.datasets import MotorcycleDataset, SyntheticDataset  # noqa: E402
from model.data.synthetic import SyntheticConfig  # noqa: E402
from model.metrics import ErrorCounts, FractionCounts, error_counts, fraction_counts, valid_pixels  # noqa: E402
from model.predictor import Predictor, PredictorConfig  # noqa: E402
from model.preprocess import crop_top_right, pad_top_right, to_normalized_tensor  # noqa: E402

# the README's held-out "photo128" scenes: the training distribution of configs/photo_cpu.yaml
PHOTO128 = dict(
    height=128,
    width=256,
    max_disparity=90,
    photo_prob=0.8,
    curved_prob=0.35,
    view_light=0.15,
    blur_prob=0.4,
    blur_asym=0.3,
    jpeg_prob=0.3,
    min_objects=2,
    max_objects=10,
)
MAPS = ("gt", "final", "s3", "s4", "half_raw")


@dataclass
class Tally:
    """Pooled statistics of one data set and one set of weights."""

    locking: dict[str, FractionCounts] = field(default_factory=lambda: {m: FractionCounts.empty() for m in MAPS})
    errors: ErrorCounts = field(default_factory=ErrorCounts)
    # final |error| summed / counted in 10 bins of frac(gt / 2)
    err_by_gt_sum: np.ndarray = field(default_factory=lambda: np.zeros(10))
    err_by_gt_n: np.ndarray = field(default_factory=lambda: np.zeros(10, np.int64))
    seconds: float = 0.0
    pairs: int = 0


def stage_maps(pred: Predictor, left: np.ndarray, right: np.ndarray) -> dict[str, np.ndarray]:
    """One forward → final, s3, s4 (H, W) px and the last stage's raw 2·d̂ on the 1/2 grid (h, w).

    The same computation as ``CFNet.infer`` (``_stages`` then ``_to_full``), keeping the 1/2-grid
    values that ``infer`` upsamples. Padding (top and right, to /32) is cropped from every map.
    """
    lt = to_normalized_tensor(left[None])
    rt = to_normalized_tensor(right[None])
    lp, pad = pad_top_right(lt)
    rp, _ = pad_top_right(rt)
    with torch.inference_mode():
        _, _, d4, _, st3, st2 = pred.model._stages(lp, rp)
        full = (int(lp.shape[2]), int(lp.shape[3]))
        out = {
            "final": crop_top_right(_to_full(st2.disparity, 2, full), pad)[0].numpy(),
            "s3": crop_top_right(_to_full(st3.disparity, 4, full), pad)[0].numpy(),
            "s4": crop_top_right(_to_full(d4, 8, full), pad)[0].numpy(),
        }
        half = (2.0 * st2.disparity)[0, 0].numpy()  # (H/2, W/2) of the padded input, full-res px
    out["half_raw"] = half
    return out


def half_grid_mask(gt_valid: np.ndarray, padded: tuple[int, int], top: int) -> np.ndarray:
    """bool (H/2, W/2) on the padded 1/2 grid: half pixels whose full-resolution pixel has valid GT.

    ``_to_full`` upsamples with align_corners=True: half index i sits at full index i·(H-1)/(h-1);
    the nearest full pixel (in the cropped image) decides.
    """
    ph, pw = padded
    hh, hw = ph // 2, pw // 2
    rows = np.rint(np.arange(hh) * (ph - 1) / (hh - 1)).astype(int) - top
    cols = np.rint(np.arange(hw) * (pw - 1) / (hw - 1)).astype(int)
    h, w = gt_valid.shape
    ok_r, ok_c = (rows >= 0) & (rows < h), cols < w
    mask = np.zeros((hh, hw), bool)
    sub = gt_valid[np.clip(rows, 0, h - 1)][:, np.clip(cols, 0, w - 1)]
    mask[:] = sub & ok_r[:, None] & ok_c[None, :]
    return mask


def run(pred: Predictor, pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[Tally, list[np.ndarray]]:
    """Statistics over ``pairs`` (left, right uint8, GT px with 0 invalid); also the final maps."""
    tally = Tally()
    finals = []
    for left, right, gt in pairs:
        t0 = time.perf_counter()
        maps = stage_maps(pred, left, right)
        tally.seconds += time.perf_counter() - t0
        tally.pairs += 1
        valid = valid_pixels(gt)
        ph, pw = pred.padded_shape(*gt.shape)
        hmask = half_grid_mask(valid, (ph, pw), ph - gt.shape[0])
        tally.locking["gt"] += fraction_counts(gt, valid)
        for m in ("final", "s3", "s4"):
            tally.locking[m] += fraction_counts(maps[m], valid)
        tally.locking["half_raw"] += fraction_counts(maps["half_raw"], hmask)
        tally.errors += error_counts(maps["final"], gt)
        g = gt[valid].astype(np.float64)
        b = np.minimum((np.mod(g, 2.0) * 5.0).astype(np.int64), 9)
        tally.err_by_gt_sum += np.bincount(b, np.abs(maps["final"][valid] - g), minlength=10)
        tally.err_by_gt_n += np.bincount(b, minlength=10)
        finals.append(maps["final"])
    return tally, finals


def format_tally(title: str, tally: Tally) -> str:
    """A plain-text block: errors, then one row per map with locking shares and both histograms."""
    m = tally.errors.metrics()
    lines = [
        f"{title}: {tally.pairs} pairs, {tally.errors.n} valid px, {tally.seconds / max(tally.pairs, 1):.1f} s/pair",
        f"  final: EPE {m['epe']:.3f} px, bad1 {m['bad1']:.2f} %, bad2 {m['bad2']:.2f} %, bad3 {m['bad3']:.2f} %",
        f"  {'map':<9} {'<0.1px':>7} {'even':>6} {'odd':>6}  frac(d) % per 0.1 bin"
        + " " * 27
        + "| frac(d/2) % per 0.1 bin",
    ]
    by_gt = tally.err_by_gt_sum / np.maximum(tally.err_by_gt_n, 1)
    lines.insert(2, "  final EPE px by frac(gt/2) bin: " + " ".join(f"{v:.2f}" for v in by_gt))
    for name in MAPS:
        s = tally.locking[name].metrics()
        hist = " ".join(f"{100 * v:4.1f}" for v in s["histogram"])  # type: ignore[union-attr]
        half = " ".join(f"{100 * v:4.1f}" for v in s["half_histogram"])  # type: ignore[union-attr]
        lines.append(
            f"  {name:<9} {100 * float(s['locking']):6.1f}% {100 * float(s['near_even']):5.1f}% "  # type: ignore[arg-type]
            f"{100 * float(s['near_odd']):5.1f}%  {hist} | {half}"  # type: ignore[arg-type]
        )
    return "\n".join(lines)


def tally_json(tally: Tally) -> dict[str, Any]:
    return {
        "pairs": tally.pairs,
        "seconds_per_pair": tally.seconds / max(tally.pairs, 1),
        "final_errors": tally.errors.metrics(),
        "final_epe_by_gt_half_fraction": (tally.err_by_gt_sum / np.maximum(tally.err_by_gt_n, 1)).tolist(),
        "pixel_locking": {k: v.metrics() for k, v in tally.locking.items()},
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default=str(REPO / "weights" / "cfnet_synthetic.fp16.pt"))
    p.add_argument("--max-disparity", type=int, default=96)
    p.add_argument("--activation", default="relu", choices=["relu", "mish"])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--scenes", type=int, default=20, help="held-out synthetic scenes (0: none)")
    p.add_argument("--seed", type=int, default=2000, help="synthetic seed (1000 and 2000 are never trained on)")
    p.add_argument("--render", default="point", choices=["point", "area"], help="SyntheticConfig.render")
    p.add_argument("--supersample", type=int, default=4, help="SyntheticConfig.supersample (area)")
    p.add_argument("--no-motorcycle", action="store_true")
    p.add_argument("--no-synthetic", action="store_true")
    p.add_argument("--fp16-roundtrip", action="store_true", help="also run the weights rounded to fp16")
    p.add_argument("--json", type=Path, help="write every number here")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)

    datasets: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    if not a.no_motorcycle:
        s = MotorcycleDataset()[0]
        assert s.disparity is not None
        datasets["motorcycle (500x741, all finite GT)"] = [(s.left, s.right, s.disparity)]
    if not a.no_synthetic and a.scenes > 0:
        cfg = SyntheticConfig(**PHOTO128, render=a.render, supersample=a.supersample)  # type: ignore[arg-type]
        ds = SyntheticDataset(cfg, length=a.scenes, seed=a.seed)
        pairs = []
        for i in range(a.scenes):
            s = ds[i]
            assert s.disparity is not None
            pairs.append((s.left, s.right, s.disparity))
        datasets[
            f"synthetic photo128 seed {a.seed}, render {a.render}"
            + (f" S={a.supersample}" if a.render == "area" else "")
        ] = pairs

    def predictor(path: str) -> Predictor:
        return Predictor(
            PredictorConfig(
                max_disparity=a.max_disparity,
                activation=a.activation,
                precision="fp32",
                checkpoint=path,
                num_threads=a.threads,
            )
        )

    weights = {"weights": predictor(a.checkpoint)}
    tmp = None
    if a.fp16_roundtrip:
        from model.checkpoint import export_weights

        tmp = tempfile.TemporaryDirectory()
        path16 = os.path.join(tmp.name, "roundtrip.fp16.pt")
        export_weights(a.checkpoint, path16, torch.float16)
        weights["fp16-rounded"] = predictor(path16)

    with open("/proc/cpuinfo") as f:
        cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), "?")
    print(
        f"checkpoint {a.checkpoint} (weights id {weights['weights'].weights_id}), max disparity "
        f"{a.max_disparity}, {a.activation}, fp32, {a.threads} threads, CPU: {cpu}"
    )
    report: dict[str, Any] = {"checkpoint": a.checkpoint, "weights_id": weights["weights"].weights_id, "cpu": cpu}
    for dname, pairs in datasets.items():
        finals: dict[str, list[np.ndarray]] = {}
        for wname, pred in weights.items():
            tally, finals[wname] = run(pred, pairs)
            print(format_tally(f"{dname} [{wname} {pred.weights_id}]", tally))
            report[f"{dname} [{wname}]"] = tally_json(tally)
        if "fp16-rounded" in finals:
            diffs = np.concatenate(
                [
                    np.abs(x - y)[valid_pixels(gt)].ravel()
                    for x, y, (_, _, gt) in zip(finals["weights"], finals["fp16-rounded"], pairs, strict=True)
                ]
            )
            line = (
                f"  fp32 vs fp16-rounded weights, final disparity on valid px: mean |Δ| {diffs.mean():.4f} px, "
                f"max {diffs.max():.3f} px, {100 * np.mean(diffs > 1.0):.3f} % moved > 1 px"
            )
            print(line)
            report[f"{dname} fp16 delta"] = {
                "mean_abs": float(diffs.mean()),
                "max": float(diffs.max()),
                "share_over_1px": float(np.mean(diffs > 1.0)),
            }
    if a.json:
        a.json.write_text(json.dumps(report, indent=2))
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
