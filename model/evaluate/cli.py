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
import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from model.data.datasets import build_dataset
from model.evaluate.baselines import SGBMMatcher
from model.evaluate.loop import Method, evaluate
from model.evaluate.report import format_table, write_outputs

__all__ = ["cfnet_method", "main"]


def _checkpoint_activation(path: str) -> str | None:
    """The activation recorded by ``model.train export`` or a trainer checkpoint, if any."""
    from model.checkpoint import load_checkpoint

    ck = load_checkpoint(path, map_location="cpu")
    for key in ("cfnet", "trainer"):
        meta = ck.extra.get(key)
        if isinstance(meta, dict) and meta.get("activation") in ("mish", "relu"):
            return str(meta["activation"])
    return None


def cfnet_method(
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
            fn, info = cfnet_method(None, a.max_disparity, a.activation, a.device, a.threads, a.seed)
            name = f"cfnet-random(seed{a.seed})"
            methods[name], notes[name] = fn, info
        elif m.startswith("cfnet="):
            path = m.split("=", 1)[1]
            fn, info = cfnet_method(path, a.max_disparity, a.activation, a.device, a.threads, a.seed)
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
        write_outputs(results, a.out, {"dataset": dataset.name, "data_spec": spec})
        sys.stdout.write(f"results written to {a.out}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
