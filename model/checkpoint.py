"""Loading and saving CFNet weights in the authors' checkpoint format.

The reference saves ``torch.save({'epoch', 'model', 'optimizer'})`` where ``model`` is the
state_dict of an ``nn.DataParallel`` (keys prefixed ``module.``). We accept that, a bare
state_dict, and ``_orig_mod.`` prefixes from ``torch.compile``, always through
``torch.load(weights_only=True)`` so that a checkpoint can never run code.

:func:`export_weights` turns a training checkpoint into the file that ships (``python -m
model.train export``): it lives here, beside the format it writes, so that code which only needs
the shipped weights' helpers does not import the trainer. :func:`write_weights` is that format's
one writer (export and ``python -m model.adapt`` use it), :class:`WeightsMeta` its ``cfnet`` entry
and :class:`WeightsLineage` the entry's record of how adapted weights were made.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import torch
from torch import nn

from model.cfnet import CFNet
from model.config import Activation, CFNetConfig

logger = logging.getLogger(__name__)

_PREFIXES = ("module.", "_orig_mod.")


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read or does not fit the network."""


@dataclass
class LoadedCheckpoint:
    """What :func:`load_checkpoint` read.

    Attributes:
        state_dict: parameter name → tensor, prefixes stripped.
        weights_id: first 12 hex digits of the file's sha256.
        epoch: the reference's epoch counter, if present.
        optimizer: the optimizer state, if present.
        extra: any other top-level entries (our trainer stores its own state there).
    """

    state_dict: dict[str, torch.Tensor]
    weights_id: str
    epoch: int | None = None
    optimizer: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def file_sha256(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def clean_state_dict(sd: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """Strip leading ``module.`` / ``_orig_mod.`` prefixes (repeatedly, in any order)."""
    out: dict[str, torch.Tensor] = {}
    for k, v in sd.items():
        name = k
        stripped = True
        while stripped:
            stripped = False
            for p in _PREFIXES:
                if name.startswith(p):
                    name, stripped = name[len(p) :], True
        if not isinstance(v, torch.Tensor):
            raise CheckpointError(f"entry {k!r} is a {type(v).__name__}, not a tensor")
        out[name] = v
    return out


def load_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> LoadedCheckpoint:
    """Read a reference checkpoint or a bare state_dict with ``weights_only=True``.

    Raises:
        CheckpointError: the file is missing, damaged, not a torch file, holds objects that the
            restricted unpickler refuses, or holds no state_dict.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"checkpoint {path!r} does not exist or is not a file")
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises many types for damaged files: report them all as one
        raise CheckpointError(f"cannot read checkpoint {path!r}: {type(e).__name__}: {e}") from e
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"checkpoint {path!r} holds a {type(obj).__name__}, not a dict")
    epoch: int | None = None
    optimizer: dict[str, Any] | None = None
    extra: dict[str, Any] = {}
    if "model" in obj and isinstance(obj["model"], Mapping):
        sd = obj["model"]
        epoch = int(obj["epoch"]) if isinstance(obj.get("epoch"), int) else None
        optimizer = obj.get("optimizer") if isinstance(obj.get("optimizer"), dict) else None
        extra = {k: v for k, v in obj.items() if k not in ("model", "epoch", "optimizer")}
    elif "state_dict" in obj and isinstance(obj["state_dict"], Mapping):
        sd = obj["state_dict"]
    else:
        sd = obj
    return LoadedCheckpoint(
        state_dict=clean_state_dict(sd),
        weights_id=file_sha256(path)[:12],
        epoch=epoch,
        optimizer=optimizer,
        extra=extra,
    )


def check_state_dict(model: nn.Module, sd: Mapping[str, torch.Tensor]) -> None:
    """Raise one CheckpointError naming every missing, unexpected and mis-shaped key."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected]
    misshaped = [
        f"{k}: checkpoint {tuple(sd[k].shape)} vs model {tuple(v.shape)}"
        for k, v in expected.items()
        if k in sd and tuple(sd[k].shape) != tuple(v.shape)
    ]
    if missing or unexpected or misshaped:

        def show(items: list[str]) -> str:
            return ", ".join(items[:10]) + (f" … (+{len(items) - 10} more)" if len(items) > 10 else "")

        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys: {show(missing)}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys: {show(unexpected)}")
        if misshaped:
            parts.append(f"{len(misshaped)} mis-shaped keys: {show(misshaped)}")
        raise CheckpointError("state_dict does not fit CFNet: " + "; ".join(parts))


def load_into(model: nn.Module, sd: Mapping[str, torch.Tensor]) -> None:
    """Check then load ``sd`` strictly; fp16/bf16 tensors are cast to the model's dtypes."""
    check_state_dict(model, sd)
    expected = model.state_dict()
    cast = {k: v.to(expected[k].dtype) for k, v in sd.items()}
    model.load_state_dict(cast, strict=True)


def save_checkpoint(
    path: str | os.PathLike[str],
    model: nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    epoch: int = 0,
    extra: Mapping[str, Any] | None = None,
    dtype: torch.dtype | None = None,
) -> str:
    """Write the reference format ``{'epoch', 'model', 'optimizer'}`` with ``module.`` keys.

    ``dtype`` (for example torch.float16) casts floating-point tensors to halve the file; integer
    buffers stay int64. The file is written atomically (temp file + rename). Returns its weights id.
    """
    sd = {}
    for k, v in model.state_dict().items():
        t = v.detach().cpu()
        if dtype is not None and t.is_floating_point():
            t = t.to(dtype)
        sd["module." + k] = t
    obj: dict[str, Any] = {"epoch": int(epoch), "model": sd, "optimizer": optimizer.state_dict() if optimizer else None}
    if extra:
        obj.update(extra)
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)
    return file_sha256(path)[:12]


def export_weights(
    ckpt: str | os.PathLike[str], out: str | os.PathLike[str], dtype: torch.dtype = torch.float16
) -> str:
    """Write the weights of a training checkpoint as a shippable file in the reference format.

    The output is ``{'epoch', 'model', 'optimizer': None, 'cfnet': {...}}`` with ``module.`` keys and
    floating-point tensors cast to ``dtype`` (fp16: ~46 MB); ``model.checkpoint.load_checkpoint`` and
    the reference's ``load_state_dict(ckpt['model'])`` both read it. ``cfnet`` records the activation,
    the training max disparity, the step and the recipe name. Returns the file's weights id.
    """
    ck = load_checkpoint(ckpt, map_location="cpu")
    state = ck.extra.get("trainer", {}) if isinstance(ck.extra.get("trainer"), dict) else {}
    activation: Activation = state.get("activation", "mish")
    maxdisp = int(state.get("max_disparity", 256))
    net = CFNet(CFNetConfig(max_disparity=maxdisp, activation=activation))
    load_into(net, ck.state_dict)
    meta = WeightsMeta(
        activation=activation,
        trained_max_disparity=maxdisp,
        step=int(state.get("step", 0)),
        recipe=state.get("config", {}).get("name", "unknown"),
        source_weights_id=ck.weights_id,
    )
    wid = write_weights(out, net, meta, epoch=ck.epoch or 0, dtype=dtype)
    logger.info("exported %s -> %s (%s, weights id %s)", ckpt, out, dtype, wid)
    return wid


@dataclass(frozen=True)
class WeightsLineage:
    """How adapted weights were made (:mod:`model.adapt`): the ``lineage`` of their ``cfnet`` entry.

    Attributes:
        parent_weights_id: the weights id of the weights adaptation started from.
        recordings_sha256: hex sha256 of the recordings' content (files' bytes, in order).
        recordings: what the recordings were (kind, where, how many pairs), as their source says.
        pairs: pairs adapted on; heldout_pairs: the held-out tail, scored before and after.
        steps: optimisation steps run.
        losses: each loss that was on → {"weight", "first", "last"}: its weight and its unweighted
            mean over the first and the last logged window of steps.
        settings: the adaptation's whole configuration (``AdaptConfig``, as YAML keys).
        heldout_before, heldout_after: the label-free held-out scores of the parent and of these
            weights (``model.adapt.scoring.HeldoutScore``: photometric, lr_inconsistent, ...).
    """

    parent_weights_id: str
    recordings_sha256: str
    recordings: str
    pairs: int
    heldout_pairs: int
    steps: int
    losses: dict[str, dict[str, float]]
    settings: dict[str, Any]
    heldout_before: dict[str, float]
    heldout_after: dict[str, float]

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any]) -> WeightsLineage | None:
        """The lineage of a weights file's ``cfnet`` entry; None for weights that were not adapted."""
        raw = meta.get("lineage")
        if not isinstance(raw, Mapping):
            return None
        try:
            return cls(**{f.name: raw[f.name] for f in fields(cls)})
        except KeyError as e:
            raise CheckpointError(f"the weights' lineage lacks {e.args[0]!r}") from e


