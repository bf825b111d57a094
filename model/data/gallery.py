"""A picture of what a training recipe's generator makes: left, right and ground-truth disparity.

    python -m model.data.gallery --config configs/photo_cpu.yaml --count 6 --out docs/img/photo_scenes.jpg

Scenes are drawn from the recipe's ``train`` dataset spec (the synthetic generator's own output,
before the trainer's augmentations), one row per pair; the disparity is colour-mapped from 0 to the
spec's ``max_disparity`` with the same Turbo map as the service's previews.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import yaml
from PIL import Image

from model.data.datasets import build_dataset

logger = logging.getLogger(__name__)


def _turbo(x: np.ndarray) -> np.ndarray:
    """``x`` in [0, 1] -> uint8 RGB through OpenCV's Turbo map (the service's previews use Turbo too)."""
    u8 = np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)[..., ::-1])


def gallery(spec: dict[str, object], count: int, first: int = 0, gap: int = 4) -> np.ndarray:
    """``count`` scenes of the dataset ``spec`` as one uint8 (rows·H, 3·W, 3) image, white gaps."""
    dataset = build_dataset(dict(spec))
    top = float(spec.get("max_disparity", 64.0))  # type: ignore[arg-type]
    rows = []
    for i in range(first, first + count):
        s = dataset[i]
        assert s.disparity is not None
        h = s.disparity.shape[0]
        white = np.full((h, gap, 3), 255, np.uint8)
        rows.append(np.concatenate([s.left, white, s.right, white, _turbo(s.disparity / top)], axis=1))
        rows.append(np.full((gap, rows[-1].shape[1], 3), 255, np.uint8))
    return np.concatenate(rows[:-1], axis=0)


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    p = argparse.ArgumentParser(prog="python -m model.data.gallery", description=__doc__)
    p.add_argument("--config", required=True, help="training recipe whose `train` spec draws the scenes")
    p.add_argument("--count", type=int, default=6)
    p.add_argument("--first", type=int, default=0, help="index of the first scene")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    spec = yaml.safe_load(Path(a.config).read_text())["train"]
    image = gallery(spec, a.count, a.first)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(a.out, optimize=True)
    logger.info("wrote %s (%dx%d)", a.out, image.shape[1], image.shape[0])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
