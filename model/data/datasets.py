"""Dataset readers over folders laid out as the datasets ship, plus the synthetic and motorcycle sets.

Every reader is a ``torch.utils.data.Dataset`` whose items are :class:`~model.data.types.StereoSample`
(uint8 RGB images, float32 disparity with 0 = invalid, or None without GT). None of them augments:
training wraps a reader in :class:`~model.data.stream.TrainStream` (:mod:`model.data.stream`), which
adds the §14.1 augmentations with a seed per sample so that a run is reproducible and resumable.

Expected layouts (only the parts that are read):

* Scene Flow: ``<root>/**/frames_finalpass/.../left/XXXX.png`` (or ``frames_cleanpass``), the right
  image under ``.../right/``, disparity ``<root>/**/disparity/.../left/XXXX.pfm`` (same relative path).
  FlyingThings3D's ``TRAIN``/``TEST`` folders select the split.
* KITTI 2015: ``<root>/training/image_2/*_10.png``, ``image_3/``, ``disp_occ_0/`` (or ``disp_noc_0``);
  KITTI 2012: ``<root>/training/colored_0/*_10.png``, ``colored_1/``, ``disp_occ/`` (or ``disp_noc``);
  ``testing/`` has no GT.
* Middlebury 2014: ``<root>/<Scene>-perfect/im0.png, im1.png, disp0.pfm`` (or MiddEval3
  ``<root>/<Scene>/im0.png, im1.png, disp0GT.pfm``); inf = invalid. ``half_resolution=True`` reads
  full-resolution folders at half size, as the paper trains and tests.
* ETH3D two-view: ``<root>/two_view_training/<scene>/im0.png, im1.png`` (grayscale) and
  ``disp0GT.pfm`` in the same folder or in ``<root>/two_view_training_gt/<scene>/``.
* List file: one pair per line, ``left right [disparity]``, paths relative to the list file's folder
  (or ``root``); ``#`` starts a comment.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from torch.utils.data import Dataset

from model.data.augment import half_resolution
from model.data.io import read_disparity, read_image
from model.data.synthetic import SyntheticConfig, generate_scene
from model.data.types import StereoSample

__all__ = [
    "ETH3DDataset",
    "FileListDataset",
    "KittiDataset",
    "ListFileDataset",
    "MiddleburyDataset",
    "MotorcycleDataset",
    "SceneFlowDataset",
    "StereoDataset",
    "SyntheticDataset",
    "build_dataset",
]

logger = logging.getLogger(__name__)

Entry = tuple[Path, Path, Path | None]


class StereoDataset(Dataset[StereoSample]):
    """Base class: ``len(ds)`` pairs, ``ds[i]`` a :class:`StereoSample` without augmentation."""

    name: str = "stereo"

    def __len__(self) -> int:
        raise NotImplementedError

    def __getitem__(self, index: int) -> StereoSample:
        raise NotImplementedError


class FileListDataset(StereoDataset):
    """Pairs given as explicit (left, right, disparity-or-None) paths."""

    def __init__(self, entries: Sequence[Entry], name: str, root: Path | None = None, half_res: bool = False) -> None:
        if not entries:
            raise ValueError(f"{name}: no stereo pairs found" + (f" under {root}" if root else ""))
        self.entries = list(entries)
        self.name = name
        self.root = root
        self.half_res = half_res

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, index: int) -> StereoSample:
        left_p, right_p, disp_p = self.entries[index]
        label = str(left_p.relative_to(self.root)) if self.root and left_p.is_relative_to(self.root) else str(left_p)
        sample = StereoSample(
            left=read_image(left_p),
            right=read_image(right_p),
            disparity=None if disp_p is None else read_disparity(disp_p),
            name=label,
        )
        return half_resolution(sample) if self.half_res else sample


def _require_dir(path: Path) -> Path:
    if not path.is_dir():
        raise FileNotFoundError(f"dataset folder not found: {path}")
    return path


class SceneFlowDataset(FileListDataset):
    """Scene Flow (FlyingThings3D, Monkaa, Driving): PNG pairs, PFM disparity (flipped on read).

    Args:
        root: folder containing ``frames_finalpass`` (or ``frames_cleanpass``) and ``disparity``,
            directly or in sub-folders (one per sub-dataset).
        split: "TRAIN" or "TEST" keeps paths with that component (FlyingThings3D); None keeps all.
        render_pass: "finalpass" or "cleanpass".
    """

    def __init__(self, root: str | Path, split: str | None = None, render_pass: str = "finalpass") -> None:
        root = _require_dir(Path(root))
        frames_name = f"frames_{render_pass}"
        entries: list[Entry] = []
        frame_dirs = [root / frames_name] if (root / frames_name).is_dir() else sorted(root.rglob(frames_name))
        for frames in frame_dirs:
            disp_root = frames.parent / "disparity"
            for left in sorted(frames.rglob("left/*.png")):
                rel = left.relative_to(frames)
                if split is not None and split not in rel.parts:
                    continue
                right = frames / Path(*[("right" if p == "left" else p) for p in rel.parts])
                disp = (disp_root / rel).with_suffix(".pfm")
                if right.is_file() and disp.is_file():
                    entries.append((left, right, disp))
        super().__init__(entries, f"sceneflow{'/' + split if split else ''}", root)


class KittiDataset(FileListDataset):
    """KITTI 2012 or 2015 stereo (uint16 PNG / 256, 0 = invalid).

    Args:
        root: the unpacked ``data_stereo_flow`` (2012) or ``data_scene_flow`` (2015) folder.
        year: 2012 or 2015.
        split: "training" (with GT) or "testing" (no GT).
        occluded: use the occluded ("occ", all pixels) GT as the reference does, else the non-occluded.
    """

    def __init__(self, root: str | Path, year: int = 2015, split: str = "training", occluded: bool = True) -> None:
        base = _require_dir(Path(root) / split)
        if year == 2015:
            left_dir, right_dir = base / "image_2", base / "image_3"
            disp_dir = base / ("disp_occ_0" if occluded else "disp_noc_0")
        elif year == 2012:
            left_dir, right_dir = base / "colored_0", base / "colored_1"
            disp_dir = base / ("disp_occ" if occluded else "disp_noc")
        else:
            raise ValueError(f"KITTI year must be 2012 or 2015, got {year}")
        entries: list[Entry] = []
        for left in sorted(left_dir.glob("*_10.png")):
            right = right_dir / left.name
            disp = disp_dir / left.name
            if right.is_file():
                entries.append((left, right, disp if disp.is_file() else None))
        super().__init__(entries, f"kitti{year}/{split}", Path(root))


class MiddleburyDataset(FileListDataset):
    """Middlebury 2014 scenes or MiddEval3 (PFM, inf = invalid).

    Args:
        root: folder of scene folders, each with im0.png, im1.png and disp0.pfm or disp0GT.pfm.
        half_resolution: downscale full-resolution folders ×0.5 (images cubic, disparity nearest and
            halved), as the paper trains and tests on Middlebury. Leave False for MiddEval3's
            ``trainingH``, which is already half size.
    """

    def __init__(self, root: str | Path, half_resolution: bool = True) -> None:
        root_p = _require_dir(Path(root))
        entries: list[Entry] = []
        for scene in sorted(p for p in root_p.iterdir() if p.is_dir()):
            left, right = scene / "im0.png", scene / "im1.png"
            if not (left.is_file() and right.is_file()):
                continue
            disp = next((d for d in (scene / "disp0.pfm", scene / "disp0GT.pfm") if d.is_file()), None)
            entries.append((left, right, disp))
        super().__init__(entries, "middlebury" + ("/half" if half_resolution else ""), root_p, half_resolution)


class ETH3DDataset(FileListDataset):
    """ETH3D two-view (grayscale PNG pairs, read as 3 equal channels; PFM GT, inf = invalid)."""

    def __init__(self, root: str | Path, split: str = "two_view_training") -> None:
        root_p = Path(root)
        base = _require_dir(root_p / split)
        gt_base = root_p / f"{split}_gt"
        entries: list[Entry] = []
        for scene in sorted(p for p in base.iterdir() if p.is_dir()):
            left, right = scene / "im0.png", scene / "im1.png"
            if not (left.is_file() and right.is_file()):
                continue
            disp = next(
                (d for d in (scene / "disp0GT.pfm", gt_base / scene.name / "disp0GT.pfm") if d.is_file()),
                None,
            )
            entries.append((left, right, disp))
        super().__init__(entries, f"eth3d/{split}", root_p)


class ListFileDataset(FileListDataset):
    """A user's own pairs: a text file with ``left right [disparity]`` per line."""

    def __init__(self, list_file: str | Path, root: str | Path | None = None) -> None:
        list_p = Path(list_file)
        base = Path(root) if root is not None else list_p.parent
        entries: list[Entry] = []
        for lineno, raw in enumerate(list_p.read_text().splitlines(), 1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.split()
            if len(parts) not in (2, 3):
                raise ValueError(f"{list_p}:{lineno}: expected 'left right [disparity]', got {raw!r}")
            paths = [p if p.is_absolute() else base / p for p in map(Path, parts)]
            for p in paths:
                if not p.is_file():
                    raise FileNotFoundError(f"{list_p}:{lineno}: missing file {p}")
            entries.append((paths[0], paths[1], paths[2] if len(paths) == 3 else None))
        super().__init__(entries, f"list/{list_p.stem}", base)


class MotorcycleDataset(StereoDataset):
    """``skimage.data.stereo_motorcycle()``: one real Middlebury 2014 pair (500×741, GT up to ~60 px).

    Args:
        scale: resize factor in (0, 1] for quick checks (images area-averaged, disparity nearest and
            multiplied by the factor; non-finite GT stays invalid).
    """

    name = "motorcycle"

    def __init__(self, scale: float = 1.0) -> None:
        if not 0 < scale <= 1:
            raise ValueError(f"scale must be in (0, 1], got {scale}")
        self.scale = scale

    def __len__(self) -> int:
        return 1

    def __getitem__(self, index: int) -> StereoSample:
        if index != 0:
            raise IndexError(index)
        from skimage.data import stereo_motorcycle

        left, right, disp = stereo_motorcycle()
        disp = np.where(np.isfinite(disp) & (disp > 0), disp, 0).astype(np.float32)
        if self.scale != 1.0:
            h, w = left.shape[:2]
            size = (max(1, round(w * self.scale)), max(1, round(h * self.scale)))
            left = cv2.resize(left, size, interpolation=cv2.INTER_AREA)
            right = cv2.resize(right, size, interpolation=cv2.INTER_AREA)
            disp = cv2.resize(disp, size, interpolation=cv2.INTER_NEAREST) * np.float32(size[0] / w)
        return StereoSample(
            left=np.ascontiguousarray(left),
            right=np.ascontiguousarray(right),
            disparity=disp.astype(np.float32),
            name="motorcycle",
        )


class SyntheticDataset(StereoDataset):
    """``length`` procedural scenes; scene ``i`` is a pure function of (seed, i).

    Use different seeds for training and held-out evaluation.
    """

    def __init__(self, cfg: SyntheticConfig, length: int, seed: int = 0) -> None:
        if length <= 0:
            raise ValueError(f"length must be positive, got {length}")
        self.cfg = cfg
        self.length = length
        self.seed = seed
        self.name = f"synthetic/seed{seed}"

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> StereoSample:
        if not 0 <= index < self.length:
            raise IndexError(index)
        scene = generate_scene(self.cfg, np.random.default_rng([self.seed, index]))
        return StereoSample(
            left=scene.left,
            right=scene.right,
            disparity=scene.disparity,
            name=f"synthetic/{self.seed}/{index:06d}",
        )


class _Concat(StereoDataset):
    def __init__(self, parts: Sequence[StereoDataset]) -> None:
        self.parts = list(parts)
        self.offsets = np.cumsum([0] + [len(p) for p in self.parts])
        self.name = "+".join(p.name for p in self.parts)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getitem__(self, index: int) -> StereoSample:
        if not 0 <= index < len(self):
            raise IndexError(index)
        part = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return self.parts[part][index - int(self.offsets[part])]


class _First(StereoDataset):
    """The first ``n`` pairs of a reader."""

    def __init__(self, base: StereoDataset, n: int) -> None:
        if n <= 0:
            raise ValueError(f"pairs must be positive, got {n}")
        self.base, self.n = base, min(n, len(base))
        self.name = base.name

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, index: int) -> StereoSample:
        if not 0 <= index < self.n:
            raise IndexError(index)
        return self.base[index]


