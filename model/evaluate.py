"""Evaluate CFNet checkpoints and OpenCV StereoSGBM on any dataset reader.

Usage::

    python -m model.evaluate --data motorcycle --method cfnet=weights/cfnet_synthetic.fp16.pt \\
        --method sgbm --method random --max-disparity 96 --out runs/eval/motorcycle
    python -m model.evaluate --data synthetic --data-arg length=20 --data-arg seed=1000 \\
        --data-arg height=256 --data-arg width=512 --data-arg max_disparity=90 --method sgbm
    python -m model.evaluate --data kitti --data-arg root=/data/kitti2015 --data-arg year=2015 ...

``--data`` is a :func:`model.data.build_dataset` type (synthetic, motorcycle, sceneflow, kitti,
middlebury, eth3d, list) and each ``--data-arg key=value`` one of its arguments (YAML-parsed values).
``--method`` (repeatable): ``cfnet=PATH`` (a reference or our checkpoint, via
:class:`model.predictor.Predictor`, which pads to /32), ``random`` (CFNet with random weights, the
floor a trained checkpoint must beat) or ``sgbm`` (OpenCV's semi-global matching).

Output: a table on stdout (metrics pooled over all valid pixels of all pairs, as the KITTI devkit
aggregates; the JSON also has the per-image mean), and with ``--out``: ``per_image.csv``,
``summary.json``, ``sparsification.csv`` (CFNet methods: EPE and bad 3 after removing the most
uncertain 0-50 % of pixels, beside the oracle that removes the largest errors) and
``error_maps/<method>/<pair>.png`` (left image | disparity | KITTI-style error colours).
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import re
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from model.data.datasets import StereoDataset, build_dataset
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

__all__ = [
    "MethodResult",
    "SGBMMatcher",
    "disparity_colors",
    "error_colors",
    "evaluate",
    "fill_invalid_background",
    "format_table",
    "main",
]

logger = logging.getLogger(__name__)

# (predicted disparity, uncertainty or None) for a pair of uint8 RGB images
Method = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray | None]]


# ----------------------------------------------------------------------------- SGBM baseline


def fill_invalid_background(disp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid pixels along each row with the smaller of the nearest valid values on either side.

    This is the KITTI devkit's background interpolation (holes are usually occlusions, which belong
    to the farther surface). Rows without any valid pixel become 0. Returns float32 (H, W).
    """
    h, w = disp.shape
    cols = np.arange(w)[None, :].repeat(h, 0)
    left_idx = np.maximum.accumulate(np.where(valid, cols, -1), axis=1)
    right_idx = np.minimum.accumulate(np.where(valid, cols, w)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    left_val = np.where(left_idx >= 0, disp[rows, np.clip(left_idx, 0, w - 1)], np.inf)
    right_val = np.where(right_idx < w, disp[rows, np.clip(right_idx, 0, w - 1)], np.inf)
    fill = np.minimum(left_val, right_val)
    fill = np.where(np.isfinite(fill), fill, 0.0)
    return np.where(valid, disp, fill).astype(np.float32)


@dataclass(frozen=True)
class SGBMMatcher:
    """OpenCV StereoSGBM with settings that work across KITTI/Middlebury-like images.

    Attributes:
        max_disparity: search range, px; rounded up to a multiple of 16 for ``numDisparities``.
        block_size: matching window (odd). P1 = 8·3·b² and P2 = 32·3·b² follow OpenCV's sample.
        fill: fill invalid output pixels by background interpolation (benchmarks score dense maps).
    """

    max_disparity: int = 128
    block_size: int = 5
    fill: bool = True

    def __call__(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """left, right: uint8 (H, W, 3) RGB -> (float32 (H, W) disparity px, None)."""
        num = math.ceil(self.max_disparity / 16.0) * 16
        b = self.block_size
        sgbm = cv2.StereoSGBM.create(
            minDisparity=0,
            numDisparities=num,
            blockSize=b,
            P1=8 * 3 * b * b,
            P2=32 * 3 * b * b,
            disp12MaxDiff=1,
            preFilterCap=63,
            uniquenessRatio=10,
            speckleWindowSize=100,
            speckleRange=2,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        )
        raw = sgbm.compute(
            cv2.cvtColor(left, cv2.COLOR_RGB2BGR), cv2.cvtColor(right, cv2.COLOR_RGB2BGR)
        )  # int16, 16·disparity, < 0 invalid
        disp = raw.astype(np.float32) / 16.0
        valid = raw >= 0
        disp = fill_invalid_background(disp, valid) if self.fill else np.where(valid, disp, 0.0).astype(np.float32)
        return disp, None


# ----------------------------------------------------------------------------- visualisation

# KITTI devkit error colours: bins of min(e / 3 px, 20 e / d) (log scale), RGB
_KITTI_ERROR_BINS = [
    (0.0, 0.0625, (49, 54, 149)),
    (0.0625, 0.125, (69, 117, 180)),
    (0.125, 0.25, (116, 173, 209)),
    (0.25, 0.5, (171, 217, 233)),
    (0.5, 1.0, (224, 243, 248)),
    (1.0, 2.0, (254, 224, 144)),
    (2.0, 4.0, (253, 174, 97)),
    (4.0, 8.0, (244, 109, 67)),
    (8.0, 16.0, (215, 48, 39)),
    (16.0, np.inf, (165, 0, 38)),
]


def error_colors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """uint8 (H, W, 3) RGB error map in the KITTI devkit's colours; invalid GT is black.

    Blue is an error well below 3 px / 5 %, red well above (the D1 outlier threshold is the boundary
    between the 5th and 6th colour).
    """
    valid = valid_pixels(gt)
    e = np.abs(pred - gt)
    with np.errstate(divide="ignore", invalid="ignore"):
        score = np.minimum(e / 3.0, 20.0 * e / np.where(valid, gt, 1.0))
    out = np.zeros((*gt.shape, 3), np.uint8)
    for lo, hi, rgb in _KITTI_ERROR_BINS:
        out[valid & (score >= lo) & (score < hi)] = rgb
    return out


def disparity_colors(disp: np.ndarray, max_disparity: float) -> np.ndarray:
    """uint8 (H, W, 3) RGB colouring of a disparity map (near = bright), 0..max_disparity."""
    x = np.clip(np.nan_to_num(disp) / max(max_disparity, 1e-6), 0.0, 1.0)
    bgr = cv2.applyColorMap(np.round(x * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    return np.ascontiguousarray(bgr[..., ::-1])


# ----------------------------------------------------------------------------- evaluation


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
                panel = np.concatenate(
                    [s.left, disparity_colors(disp, max_disparity_vis), error_colors(disp, s.disparity)],
                    axis=0,
                )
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


def format_table(results: Sequence[MethodResult], title: str) -> str:
    """A plain-text table of pooled metrics, one row per method."""
    header = (
        f"{'method':<28} {'pairs':>5} {'EPE px':>8} {'D1 %':>7} {'bad1 %':>7} {'bad2 %':>7} {'bad3 %':>7} {'s/pair':>7}"
    )
    lines = [title, header, "-" * len(header)]
    for r in results:
        m = r.pooled
        lines.append(
            f"{r.method:<28} {len(r.per_image):>5} {m['epe']:>8.3f} {m['d1']:>7.2f} {m['bad1']:>7.2f} "
            f"{m['bad2']:>7.2f} {m['bad3']:>7.2f} {r.seconds_per_pair:>7.2f}"
        )
    lines.append("(pooled over all valid pixels of all pairs; EPE = average error; D1: > 3 px and > 5 %)")
    spars = [r for r in results if r.sparsification is not None]
    if spars:
        lines.append("")
        lines.append("sparsification (EPE px after removing the most uncertain / the largest-error pixels):")
        fr = spars[0].sparsification.fractions if spars[0].sparsification else []
        lines.append(f"{'method':<28} {'curve':<7} " + " ".join(f"{100 * f:>6.0f}%" for f in fr) + "    AUSE")
        for r in spars:
            c = r.sparsification
            assert c is not None
            lines.append(
                f"{r.method:<28} {'model':<7} " + " ".join(f"{v:>7.3f}" for v in c.epe) + f" {c.ause_epe:>7.3f}"
            )
            lines.append(f"{'':<28} {'oracle':<7} " + " ".join(f"{v:>7.3f}" for v in c.oracle_epe))
    return "\n".join(lines)


def _write_outputs(results: Sequence[MethodResult], out_dir: Path, meta: dict[str, Any]) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = [row for r in results for row in r.per_image]
    if rows:
        with open(out_dir / "per_image.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
            writer.writeheader()
            writer.writerows(rows)
    with open(out_dir / "sparsification.csv", "w", newline="") as f:
        spars_writer = csv.writer(f)
        spars_writer.writerow(["method", "removed_fraction", "epe", "bad3", "oracle_epe", "oracle_bad3"])
        for r in results:
            c = r.sparsification
            if c is None:
                continue
            for k, frac in enumerate(c.fractions):
                spars_writer.writerow([r.method, frac, c.epe[k], c.bad3[k], c.oracle_epe[k], c.oracle_bad3[k]])
    summary = {
        **meta,
        "aggregation": "pooled over all valid pixels of all pairs (KITTI devkit style); "
        "mean_of_images weights each pair equally",
        "methods": [
            {
                "method": r.method,
                "pooled": r.pooled,
                "mean_of_images": r.mean_of_images,
                "seconds_per_pair": r.seconds_per_pair,
                "sparsification": asdict(r.sparsification) if r.sparsification else None,
                "pixel_locking": r.pixel_locking,
                **r.notes,
            }
            for r in results
        ],
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=True))


# ----------------------------------------------------------------------------- CLI


def _checkpoint_activation(path: str) -> str | None:
    """The activation recorded by ``model.train export`` or a trainer checkpoint, if any."""
    from model.checkpoint import load_checkpoint

    ck = load_checkpoint(path, map_location="cpu")
    for key in ("cfnet", "trainer"):
        meta = ck.extra.get(key)
        if isinstance(meta, dict) and meta.get("activation") in ("mish", "relu"):
            return str(meta["activation"])
    return None


def _cfnet_method(
    checkpoint: str | None,
    max_disparity: int,
    activation: str | None,
    device: str,
    threads: int | None,
    seed: int,
) -> tuple[Method, dict[str, Any]]:
    from model.predictor import Predictor, PredictorConfig

    act = activation or (_checkpoint_activation(checkpoint) if checkpoint else None) or "mish"
    pred = Predictor(
        PredictorConfig(
            max_disparity=max_disparity,
            activation=act,  # type: ignore[arg-type]
            device=device,
            checkpoint=checkpoint,
            allow_random_weights=checkpoint is None,
            seed=seed,
            num_threads=threads,
        )
    )

    def run(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        p = pred.predict(left, right)
        return p.disparity, p.uncertainty

    return run, {"weights_id": pred.weights_id, "activation": act, "max_disparity": max_disparity}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m model.evaluate``."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    p = argparse.ArgumentParser(prog="python -m model.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="dataset type (synthetic, motorcycle, kitti, middlebury, ...)")
    p.add_argument("--data-arg", action="append", default=[], metavar="KEY=VALUE", help="dataset argument")
    p.add_argument("--method", action="append", default=[], help="cfnet=PATH | random | sgbm (repeatable)")
    p.add_argument("--max-disparity", type=int, default=192, help="CFNet search range (multiple of 32) and SGBM's")
    p.add_argument("--activation", choices=["mish", "relu"], help="CFNet activation (default: from checkpoint)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p.add_argument("--max-pairs", type=int, default=None)
    p.add_argument("--seed", type=int, default=0, help="seed of the random-weights CFNet")
    p.add_argument("--sgbm-block", type=int, default=5, help="SGBM block size (odd)")
    p.add_argument("--out", type=Path, help="folder for per_image.csv, summary.json, sparsification.csv, error maps")
    a = p.parse_args(argv)

    spec: dict[str, Any] = {"type": a.data}
    for item in a.data_arg:
        if "=" not in item:
            p.error(f"--data-arg {item!r} is not KEY=VALUE")
        k, v = item.split("=", 1)
        spec[k] = yaml.safe_load(v)
    if a.data == "synthetic":
        spec.setdefault("length", 10)
        spec.setdefault("seed", 1000)
    dataset = build_dataset(spec)

    methods: dict[str, Method] = {}
    notes: dict[str, dict[str, Any]] = {}
    for m in a.method or ["sgbm"]:
        if m == "sgbm":
            name = f"sgbm(b{a.sgbm_block})"
            methods[name] = SGBMMatcher(max_disparity=a.max_disparity, block_size=a.sgbm_block)
            notes[name] = {"num_disparities": math.ceil(a.max_disparity / 16.0) * 16}
        elif m == "random":
            fn, info = _cfnet_method(None, a.max_disparity, a.activation, a.device, a.threads, a.seed)
            name = f"cfnet-random(seed{a.seed})"
            methods[name], notes[name] = fn, info
        elif m.startswith("cfnet="):
            path = m.split("=", 1)[1]
            fn, info = _cfnet_method(path, a.max_disparity, a.activation, a.device, a.threads, a.seed)
            name = f"cfnet({Path(path).name})"
            methods[name], notes[name] = fn, info
        else:
            p.error(f"unknown --method {m!r}: use cfnet=PATH, random or sgbm")

    results = evaluate(dataset, methods, a.max_pairs, a.out, max_disparity_vis=float(a.max_disparity))
    for r in results:
        r.notes = notes.get(r.method, {})
    title = f"dataset {dataset.name}: {len(dataset)} pairs" + (f" (first {a.max_pairs})" if a.max_pairs else "")
    sys.stdout.write(format_table(results, title) + "\n")
    if a.out is not None:
        _write_outputs(results, a.out, {"dataset": dataset.name, "data_spec": spec})
        sys.stdout.write(f"results written to {a.out}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
