"""Surface textures cut from natural photographs, for FlyingThings-style synthetic scenes.

The 1/f noise of :mod:`model.data.synthetic` has the right spectrum but none of the structure of
photographs (edges, text, regular man-made patterns, saturated colour regions, specular spots).
FlyingThings3D textures its flying objects and backgrounds with crops of photographs; we do the
same with photographs that installed packages ship, so nothing is downloaded at run time.

The bank is a list of named sources (:data:`PHOTO_SOURCES`, the registry in
:mod:`model.data.photo_sources`): each a package and the files of it that are photographs, with the
sha256 of every file as the pinned package version ships it; ``skimage`` (scikit-image's 18
photographs, configs/photo_cpu.yaml's bank) is the default, the Debian wallpaper sources are opt-in. This module
loads them (once per process and set of sources) and cuts textures from them. A requested source
that is not installed raises :class:`PhotoSourceMissingError` naming what to install; a file whose
bytes differ from the pinned version's raises :class:`PhotoSourceMismatchError` (the bank, hence
the training stream, would silently change). Drawings, renders, logos and synthetic figures are left
out of every source; so is every view of a real stereo pair with ground truth: each photograph goes
through :func:`check_not_stereo_view` (:mod:`model.data.stereo_exclusion`) as it is loaded, and a hit
refuses the whole bank. docs/textures.md lists every file with its photographer and licence.

A texture is a random similarity transform of one photograph (scale, rotation, mirror, shift),
resampled without aliasing, with a random colour transform (hue rotation, saturation, contrast,
brightness; grey photographs get a colour cast). It is painted in left-image coordinates by the
scene generator, so both views see the same surface.

The registry's and the exclusion's names are importable from here, as before the split.
"""

from __future__ import annotations

import functools
import hashlib
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from model.data.photo_sources import (
    DEFAULT_PHOTO_SOURCES,
    PHOTO_FILES,
    PHOTO_SOURCES,
    PhotoFile,
    PhotoSource,
    PhotoSourceMismatchError,
    PhotoSourceMissingError,
    normalize_sources,
)
from model.data.stereo_exclusion import StereoViewError, check_not_stereo_view

__all__ = [
    "DEFAULT_PHOTO_SOURCES",
    "PHOTO_FILES",
    "PHOTO_SOURCES",
    "Photo",
    "PhotoFile",
    "PhotoSource",
    "PhotoSourceMismatchError",
    "PhotoSourceMissingError",
    "StereoViewError",
    "check_not_stereo_view",
    "load_photo_bank",
    "load_photos",
    "normalize_sources",
    "photo_texture",
]


class Photo(NamedTuple):
    """A loaded photograph: float32 (H, W, 3) RGB in [0, 1] (grey ones as three equal channels)."""

    source: str
    path: str
    image: np.ndarray


# ---------------------------------------------------------------------------------------------------
# Loading.


def _root(source: PhotoSource) -> Path:
    """The source's directory; :class:`PhotoSourceMissingError` when its package is not installed."""
    candidates = source.roots()
    for root in candidates:
        if all((root / f.path).is_file() for f in source.files):
            return root
    looked = ", ".join(str(r) for r in candidates) or "no installed package"
    raise PhotoSourceMissingError(
        f"photo source {source.name!r} needs {source.package}: {source.install} (looked in {looked})"
    )


def _load_file(source: PhotoSource, root: Path, f: PhotoFile) -> np.ndarray:
    from PIL import Image

    data = (root / f.path).read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    name = f"{source.name}:{f.path}"
    # before the pinned-hash check: a listed file is refused as a stereo view whatever its hash
    check_not_stereo_view(name, None, digest)
    if digest != f.sha256:
        raise PhotoSourceMismatchError(
            f"{root / f.path} differs from {source.package}'s (sha256 {digest}, expected {f.sha256}): the "
            f"texture bank would change; install that version ({source.install})"
        )
    with Image.open(root / f.path) as im:
        if source.max_side is not None and im.format == "JPEG":
            # decode at the smallest DCT scale that still covers the target size (faster, same result
            # for a given Pillow/libjpeg-turbo), then area averaging to the target
            scale = source.max_side / max(im.size)
            im.draft(im.mode, (max(1, round(im.size[0] * scale)), max(1, round(im.size[1] * scale))))
        # grey photographs become three equal channels; colour ones lose any alpha channel
        rgb = np.asarray(im.convert("RGB"))
    check_not_stereo_view(name, rgb, digest)
    img = rgb.astype(np.float32) / 255.0
    if source.max_side is not None and max(img.shape[:2]) > source.max_side:
        scale = source.max_side / max(img.shape[:2])
        size = (max(8, round(img.shape[1] * scale)), max(8, round(img.shape[0] * scale)))
        img = np.clip(cv2.resize(img, size, interpolation=cv2.INTER_AREA), 0.0, 1.0)
    return np.ascontiguousarray(img, dtype=np.float32)


@functools.lru_cache(maxsize=4)
def _load(sources: tuple[str, ...]) -> tuple[Photo, ...]:
    # every source is located before any is read, so a missing one fails fast
    roots = {name: _root(PHOTO_SOURCES[name]) for name in sources}
    bank = []
    for name in sources:
        source = PHOTO_SOURCES[name]
        bank += [Photo(name, f.path, _load_file(source, roots[name], f)) for f in source.files]
    return tuple(bank)


