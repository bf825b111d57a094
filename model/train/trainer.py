"""The trainer: CFNet trained as the paper and the reference scripts describe (ARCHITECTURE.md §13-§15).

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
* cheap periodic validation (EPE, bad 3 on a few held-out pairs: :mod:`model.train.validation`), a
  ``metrics.jsonl`` log, a progress bar on a terminal and log lines otherwise;
* checkpoints in the reference format (``{'epoch', 'model', 'optimizer'}``, ``module.`` keys) written
  by :func:`model.checkpoint.save_checkpoint`, with our trainer state (step, RNG states, scaler,
  activation, config) in an extra ``trainer`` entry, every ``checkpoint_minutes``, at the end and on
  SIGTERM/SIGINT;
* CPU or CUDA from ``device`` (autocast bf16/fp16 on CUDA, bf16 on CPUs where it is native, else
  fp32), ``num_threads`` intra-op
  threads; an optional real-image ``monitor`` set scored and logged now and then.

The configuration is :mod:`model.train.config`, the command line :mod:`model.train.cli`.
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import math
import random
import re
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from model.checkpoint import load_checkpoint, load_into, save_checkpoint
from model.config import Activation, CFNetConfig
from model.data.datasets import StereoDataset, build_dataset
from model.data.stream import TrainStream, collate_samples
from model.losses import REFERENCE_WEIGHTS, cfnet_loss_terms, subpixel_loss
from model.precision import cpu_bf16_native, cpu_isa_summary
from model.preprocess import to_normalized_tensor
from model.train.config import Precision, StepSchedule, TrainConfig
from model.train.invariance import FEATURE, capture_features, feature_invariance_loss, shortcut_perturbed
from model.train.validation import validate

__all__ = ["CKPT_PATTERN", "Trainer", "find_latest_checkpoint"]

logger = logging.getLogger(__name__)

CKPT_PATTERN = re.compile(r"checkpoint_(\d+)\.ckpt$")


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
    """Owns the network, optimizer, data stream and checkpoints of one run.

    ``train_set`` hands the trainer its training pairs when they are no dataset spec (then
    ``cfg.train`` is None): :class:`model.adapt.Adapter` trains on a fleet's recordings this way,
    with its own :meth:`train_step` and the loop, checkpoints and resume of this class.
    """

    def __init__(self, cfg: TrainConfig, resume: str | None = None, train_set: StereoDataset | None = None) -> None:
        self.cfg = cfg
        self.device = torch.device(cfg.device)
        torch.set_num_threads(cfg.num_threads)
        torch.manual_seed(cfg.seed)
        random.seed(cfg.seed)
        self.run_dir = cfg.run_dir
        self.run_dir.mkdir(parents=True, exist_ok=True)

        if (train_set is None) == (cfg.train is None):
            raise ValueError("give the training pairs either as cfg.train (a dataset spec) or as train_set")
        if train_set is None:
            assert cfg.train is not None  # checked just above
            train_set = build_dataset(cfg.train)
        self.train_set = train_set
        self.val_set = build_dataset(cfg.val) if cfg.val else None
        self.monitor_set = build_dataset(cfg.monitor) if cfg.monitor else None
        self.autocast_dtype = _autocast_dtype(self.device, cfg.precision)
        if self.device.type == "cpu" and self.autocast_dtype is not None and not cpu_bf16_native():
            # emulated bf16 is slower than fp32 and rounds more: only where the CPU multiplies bf16
            # itself (the predictor's policy too); the run's numbers then are fp32's
            logger.warning(
                "precision bf16 asked for, but this CPU has no AMX or AVX-512-BF16 (%s): emulated bf16 is "
                "slower than fp32, so the run trains in fp32",
                cpu_isa_summary(),
            )
            self.autocast_dtype = None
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
        # the last step's unweighted feature-invariance term (None while invariance_weight is 0)
        self.last_invariance: float | None = None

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

    def _stream(self) -> Dataset[dict[str, torch.Tensor]]:
        """Position k of the run → a collatable sample (a pure function of the seed and k)."""
        return TrainStream(self.train_set, self.cfg.augment_config(), seed=self.cfg.seed, shuffle=True)

    def _loader(self) -> Iterator[dict[str, torch.Tensor]]:
        cfg = self.cfg
        stream = self._stream()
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
        inv_w = self.cfg.invariance_weight
        extractor: torch.nn.Module = self.net.feature_extraction  # type: ignore[assignment]
        if inv_w > 0:  # the perturbed views first, from the weights before this step (ITSA's order)
            eps = self.cfg.invariance_eps
            perturbed = [shortcut_perturbed(extractor, v, eps) for v in (left, right)]
        with contextlib.ExitStack() as stack:
            stack.enter_context(torch.autocast(device_type=self.device.type, dtype=dtype, enabled=dtype is not None))
            clean = stack.enter_context(capture_features(extractor)) if inv_w > 0 else []
            if sub_w > 0:
                full = self.net.forward_train_with_distributions(left, right)  # type: ignore[operator]
                outs = full.disparities
            else:  # the reference path, untouched: nothing extra is returned or computed
                outs = self.net.forward_train(left, right)  # type: ignore[operator]
        if inv_w > 0:
            with torch.autocast(device_type=self.device.type, dtype=dtype, enabled=dtype is not None):
                moved = [extractor(v)[FEATURE] for v in perturbed]
            invariance = feature_invariance_loss([c.float() for c in clean[:2]], [m.float() for m in moved])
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
        if inv_w > 0:
            loss = loss + inv_w * invariance
            self.last_invariance = float(invariance.detach())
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
        wid = save_checkpoint(target, self.net, self.optimizer, epoch=epoch, extra={"trainer": self.trainer_state()})
        logger.info("saved %s (step %d, weights id %s)", target, self.step, wid)
        if path is None:
            self._prune()
        self._last_ckpt_time = time.monotonic()
        return target

    def _prune(self) -> None:
        found = sorted((int(m.group(1)), p) for p in self.run_dir.iterdir() if (m := CKPT_PATTERN.search(p.name)))
        for _, p in found[: max(0, len(found) - self.cfg.keep_checkpoints)]:
            p.unlink()

    def _log_extras(self) -> dict[str, Any]:
        """Entries of the periodic metrics record beside the loss and its terms (the last step's)."""
        extras: dict[str, Any] = {}
        if self.last_subpixel:  # beside the nine terms, unweighted, nats
            extras["subpixel"] = self.last_subpixel
        if self.last_invariance is not None:  # unweighted mean squared feature change
            extras["invariance"] = self.last_invariance
        return extras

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
        end = self.total_steps if max_new_steps is None else min(self.total_steps, self.step + max_new_steps)
        if self.step >= end:
            logger.info("nothing to do: step %d >= %d", self.step, end)
            return {}
        last: dict[str, float] = {}
        with self._signals_caught():
            batches = self._loader()
            quiet = not sys.stderr.isatty()
            bar = tqdm(total=end, initial=self.step, desc=self.cfg.name, disable=quiet, dynamic_ncols=True)
            window = _LogWindow()
            try:
                while self.step < end and self._stop_signal is None:
                    self._maybe_switch_activation()
                    loss, terms = self._timed_step(batches)
                    window.losses.append(loss)
                    bar.update(1)
                    bar.set_postfix(loss=f"{loss:.3f}", lr=f"{self.lr_at(self.step - 1):.2e}")
                    last = {"step": float(self.step), "loss": loss}
                    last.update(self._after_step(window, terms, end))
                    if window.closed:
                        window = _LogWindow()
            finally:
                bar.close()
                del batches
        self.save()
        if self._stop_signal is not None:
            logger.warning("stopped by signal %d at step %d", self._stop_signal, self.step)
        return last

    @contextlib.contextmanager
    def _signals_caught(self) -> Iterator[None]:
        """SIGTERM and SIGINT finish the current step and checkpoint instead of killing the run."""
        handlers = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(ValueError):  # signals only install in the main thread
                handlers[sig] = signal.signal(sig, self._on_signal)
        try:
            yield
        finally:
            for sig, h in handlers.items():
                signal.signal(sig, h)

    def _maybe_switch_activation(self) -> None:
        at = self.cfg.switch_to_mish_at
        if at is not None and self.activation == "relu" and self.step >= at:
            self.switch_to_mish()

    def _timed_step(self, batches: Iterator[dict[str, torch.Tensor]]) -> tuple[float, list[float]]:
        """One optimiser step on the next batch; its wall time (data wait included) counts as run time."""
        t0 = time.monotonic()
        loss, terms = self.train_step(next(batches))
        self.elapsed_s += time.monotonic() - t0
        return loss, terms

    def _after_step(self, window: _LogWindow, terms: list[float], end: int) -> dict[str, float]:
        """What is due after a step: the log record, validation, the monitor, a checkpoint.

        Returns the validation's figures (``val_*``) when it ran. Closes ``window`` when it logged.
        """
        cfg = self.cfg
        out: dict[str, float] = {}
        if self.step % cfg.log_every == 0 or self.step == end:
            self._log_progress(window, terms, end)
        if self.val_set is not None and (self.step % cfg.val_every == 0 or self.step == end):
            out = {f"val_{k}": v for k, v in self._validate().items()}
        if self.monitor_set is not None and (self.step % cfg.monitor_every == 0 or self.step == end):
            self._monitor()
        due_time = time.monotonic() - self._last_ckpt_time >= cfg.checkpoint_minutes * 60
        due_step = cfg.checkpoint_every is not None and self.step % cfg.checkpoint_every == 0
        if due_time or due_step:
            self.save()
        return out

    def _log_progress(self, window: _LogWindow, terms: list[float], end: int) -> None:
        """The periodic record: the mean loss since the last one, the last step's terms, the rate."""
        rate = window.close()
        record = {
            "step": self.step,
            "epoch": round(self.epoch_at(self.step), 4),
            "loss": float(np.mean(window.losses)),
            "terms": terms,
            "lr": self.lr_at(self.step - 1),
            "steps_per_s": rate,
            "activation": self.activation,
            "elapsed_s": round(self.elapsed_s, 1),
            **self._log_extras(),
        }
        self._log(record)
        logger.info(
            "step %d/%d loss %.4f (mean of %d) lr %.2e %.3f steps/s %s",
            self.step,
            end,
            record["loss"],
            len(window.losses),
            record["lr"],
            rate,
            self.activation,
        )

    def _validate(self) -> dict[str, float]:
        assert self.val_set is not None
        val = validate(self.net, self.val_set, self.device, self.cfg.val_max_pairs, self.cfg.max_disparity)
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
        return val

    def _monitor(self) -> None:
        assert self.monitor_set is not None
        mon = validate(self.net, self.monitor_set, self.device, len(self.monitor_set), self.cfg.max_disparity)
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


@dataclass
class _LogWindow:
    """The steps' losses since the last log record, and when the window opened (for the rate)."""

    losses: list[float] = field(default_factory=list)
    opened: float = field(default_factory=time.monotonic)
    closed: bool = False

    def close(self) -> float:
        """Mark the window logged; returns its steps per second."""
        self.closed = True
        return len(self.losses) / max(time.monotonic() - self.opened, 1e-9)
