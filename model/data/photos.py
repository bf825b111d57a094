"""Surface textures cut from natural photographs, for FlyingThings-style synthetic scenes.

The 1/f noise of :mod:`model.data.synthetic` has the right spectrum but none of the structure of
photographs (edges, text, regular man-made patterns, saturated colour regions, specular spots).
FlyingThings3D textures its flying objects and backgrounds with crops of photographs; we do the
same with the photographs that ship inside scikit-image (``skimage/data``), so nothing is
downloaded. Both views of the Middlebury motorcycle pair, which is our real-image test, are left
out, as are the drawings and synthetic figures (logo, phantom, chessboards, the horse silhouette).

A texture is a random similarity transform of one photograph (scale, rotation, mirror, shift),
resampled without aliasing, with a random colour transform (hue rotation, saturation, contrast,
brightness; grey photographs get a colour cast). It is painted in left-image coordinates by the
scene generator, so both views see the same surface.
"""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np

__all__ = ["PHOTO_FILES", "load_photo_bank", "photo_texture"]

# skimage/data files used as texture sources. Excluded on purpose: motorcycle_left/right.png (the
# test pair), horse.png (a binary silhouette), logo.png, phantom.png, chessboard_*.png (drawings),
# microaneurysms.png (102×102, too small), and the non-image files.
PHOTO_FILES: tuple[str, ...] = (
    "astronaut.png",
    "brick.png",
    "camera.png",
    "cell.png",
    "chelsea.png",
    "clock_motion.png",
    "coffee.png",
    "coins.png",
    "color.png",
    "grass.png",
    "gravel.png",
    "hubble_deep_field.jpg",
    "ihc.png",
    "moon.png",
    "page.png",
    "retina.jpg",
    "rocket.jpg",
    "text.png",
)


def _skimage_data_dir() -> Path:
    import skimage.data

    return Path(skimage.data.__file__).parent


@functools.lru_cache(maxsize=1)
def load_photo_bank() -> tuple[np.ndarray, ...]:
    """The texture photographs as float32 (H, W, 3) RGB in [0, 1]; grey ones repeated to 3 channels.

    Loaded once per process (DataLoader workers each load their own copy, ~20 MB).
    """
    from PIL import Image

    root = _skimage_data_dir()
    bank = []
    for name in PHOTO_FILES:
        with Image.open(root / name) as im:
            # grey photographs become three equal channels; colour ones lose any alpha channel
            img = np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0
        bank.append(np.ascontiguousarray(img))
    return tuple(bank)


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


def photo_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A (height, width, 3) float32 texture in [0, 1] cut from a random photograph.

    Scale: a photograph pixel covers 1/0.35 … 1/1.8 texture pixels (log-uniform), so both minified
    detail and magnified, blurrier surfaces appear; rotation: any angle half of the time, within
    ±20° otherwise (man-made surfaces are often upright); mirrored half of the time; reflected at the
    borders where the transformed photograph does not cover the canvas.
    """
    bank = load_photo_bank()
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