def _suite(path: str, pairs: int | None = None, sets: Sequence[str] | None = None) -> StereoDataset:
    """The sets of a held-out suite file (``model.evaluate.suite``'s format: a ``sets`` mapping of
    dataset specs), each cut to its first ``pairs`` pairs, one after another: how a training run
    validates on the suite without writing its sets twice."""
    import yaml

    raw = yaml.safe_load(Path(path).read_text())
    if not isinstance(raw, dict) or not isinstance(raw.get("sets"), dict):
        raise ValueError(f"{path}: not a suite (a mapping with a `sets` mapping of dataset specs)")
    names = list(raw["sets"]) if sets is None else list(sets)
    unknown = [n for n in names if n not in raw["sets"]]
    if unknown:
        raise ValueError(f"{path}: unknown set(s) {unknown}; the suite has {list(raw['sets'])}")
    parts = [build_dataset(dict(raw["sets"][n])) for n in names]
    if pairs is not None:
        parts = [_First(p, int(pairs)) for p in parts]
    ds = _Concat(parts)
    ds.name = f"suite/{Path(path).stem}(" + ",".join(names) + ")"
    return ds


_BUILDERS: dict[str, Callable[..., StereoDataset]] = {
    "sceneflow": SceneFlowDataset,
    "kitti": KittiDataset,
    "middlebury": MiddleburyDataset,
    "eth3d": ETH3DDataset,
    "list": ListFileDataset,
    "motorcycle": MotorcycleDataset,
    "suite": _suite,
}


