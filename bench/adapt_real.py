"""Real pairs, as test-time adaptation (issue 24, measure steps 2 and 3): the settings fixed on the
rendered new camera, run on a real pair's two views alone, and the cost of a step.

    OMP_WAIT_POLICY=PASSIVE nice -n 10 .venv/bin/python bench/adapt_real.py          # adapt, score, time
    .venv/bin/python bench/adapt_real.py --report                                    # the tables

Step 2. The Middlebury motorcycle pair (``skimage.data.stereo_motorcycle()``, 500×741): its two
views alone are written to ``runs/adapt/motorcycle/pair/{left,right}/`` and ``python -m model.adapt``'s
:class:`~model.adapt.Adapter` adapts the shipped weights on them with ``configs/adapt/newcamera.yaml``'s
settings (losses, learning rate, steps, crop: none chosen here) and ``safety.test_time``: the pair
is adapted on and scored by the label-free check, nothing held out. Only then is its ground truth
read, to score the start, the adapted weights and StereoSGBM (EPE, bad-1/2/3 over its valid pixels).
The table says "adapted on the pair itself without labels": it is test-time adaptation, not a
held-out result. No other real pair with ground truth is installed here.

Step 3. CPU seconds of one adaptation step at 256×512 (batch 1, the same settings), this process
only, averaged over steps 2-4; the data worker's share (decoding and cropping a pair, SGBM's proxy
labels when on) is timed on its own; and what a fleet's hour of recordings (1000 pairs, one pass)
costs on this machine, with the CPU and the load average named.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

RECIPE = ROOT / "configs" / "adapt" / "newcamera.yaml"
OUT = ROOT / "runs" / "adapt" / "motorcycle"
SHIPPED = ROOT / "weights" / "cfnet_synthetic.fp16.pt"
MAX_DISPARITY = 96  # the shipped weights' search range, for CFNet and SGBM alike


def _cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    return platform.processor() or "unknown CPU"


def _write_pair(folder: Path) -> None:
    """The motorcycle pair's two views as PNGs (the ground truth is not written)."""
    from PIL import Image
    from skimage.data import stereo_motorcycle

    left, right, _ = stereo_motorcycle()
    for side, image in (("left", left), ("right", right)):
        (folder / side).mkdir(parents=True, exist_ok=True)
        Image.fromarray(image).save(folder / side / "motorcycle.png")


def _score(weights: Path | None) -> dict[str, Any]:
    from model.data.datasets import MotorcycleDataset
    from model.evaluate.baselines import SGBMMatcher
    from model.evaluate.cli import cfnet_method
    from model.evaluate.suite import score_set

    if weights is None:
        method = SGBMMatcher(max_disparity=MAX_DISPARITY)
    else:
        method, _ = cfnet_method(str(weights), MAX_DISPARITY, None, "cpu", 2, 0)
    return score_set(MotorcycleDataset(), method).metrics


def _adapt(pair: Path) -> dict[str, Any]:
    from model.adapt import Adapter, AdaptRefusedError, load_adapt_config

    cfg = load_adapt_config(
        RECIPE,
        ["name=motorcycle-tta", f"out_dir={OUT / 'run'}", f"source={json.dumps({'type': 'folder', 'root': str(pair)})}",
         "safety.test_time=true"],
    )  # fmt: skip
    weights = OUT / "adapted.fp16.pt"
    adapter = Adapter(cfg, resume="auto")
    refused: list[str] = []
    try:
        if adapter.run(weights) is None:
            raise SystemExit(4)
    except AdaptRefusedError as e:
        refused = e.reasons
    report = json.loads((OUT / "run" / "report.json").read_text())
    return {"refused": refused, "lineage": report["lineage"], "cpu_s_per_step": report["cpu_s_per_step"]}


def _cost(pair: Path) -> dict[str, Any]:
    """CPU s per step at 256×512 (steps 2-4 of a fresh run) and per data item, and the inputs of the estimate."""
    import torch

    from model.adapt import Adapter, load_adapt_config
    from model.adapt.scoring import score_heldout

    run = OUT / "cost"
    cfg = load_adapt_config(
        RECIPE,
        ["name=cost", f"out_dir={run}", f"source={json.dumps({'type': 'folder', 'root': str(pair)})}",
         "safety.test_time=true", "crop=[256, 512]", "steps=4", "num_workers=0", "checkpoint_minutes=1000"],
    )  # fmt: skip
    adapter = Adapter(cfg)
    stream = adapter._stream()
    t0 = time.process_time()
    items = [stream[k] for k in range(3)]
    item_cpu = (time.process_time() - t0) / 3
    from model.data.stream import collate_samples

    per_step = []
    for k in range(4):
        batch = collate_samples([items[k % 3]])
        t0 = time.process_time()
        adapter.train_step(batch)
        per_step.append(time.process_time() - t0)
    # the held-out check: one pair at the recording's size, both views, one network
    pairs = adapter.heldout_pairs()
    t0 = time.process_time()
    score_heldout(adapter.net, pairs, adapter.labeler)
    check_cpu = time.process_time() - t0
    return {
        "crop": list(cfg.crop),
        "threads": torch.get_num_threads(),
        "cpu_s_per_step": per_step,
        "cpu_s_per_item": item_cpu,
        "cpu_s_per_checked_pair": check_cpu / len(pairs),
        "checked_pair_size": list(pairs[0].left.shape[:2]),
        "load_average": os.getloadavg(),
        "cpu": _cpu_name(),
    }


