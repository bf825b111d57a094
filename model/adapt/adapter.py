"""The adaptation run: :class:`Adapter`, the trainer's loop with the self-supervised step.

:class:`Adapter` is a :class:`model.train.Trainer` whose training pairs are the recording's
(handed over, no dataset spec), whose step is the adaptation loss of :class:`~model.adapt.config.Losses`
and whose checkpoints carry an ``adapt`` entry (the parent weights, the recordings' hash, the
settings, the held-out score of the start): the loop, the progress bar, the periodic and SIGTERM
checkpoints and the exact resume are the trainer's own. :meth:`Adapter.run` scores the held-out
pairs before and after and writes the new weights only when they are not worse
(:class:`AdaptRefusedError` otherwise), atomically, with their lineage.

What happens before anything is written: the parent weights are read (a damaged file is a
:class:`~model.checkpoint.CheckpointError`), and every recording pair is read and checked
(:class:`~model.adapt.sources.RecordingError`); only then is the run folder made.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from model.adapt.config import AdaptConfig
from model.adapt.losses import anchor_loss, photometric_loss, smoothness_loss, uncertainty_gate
from model.adapt.proxy import ProxyLabeler
from model.adapt.scoring import HeldoutScore, score_heldout, worse_reasons
from model.adapt.sources import SourceSplit, build_source, check_source, split_source, subset
from model.checkpoint import LoadedCheckpoint, WeightsLineage, WeightsMeta, load_checkpoint, write_weights
from model.config import Activation
from model.data.augment import AugmentConfig
from model.data.datasets import build_dataset
from model.data.stream import TrainStream
from model.data.types import StereoSample
from model.losses import REFERENCE_WEIGHTS, cfnet_loss
from model.preprocess import to_normalized_tensor
from model.train.trainer import Trainer

__all__ = ["AdaptRefusedError", "AdaptResult", "Adapter"]

logger = logging.getLogger(__name__)

#: the order of the terms in train_step's list and the metrics log
TERMS = ("photometric", "smoothness", "proxy", "anchor", "replay")


class AdaptRefusedError(RuntimeError):
    """The adapted weights score worse than the start on the held-out pairs; nothing was written."""

    def __init__(self, reasons: Sequence[str], report: Path) -> None:
        self.reasons = list(reasons)
        self.report = report
        super().__init__("adapted weights refused: " + "; ".join(self.reasons) + f" (report: {report})")


class AdaptStream(Dataset[dict[str, torch.Tensor]]):
    """Position k → the k-th crop of the recordings, with its SGBM proxy labels and a replayed
    labeled scene when those are on; a pure function of (seed, k), like the training stream."""

    def __init__(self, pairs: TrainStream, labeler: ProxyLabeler | None, replay: TrainStream | None) -> None:
        self.pairs, self.labeler, self.replay = pairs, labeler, replay

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        item = self.pairs[k]
        del item["disparity"]  # zeros: the recordings have none
        if self.labeler is not None:
            item["proxy"] = torch.from_numpy(self.labeler(item["left"].numpy(), item["right"].numpy()))
        if self.replay is not None:
            r = self.replay[k]
            item.update(replay_left=r["left"], replay_right=r["right"], replay_disparity=r["disparity"])
        return item


@dataclass(frozen=True)
class AdaptResult:
    """What :meth:`Adapter.run` wrote: the weights file, its id and lineage, and the run's report."""

    out: Path
    weights_id: str
    lineage: WeightsLineage
    report: Path


def _network_of(ck: LoadedCheckpoint) -> tuple[Activation, int]:
    """The activation and max disparity the weights are for: their ``cfnet`` entry (shipped and
    exported weights), a trainer checkpoint's state, else the authors' mish and 256, as the
    predictor reads them."""
    for key, disparity_key in (("cfnet", "trained_max_disparity"), ("trainer", "max_disparity")):
        meta = ck.extra.get(key)
        if isinstance(meta, dict) and meta.get("activation") in ("mish", "relu"):
            return meta["activation"], int(meta.get(disparity_key, 256))
    logger.warning("the starting weights do not say their network: assuming the authors' (mish, 256 px)")
    return "mish", 256


