"""Layer textures, painted in left-image coordinates: 1/f^a noise (natural images have roughly a 1/f
amplitude spectrum), sometimes thresholded into blotches, nearly textureless or periodic paint (the
hard cases of stereo matching), or (``photo_prob``) a crop of a natural photograph
(:mod:`model.data.photos`, FlyingThings style)."""

from __future__ import annotations

import numpy as np

from model.data.synthetic.config import SyntheticConfig

__all__ = ["make_texture"]


def _pink_noise(rng: np.random.Generator, h: int, w: int, exponent: float, aniso: float) -> np.ndarray:
    """Zero-mean, unit-std noise with amplitude spectrum 1/f^exponent, (h, w) float32."""
    white = rng.standard_normal((h, w)).astype(np.float32)
    spec = np.fft.rfft2(white)
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt((fx * aniso) ** 2 + (fy / aniso) ** 2)
    f[0, 0] = np.inf
    spec *= f ** (-exponent)
    field = np.fft.irfft2(spec, s=(h, w)).astype(np.float32)
    field -= field.mean()
    std = float(field.std())
    return field / std if std > 0 else field


def make_texture(rng: np.random.Generator, h: int, w: int, cfg: SyntheticConfig) -> tuple[np.ndarray, bool]:
    """A layer texture, float32 (h, w, 3) in [0, 1], and whether it is textured."""
    if cfg.photo_prob > 0 and rng.uniform() < cfg.photo_prob:
        from model.data.photos import photo_texture

        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        gx, gy = rng.uniform(-0.3, 0.3, size=2)
        shade = 1.0 + gx * (xx / w - 0.5) + gy * (yy / h - 0.5)
        tex = photo_texture(rng, h, w, cfg.photo_sources) * shade[..., None]
        return np.clip(tex, 0.0, 1.0).astype(np.float32), True
    base = rng.uniform(0.1, 0.9, size=3).astype(np.float32)
    kind = rng.uniform()
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    textured = True
    lum: np.ndarray
    chroma: np.ndarray
    if kind < cfg.textureless_prob:
        # nearly uniform paint with a faint smooth gradient: matching must be inferred from context
        lum = 0.004 * _pink_noise(rng, h, w, 2.0, 1.0)
        chroma = np.zeros((h, w), np.float32)
        textured = False
    elif kind < cfg.textureless_prob + cfg.repetitive_prob:
        period = rng.uniform(4.0, 24.0)
        theta = rng.uniform(-0.5, 0.5) if rng.uniform() < 0.7 else rng.uniform(0, np.pi)
        phase = rng.uniform(0, 2 * np.pi)
        u = (xx * np.cos(theta) + yy * np.sin(theta)) * (2 * np.pi / period) + phase
        pattern = np.sin(u)
        if rng.uniform() < 0.4:  # checkerboard-like
            v = (-xx * np.sin(theta) + yy * np.cos(theta)) * (2 * np.pi / rng.uniform(4.0, 24.0))
            pattern = pattern * np.sin(v)
        if rng.uniform() < 0.5:
            pattern = np.sign(pattern)
        lum = (rng.uniform(0.08, 0.3) * pattern + 0.02 * _pink_noise(rng, h, w, 1.2, 1.0)).astype(np.float32)
        chroma = np.zeros((h, w), np.float32)
    else:
        exponent = rng.uniform(0.6, 1.5)
        aniso = float(np.exp(rng.uniform(-0.7, 0.7))) if rng.uniform() < 0.3 else 1.0
        lum = _pink_noise(rng, h, w, exponent, aniso)
        if rng.uniform() < 0.35:  # blotchy, piecewise-constant paint with sharp edges
            lum = np.tanh(rng.uniform(2.0, 8.0) * lum)
        lum *= float(np.exp(rng.uniform(np.log(0.05), np.log(0.35))))
        chroma = float(rng.uniform(0.0, 0.12)) * _pink_noise(rng, h, w, rng.uniform(1.2, 2.0), 1.0)
    cdir = rng.standard_normal(3).astype(np.float32)
    cdir -= cdir.mean()
    cdir /= float(np.linalg.norm(cdir)) + 1e-6
    # smooth shading over the surface (Lambertian, hence the same in both views)
    gx, gy = rng.uniform(-0.3, 0.3, size=2)
    shade = 1.0 + gx * (xx / w - 0.5) + gy * (yy / h - 0.5)
    tex = (base[None, None, :] + lum[..., None] + chroma[..., None] * cdir[None, None, :]) * shade[..., None]
    return np.clip(tex, 0.0, 1.0).astype(np.float32), textured
