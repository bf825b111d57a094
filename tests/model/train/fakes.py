"""Shared by the training tests: a tiny synthetic recipe that trains in seconds on one thread."""

from __future__ import annotations

from pathlib import Path

from model.train import TrainConfig

TINY = {"type": "synthetic", "length": 1, "height": 64, "width": 128, "max_disparity": 48}


def tiny_config(tmp_path: Path, **kw: object) -> TrainConfig:
    base: dict[str, object] = dict(
        name="tiny",
        out_dir=str(tmp_path / "run"),
        train=dict(TINY),
        augment=None,
        max_disparity=64,
        activation="relu",
        batch_size=1,
        lr=1e-3,
        max_steps=8,
        num_workers=0,
        num_threads=1,
        log_every=100,
        val_every=1000,
        checkpoint_minutes=1e9,
        schedule_unit="step",
    )
    base.update(kw)
    return TrainConfig(**base)  # type: ignore[arg-type]
