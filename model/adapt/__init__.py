"""Label-free adaptation of the CFNet weights to a fleet's own cameras (issue 24, docs/adapt.md).

``python -m model.adapt`` (:mod:`~model.adapt.cli`) takes the current weights and unlabeled
rectified pairs and writes adapted weights that record their lineage. The pieces:
:mod:`~model.adapt.config` (the recipe), :mod:`~model.adapt.sources` (where the pairs come from,
their checks and the held-out split), :mod:`~model.adapt.losses` (the self-supervised terms),
:mod:`~model.adapt.proxy` (StereoSGBM's confident labels), :mod:`~model.adapt.scoring` (the
label-free held-out score and the refusal rule) and :mod:`~model.adapt.adapter` (the run: the
trainer's loop with the adaptation step).
"""

from model.adapt.adapter import Adapter, AdaptRefusedError, AdaptResult
from model.adapt.config import AdaptConfig, Losses, Safety, load_adapt_config
from model.adapt.sources import FolderSource, PairSource, RecordingError, SyntheticSource, build_source

__all__ = [
    "AdaptConfig",
    "AdaptRefusedError",
    "AdaptResult",
    "Adapter",
    "FolderSource",
    "Losses",
    "PairSource",
    "RecordingError",
    "Safety",
    "SyntheticSource",
    "build_source",
    "load_adapt_config",
]
