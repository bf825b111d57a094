"""Shared by the texture-bank tests: fake photo sources, encoded images, and which optional sources
(Debian wallpaper packages) are installed here."""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import numpy as np
from PIL import Image

from model.data import photos
from model.data.photos import PHOTO_SOURCES, PhotoFile, PhotoSource, PhotoSourceMissingError
from tests.fakes import require_system

COUNTS = {"skimage": 18, "lomiri": 14, "mate": 12, "plasma": 11, "opencv": 18}


def need_source(name: str) -> None:
    source = PHOTO_SOURCES[name]
    try:
        photos._root(source)
    except PhotoSourceMissingError as e:
        require_system(False, f"optional photo source {name!r} is not installed ({e})")


def source_installed(name: str) -> bool:
    try:
        photos._root(PHOTO_SOURCES[name])
    except PhotoSourceMissingError:
        return False
    return True


def fake_source(root: Path, files: dict[str, bytes], name: str = "fake") -> PhotoSource:
    """A source of the given files, with their true hashes (so only the exclusion can refuse them)."""
    root.mkdir(parents=True, exist_ok=True)
    entries = []
    for path, data in files.items():
        (root / path).parent.mkdir(parents=True, exist_ok=True)
        (root / path).write_bytes(data)
        entries.append(PhotoFile(path, hashlib.sha256(data).hexdigest(), "test"))
    return PhotoSource(
        name, "a test source", "nothing to install", pypi=None, debian=None,
        roots=lambda: [root], files=tuple(entries), max_side=None, licence_text="none",
    )  # fmt: skip


def encode(rgb: np.ndarray, fmt: str = "PNG", **kw: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, fmt, **kw)
    return buf.getvalue()


def texture_like(seed: int, h: int = 300, w: int = 400) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.uniform(0, 255, (h // 10, w // 10, 3)).repeat(10, 0).repeat(10, 1)).astype(np.uint8)
