"""One random scene: its layers (:mod:`~model.data.synthetic.geometry`), both views
(:mod:`~model.data.synthetic.render`), then each camera's photometry
(:mod:`~model.data.synthetic.photometry`); one generator state gives one scene, in both render modes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.data.synthetic.config import SyntheticConfig
from model.data.synthetic.geometry import scene_layers
from model.data.synthetic.photometry import (
    bayer_demosaic,
    blur,
    gain_gamma_noise,
    illumination,
    lens_vignetting,
    maybe_jpeg,
    maybe_jpeg_pair,
    to_uint8,
)
from model.data.synthetic.render import render_views

__all__ = ["SyntheticScene", "generate_scene"]


@dataclass
class SyntheticScene:
    """One rendered stereo pair.

    Attributes:
        left, right: uint8 (H, W, 3) RGB images.
        disparity: float32 (H, W) exact disparity of the left view, in pixels (all > 0).
        occlusion: bool (H, W), True where the left pixel's surface point is not visible in the right
            view (hidden by a closer layer, or outside the right image).
        layers: int16 (H, W), index of the visible layer in the left view (0 = background).
        textured: bool (H, W), False on layers rendered (nearly) textureless.
    """

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    occlusion: np.ndarray
    layers: np.ndarray
    textured: np.ndarray


def generate_scene(cfg: SyntheticConfig, rng: np.random.Generator) -> SyntheticScene:
    """Render one random scene.

    Args:
        cfg: the scene distribution.
        rng: source of randomness; the same generator state gives the same scene.

    Returns:
        The rendered pair with exact left disparity, occlusion and layer maps.
    """
    h, w = cfg.height, cfg.width
    canvas_w = w + int(np.ceil(cfg.max_disparity)) + 2
    layers = scene_layers(rng, cfg, canvas_w)
    views = render_views(layers, cfg, canvas_w)
    left, right, left_id = views.left, views.right, views.left_id
    textured_layer = np.array([layer.textured for layer in layers])

    if cfg.photometric:
        if rng.uniform() < cfg.blur_prob:
            sigma = float(rng.uniform(*cfg.blur_range))
            sigma_r = sigma * float(rng.uniform(1.0 - cfg.blur_asym, 1.0 + cfg.blur_asym)) if cfg.blur_asym else sigma
            left, right = blur(left, sigma), blur(right, sigma_r)
        if cfg.view_light > 0:
            left = left * illumination(rng, h, w, cfg.view_light)[..., None]
            right = right * illumination(rng, h, w, cfg.view_light)[..., None]
        if cfg.vignetting > 0:
            strength = float(rng.uniform(0.5, 1.0)) * cfg.vignetting
            left = left * lens_vignetting(h, w, strength)[..., None]
            right = right * lens_vignetting(h, w, strength * float(rng.uniform(0.9, 1.1)))[..., None]
        noise = {"gamma_range": cfg.gamma_range, "noise_range": cfg.noise_range, "shot_noise": cfg.shot_noise}
        left = gain_gamma_noise(rng, left, **noise)
        right = gain_gamma_noise(rng, right, **noise)
    left_u8, right_u8 = to_uint8(left), to_uint8(right)
    if cfg.photometric and cfg.bayer_prob > 0 and rng.uniform() < cfg.bayer_prob:
        left_u8, right_u8 = bayer_demosaic(left_u8), bayer_demosaic(right_u8)
    if cfg.photometric and cfg.jpeg_prob > 0:
        if cfg.jpeg_mode == "paired":
            left_u8, right_u8 = maybe_jpeg_pair(rng, left_u8, right_u8, cfg.jpeg_prob)
        else:
            left_u8 = maybe_jpeg(rng, left_u8, cfg.jpeg_prob)
            right_u8 = maybe_jpeg(rng, right_u8, cfg.jpeg_prob)
    return SyntheticScene(
        left=left_u8,
        right=right_u8,
        disparity=views.disparity,
        occlusion=views.occlusion,
        layers=left_id,
        textured=textured_layer[left_id],
    )