def _report() -> str:
    r = json.loads((OUT / "results.json").read_text())
    lines = [
        "Middlebury motorcycle (500×741), adapted on the pair itself without labels (test-time adaptation, "
        "the settings of the new camera; the ground truth read only to score):",
        "",
        "| weights | EPE px | bad-1 % | bad-2 % | bad-3 % |",
        "|---|---|---|---|---|",
    ]
    for name, key in (("start (shipped)", "start"), ("adapted on the pair itself without labels", "adapted"),
                      ("StereoSGBM", "sgbm")):  # fmt: skip
        m = r[key]
        lines.append(f"| {name} | {m['epe']:.3f} | {m['bad1']:.2f} | {m['bad2']:.2f} | {m['bad3']:.2f} |")
    b, a = r["adapt"]["lineage"]["heldout_before"], r["adapt"]["lineage"]["heldout_after"]
    lines += [
        "",
        f"Label-free check on the pair, before → after: photometric {b['photometric']:.4f} → {a['photometric']:.4f}, "
        f"left-right inconsistent {b['lr_inconsistent']:.2f} → {a['lr_inconsistent']:.2f} %, off confident SGBM "
        f"{b['sgbm_disagree']:.2f} → {a['sgbm_disagree']:.2f} %"
        + (f"; refused: {'; '.join(r['adapt']['refused'])}" if r["adapt"]["refused"] else "; written"),
    ]
    c = r["cost"]
    step = float(np.mean(c["cpu_s_per_step"][1:]))
    hour = 1000 * (step + c["cpu_s_per_item"])
    check = 2 * 16 * c["cpu_s_per_checked_pair"]  # safety.max_pairs (16) pairs, before and after
    lines += [
        "",
        f"Cost on {c['cpu']} ({c['threads']} torch threads, load average {c['load_average'][0]:.1f} / "
        f"{c['load_average'][1]:.1f} / {c['load_average'][2]:.1f} during the measurement):",
        "",
        f"* one adaptation step at {c['crop'][0]}×{c['crop'][1]}, batch 1: {step:.1f} CPU s (steps 2-4: "
        + ", ".join(f"{v:.1f}" for v in c["cpu_s_per_step"][1:])
        + ")",
        f"* the data worker per crop (decode, crop, proxy labels when on): {c['cpu_s_per_item']:.2f} CPU s",
        f"* the held-out check per scored pair at {c['checked_pair_size'][1]}×{c['checked_pair_size'][0]} "
        f"(both views, one network): {c['cpu_s_per_checked_pair']:.1f} CPU s",
        f"* 1000 pairs, one pass: 1000 × ({step:.1f} + {c['cpu_s_per_item']:.2f}) = {hour / 3600:.1f} CPU hours, plus "
        f"the check (16 pairs, before and after) {check / 60:.1f} CPU minutes",
    ]
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--report", action="store_true", help="print the tables of the finished run")
    a = p.parse_args()
    if a.report:
        sys.stdout.write(_report() + "\n")
        return 0
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stdout)
    import cv2
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(2)
    pair = OUT / "pair"
    if not (pair / "left" / "motorcycle.png").is_file():
        _write_pair(pair)
    results: dict[str, Any] = {"adapt": _adapt(pair)}  # the ground truth is not read before this is done
    scored = OUT / "adapted.fp16.pt"
    if results["adapt"]["refused"]:
        from model.adapt import Adapter, load_adapt_config
        from model.checkpoint import WeightsMeta, write_weights
        from model.train.trainer import find_latest_checkpoint

        cfg = load_adapt_config(RECIPE, ["name=motorcycle-tta", f"out_dir={OUT / 'run'}",
                                         f"source={json.dumps({'type': 'folder', 'root': str(pair)})}",
                                         "safety.test_time=true"])  # fmt: skip
        ad = Adapter(cfg, resume=str(find_latest_checkpoint(OUT / "run")))
        scored = OUT / "refused.fp16.pt"
        write_weights(
            scored, ad.net, WeightsMeta(ad.activation, ad.cfg.max_disparity, ad.step, "refused", ad.parent_id)
        )
    results["start"] = _score(SHIPPED)
    results["adapted"] = _score(scored)
    results["sgbm"] = _score(None)
    results["cost"] = _cost(pair)
    (OUT / "results.json").write_text(json.dumps(results, indent=1))
    sys.stdout.write(_report() + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
