"""Where the unlabeled rectified pairs of an adaptation come from: the :class:`PairSource` protocol,
its sources, the checks every recording passes before anything is written, and the held-out split.

A source is a :class:`~model.data.datasets.StereoDataset` without ground truth (``disparity`` is
None), in recording order, that can say what it is (:meth:`PairSource.describe`) and fingerprint
its content (:meth:`PairSource.fingerprint`, the weights' lineage records it). Sources:

* :class:`FolderSource`: a folder with ``left/`` and ``right/`` beside each other, pairs matched by
  file name and ordered by it (``python -m service.client`` reads the same layout);
* :class:`SyntheticSource`: the generator's scenes with their ground truth dropped, for measuring
  adaptation on a rendered camera (configs/adapt/newcamera.yaml), never for a fleet;
* rosbag2 recordings: not here yet. The reader is the neutral ``cfnet_recordings`` package
  (being written, torch-free, importable by ``model``); until it lands, ``type: rosbag2`` is an
  error that says so. docs/adapt.md shows how to turn a bag into a folder of pairs meanwhile.

:func:`check_source` reads every pair once and raises :class:`RecordingError` for an unreadable
or corrupt image, left and right views of different sizes, pairs of different sizes, pairs smaller
than the training crop, and a recording too short to hold out a split. The tail of the recording
is held out (:func:`split_source`): consecutive frames are near copies of each other, so an
interleaved split would score the network on frames it trained on.
"""

from __future__ import annotations

import abc
import hashlib
import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model.data.datasets import StereoDataset, SyntheticDataset
from model.data.io import read_image
from model.data.synthetic import SyntheticConfig
from model.data.types import StereoSample

__all__ = [
    "FolderSource",
    "PairSource",
    "RecordingError",
    "SourceSplit",
    "SyntheticSource",
    "build_source",
    "check_source",
    "split_source",
    "subset",
]

logger = logging.getLogger(__name__)

#: image files a folder source reads (what PIL decodes losslessly or as the robot wrote it)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp")


class RecordingError(ValueError):
    """A recording that cannot be adapted on: unreadable, corrupt, inconsistent or too short."""


class PairSource(StereoDataset, abc.ABC):
    """Unlabeled rectified pairs in recording order: ``source[i]`` is a StereoSample without ground truth."""

    @abc.abstractmethod
    def fingerprint(self) -> str:
        """Hex sha256 of what fixes the pairs (the files' bytes, or the generator's settings)."""

    @abc.abstractmethod
    def describe(self) -> str:
        """What the pairs are, for people and the lineage: the kind, where they are, how many."""

    def image_size(self) -> tuple[int, int] | None:
        """(H, W) of every pair when the source knows it without reading them, else None."""
        return None


def _file_sha256(path: Path, h: Any) -> None:
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)


class FolderSource(PairSource):
    """``root/left/NAME.ext`` with ``root/right/NAME.ext``, ordered by NAME.

    Raises:
        RecordingError: no such folders, no pair in them, or an image without its other view.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.name = f"folder/{self.root.name}"
        left_dir, right_dir = self.root / "left", self.root / "right"
        if not (left_dir.is_dir() and right_dir.is_dir()):
            raise RecordingError(f"{self.root}: a folder of pairs needs left/ and right/ sub-folders")

        def images(folder: Path) -> dict[str, Path]:
            return {p.stem: p for p in sorted(folder.iterdir()) if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES}

        lefts, rights = images(left_dir), images(right_dir)
        alone = sorted(set(lefts) ^ set(rights))
        if alone:
            shown = ", ".join(alone[:5]) + (f" … (+{len(alone) - 5})" if len(alone) > 5 else "")
            raise RecordingError(f"{self.root}: {len(alone)} image(s) without the other view: {shown}")
        if not lefts:
            raise RecordingError(f"{self.root}: no image pairs in left/ and right/")
        self.pairs = [(lefts[n], rights[n]) for n in sorted(lefts)]

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> StereoSample:
        left_p, right_p = self.pairs[index]
        views = []
        for p in (left_p, right_p):
            try:
                views.append(read_image(p))
            except Exception as e:  # PIL raises many kinds for damaged files: one error names the file
                raise RecordingError(f"cannot read {p}: {type(e).__name__}: {e}") from e
        return _sample(views[0], views[1], left_p.stem)

    def fingerprint(self) -> str:
        h = hashlib.sha256(b"cfnet-pairs-folder\0")
        for left_p, right_p in self.pairs:
            for p in (left_p, right_p):
                h.update(f"{p.parent.name}/{p.name}\0".encode())
                _file_sha256(p, h)
        return h.hexdigest()

    def describe(self) -> str:
        return f"folder {self.root.resolve()} ({len(self)} pairs)"


class SyntheticSource(PairSource):
    """The generator's scenes of a synthetic dataset spec, ground truth dropped (measuring only)."""

    def __init__(self, spec: Mapping[str, Any]) -> None:
        spec = dict(spec)
        self.spec = spec
        kw = {k: v for k, v in spec.items() if k not in ("length", "seed")}
        self._scenes = SyntheticDataset(
            SyntheticConfig(**kw), length=int(spec["length"]), seed=int(spec.get("seed", 0))
        )
        self.name = f"synthetic-unlabeled/seed{self._scenes.seed}"

    def __len__(self) -> int:
        return len(self._scenes)

    def __getitem__(self, index: int) -> StereoSample:
        s = self._scenes[index]
        return StereoSample(left=s.left, right=s.right, disparity=None, name=s.name)

    def fingerprint(self) -> str:
        text = json.dumps(self.spec, sort_keys=True, default=list)
        return hashlib.sha256(b"cfnet-pairs-synthetic\0" + text.encode()).hexdigest()

    def describe(self) -> str:
        return f"synthetic scenes, seed {self._scenes.seed} ({len(self)} pairs, ground truth dropped)"

    def image_size(self) -> tuple[int, int]:
        return self._scenes.cfg.height, self._scenes.cfg.width


