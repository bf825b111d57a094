"""Where the unlabeled rectified pairs of an adaptation come from: the :class:`PairSource` protocol,
its sources, the checks every recording passes before anything is written, and the held-out split.

A source is a :class:`~model.data.datasets.StereoDataset` without ground truth (``disparity`` is
None), in recording order, that can say what it is (:meth:`PairSource.describe`) and fingerprint
its content (:meth:`PairSource.fingerprint`, the weights' lineage records it). Sources:

* :class:`FolderSource`: a folder with ``left/`` and ``right/`` beside each other, pairs matched by
  file name and ordered by it (``python -m service.client`` reads the same layout);
* :class:`SyntheticSource`: the generator's scenes with their ground truth dropped, for measuring
  adaptation on a rendered camera (configs/adapt/newcamera.yaml), never for a fleet;
* :class:`BagSource`: rosbag2 recordings (SQLite or MCAP) of the four topics, read through
  ``cfnet_recordings`` (the ROS 2 node's and the client's own pairing and camera rule), so that a
  recording gives adaptation the pairs the node would have answered.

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
import os
import shutil
import tempfile
import weakref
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
    "BagSource",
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


class BagSource(PairSource):
    """The stereo pairs of one or more rosbag2 recordings, in recording order (each bag in stamp order).

    The bags are read once here, through :class:`cfnet_recordings.StereoBag`: every pair's images
    and its camera (each side's camera_info of the pair's stamp). The pixels are kept as lossless
    PNGs in a scratch folder (removed when the source is), which the data workers read. A bag that
    cannot be read, one without camera_info on the topics, a pair whose two images differ in size
    and images of an unusable encoding are a :class:`RecordingError`; pairs whose camera_info did
    not come in time are used (their pixels are all adaptation needs) and counted in the log.

    Args:
        paths: rosbag2 folders (or ROS 1 ``.bag`` files).
        left_topic, right_topic: the rectified image topics.
        left_info_topic, right_info_topic: their camera_info topics (default: beside the images,
            image_transport's naming).
    """

    def __init__(
        self,
        paths: str | Path | Sequence[str | Path],
        left_topic: str = "/stereo/left/image_rect",
        right_topic: str = "/stereo/right/image_rect",
        left_info_topic: str | None = None,
        right_info_topic: str | None = None,
    ) -> None:
        import cv2

        import cfnet_recordings

        self.paths = [Path(p) for p in ([paths] if isinstance(paths, str | Path) else paths)]
        if not self.paths:
            raise RecordingError("a rosbag2 source needs at least one recording")
        self.name = "rosbag2/" + "+".join(p.name for p in self.paths)
        self._scratch = Path(tempfile.mkdtemp(prefix="cfnet-adapt-bag-"))
        # a forked data worker that drops its copy of the source must not remove the main process's files
        weakref.finalize(self, _remove_scratch, self._scratch, os.getpid())
        self.pairs: list[tuple[Path, Path, str]] = []
        self.cameras: set[tuple[float, float]] = set()
        without_camera = 0
        for bag_path in self.paths:
            bag = cfnet_recordings.StereoBag(
                bag_path, left_topic, right_topic, left_info_topic=left_info_topic, right_info_topic=right_info_topic
            )
            try:
                for pair in bag.pairs():
                    name = f"{len(self.pairs):06d}-{pair.name}"
                    files = self._scratch / f"{name}_left.png", self._scratch / f"{name}_right.png"
                    for image, file in zip((pair.left, pair.right), files, strict=True):
                        pixels = image.rgb()[:, :, ::-1]  # OpenCV writes BGR
                        cv2.imwrite(str(file), np.ascontiguousarray(pixels), [cv2.IMWRITE_PNG_COMPRESSION, 1])
                    self.pairs.append((files[0], files[1], pair.name))
                    if pair.camera is None:
                        without_camera += 1
                    else:
                        self.cameras.add((round(pair.camera.fx, 3), round(pair.camera.baseline_m, 6)))
            except (cfnet_recordings.RecordingError, ValueError) as e:
                raise RecordingError(str(e)) from e  # cfnet_recordings' message names the bag and why
        if without_camera:
            logger.warning("%s: %d of %d pair(s) had no camera_info of their stamp (used all the same)",
                           self.name, without_camera, len(self.pairs))  # fmt: skip
        if len(self.cameras) > 1:
            logger.warning("%s: %d different cameras (f, baseline) in the recordings: %s",
                           self.name, len(self.cameras), sorted(self.cameras))  # fmt: skip

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> StereoSample:
        left_p, right_p, name = self.pairs[index]
        return _sample(read_image(left_p), read_image(right_p), name)

    def fingerprint(self) -> str:
        h = hashlib.sha256(b"cfnet-pairs-rosbag2\0")
        for bag_path in self.paths:
            files = sorted(p for p in bag_path.rglob("*") if p.is_file()) if bag_path.is_dir() else [bag_path]
            for p in files:
                h.update(f"{p.relative_to(bag_path) if bag_path.is_dir() else p.name}\0".encode())
                _file_sha256(p, h)
        return h.hexdigest()

    def describe(self) -> str:
        cams = ", ".join(f"f {f:g} px, baseline {b:g} m" for f, b in sorted(self.cameras)) or "camera unknown"
        return f"rosbag2 {', '.join(str(p.resolve()) for p in self.paths)} ({len(self)} pairs; {cams})"


def _remove_scratch(path: Path, owner_pid: int) -> None:
    if os.getpid() == owner_pid:
        shutil.rmtree(path, ignore_errors=True)


def _sample(left: np.ndarray, right: np.ndarray, name: str) -> StereoSample:
    if left.shape != right.shape:
        raise RecordingError(f"pair {name}: left {left.shape[1]}x{left.shape[0]} and right "
                             f"{right.shape[1]}x{right.shape[0]} differ in size")  # fmt: skip
    return StereoSample(left=left, right=right, disparity=None, name=name)


def build_source(spec: Mapping[str, Any]) -> PairSource:
    """A source from its spec: ``{type: folder, root}``, ``{type: rosbag2, paths, left_topic,
    right_topic, left_info_topic, right_info_topic}`` or ``{type: synthetic, <generator keys>,
    length, seed}``."""
    spec = dict(spec)
    kind = spec.pop("type", None)
    if kind == "folder":
        return FolderSource(**spec)
    if kind == "synthetic":
        return SyntheticSource(spec)
    if kind == "rosbag2":
        return BagSource(**spec)
    raise RecordingError(f"unknown source type {kind!r}; known: folder, rosbag2, synthetic")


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


def split_source(
    source: PairSource, size: tuple[int, int], heldout_fraction: float, test_time: bool = False
) -> SourceSplit:
    """The last ``heldout_fraction`` of the pairs (at least one) held out, the rest adapted on;
    ``test_time``: every pair both adapted on and scored (test-time adaptation, declared)."""
    n = len(source)
    if test_time:
        return SourceSplit(source, range(n), range(n), size[0], size[1])
    held = max(1, math.ceil(n * heldout_fraction))
    if held >= n:
        raise RecordingError(f"{source.name}: {n} pair(s) leave none to adapt on after holding out {held}")
    return SourceSplit(source, range(n - held), range(n - held, n), size[0], size[1])


def subset(source: PairSource, indices: Sequence[int]) -> StereoDataset:
    """The pairs of ``source`` at ``indices``, as a dataset (the trainer's training set)."""
    return _Subset(source, indices)
