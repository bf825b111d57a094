"""Training CFNet: configuration (:mod:`~model.train.config`), the trainer (:mod:`~model.train.trainer`,
with its validation in :mod:`~model.train.validation`) and the command line (:mod:`~model.train.cli`,
``python -m model.train``; docs/training.md).

The names below are the package's public API; :func:`export_weights` lives beside the checkpoint
format, in :mod:`model.checkpoint`, and is importable from here because shipping weights ends a run.
"""

from model.checkpoint import export_weights
from model.train.cli import main
from model.train.config import StepSchedule, TrainConfig, load_config
from model.train.trainer import Trainer, find_latest_checkpoint
from model.train.validation import validate

__all__ = [
    "StepSchedule",
    "TrainConfig",
    "Trainer",
    "export_weights",
    "find_latest_checkpoint",
    "load_config",
    "main",
    "validate",
]
