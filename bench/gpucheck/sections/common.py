"""What the sections share: the part file each writes, the test pair, timing statistics, predictors of
a section's settings and precision variants, and CUDA memory bookkeeping."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = [
    "MAPS",
    "Part",
    "error_text",
    "free_memory",
    "hw",
    "make_predictor",
    "make_variant",
    "peak_gib",
    "reset_peak_memory",
    "set_tf32",
    "stats_ms",
    "textured_pair",
]

MAPS = ("disparity", "uncertainty", "disparity_s3", "uncertainty_s3", "disparity_s4", "uncertainty_s4")


def hw(size: str) -> tuple[int, int]:
    h, w = size.split("x")
    return int(h), int(w)


def textured_pair(h: int, w: int, seed: int) -> tuple[Any, Any]:
    """A textured left image and a right image shifted by a few pixels (uint8 H×W×3)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, size=(h // 4 + 1, w // 4 + 1, 3), dtype=np.uint8)
    left = np.kron(coarse, np.ones((4, 4, 1), dtype=np.uint8))[:h, :w]
    left = np.clip(left.astype(np.int16) + rng.integers(-20, 21, size=left.shape), 0, 255).astype(np.uint8)
    shift = 3 + seed % 5
    right = np.concatenate([left[:, shift:], left[:, -shift:]], axis=1)
    return np.ascontiguousarray(left), np.ascontiguousarray(right)


def stats_ms(values: list[float]) -> dict[str, float]:
    import numpy as np

    a = np.asarray(values, dtype=np.float64) * 1000.0
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "min_ms": float(a.min()),
            "n": len(values)}  # fmt: skip


class Part:
    """A section's results, saved to its part file after every change (a cut-off run keeps them)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data: dict[str, Any] = {"rows": []}

    def save(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=1, default=str))
        os.replace(tmp, self.path)

    def row(self, row: dict[str, Any]) -> None:
        self.data["rows"].append(row)
        self.save()
        print(json.dumps(row, default=str), flush=True)


def error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}".splitlines()[0][:400]


def make_predictor(cfg: dict[str, Any], precision: str, **kw: Any) -> Any:
    """A predictor of the section's settings; ``checkpoint`` in ``cfg`` loads those weights instead."""
    from model.predictor import Predictor, PredictorConfig

    fields: dict[str, Any] = {
        "max_disparity": cfg["max_disparity"], "activation": cfg["activation"], "device": cfg["device"],
        "precision": precision, "allow_random_weights": True, "seed": 0, "num_threads": cfg["threads"],
    }  # fmt: skip
    if cfg.get("checkpoint"):  # its metadata gives max disparity and activation
        fields.update(checkpoint=str(cfg["checkpoint"]), max_disparity=None, activation=None)
    fields.update(kw)
    return Predictor(PredictorConfig(**fields))


def set_tf32(on: bool) -> None:
    """TF32 for fp32 convolutions and matmuls (the flags model.predictor turns off)."""
    import torch

    torch.backends.cudnn.allow_tf32 = on
    torch.backends.cuda.matmul.allow_tf32 = on


def make_variant(cfg: dict[str, Any], name: str) -> tuple[Any, Any]:
    """(predictor, autocast dtype of its runner) for a forward variant."""
    import torch

    if name == "fp32-tf32":
        p = make_predictor(cfg, "fp32")
        if cfg["device"].startswith("cuda"):
            set_tf32(True)  # after the predictor turned it off
        return p, None
    if name == "bf16-autocast":  # the CPU baseline of a "whole network" autocast, on the fp32 fast path
        return make_predictor(cfg, "fp32"), torch.bfloat16
    p = make_predictor(cfg, name)
    return p, p._autocast_dtype()


def reset_peak_memory(cuda: bool) -> None:
    if cuda:
        import torch

        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()


def peak_gib(cuda: bool) -> float | None:
    if not cuda:
        return None
    import torch

    return float(torch.cuda.max_memory_allocated()) / 2**30


def free_memory(cuda: bool) -> None:
    import gc

    gc.collect()
    if cuda:
        import torch

        torch.cuda.synchronize()
        torch.cuda.empty_cache()
