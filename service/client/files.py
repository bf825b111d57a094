"""Input pairs from files and folders, and the files the client writes for each result."""

from __future__ import annotations

import io
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from service.client.types import StereoResult
from service.wire import encoders
from service.wire.messages import ImageInput

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm")
#: ``NAME_left.png`` / ``NAME-right.jpg`` / ``NAME.left.ppm`` (case-insensitive).
_SIDE_RE = re.compile(r"^(?P<name>.*?)[._-]?(?P<side>left|right)$", re.IGNORECASE)
#: Output formats: KITTI uint16 PNG, lossless NPZ, colour-mapped preview PNG.
FORMATS = ("kitti", "npz", "preview")


@dataclass(frozen=True)
class PairFiles:
    name: str
    left: Path
    right: Path


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _folder_pair(left_dir: Path, right_dir: Path) -> list[PairFiles]:
    rights = {p.stem: p for p in _images(right_dir)}
    pairs = [PairFiles(p.stem, p, rights[p.stem]) for p in _images(left_dir) if p.stem in rights]
    if not pairs:
        raise ValueError(f"no images with the same name in {left_dir} and {right_dir}")
    return pairs


def find_pairs(inputs: list[Path]) -> list[PairFiles]:
    """The pairs named by the command line.

    * two files: one pair (left, right);
    * two folders: left and right images matched by file name;
    * one folder with ``left/`` and ``right/`` inside: the same;
    * one folder of ``NAME_left.EXT`` and ``NAME_right.EXT`` files (also ``-`` or ``.``).
    """
    if len(inputs) == 2 and all(p.is_file() for p in inputs):
        return [PairFiles(inputs[0].stem, inputs[0], inputs[1])]
    if len(inputs) == 2 and all(p.is_dir() for p in inputs):
        return _folder_pair(inputs[0], inputs[1])
    if len(inputs) == 1 and inputs[0].is_dir():
        folder = inputs[0]
        if (folder / "left").is_dir() and (folder / "right").is_dir():
            return _folder_pair(folder / "left", folder / "right")
        sides: dict[str, dict[str, Path]] = {}
        for path in _images(folder):
            match = _SIDE_RE.match(path.stem)
            if match:
                sides.setdefault(match["name"], {})[match["side"].lower()] = path
        pairs = [PairFiles(n, s["left"], s["right"]) for n, s in sorted(sides.items()) if len(s) == 2]
        if not pairs:
            raise ValueError(f"{folder}: no left/ and right/ folders and no NAME_left / NAME_right images")
        return pairs
    raise ValueError("give two image files, two folders, or one folder of pairs (or --bag)")


def rgb_of(data: ImageInput) -> np.ndarray:
    """uint8 RGB of an encoded image or a raw array (for the preview)."""
    if isinstance(data, np.ndarray):
        array = data if data.ndim == 3 else data[:, :, None]
        return np.ascontiguousarray(np.repeat(array, 3, axis=2) if array.shape[2] == 1 else array[:, :, :3])
    with Image.open(io.BytesIO(data)) as image:
        if image.mode.startswith("I;16") or image.mode == "I":
            wide = np.asarray(image).astype(np.int64)
            gray = (np.clip(wide, 0, 65535) >> 8).astype(np.uint8)
            return np.repeat(gray[:, :, None], 3, axis=2)
        return np.asarray(image.convert("RGB"), dtype=np.uint8)


def write_outputs(
    out_dir: Path, name: str, result: StereoResult, left: ImageInput | None, formats: tuple[str, ...]
) -> list[Path]:
    """Write ``NAME_disparity.png`` (KITTI: uint16 round(d*256), 0 invalid), ``NAME.npz``
    (float32 disparity, uncertainty, depth; bool valid) and ``NAME_preview.png``."""
    assert result.disparity is not None and result.uncertainty is not None
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    if "kitti" in formats:
        path = out_dir / f"{name}_disparity.png"
        path.write_bytes(encoders.encode_png16(encoders.kitti_png_values(result.disparity, result.valid)))
        written.append(path)
    if "npz" in formats:
        path = out_dir / f"{name}.npz"
        path.write_bytes(encoders.encode_npz(result.arrays()))
        written.append(path)
    if "preview" in formats and left is not None:
        path = out_dir / f"{name}_preview.png"
        weights = result.metadata.weights_id or None
        path.write_bytes(encoders.encode_preview(rgb_of(left), result.disparity, result.uncertainty, weights))
        written.append(path)
    return written