def _rgb01(images: torch.Tensor, device: torch.device) -> torch.Tensor:
    """uint8 (B, H, W, 3) → float (B, 3, H, W) in [0, 1] (what the photometric terms compare)."""
    return images.to(device).permute(0, 3, 1, 2).float().div_(255.0)


class Adapter(Trainer):
    """Adapt ``cfg.weights`` to ``cfg.source``'s pairs; see the module docstring."""

    def __init__(self, cfg: AdaptConfig, resume: str | None = None) -> None:
        self.adapt_cfg = cfg
        parent = load_checkpoint(cfg.weights, map_location="cpu")
        activation, max_disparity = _network_of(parent)
        self.parent_id = parent.weights_id
        source = build_source(cfg.source)
        safety = cfg.safety
        size = check_source(source, 1 if safety.test_time else safety.min_pairs, cfg.crop)
        self.split: SourceSplit = split_source(source, size, safety.heldout_fraction, safety.test_time)
        self.recordings_sha256 = source.fingerprint()
        if safety.test_time:
            logger.warning("test-time adaptation: the %d pair(s) are adapted on and scored, none held out", len(source))
        logger.info(
            "recordings %s: %d pairs of %dx%d (sha256 %s…), %d adapted on, %d scored",
            source.name, len(source), size[1], size[0], self.recordings_sha256[:12],
            len(self.split.train), len(self.split.heldout),
        )  # fmt: skip
        self.before: HeldoutScore | None = None
        self.loss_first: dict[str, float] = {}
        self._recent: deque[dict[str, float]] = deque(maxlen=cfg.log_every)
        tcfg = cfg.train_config(max_disparity, activation)
        super().__init__(tcfg, resume=resume, train_set=subset(source, self.split.train))
        losses = cfg.losses
        # the starting weights, for the anchor: the parent's parameters (not its buffers), fp32
        self.start: dict[str, torch.Tensor] = {}
        if losses.anchor > 0:
            params = dict(self.net.named_parameters())
            self.start = {n: parent.state_dict[n].to(self.device, torch.float32) for n in params}
        self.labeler = ProxyLabeler(
            max_disparity=cfg.sgbm_max_disparity or max_disparity,
            uniqueness_ratio=losses.proxy_uniqueness,
            lr_max_px=losses.proxy_lr_px,
        )
        self.replay_set = build_dataset(losses.replay_data) if losses.replay > 0 and losses.replay_data else None
        self.last_terms: dict[str, float] = {}
        # CPU seconds of this process in the steps it ran (the data workers' excluded), for the cost
        self.step_cpu_s = 0.0
        self.steps_run = 0

    # -- the trainer's hooks

    def _build_net(self, activation: Activation) -> torch.nn.Module:
        net = super()._build_net(activation)
        # frozen: eval-mode batch norm (the parent's statistics); CFNet has no dropout, and the
        # training contract does not depend on the mode, so the forward is otherwise training's
        return net if self.adapt_cfg.bn == "train" else net.eval()

    def _stream(self) -> Dataset[dict[str, torch.Tensor]]:
        cfg = self.adapt_cfg
        pairs = TrainStream(self.train_set, self.cfg.augment_config(), seed=cfg.seed, shuffle=True)
        replay = None
        if self.replay_set is not None:
            # the supervised recipe's colour jitter is fine here: replayed scenes have labels
            aug = AugmentConfig(chromatic=True, crop=cfg.crop, occlusion_prob=0.0)
            replay = TrainStream(self.replay_set, aug, seed=cfg.seed + 1, shuffle=True)
        return AdaptStream(pairs, self.labeler if cfg.losses.proxy > 0 else None, replay)

    def _log_extras(self) -> dict[str, Any]:
        return {"adapt": dict(self.last_terms)}

    def trainer_state(self) -> dict[str, Any]:
        state = super().trainer_state()
        state["adapt"] = self._identity() | {
            "before": None if self.before is None else self.before.as_dict(),
            "loss_first": self.loss_first,
            "recent": list(self._recent),
        }
        return state

    def _identity(self) -> dict[str, Any]:
        """What a checkpoint of this adaptation must match to be resumed by it."""
        return {
            "parent_weights_id": self.parent_id,
            "recordings_sha256": self.recordings_sha256,
            "settings": self.adapt_cfg.settings(),
        }

    def _resume(self, path: Path) -> None:
        ck = load_checkpoint(path, map_location="cpu")
        trainer = ck.extra.get("trainer")
        saved = trainer.get("adapt") if isinstance(trainer, dict) else None
        if not isinstance(saved, dict):
            raise ValueError(f"{path} is no adaptation checkpoint (no adapt state)")
        mine = self._identity()
        for key, value in mine.items():
            if key == "settings":
                # only the run's length may differ: a finished run resumed with more steps goes on
                a = {k: v for k, v in saved["settings"].items() if k != "steps"}
                b = {k: v for k, v in value.items() if k != "steps"}
                if a != b:
                    changed = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
                    raise ValueError(f"{path} was made with other settings ({', '.join(changed)}): start a new run")
            elif saved.get(key) != value:
                raise ValueError(
                    f"{path} adapts other {key.split('_')[0]} ({saved.get(key)} vs {value}): start a new run"
                )
        super()._resume(path)
        if saved.get("before") is not None:
            self.before = HeldoutScore(**{k: saved["before"][k] for k in HeldoutScore.__dataclass_fields__})
        self.loss_first = dict(saved.get("loss_first") or {})
        self._recent.extend(saved.get("recent") or [])

    # -- one step

    def train_step(self, batch: dict[str, torch.Tensor]) -> tuple[float, list[float]]:
        """One adaptation step on a collated batch; returns (weighted loss, the TERMS, unweighted)."""
        cpu0 = time.process_time()
        w = self.adapt_cfg.losses
        lr = self.lr_at(self.step)
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        dev = self.device
        left = to_normalized_tensor(batch["left"], dev)  # B×3×H×W
        right = to_normalized_tensor(batch["right"], dev)
        self.optimizer.zero_grad(set_to_none=True)
        terms: dict[str, torch.Tensor] = {}
        if w.gate_px is not None:
            full = self.net.forward_train_with_distributions(left, right)  # type: ignore[operator]
            outs, gate = full.disparities, uncertainty_gate(full.uncertainty.detach(), w.gate_px)
        else:
            outs, gate = self.net.forward_train(left, right), None  # type: ignore[operator]
        outs = [o.float() for o in outs]
        if w.photometric > 0 or w.smoothness > 0:
            rgb_l, rgb_r = _rgb01(batch["left"], dev), _rgb01(batch["right"], dev)
            if w.outputs == "final":
                scored = [(outs[-1], 1.0)]
            else:
                total = sum(REFERENCE_WEIGHTS)
                scored = [(o, r / total) for o, r in zip(outs, REFERENCE_WEIGHTS, strict=True)]
            if w.photometric > 0:
                terms["photometric"] = sum(
                    (c * photometric_loss(rgb_l, rgb_r, o, gate) for o, c in scored), torch.zeros((), device=dev)
                )
            if w.smoothness > 0:
                terms["smoothness"] = sum(
                    (c * smoothness_loss(o, rgb_l, gate) for o, c in scored), torch.zeros((), device=dev)
                )
        if w.proxy > 0:  # 0 = no label: the reference loss's own mask skips those pixels
            terms["proxy"] = cfnet_loss(outs, batch["proxy"].to(dev), self.cfg.max_disparity)
        if w.anchor > 0:
            terms["anchor"] = anchor_loss(self.net.named_parameters(), self.start)
        if w.replay > 0:
            rl = to_normalized_tensor(batch["replay_left"], dev)
            rr = to_normalized_tensor(batch["replay_right"], dev)
            replayed = [o.float() for o in self.net.forward_train(rl, rr)]  # type: ignore[operator]
            terms["replay"] = cfnet_loss(replayed, batch["replay_disparity"].to(dev), self.cfg.max_disparity)
        weights = w.weights()
        loss = sum((weights[k] * v for k, v in terms.items()), torch.zeros((), device=dev))
        if not torch.isfinite(loss):
            logger.warning("step %d: non-finite adaptation loss %s, step skipped", self.step, float(loss))
            self.optimizer.zero_grad(set_to_none=True)
        else:
            loss.backward()
            self.optimizer.step()
        self.step += 1
        self.steps_run += 1
        self.step_cpu_s += time.process_time() - cpu0
        values = {k: float(v.detach()) for k, v in terms.items()}
        self.last_terms = values
        self._recent.append(values)
        if self.step <= self.adapt_cfg.log_every:  # the first window's mean, kept for the lineage
            n = self.step
            self.loss_first = {k: (self.loss_first.get(k, 0.0) * (n - 1) + v) / n for k, v in values.items()}
        return float(loss.detach()), [values.get(k, 0.0) for k in TERMS]

    # -- the whole adaptation

    def heldout_pairs(self) -> list[StereoSample]:
        """The held-out pairs scored: at most safety.max_pairs of the tail, evenly spaced."""
        held = list(self.split.heldout)
        n = min(len(held), self.adapt_cfg.safety.max_pairs)
        picks = [held[int(i)] for i in np.linspace(0, len(held) - 1, n).round().astype(int)]
        return [self.split.source[i] for i in picks]

    def run(self, out: str | Path) -> AdaptResult | None:
        """Score the start, adapt, score the result; write it to ``out`` unless it is worse.

        Returns None when a signal stopped the run before its last step: it checkpointed, and a
        run with ``resume="auto"`` goes on from there; nothing else is written.

        Raises:
            AdaptRefusedError: worse than the start on the held-out pairs (the report says by how much).
        """
        out = Path(out)
        cfg = self.adapt_cfg
        pairs = self.heldout_pairs()
        sgbm = [self.labeler(p.left, p.right) for p in pairs]
        if self.before is None:
            t0 = time.monotonic()
            self.before = score_heldout(self.net, pairs, self.labeler, sgbm)
            logger.info("held-out score of the start (%.1f s): %s", time.monotonic() - t0, self.before)
        self.fit()
        if self.step < self.total_steps:
            logger.warning(
                "stopped at step %d of %d: resume to finish; no weights written", self.step, self.total_steps
            )
            return None
        after = score_heldout(self.net, pairs, self.labeler, sgbm)
        logger.info("held-out score after %d steps: %s", self.step, after)
        reasons = worse_reasons(self.before, after, cfg.safety.tolerances())
        lineage = self.lineage(after)
        report = self.run_dir / "report.json"
        doc = {
            "lineage": asdict(lineage),
            "written": None if reasons else str(out),
            "refused": reasons,
            "cpu_s_per_step": self.step_cpu_s / self.steps_run if self.steps_run else None,
        }
        tmp = report.with_suffix(".tmp")
        tmp.write_text(json.dumps(doc, indent=1))
        tmp.replace(report)
        if reasons:
            raise AdaptRefusedError(reasons, report)
        meta = WeightsMeta(
            activation=self.activation,
            trained_max_disparity=self.cfg.max_disparity,
            step=self.step,
            recipe=f"adapt/{cfg.name}",
            source_weights_id=self.parent_id,
            lineage=lineage,
        )
        wid = write_weights(out, self.net, meta)
        logger.info("adapted weights %s written to %s (parent %s)", wid, out, self.parent_id)
        return AdaptResult(out, wid, lineage, report)

    def lineage(self, after: HeldoutScore) -> WeightsLineage:
        assert self.before is not None
        weights = self.adapt_cfg.losses.weights()
        last: dict[str, float] = {}
        for k in weights:
            vals = [r[k] for r in self._recent if k in r]
            last[k] = float(np.mean(vals)) if vals else math.nan
        return WeightsLineage(
            parent_weights_id=self.parent_id,
            recordings_sha256=self.recordings_sha256,
            recordings=self.split.source.describe(),
            pairs=len(self.split.train),
            heldout_pairs=len(self.split.heldout),
            steps=self.step,
            losses={
                k: {"weight": v, "first": self.loss_first.get(k, math.nan), "last": last[k]} for k, v in weights.items()
            },
            settings=self.adapt_cfg.settings(),
            heldout_before=self.before.as_dict(),
            heldout_after=after.as_dict(),
        )