def load_photos(sources: Iterable[str] | str = DEFAULT_PHOTO_SOURCES) -> tuple[Photo, ...]:
    """The photographs of ``sources`` with their source and path, in :data:`PHOTO_SOURCES`' order.

    Loaded once per process and set of sources (DataLoader workers each load their own copy: ~70 MB
    for scikit-image's, ~5 MB per wallpaper). Raises :class:`PhotoSourceMissingError`,
    :class:`PhotoSourceMismatchError` or :class:`StereoViewError`.
    """
    return _load(normalize_sources(sources))


def load_photo_bank(sources: Iterable[str] | str = DEFAULT_PHOTO_SOURCES) -> tuple[np.ndarray, ...]:
    """The texture photographs as float32 (H, W, 3) RGB in [0, 1]; grey ones repeated to 3 channels.

    The default is scikit-image's 18 photographs, read exactly as configs/photo_cpu.yaml's stream read them.
    """
    return _bank(normalize_sources(sources))


@functools.lru_cache(maxsize=4)
def _bank(sources: tuple[str, ...]) -> tuple[np.ndarray, ...]:
    return tuple(p.image for p in _load(sources))


# ---------------------------------------------------------------------------------------------------
# Textures.


def _colour_transform(rng: np.random.Generator, tex: np.ndarray, grey: bool) -> np.ndarray:
    """Random hue rotation, saturation, contrast and brightness of an (H, W, 3) float texture."""
    # opponent colour space: luminance + two chroma axes, so hue rotation and saturation are linear
    lum = tex.mean(axis=2, keepdims=True)
    chroma = tex - lum
    if grey:
        # grey photographs get a colour cast (painted or lit surfaces), sometimes a strong one
        cast = rng.standard_normal(3).astype(np.float32)
        cast -= cast.mean()
        cast *= np.float32(rng.uniform(0.0, 0.25) / (np.linalg.norm(cast) + 1e-6))
        chroma = chroma + cast[None, None, :] * (0.5 + lum)
    else:
        theta = rng.uniform(-np.pi, np.pi) if rng.uniform() < 0.5 else rng.uniform(-0.4, 0.4)
        # rotation about the grey axis (1, 1, 1)/sqrt(3): Rodrigues' formula
        k = np.full(3, 1.0 / np.sqrt(3.0))
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        rot = (np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * (kx @ kx)).astype(np.float32)
        chroma = chroma @ rot.T
        chroma = chroma * np.float32(np.exp(rng.uniform(np.log(0.3), np.log(1.6))))
    mean = float(lum.mean())
    contrast = float(np.exp(rng.uniform(np.log(0.25), np.log(1.3))))
    level = float(rng.uniform(0.2, 0.8))
    out = level + contrast * (lum - mean) + chroma
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def photo_texture(
    rng: np.random.Generator, height: int, width: int, sources: Iterable[str] | str = DEFAULT_PHOTO_SOURCES
) -> np.ndarray:
    """A (height, width, 3) float32 texture in [0, 1] cut from a random photograph of ``sources``.

    Every photograph of the bank is equally likely. Scale: a photograph pixel covers 1/0.35 … 1/1.8
    texture pixels (log-uniform), so both minified detail and magnified, blurrier surfaces appear;
    rotation: any angle half of the time, within ±20° otherwise (man-made surfaces are often
    upright); mirrored half of the time; reflected at the borders where the transformed photograph
    does not cover the canvas. With the default sources the stream is configs/photo_cpu.yaml's, draw for draw.
    """
    bank = load_photo_bank(sources)
    idx = int(rng.integers(len(bank)))
    photo = bank[idx]
    grey = bool(np.all(photo[..., 0] == photo[..., 1]))
    scale = float(np.exp(rng.uniform(np.log(0.35), np.log(1.8))))
    if scale < 1.0:
        # minify with area averaging first: warpAffine's bilinear sampling would alias
        ph, pw = photo.shape[:2]
        size = (max(8, round(pw * scale)), max(8, round(ph * scale)))
        photo = cv2.resize(photo, size, interpolation=cv2.INTER_AREA)
        scale = 1.0
    if rng.uniform() < 0.5:
        photo = photo[:, ::-1]
    ph, pw = photo.shape[:2]
    angle = rng.uniform(-180.0, 180.0) if rng.uniform() < 0.5 else rng.uniform(-20.0, 20.0)
    # map the photograph's random point (px, py) to the canvas centre
    px, py = rng.uniform(0, pw), rng.uniform(0, ph)
    m = cv2.getRotationMatrix2D((px, py), angle, scale)
    m[0, 2] += width / 2.0 - px
    m[1, 2] += height / 2.0 - py
    tex = cv2.warpAffine(
        np.ascontiguousarray(photo),
        m,
        (width, height),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT_101,
    )
    return _colour_transform(rng, tex, grey)


def _skimage_data_dir() -> Path:
    """scikit-image's data directory (the default source's root)."""
    return _root(PHOTO_SOURCES["skimage"])


def main(argv: list[str] | None = None) -> int:
    """``python -m model.data.photos [SOURCE ...]``: load the sources (default: all), one line each."""
    names = (argv if argv is not None else sys.argv[1:]) or list(PHOTO_SOURCES)
    status = 0
    for name in normalize_sources(names):
        source = PHOTO_SOURCES[name]
        try:
            photos = load_photos((name,))
            sizes = sorted(max(p.image.shape[:2]) for p in photos)
            line = f"{name}: {len(photos)} photograph(s), {sizes[0]}-{sizes[-1]} px, from {source.package}"
        except (PhotoSourceMissingError, PhotoSourceMismatchError, StereoViewError) as e:
            line, status = f"{name}: {type(e).__name__}: {e}", 1
        sys.stdout.write(line + "\n")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
