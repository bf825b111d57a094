"""Training CFNet as the paper and the reference scripts describe (ARCHITECTURE.md §13-§15).

Usage::

    python -m model.train --config configs/synthetic_cpu.yaml [--resume auto|PATH] [key=value ...]
    python -m model.train export --ckpt runs/synthetic_cpu/checkpoint_000500.ckpt \\
        --out weights/cfnet_synthetic.fp16.pt

``key=value`` overrides any config entry (dotted keys reach nested ones, values are parsed as YAML),
e.g. ``max_steps=10 train.length=100 augment.crop=[64,128]``.

What a run does:

* Adam(β = 0.9, 0.999), the reference's step schedule ("e1,e2,...:r" divides the LR by r at each
  listed milestone reached), counted in epochs (the reference) or steps (``schedule_unit: step``);
* the loss of §13 on the nine training outputs, plus, opt-in (``subpixel_weight`` > 0), the
  cross-entropy of the cascade stages' distributions against a two-hot target of the ground truth
  (:func:`model.losses.subpixel_loss`);
* optional ReLU-then-Mish switch training: the run starts with ``activation: relu`` and at step
  ``switch_to_mish_at`` builds the Mish network and loads the ReLU network's state dict (the layouts
  are identical); the optimizer restarts, as a second reference run with ``--loadckpt`` would;
* data produced by DataLoader worker processes ahead of the trainer, each sample a pure function of
  (seed, position in the run), so resuming continues the same stream;
* cheap periodic validation (EPE, bad 3 on a few held-out pairs), a ``metrics.jsonl`` log, a
  progress bar on a terminal and log lines otherwise;
* checkpoints in the reference format (``{'epoch', 'model', 'optimizer'}``, ``module.`` keys) written
  by :func:`model.checkpoint.save_checkpoint`, with our trainer state (step, RNG states, scaler,
  activation, config) in an extra ``trainer`` entry, every ``checkpoint_minutes``, at the end and on
  SIGTERM/SIGINT;
* CPU or CUDA from ``device`` (autocast bf16/fp16 on CUDA, bf16 on CPUs), ``num_threads`` intra-op
  threads; an optional real-image ``monitor`` set scored and logged now and then.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import logging
import math
import os
import random
import re
import signal
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from types import FrameType
from typing import Any, Literal

import numpy as np
import torch
import yaml
from torch.utils.data import DataLoader
from tqdm import tqdm

from model.checkpoint import load_checkpoint, load_into, save_checkpoint
from model.config import Activation, CFNetConfig
from model.data.augment import AugmentConfig
from model.data.datasets import StereoDataset, TrainStream, build_dataset, collate_samples
from model.losses import REFERENCE_WEIGHTS, cfnet_loss_terms, subpixel_loss
from model.metrics import ErrorCounts, FractionCounts, error_counts, fraction_counts
from model.precision import cpu_bf16_native, cpu_isa_summary
from model.preprocess import pad_top_right, to_normalized_tensor

__all__ = [
    "StepSchedule",
    "TrainConfig",
    "Trainer",
    "export_weights",
    "find_latest_checkpoint",
    "load_config",
    "main",
]

logger = logging.getLogger(__name__)

Precision = Literal["fp32", "bf16", "fp16"]
CKPT_PATTERN = re.compile(r"checkpoint_(\d+)\.ckpt$")


# ----------------------------------------------------------------------------- configuration


@dataclass
class TrainConfig:
    """One training run. Field names are the YAML keys.

    Attributes:
        name: run name; checkpoints and logs go to ``out_dir`` (default ``runs/<name>``).
        train: dataset spec for :func:`model.data.build_dataset`.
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
    """

    name: str = "run"
    train: dict[str, Any] = field(default_factory=lambda: {"type": "synthetic", "length": 100000})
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
        for key in ("crop", "occlusion_row_half", "occlusion_col_half"):
            if kw.get(key) is not None:
                kw[key] = tuple(kw[key])
        return AugmentConfig(**kw)


def _set_dotted(cfg: dict[str, Any], key: str, value: Any) -> None:
    node = cfg
    parts = key.split(".")
    for p in parts[:-1]:
        if not isinstance(node.get(p), dict):
            node[p] = {}
        node = node[p]
    node[parts[-1]] = value


def load_config(path: str | Path | None, overrides: Sequence[str] = ()) -> TrainConfig:
    """Read a YAML recipe and apply ``key=value`` overrides (values parsed as YAML)."""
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


# ----------------------------------------------------------------------------- helpers


def find_latest_checkpoint(run_dir: Path) -> Path | None:
    """The periodic checkpoint with the highest step in ``run_dir``, or None."""
    best: tuple[int, Path] | None = None
    if run_dir.is_dir():
        for p in run_dir.iterdir():
            m = CKPT_PATTERN.search(p.name)
            if m and (best is None or int(m.group(1)) > best[0]):
                best = (int(m.group(1)), p)
    return best[1] if best else None


def _rng_state(device: torch.device) -> dict[str, Any]:
    state: dict[str, Any] = {"torch": torch.get_rng_state(), "python": random.getstate()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state_all(state["cuda"])


def _autocast_dtype(device: torch.device, precision: Precision) -> torch.dtype | None:
    """The autocast dtype of a run: bf16/fp16 on CUDA, bf16 on a CPU (fp16 autocast is CUDA-only here)."""
    if precision == "fp32":
        return None
    if device.type == "cpu":
        if precision != "bf16":
            raise ValueError("precision fp16 needs CUDA; on a CPU use bf16 (native with AMX / AVX-512-BF16) or fp32")
        return torch.bfloat16
    return torch.bfloat16 if precision == "bf16" else torch.float16


def validate(
    net: torch.nn.Module, dataset: StereoDataset, device: torch.device, max_pairs: int, max_disparity: float
) -> dict[str, float]:
    """EPE / bad-1 / bad-3 / D1 and pixel locking of ``net`` (eval mode) over up to ``max_pairs``
    pairs, pooled over pixels.

    Pairs are padded to /32 at the top and right and the prediction cropped back. Ground truth at or
    beyond ``max_disparity`` is excluded, as in training.
    """
    was_training = net.training
    net.eval()
    total = ErrorCounts()
    fractions = FractionCounts.empty()
    try:
        with torch.inference_mode():
            for i in range(min(max_pairs, len(dataset))):
                s = dataset[i]
                if s.disparity is None:
                    continue
                left = to_normalized_tensor(s.left, device)
                right = to_normalized_tensor(s.right, device)
                h, w = s.left.shape[:2]
                lp, _ = pad_top_right(left)
                rp, pad = pad_top_right(right)
                out = net.infer(lp, rp)  # type: ignore[operator]
                disp = out.disparity[0, pad.top : pad.top + h, :w].float().cpu().numpy()
                mask = s.disparity < max_disparity
                total = total + error_counts(disp, s.disparity, mask)
                fractions = fractions + fraction_counts(disp, mask & (s.disparity > 0))
    finally:
        net.train(was_training)
    m = total.metrics()
    locking = fractions.metrics()["locking"]
    assert isinstance(locking, float)
    return {
        "epe": m["epe"],
        "bad1": m["bad1"],
        "bad3": m["bad3"],
        "d1": m["d1"],
        # share of predictions within 0.1 px of an integer (0.2 when fractions are uniform)
        "locking": locking,
        "pixels": float(total.n),
    }


def _data_worker_init(worker_id: int) -> None:
    """One thread per data worker, and signals left to the trainer.

    OpenCV's own pool would compete with the trainer's threads. A SIGTERM or Ctrl-C sent to the
    whole process group must reach only the trainer, which finishes its step and checkpoints, then
    ends its workers itself: a worker that died of the signal would crash the trainer's next
    ``next(batches)`` before it could write the checkpoint.
    """
    import cv2

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


# ----------------------------------------------------------------------------- trainer


class Trainer:
    """Owns the network, optimizer, data stream and checkpoints of one run."""

    def __init__(self, cfg: TrainConfig, resume: str | None = None) -> None:
        self.cfg = cfg
        self.device = torch.device(cfg.device)
        torch.set_num_threads(cfg.num_threads)
        torch.manual_seed(cfg.seed)
        random.seed(cfg.seed)
        self.run_dir = cfg.run_dir
        self.run_dir.mkdir(parents=True, exist_ok=True)

        self.train_set = build_dataset(cfg.train)
        self.val_set = build_dataset(cfg.val) if cfg.val else None
        self.monitor_set = build_dataset(cfg.monitor) if cfg.monitor else None
        self.autocast_dtype = _autocast_dtype(self.device, cfg.precision)
        if self.device.type == "cpu" and self.autocast_dtype is not None and not cpu_bf16_native():
            logger.warning(
                "precision bf16 on a CPU without AMX or AVX-512-BF16 (%s): emulated, slower than fp32",
                cpu_isa_summary(),
            )
        n = len(self.train_set)
        self.samples_per_epoch = n
        if cfg.max_steps is not None:
            self.total_steps = int(cfg.max_steps)
        else:
            assert cfg.epochs is not None
            self.total_steps = math.ceil(cfg.epochs * n / cfg.batch_size)
        self.schedule = StepSchedule.parse(cfg.lr, cfg.lr_schedule)

        self.step = 0
        self.elapsed_s = 0.0
        self.activation: Activation = cfg.activation
        resume_path = self._resolve_resume(resume)
        if resume_path is None and cfg.switch_to_mish_at is not None and cfg.switch_to_mish_at <= 0:
            self.activation = "mish"
        self.net = self._build_net(self.activation)
        self.optimizer = self._build_optimizer()
        scaler_on = self.device.type == "cuda" and cfg.precision == "fp16"
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=scaler_on)

        if resume_path is not None:
            self._resume(resume_path)
        elif cfg.init_from:
            ck = load_checkpoint(cfg.init_from, map_location="cpu")
            load_into(self.net, ck.state_dict)
            logger.info("initialised weights from %s (weights id %s)", cfg.init_from, ck.weights_id)
        self._last_ckpt_time = time.monotonic()
        self._stop_signal: int | None = None
        self.metrics_path = self.run_dir / "metrics.jsonl"
        # the last step's unweighted sub-pixel terms per stage (empty while subpixel_weight is 0)
        self.last_subpixel: dict[str, float] = {}

    # -- construction

    def _resolve_resume(self, resume: str | None) -> Path | None:
        if resume is None:
            return None
        if resume == "auto":
            latest = find_latest_checkpoint(self.run_dir)
            if latest is None:
                logger.info("no checkpoint in %s: starting a new run", self.run_dir)
            return latest
        return Path(resume)

    def _build_net(self, activation: Activation) -> torch.nn.Module:
        from model.cfnet import CFNet

        net = CFNet(CFNetConfig(max_disparity=self.cfg.max_disparity, activation=activation))
        return net.to(self.device).train()

    def _build_optimizer(self) -> torch.optim.Optimizer:
        return torch.optim.Adam(self.net.parameters(), lr=self.cfg.lr, betas=(0.9, 0.999), weight_decay=0.0)

    def _resume(self, path: Path) -> None:
        ck = load_checkpoint(path, map_location="cpu")
        state = ck.extra.get("trainer")
        if not isinstance(state, dict):
            raise ValueError(f"{path} has no trainer state: use init_from= to start from its weights")
        act: Activation = state["activation"]
        if act != self.activation:
            self.activation = act
            self.net = self._build_net(act)
            self.optimizer = self._build_optimizer()
        load_into(self.net, ck.state_dict)
        if ck.optimizer is not None:
            self.optimizer.load_state_dict(ck.optimizer)
        if state.get("scaler"):
            self.scaler.load_state_dict(state["scaler"])
        self.step = int(state["step"])
        self.elapsed_s = float(state.get("elapsed_s", 0.0))
        _set_rng_state(state["rng"], self.device)
        logger.info("resumed %s at step %d (%s)", path, self.step, act)

    # -- data

    def _loader(self) -> Iterator[dict[str, torch.Tensor]]:
        cfg = self.cfg
        stream = TrainStream(self.train_set, cfg.augment_config(), seed=cfg.seed, shuffle=True)
        bs = cfg.batch_size
        positions = range(self.step * bs, self.total_steps * bs)
        loader = DataLoader(
            stream,
            batch_size=bs,
            sampler=positions,
            num_workers=cfg.num_workers,
            collate_fn=collate_samples,
            prefetch_factor=cfg.prefetch_factor if cfg.num_workers > 0 else None,
            persistent_workers=False,
            pin_memory=self.device.type == "cuda",
            drop_last=True,
            worker_init_fn=_data_worker_init,
        )
        return iter(loader)

    # -- schedule

    def epoch_at(self, step: int) -> float:
        """Passes over the training set completed before ``step``."""
        return step * self.cfg.batch_size / self.samples_per_epoch

    def lr_at(self, step: int) -> float:
        t = float(step) if self.cfg.schedule_unit == "step" else self.epoch_at(step)
        return self.schedule.lr(t)

    # -- one step

    def train_step(self, batch: dict[str, torch.Tensor]) -> tuple[float, list[float]]:
        """One optimisation step on a collated batch; returns (weighted loss, nine unweighted terms)."""
        lr = self.lr_at(self.step)
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        left = to_normalized_tensor(batch["left"], self.device)  # B×3×H×W
        right = to_normalized_tensor(batch["right"], self.device)
        gt = batch["disparity"].to(self.device, non_blocking=True)  # B×H×W px
        dtype = self.autocast_dtype
        self.optimizer.zero_grad(set_to_none=True)
        sub_w = self.cfg.subpixel_weight
        with torch.autocast(device_type=self.device.type, dtype=dtype, enabled=dtype is not None):
            if sub_w > 0:
                full = self.net.forward_train_with_distributions(left, right)  # type: ignore[operator]
                outs = full.disparities
            else:  # the reference path, untouched: nothing extra is returned or computed
                outs = self.net.forward_train(left, right)  # type: ignore[operator]
        terms = cfnet_loss_terms([o.float() for o in outs], gt, self.cfg.max_disparity)
        weights = torch.tensor(REFERENCE_WEIGHTS, dtype=terms.dtype, device=terms.device)
        loss = (terms * weights).sum()
        if sub_w > 0:
            sub: dict[str, torch.Tensor] = {}
            for stage in self.cfg.subpixel_stages:
                dist = getattr(full, stage)  # model.cfnet.StageDistribution, B×N×h×w
                sub[stage] = subpixel_loss(dist.logits, dist.planes, gt, dist.scale, self.cfg.max_disparity)
            loss = loss + sub_w * torch.stack(list(sub.values())).sum()
            self.last_subpixel = {s: float(v.detach()) for s, v in sub.items()}
        if not torch.isfinite(loss):
            logger.warning("step %d: non-finite loss %s, step skipped", self.step, float(loss))
            self.optimizer.zero_grad(set_to_none=True)
        else:
            self.scaler.scale(loss).backward()
            self.scaler.step(self.optimizer)
            self.scaler.update()
        self.step += 1
        return float(loss.detach()), [float(t) for t in terms.detach().cpu()]

    # -- checkpoints

    def trainer_state(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "activation": self.activation,
            "max_disparity": self.cfg.max_disparity,
            "elapsed_s": self.elapsed_s,
            "rng": _rng_state(self.device),
            "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else None,
            "config": json.loads(json.dumps(asdict(self.cfg))),
        }

    def save(self, path: Path | None = None) -> Path:
        """Write a checkpoint (default: ``run_dir/checkpoint_<step>.ckpt``) and prune old ones."""
        target = path or self.run_dir / f"checkpoint_{self.step:06d}.ckpt"
        epoch = int(self.epoch_at(self.step))
        wid = save_checkpoint(
            target, self.net, self.optimizer, epoch=epoch, extra={"trainer": self.trainer_state()}
        )
        logger.info("saved %s (step %d, weights id %s)", target, self.step, wid)
        if path is None:
            self._prune()
        self._last_ckpt_time = time.monotonic()
        return target

    def _prune(self) -> None:
        found = sorted(
            (int(m.group(1)), p) for p in self.run_dir.iterdir() if (m := CKPT_PATTERN.search(p.name))
        )
        for _, p in found[: max(0, len(found) - self.cfg.keep_checkpoints)]:
            p.unlink()

    def _log(self, record: dict[str, Any]) -> None:
        with open(self.metrics_path, "a") as f:
            f.write(json.dumps(record) + "\n")

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        logger.warning("signal %d: finishing the current step, then checkpointing", signum)
        self._stop_signal = signum

    # -- the loop

    def switch_to_mish(self) -> None:
        """Rebuild the network with Mish and load the ReLU network's weights (same layout)."""
        sd = copy.deepcopy(self.net.state_dict())
        self.activation = "mish"
        self.net = self._build_net("mish")
        load_into(self.net, sd)
        self.optimizer = self._build_optimizer()
        logger.info("step %d: switched ReLU -> Mish (optimizer restarted)", self.step)

    def fit(self, max_new_steps: int | None = None) -> dict[str, float]:
        """Train until ``total_steps`` (or ``max_new_steps`` more); returns the last log values."""
        cfg = self.cfg
        end = self.total_steps if max_new_steps is None else min(self.total_steps, self.step + max_new_steps)
        if self.step >= end:
            logger.info("nothing to do: step %d >= %d", self.step, end)
            return {}
        handlers = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(ValueError):  # signals only install in the main thread
                handlers[sig] = signal.signal(sig, self._on_signal)
        batches = self._loader()
        bar = tqdm(
            total=end, initial=self.step, desc=cfg.name, disable=not sys.stderr.isatty(), dynamic_ncols=True
        )
        window: list[float] = []
        last: dict[str, float] = {}
        t_log = time.monotonic()
        steps_since_log = 0
        try:
            while self.step < end and self._stop_signal is None:
                if (
                    cfg.switch_to_mish_at is not None
                    and self.activation == "relu"
                    and self.step >= cfg.switch_to_mish_at
                ):
                    self.switch_to_mish()
                t0 = time.monotonic()
                batch = next(batches)
                loss, terms = self.train_step(batch)
                dt = time.monotonic() - t0
                self.elapsed_s += dt
                window.append(loss)
                steps_since_log += 1
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.3f}", lr=f"{self.lr_at(self.step - 1):.2e}")
                last = {"step": float(self.step), "loss": loss}
                if self.step % cfg.log_every == 0 or self.step == end:
                    now = time.monotonic()
                    rate = steps_since_log / max(now - t_log, 1e-9)
                    record = {
                        "step": self.step,
                        "epoch": round(self.epoch_at(self.step), 4),
                        "loss": float(np.mean(window)),
                        "terms": terms,
                        "lr": self.lr_at(self.step - 1),
                        "steps_per_s": rate,
                        "activation": self.activation,
                        "elapsed_s": round(self.elapsed_s, 1),
                    }
                    if self.last_subpixel:  # beside the nine terms, unweighted, nats
                        record["subpixel"] = self.last_subpixel
                    self._log(record)
                    logger.info(
                        "step %d/%d loss %.4f (mean of %d) lr %.2e %.3f steps/s %s",
                        self.step,
                        end,
                        record["loss"],
                        len(window),
                        record["lr"],
                        rate,
                        self.activation,
                    )
                    window, t_log, steps_since_log = [], now, 0
                if self.val_set is not None and (self.step % cfg.val_every == 0 or self.step == end):
                    val = validate(self.net, self.val_set, self.device, cfg.val_max_pairs, cfg.max_disparity)
                    self._log({"step": self.step, "val": val})
                    logger.info(
                        "step %d validation: EPE %.3f px, bad1 %.2f %%, bad3 %.2f %%, D1 %.2f %%, locking %.3f",
                        self.step,
                        val["epe"],
                        val["bad1"],
                        val["bad3"],
                        val["d1"],
                        val["locking"],
                    )
                    last.update({f"val_{k}": v for k, v in val.items()})
                if self.monitor_set is not None and (self.step % cfg.monitor_every == 0 or self.step == end):
                    mon = validate(self.net, self.monitor_set, self.device, len(self.monitor_set), cfg.max_disparity)
                    self._log({"step": self.step, "monitor": mon, "monitor_set": self.monitor_set.name})
                    logger.info(
                        "step %d monitor %s: EPE %.3f px, bad1 %.2f %%, bad3 %.2f %%, locking %.3f",
                        self.step,
                        self.monitor_set.name,
                        mon["epe"],
                        mon["bad1"],
                        mon["bad3"],
                        mon["locking"],
                    )
                due_time = time.monotonic() - self._last_ckpt_time >= cfg.checkpoint_minutes * 60
                due_step = cfg.checkpoint_every is not None and self.step % cfg.checkpoint_every == 0
                if due_time or due_step:
                    self.save()
        finally:
            bar.close()
            del batches
            for sig, h in handlers.items():
                signal.signal(sig, h)
        self.save()
        if self._stop_signal is not None:
            logger.warning("stopped by signal %d at step %d", self._stop_signal, self.step)
        return last


