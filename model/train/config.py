"""A training run's configuration: :class:`TrainConfig` (the YAML recipe's keys), the reference's
step schedule, and reading a recipe with ``key=value`` overrides.

The field names are the keys of ``configs/*.yaml`` and of the ``config`` entry that every
checkpoint's trainer state records (``json(asdict(cfg))``), so they never change name.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

import yaml

from model.config import Activation, CFNetConfig
from model.data.augment import AugmentConfig
from model.data.photo_sources import training_sources

__all__ = ["Precision", "StepSchedule", "TrainConfig", "load_config", "read_recipe", "refuse_held_out"]

Precision = Literal["fp32", "bf16", "fp16"]


@dataclass
class TrainConfig:
    """One training run. Field names are the YAML keys.

    Attributes:
        name: run name; checkpoints and logs go to ``out_dir`` (default ``runs/<name>``).
        train: dataset spec for :func:`model.data.build_dataset`; None when the caller hands the
            trainer its pairs itself (``Trainer(cfg, train_set=...)``: :mod:`model.adapt`'s recordings).
        val: dataset spec of the held-out pairs validated every ``val_every`` steps (None: no validation).
        augment: :class:`~model.data.augment.AugmentConfig` fields; None disables augmentation.
        max_disparity: the network's search range, px (multiple of 32).
        activation: "relu" or "mish" at the start of the run.
        switch_to_mish_at: step at which a ReLU run switches to Mish (None: never).
        batch_size, lr: per step; Adam betas are the reference's (0.9, 0.999), no weight decay.
        lr_schedule: "m1,m2,...:r" (reference --lrepochs); empty for a constant LR.
        schedule_unit: "epoch" (milestones in passes over ``train``) or "step".
        max_steps / epochs: run length; give one (epochs converts with len(train) / batch_size).
        init_from: checkpoint whose weights (only) start the run (the paper's stage 2/3, or stage 1b).
        seed: seeds the weights and the data stream (the reference uses torch.manual_seed(1)).
        device: "cpu", "cuda" or "cuda:N". precision: autocast dtype: bf16 or fp16 on CUDA, bf16 on
            a CPU (worth it only with AMX or AVX-512-BF16: the trainer warns otherwise); the loss,
            the gradients' master weights and Adam stay fp32.
        monitor: an extra dataset spec scored every ``monitor_every`` steps and only logged (e.g. the
            real motorcycle pair: a look at transfer to real images, never trained on and never used
            to pick a checkpoint). None: no monitor.
        num_threads: torch intra-op threads of the trainer process; num_workers: DataLoader workers.
        prefetch_factor: batches each worker prepares ahead.
        log_every, val_every: in steps. val_max_pairs: at most this many validation pairs.
        checkpoint_minutes: wall-clock interval between checkpoints; checkpoint_every: also every N
            steps (None: time only). keep_checkpoints: how many periodic checkpoints to keep.
        subpixel_weight: weight of :func:`model.losses.subpixel_loss` (nats) added to the reference
            loss for each stage of ``subpixel_stages``; 0 (default): the reference loss exactly, and
            the stage distributions are not even returned. docs/training.md gives the measured 0.7.
        subpixel_stages: the stages it supervises: "s2" (1/2, the final output) and/or "s3" (1/4).
        invariance_weight: λ of the ITSA-style feature-invariance term
            (:mod:`model.train.invariance`); 0 (default): off, nothing extra is computed.
        invariance_eps: ε, the size of its shortcut perturbation per pixel (normalised units).
    """

    name: str = "run"
    train: dict[str, Any] | None = field(default_factory=lambda: {"type": "synthetic", "length": 100000})
    val: dict[str, Any] | None = None
    augment: dict[str, Any] | None = field(default_factory=dict)
    max_disparity: int = 192
    activation: Activation = "mish"
    switch_to_mish_at: int | None = None
    batch_size: int = 1
    lr: float = 1e-3
    lr_schedule: str = ""
    schedule_unit: Literal["epoch", "step"] = "epoch"
    max_steps: int | None = None
    epochs: int | None = None
    init_from: str | None = None
    seed: int = 1
    device: str = "cpu"
    precision: Precision = "fp32"
    num_threads: int = 1
    num_workers: int = 1
    prefetch_factor: int = 4
    log_every: int = 10
    val_every: int = 200
    val_max_pairs: int = 8
    monitor: dict[str, Any] | None = None
    monitor_every: int = 1000
    checkpoint_minutes: float = 15.0
    checkpoint_every: int | None = None
    keep_checkpoints: int = 2
    out_dir: str | None = None
    subpixel_weight: float = 0.0
    subpixel_stages: list[str] = field(default_factory=lambda: ["s2"])
    invariance_weight: float = 0.0
    invariance_eps: float = 0.5

    def __post_init__(self) -> None:
        CFNetConfig(max_disparity=self.max_disparity, activation=self.activation)  # validates both
        if (self.max_steps is None) == (self.epochs is None):
            raise ValueError("give exactly one of max_steps and epochs")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.precision not in ("fp32", "bf16", "fp16"):
            raise ValueError(f"precision must be fp32, bf16 or fp16, got {self.precision!r}")
        if self.schedule_unit not in ("epoch", "step"):
            raise ValueError(f"schedule_unit must be 'epoch' or 'step', got {self.schedule_unit!r}")
        StepSchedule.parse(self.lr, self.lr_schedule)  # validates the string
        if self.train is not None:
            refuse_held_out(self.train)
        if not (self.invariance_weight >= 0 and math.isfinite(self.invariance_weight)):
            raise ValueError(f"invariance_weight must be finite and >= 0, got {self.invariance_weight}")
        if not self.invariance_eps > 0:
            raise ValueError(f"invariance_eps must be > 0, got {self.invariance_eps}")
        if not (self.subpixel_weight >= 0 and math.isfinite(self.subpixel_weight)):
            raise ValueError(f"subpixel_weight must be finite and >= 0, got {self.subpixel_weight}")
        if not self.subpixel_stages or not set(self.subpixel_stages) <= {"s2", "s3"}:
            raise ValueError(f"subpixel_stages must be a non-empty subset of ['s2', 's3'], got {self.subpixel_stages}")

    @property
    def run_dir(self) -> Path:
        return Path(self.out_dir) if self.out_dir else Path("runs") / self.name

    def augment_config(self) -> AugmentConfig | None:
        if self.augment is None:
            return None
        kw = dict(self.augment)
        for key in ("crop", "occlusion_row_half", "occlusion_col_half", "saturation", "stretch"):
            if kw.get(key) is not None:
                kw[key] = tuple(kw[key])
        return AugmentConfig(**kw)


def refuse_held_out(spec: dict[str, Any]) -> None:
    """A training spec (and every part of a concat) may neither be a held-out suite nor texture scenes
    with a held-out source."""
    if spec.get("type") == "suite":
        raise ValueError("a held-out suite cannot be a training set: it judges checkpoints (val: may use it)")
    if spec.get("type") == "concat":
        for part in spec.get("parts", []):
            refuse_held_out(part)
    elif spec.get("photo_sources") is not None:
        training_sources(spec["photo_sources"])


def _set_dotted(cfg: dict[str, Any], key: str, value: Any) -> None:
    node = cfg
    parts = key.split(".")
    for p in parts[:-1]:
        if not isinstance(node.get(p), dict):
            node[p] = {}
        node = node[p]
    node[parts[-1]] = value


def read_recipe(path: str | Path | None, overrides: Sequence[str] = ()) -> dict[str, Any]:
    """A YAML recipe as a mapping, with ``key=value`` overrides applied (dotted keys reach nested
    mappings, values are parsed as YAML). The reading rule of every recipe (training, adaptation)."""
    raw: dict[str, Any] = {}
    if path is not None:
        loaded = yaml.safe_load(Path(path).read_text())
        if not isinstance(loaded, dict):
            raise ValueError(f"{path}: a config must be a YAML mapping")
        raw = loaded
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not key=value")
        key, value = item.split("=", 1)
        _set_dotted(raw, key.strip(), yaml.safe_load(value))
    return raw


def load_config(path: str | Path | None, overrides: Sequence[str] = ()) -> TrainConfig:
    """Read a YAML recipe and apply ``key=value`` overrides (values parsed as YAML)."""
    raw = read_recipe(path, overrides)
    known = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ValueError(f"unknown config keys {unknown}; known: {sorted(known)}")
    return TrainConfig(**raw)


@dataclass(frozen=True)
class StepSchedule:
    """The reference step rule: lr = base / r^(number of milestones ≤ t)."""

    base: float
    milestones: tuple[float, ...]
    rate: float

    @staticmethod
    def parse(base: float, spec: str) -> StepSchedule:
        """Parse "e1,e2,...:r" (empty string: constant LR)."""
        spec = spec.strip()
        if not spec:
            return StepSchedule(base, (), 1.0)
        if ":" not in spec:
            raise ValueError(f"lr_schedule {spec!r} must read 'm1,m2,...:rate'")
        ms, rate = spec.split(":", 1)
        milestones = tuple(sorted(float(m) for m in ms.split(",") if m.strip()))
        r = float(rate)
        if r <= 0:
            raise ValueError(f"lr_schedule rate must be positive, got {r}")
        return StepSchedule(base, milestones, r)

    def lr(self, t: float) -> float:
        """Learning rate at time t (epochs or steps, matching the milestones)."""
        n = sum(1 for m in self.milestones if t >= m)
        return self.base / (self.rate**n)