def _sample(left: np.ndarray, right: np.ndarray, name: str) -> StereoSample:
    if left.shape != right.shape:
        raise RecordingError(f"pair {name}: left {left.shape[1]}x{left.shape[0]} and right "
                             f"{right.shape[1]}x{right.shape[0]} differ in size")  # fmt: skip
    return StereoSample(left=left, right=right, disparity=None, name=name)


def build_source(spec: Mapping[str, Any]) -> PairSource:
    """A source from its spec: ``{type: folder, root}``, ``{type: synthetic, <generator keys>,
    length, seed}`` or ``{type: rosbag2, ...}`` (not yet: see the module docstring)."""
    spec = dict(spec)
    kind = spec.pop("type", None)
    if kind == "folder":
        return FolderSource(**spec)
    if kind == "synthetic":
        return SyntheticSource(spec)
    if kind == "rosbag2":
        raise RecordingError(
            "rosbag2 recordings are not readable yet: their reader (the cfnet_recordings package) has not "
            "landed; export the bag's pairs to a folder with left/ and right/ (docs/adapt.md) and use type: folder"
        )
    raise RecordingError(f"unknown source type {kind!r}; known: folder, synthetic (rosbag2 once its reader lands)")


@dataclass(frozen=True)
class SourceSplit:
    """The pairs adapted on and the held-out tail, scored before and after (indices into the source)."""

    source: PairSource
    train: Sequence[int]
    heldout: Sequence[int]
    height: int
    width: int


class _Subset(StereoDataset):
    def __init__(self, source: PairSource, indices: Sequence[int]) -> None:
        self.source, self.indices, self.name = source, list(indices), source.name

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, index: int) -> StereoSample:
        return self.source[self.indices[index]]


def check_source(source: PairSource, min_pairs: int, crop: tuple[int, int]) -> tuple[int, int]:
    """Read every pair once and return their (H, W), or raise :class:`RecordingError`.

    A source that knows its size without reading (the generator) is not read.
    """
    n = len(source)
    if n < min_pairs:
        raise RecordingError(f"{source.name}: {n} pair(s), too short: adaptation needs at least {min_pairs} "
                             "(a training part and a held-out part)")  # fmt: skip
    size = source.image_size()
    if size is None:
        for i in range(n):
            s = source[i]
            shape = (int(s.left.shape[0]), int(s.left.shape[1]))
            if size is None:
                size = shape
            elif shape != size:
                raise RecordingError(f"{source.name}: pair {s.name} is {shape[1]}x{shape[0]}, the recording's "
                                     f"first pair {size[1]}x{size[0]}: one camera, one size")  # fmt: skip
    assert size is not None
    if size[0] < crop[0] or size[1] < crop[1]:
        raise RecordingError(f"{source.name}: pairs of {size[1]}x{size[0]} are smaller than the training crop "
                             f"{crop[1]}x{crop[0]}")  # fmt: skip
    return size


def split_source(source: PairSource, size: tuple[int, int], heldout_fraction: float) -> SourceSplit:
    """The last ``heldout_fraction`` of the pairs (at least one) held out, the rest adapted on."""
    n = len(source)
    held = max(1, math.ceil(n * heldout_fraction))
    if held >= n:
        raise RecordingError(f"{source.name}: {n} pair(s) leave none to adapt on after holding out {held}")
    return SourceSplit(source, range(n - held), range(n - held, n), size[0], size[1])


def subset(source: PairSource, indices: Sequence[int]) -> StereoDataset:
    """The pairs of ``source`` at ``indices``, as a dataset (the trainer's training set)."""
    return _Subset(source, indices)
