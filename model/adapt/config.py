"""An adaptation's configuration: :class:`AdaptConfig` with its :class:`Losses` and :class:`Safety`
(the keys of ``configs/adapt/*.yaml``), read with :func:`load_adapt_config`.

The field names are YAML keys and the ``settings`` the adapted weights' lineage records, so they
never change name. Every loss is behind its own weight; 0 turns it off and then nothing of it is
computed (no SGBM run, no second forward, no copy of the starting weights' gradients).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

from model.adapt.scoring import Tolerances
from model.train.config import TrainConfig, read_recipe, refuse_held_out

__all__ = ["AdaptConfig", "Losses", "Safety", "load_adapt_config"]

Outputs = Literal["final", "all"]


def _number(name: str, value: Any) -> float:
    """A YAML number; YAML 1.1 reads ``1e-4`` (no dot) as a string, which is meant as a number too."""
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None


@dataclass(frozen=True)
class Losses:
    """The adaptation loss: Σ weight·term, each term unweighted in its own unit. The defaults are
    the settings chosen on the rendered new camera (configs/adapt/newcamera.yaml, docs/adapt.md §4).

    Attributes:
        photometric: weight of the SSIM + L1 reconstruction of the left view from the right one
            (:func:`model.adapt.losses.photometric_loss`; occluded and out-of-view pixels masked).
        smoothness: weight of the edge-aware smoothness of the mean-normalised disparity.
        outputs: which of the nine training outputs the two terms above score: "final" (the 1/2
            stage's output, what is served) or "all" (each with the reference loss's weight,
            normalised to sum 1, as the supervised loss spreads its gradient).
        proxy: weight of the reference smooth-L1 loss against StereoSGBM's confident,
            left-right-consistent pixels (:mod:`model.adapt.proxy`); 0: SGBM never runs.
        proxy_uniqueness: SGBM's uniqueness ratio for the proxy labels, %.
        proxy_lr_px: the proxy labels' left-right tolerance, px.
        anchor: weight of the squared distance from the starting weights, summed over the
            parameters (L2-SP; Adam's steps of lr each move a parameter by about lr, so a run's
            drift is up to steps·lr per parameter whatever this is).
        replay: weight of the reference loss on a replayed batch of labeled synthetic scenes
            (``replay_data``) each step: a second forward and backward.
        replay_data: the replayed scenes' dataset spec (a training spec: held-out texture
            sources are refused); required when ``replay`` > 0.
        gate_px: the uncertainty gate: only pixels whose predicted uncertainty (the final stage's
            std, px) is at most this teach the photometric and smoothness terms; None: all pixels.
    """

    photometric: float = 1.0
    smoothness: float = 0.05
    outputs: Outputs = "all"
    proxy: float = 0.05
    proxy_uniqueness: int = 15
    proxy_lr_px: float = 1.0
    anchor: float = 0.0
    replay: float = 0.0
    replay_data: dict[str, Any] | None = None
    gate_px: float | None = None

    def __post_init__(self) -> None:
        for name in ("photometric", "smoothness", "proxy", "anchor", "replay"):
            v = _number(f"losses.{name}", getattr(self, name))
            object.__setattr__(self, name, v)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"losses.{name} must be a finite weight >= 0, got {v}")
        if self.photometric == self.proxy == self.replay == 0:
            raise ValueError(
                "no loss teaches anything: give losses.photometric, losses.proxy or losses.replay a weight"
            )
        if self.outputs not in ("final", "all"):
            raise ValueError(f"losses.outputs must be 'final' or 'all', got {self.outputs!r}")
        if self.replay > 0:
            if not isinstance(self.replay_data, dict):
                raise ValueError("losses.replay > 0 needs losses.replay_data, a dataset spec of labeled scenes")
            refuse_held_out(self.replay_data)
        if self.gate_px is not None and not self.gate_px > 0:
            raise ValueError(f"losses.gate_px must be > 0 px or null, got {self.gate_px}")

    def weights(self) -> dict[str, float]:
        """The terms that are on, with their weights."""
        all_ = {k: getattr(self, k) for k in ("photometric", "smoothness", "proxy", "anchor", "replay")}
        return {k: float(v) for k, v in all_.items() if v > 0}


@dataclass(frozen=True)
class Safety:
    """The held-out check (:mod:`model.adapt.scoring`).

    Attributes:
        heldout_fraction: the recording's tail held out from adaptation (at least one pair).
        max_pairs: at most this many of the held-out pairs are scored (evenly spaced), each at
            full resolution and twice (both views): the check's cost.
        min_pairs: a recording with fewer pairs is too short to adapt on.
        tolerance_photometric, tolerance_lr, tolerance_sgbm: how much worse than the start each
            held-out metric may be and the weights still be written (absolute: photometric error,
            then percentage points); 0: any worsening refuses them.
        test_time: test-time adaptation: the pairs are adapted on *and* scored, nothing is held
            out (the weights are for answering these very pairs, and say so in their lineage's
            settings); a single pair is then enough (``min_pairs`` is not applied).
    """

    heldout_fraction: float = 0.2
    max_pairs: int = 16
    min_pairs: int = 10
    tolerance_photometric: float = 0.0
    tolerance_lr: float = 0.0
    tolerance_sgbm: float = 0.0
    test_time: bool = False

    def __post_init__(self) -> None:
        if not 0 < self.heldout_fraction < 1:
            raise ValueError(f"safety.heldout_fraction must lie in (0, 1), got {self.heldout_fraction}")
        if self.max_pairs < 1 or self.min_pairs < 2:
            raise ValueError(
                f"safety.max_pairs must be >= 1 and min_pairs >= 2, got {self.max_pairs}, {self.min_pairs}"
            )
        for name in ("tolerance_photometric", "tolerance_lr", "tolerance_sgbm"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"safety.{name} must be >= 0, got {getattr(self, name)}")

    def tolerances(self) -> Tolerances:
        return Tolerances(self.tolerance_photometric, self.tolerance_lr, self.tolerance_sgbm)


@dataclass(frozen=True)
class AdaptConfig:
    """One adaptation. Field names are the YAML keys; the defaults of the run's length, crop and
    learning rate are those chosen on the rendered new camera (docs/adapt.md §4).

    Attributes:
        name: the run's name; its checkpoints and report go to ``out_dir`` (default ``runs/adapt/<name>``).
        weights: the starting (parent) weights, a checkpoint or shipped weights file.
        source: where the unlabeled pairs come from (:func:`model.adapt.sources.build_source`).
        steps: optimisation steps; batch_size pairs (random crops) each.
        crop: (height, width) of the training crops, multiples of 32.
        lr: Adam's learning rate (constant), betas (0.9, 0.999) as in training.
        seed: seeds the crops' positions and the replayed scenes.
        device: "cpu", "cuda" or "cuda:N".
        num_threads: torch intra-op threads of the adapting process; num_workers: data processes
            (each one thread), which decode the pairs, crop them and run SGBM for the proxy labels.
        sgbm_max_disparity: StereoSGBM's search range for the proxy labels and the held-out check,
            px (None: the network's); a fleet whose nearest objects are far sets it lower, so that
            SGBM searches less and leaves fewer columns at the image's left unmatched.
        bn: "frozen" keeps the batch-norm statistics of the starting weights (batches of one or two
            crops cannot estimate them); "train" updates them as training does.
        log_every, checkpoint_minutes, keep_checkpoints: as in :class:`model.train.TrainConfig`.
        losses: :class:`Losses`. safety: :class:`Safety`.
    """

    name: str
    weights: str
    source: dict[str, Any]
    steps: int = 80
    batch_size: int = 1
    crop: tuple[int, int] = (128, 256)
    lr: float = 5e-5
    seed: int = 1
    device: str = "cpu"
    num_threads: int = 2
    num_workers: int = 1
    sgbm_max_disparity: int | None = None
    bn: Literal["frozen", "train"] = "frozen"
    log_every: int = 10
    checkpoint_minutes: float = 10.0
    keep_checkpoints: int = 2
    out_dir: str | None = None
    losses: Losses = field(default_factory=Losses)
    safety: Safety = field(default_factory=Safety)

    def __post_init__(self) -> None:
        if not isinstance(self.source, dict) or "type" not in self.source:
            raise ValueError(f"source must be a mapping with a type, got {self.source!r}")
        crop = tuple(int(v) for v in self.crop)
        if len(crop) != 2 or min(crop) < 64 or crop[0] % 32 or crop[1] % 32:
            raise ValueError(f"crop must be (height, width), multiples of 32 and at least 64, got {self.crop}")
        object.__setattr__(self, "crop", crop)
        object.__setattr__(self, "lr", _number("lr", self.lr))
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError(f"steps and batch_size must be >= 1, got {self.steps}, {self.batch_size}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.sgbm_max_disparity is not None and self.sgbm_max_disparity < 16:
            raise ValueError(f"sgbm_max_disparity must be >= 16 px or null, got {self.sgbm_max_disparity}")
        if self.bn not in ("frozen", "train"):
            raise ValueError(f"bn must be 'frozen' or 'train', got {self.bn!r}")
        if self.num_threads < 1 or self.num_workers < 0:
            raise ValueError(
                f"num_threads must be >= 1 and num_workers >= 0, got {self.num_threads}, {self.num_workers}"
            )

    @property
    def run_dir(self) -> Path:
        return Path(self.out_dir) if self.out_dir else Path("runs") / "adapt" / self.name

    def settings(self) -> dict[str, Any]:
        """The configuration as JSON-able data (the lineage's ``settings``)."""
        d = asdict(self)
        d["crop"] = list(self.crop)
        return d

    def train_config(self, max_disparity: int, activation: str) -> TrainConfig:
        """The optimisation run the trainer carries out: crops only (no colour jitter, which would
        break the photometric constancy the loss relies on), a constant LR, fp32."""
        return TrainConfig(
            name=self.name,
            train=None,
            val=None,
            augment={"chromatic": False, "crop": list(self.crop), "occlusion_prob": 0.0},
            max_disparity=max_disparity,
            activation=activation,  # type: ignore[arg-type]
            batch_size=self.batch_size,
            lr=self.lr,
            schedule_unit="step",
            max_steps=self.steps,
            init_from=self.weights,
            seed=self.seed,
            device=self.device,
            num_threads=self.num_threads,
            num_workers=self.num_workers,
            log_every=self.log_every,
            checkpoint_minutes=self.checkpoint_minutes,
            keep_checkpoints=self.keep_checkpoints,
            out_dir=str(self.run_dir),
        )


def load_adapt_config(path: str | Path | None, overrides: Sequence[str] = ()) -> AdaptConfig:
    """Read a YAML adaptation recipe with ``key=value`` overrides (dotted keys: ``losses.proxy=0.5``)."""
    raw = read_recipe(path, overrides)
    known = {f.name for f in fields(AdaptConfig)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ValueError(f"unknown adaptation keys {unknown}; known: {sorted(known)}")
    for key, cls in (("losses", Losses), ("safety", Safety)):
        part = raw.get(key) or {}
        if not isinstance(part, dict):
            raise ValueError(f"{key} must be a mapping, got {part!r}")
        names = {f.name for f in fields(cls)}
        bad = sorted(set(part) - names)
        if bad:
            raise ValueError(f"unknown {key} keys {bad}; known: {sorted(names)}")
        raw[key] = cls(**part)
    missing = [k for k in ("name", "weights", "source") if k not in raw]
    if missing:
        raise ValueError(f"an adaptation needs {missing}")
    return AdaptConfig(**raw)
