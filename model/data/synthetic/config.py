"""The scene distribution's parameters: :class:`SyntheticConfig` (the keys of a recipe's synthetic dataset spec)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from model.data.photo_sources import normalize_sources

__all__ = ["JpegMode", "Render", "SyntheticConfig"]

Render = Literal["point", "area"]
JpegMode = Literal["independent", "paired"]


@dataclass(frozen=True)
class SyntheticConfig:
    """Parameters of the scene distribution.

    Attributes:
        height, width: image size in pixels.
        max_disparity: ground-truth disparities lie in [min_disparity, max_disparity), in pixels.
        min_disparity: smallest disparity of the background, in pixels.
        min_objects, max_objects: number of foreground objects (inclusive range).
        textureless_prob, repetitive_prob: probability that a layer gets a (nearly) textureless or a
            periodic texture instead of 1/f noise.
        photometric: apply gain, gamma and noise per view (False renders both views with the same
            exact radiometry, for testing geometry).
        blur_prob: probability of a slight Gaussian blur (only if photometric).
        photo_prob: probability that a layer's texture is cut from a natural photograph (otherwise
            procedural: textureless / periodic / 1/f noise as above).
        curved_prob: probability that a layer is a curved (quadratic) surface instead of a plane.
        view_light: amplitude of a smooth illumination field (gradient and vignetting) drawn
            independently for each view (0: none; only if photometric).
        blur_asym: relative difference of the two views' blur (σ_right = σ·U(1 - s, 1 + s)).
        jpeg_prob: probability, per view, of JPEG compression at quality 55-95 (only if photometric).
        render: how pixels are formed (:mod:`model.data.synthetic.render`). "point" (the default, so
            that earlier recipes' streams reproduce): left view = texels, right view = bilinear
            samples, so the right view's sharpness depends on
            the disparity's fraction. "area": both views integrate one band-limited continuous scene
            over each pixel's area, z-buffered per sub-sample; neither view's sharpness does.
        supersample: sub-samples per pixel along x in "area" mode (ignored by "point"). 4 keeps a
            right view whose surface is compressed up to 2x (|∂d/∂x| < 1/2) sampled finer than the
            texels; see docs/training.md ("Sub-pixel rendering and pixel locking") for the cost.
        jpeg_mode: "independent" (default): each view is compressed with probability ``jpeg_prob``
            at its own quality, so 2·p·(1-p) of the pairs have one JPEG view and one clean one.
            "paired": with probability ``jpeg_prob`` both views are compressed, at qualities within
            ±5 of each other, as a robot that streams both cameras with one encoder setting sends them.
        photo_sources: the texture bank's sources (:data:`model.data.photos.PHOTO_SOURCES`; default
            scikit-image's 18 photographs, the bank of configs/photo_cpu.yaml; docs/textures.md).
        fill_prob: probability that a scene has the "fill" layout (:mod:`model.data.synthetic.geometry`)
            instead of the default layout (a far background, objects anywhere in front of it,
            sizes independent of depth): a ground plane that runs from far at the top to near at
            the bottom and objects whose size grows with their disparity, as near things are big in
            a real view, so the pixels' disparities spread over the whole range up to
            ``max_disparity``. Drawn only when strictly between 0 and 1.
        foliage_prob: probability that a foreground object is foliage: thin branches with clusters of
            small leaves, with the background showing through it (large, fragmented occlusions).
        The camera model (only if photometric; the defaults draw what the recipes before these keys
        drew, so their streams reproduce):
        gamma_range: per-view gamma, log-uniform in [lo, hi].
        noise_range: per-view Gaussian noise σ (in [0, 1] units), uniform in [lo, hi].
        shot_noise: signal-dependent noise, σ² = k·v, k uniform in [lo, hi] per view; (0, 0): none.
        blur_range: σ of the slight blur (``blur_prob``), px, uniform in [lo, hi].
        vignetting: strength of the lens falloff 1 - s·r⁴ (r = 1 at the image corners), with s up
            to this value and the two lenses within 10 % of each other; 0: none.
        bayer_prob: probability that both views go through an RGGB Bayer mosaic and OpenCV's
            bilinear demosaicing, as a raw sensor's pipeline does (colour fringes at edges).
    """

    height: int = 128
    width: int = 256
    max_disparity: float = 64.0
    min_disparity: float = 0.5
    min_objects: int = 2
    max_objects: int = 8
    textureless_prob: float = 0.12
    repetitive_prob: float = 0.12
    photometric: bool = True
    blur_prob: float = 0.3
    photo_prob: float = 0.0
    curved_prob: float = 0.0
    view_light: float = 0.0
    blur_asym: float = 0.0
    jpeg_prob: float = 0.0
    render: Render = "point"
    supersample: int = 4
    jpeg_mode: JpegMode = "independent"
    photo_sources: tuple[str, ...] = ("skimage",)
    fill_prob: float = 0.0
    foliage_prob: float = 0.0
    gamma_range: tuple[float, float] = (0.8, 1.25)
    noise_range: tuple[float, float] = (0.0, 0.02)
    shot_noise: tuple[float, float] = (0.0, 0.0)
    blur_range: tuple[float, float] = (0.3, 0.8)
    vignetting: float = 0.0
    bayer_prob: float = 0.0

    def __post_init__(self) -> None:
        if self.height < 8 or self.width < 8:
            raise ValueError(f"image too small: {self.height}x{self.width}")
        if not 0 <= self.min_disparity < self.max_disparity:
            raise ValueError(f"need 0 <= min_disparity < max_disparity, got {self.min_disparity}, {self.max_disparity}")
        if not 0 <= self.min_objects <= self.max_objects:
            raise ValueError(f"bad object count range [{self.min_objects}, {self.max_objects}]")
        probabilities = (
            "textureless_prob",
            "repetitive_prob",
            "blur_prob",
            "photo_prob",
            "curved_prob",
            "jpeg_prob",
            "foliage_prob",
            "fill_prob",
            "bayer_prob",
        )
        for name in probabilities:
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {getattr(self, name)}")
        if not 0.0 <= self.view_light < 1.0 or not 0.0 <= self.blur_asym < 1.0:
            raise ValueError(f"view_light and blur_asym must lie in [0, 1), got {self.view_light}, {self.blur_asym}")
        if self.render not in ("point", "area"):
            raise ValueError(f"render must be 'point' or 'area', got {self.render!r}")
        if not 1 <= self.supersample <= 64:
            raise ValueError(f"supersample must be in [1, 64], got {self.supersample}")
        if self.jpeg_mode not in ("independent", "paired"):
            raise ValueError(f"jpeg_mode must be 'independent' or 'paired', got {self.jpeg_mode!r}")
        for name, low in (("gamma_range", 1e-3), ("noise_range", 0.0), ("shot_noise", 0.0), ("blur_range", 1e-3)):
            lo_hi = tuple(float(v) for v in getattr(self, name))
            if len(lo_hi) != 2 or not low <= lo_hi[0] <= lo_hi[1]:
                raise ValueError(f"{name} must be [lo, hi] with {low} <= lo <= hi, got {getattr(self, name)}")
            object.__setattr__(self, name, lo_hi)
        if not 0.0 <= self.vignetting < 1.0:
            raise ValueError(f"vignetting must lie in [0, 1), got {self.vignetting}")
        # a YAML list becomes the validated tuple (unknown names fail here, not in a data worker)
        object.__setattr__(self, "photo_sources", normalize_sources(self.photo_sources))