@dataclass(frozen=True)
class WeightsMeta:
    """The ``cfnet`` entry of a weights file: what the predictor builds the network from.

    Attributes:
        activation, trained_max_disparity: the network the weights are for.
        step: the training (or adaptation) step they come from; recipe: its run's name.
        source_weights_id: the weights id of the checkpoint they were written from (export) or of
            the parent weights (adaptation).
        lineage: for adapted weights, how they were made; None otherwise.
    """

    activation: Activation
    trained_max_disparity: int
    step: int
    recipe: str
    source_weights_id: str
    lineage: WeightsLineage | None = None

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if self.lineage is None:
            del d["lineage"]  # exported weights' entry stays what it always was
        return d


def write_weights(
    out: str | os.PathLike[str], net: nn.Module, meta: WeightsMeta, epoch: int = 0, dtype: torch.dtype = torch.float16
) -> str:
    """Write ``net``'s weights as a shippable file: ``{'epoch', 'model', 'optimizer': None, 'cfnet'}``.

    ``module.`` keys, floating-point tensors cast to ``dtype`` (fp16: ~46 MB), ``cfnet`` from
    ``meta``; written atomically (temp file + rename), so a crash leaves no partial file. Returns
    the file's weights id.
    """
    return save_checkpoint(out, net, optimizer=None, epoch=epoch, extra={"cfnet": meta.as_dict()}, dtype=dtype)