# ----------------------------------------------------------------------------- export


def export_weights(ckpt: str | Path, out: str | Path, dtype: torch.dtype = torch.float16) -> str:
    """Write the weights of a training checkpoint as a shippable file in the reference format.

    The output is ``{'epoch', 'model', 'optimizer': None, 'cfnet': {...}}`` with ``module.`` keys and
    floating-point tensors cast to ``dtype`` (fp16: ~46 MB); ``model.checkpoint.load_checkpoint`` and
    the reference's ``load_state_dict(ckpt['model'])`` both read it. ``cfnet`` records the activation,
    the training max disparity, the step and the recipe name. Returns the file's weights id.
    """
    from model.cfnet import CFNet

    ck = load_checkpoint(ckpt, map_location="cpu")
    state = ck.extra.get("trainer", {}) if isinstance(ck.extra.get("trainer"), dict) else {}
    activation: Activation = state.get("activation", "mish")
    maxdisp = int(state.get("max_disparity", 256))
    net = CFNet(CFNetConfig(max_disparity=maxdisp, activation=activation))
    load_into(net, ck.state_dict)
    meta = {
        "activation": activation,
        "trained_max_disparity": maxdisp,
        "step": int(state.get("step", 0)),
        "recipe": state.get("config", {}).get("name", "unknown"),
        "source_weights_id": ck.weights_id,
    }
    wid = save_checkpoint(out, net, optimizer=None, epoch=ck.epoch or 0, extra={"cfnet": meta}, dtype=dtype)
    logger.info("exported %s -> %s (%s, weights id %s)", ckpt, out, dtype, wid)
    return wid