def build_dataset(spec: dict[str, Any]) -> StereoDataset:
    """Build a reader from a config mapping.

    ``{"type": "synthetic", "height", "width", "max_disparity", "length", "seed", ...}``,
    ``{"type": "kitti", "root", "year"}``, ``{"type": "concat", "parts": [spec, ...]}``,
    ``{"type": "suite", "path": "configs/suites/heldout.yaml", "pairs": 8}`` (each set's first pairs), where any spec
    may carry ``repeat: n`` (the reference repeats ETH3D twice in its fine-tuning mix). Other types:
    sceneflow, middlebury, eth3d, list, motorcycle, with their constructor arguments as keys.
    """
    spec = dict(spec)
    kind = spec.pop("type")
    repeat = int(spec.pop("repeat", 1))
    ds: StereoDataset
    if kind == "concat":
        ds = _Concat([build_dataset(p) for p in spec.pop("parts")])
    elif kind == "synthetic":
        length = int(spec.pop("length"))
        seed = int(spec.pop("seed", 0))
        ds = SyntheticDataset(SyntheticConfig(**spec), length=length, seed=seed)
    elif kind in _BUILDERS:
        ds = _BUILDERS[kind](**spec)
    else:
        raise ValueError(f"unknown dataset type {kind!r}; known: synthetic, concat, {', '.join(_BUILDERS)}")
    if repeat > 1:
        ds = _Concat([ds] * repeat)
    logger.info("dataset %s: %d pairs", ds.name, len(ds))
    return ds