# ----------------------------------------------------------------------------- CLI


def _setup_logging() -> None:
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stdout
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m model.train``."""
    args_in = list(sys.argv[1:] if argv is None else argv)
    _setup_logging()
    if args_in and args_in[0] == "export":
        p = argparse.ArgumentParser(prog="python -m model.train export", description=export_weights.__doc__)
        p.add_argument("--ckpt", required=True, help="training checkpoint (checkpoint_XXXXXX.ckpt)")
        p.add_argument("--out", required=True, help="output file, e.g. weights/cfnet_synthetic.fp16.pt")
        p.add_argument("--dtype", choices=["fp16", "bf16", "fp32"], default="fp16")
        a = p.parse_args(args_in[1:])
        dt = {"fp16": torch.float16, "bf16": torch.bfloat16, "fp32": torch.float32}[a.dtype]
        wid = export_weights(a.ckpt, a.out, dt)
        sys.stdout.write(f"{a.out}: weights id {wid}, {os.path.getsize(a.out) / 1e6:.1f} MB\n")
        return 0
    p = argparse.ArgumentParser(
        prog="python -m model.train", description="Train CFNet (see docs/training.md)."
    )
    p.add_argument("--config", help="YAML recipe (configs/*.yaml)")
    p.add_argument("--resume", help="'auto' (latest checkpoint of the run) or a checkpoint path")
    p.add_argument("overrides", nargs="*", help="key=value config overrides (dotted keys, YAML values)")
    a = p.parse_args(args_in)
    if os.environ.get("OMP_WAIT_POLICY", "").upper() != "PASSIVE":
        # measured on 2 cores with one data worker: 15 s a step with spinning OpenMP threads, 2.2 s without
        logger.warning("OMP_WAIT_POLICY is not PASSIVE: spinning OpenMP threads starve the data workers")
    cfg = load_config(a.config, a.overrides)
    trainer = Trainer(cfg, resume=a.resume)
    logger.info(
        "run %s: %d steps, batch %d, max disparity %d, %s, device %s, %d threads, %d workers -> %s",
        cfg.name,
        trainer.total_steps,
        cfg.batch_size,
        cfg.max_disparity,
        trainer.activation,
        cfg.device,
        cfg.num_threads,
        cfg.num_workers,
        trainer.run_dir,
    )
    trainer.fit()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
