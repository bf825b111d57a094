"""Procedural stereo scenes with exact ground-truth disparity (numpy only, fast enough to feed training).

A scene is a stack of planar layers seen by a rectified stereo pair:

* a **background plane** covering the whole view, slanted (often like a ground plane: disparity
  growing towards the bottom);
* several **foreground objects** (ellipses, convex polygons, star-shaped blobs, thin poles), each a
  slanted plane at its own depth, occluding what lies behind.

Each layer carries a texture painted in left-image coordinates: 1/f^a noise (natural images have
roughly a 1/f amplitude spectrum), sometimes thresholded into blotches, or (``photo_prob``) a crop of
a natural photograph (:mod:`model.data.photos`, FlyingThings style); some layers are nearly
textureless, some repetitive (stripes, checkers), to include the hard cases of stereo matching.

Rendering. A layer's disparity is d(x, y) = a + b·x + c·y + e·x² + f·y² + g·x·y in left pixels:
a slanted plane, or (``curved_prob``) a gently curved surface. Along a row y it is a quadratic
d = α + β·x + e·x² with α = a + c·y + f·y², β = b + g·y, so the warp into the right view,
x_r = x - d(x, y), is inverted in closed form on the branch where it is monotone (1 - ∂d/∂x > 0):

    x = 2·(α + x_r) / ((1 - β) + sqrt((1 - β)² - 4·e·(α + x_r)))

which is (x_r + α)/(1 - β) for a plane. Every layer's right view is therefore evaluated through its
exact inverse: no holes and no splatting. Curvatures are bounded so that |∂d/∂x| < 1/2 wherever a
layer exists. Both views are composited with a z-buffer on disparity (larger = closer), so
occlusions are exact and the left view's disparity is exact at every pixel. Left pixels whose
surface point is hidden in the right view (or falls outside it) are flagged in ``occlusion``.
Photometric differences between the views (gain, gamma, noise, a smooth illumination field, blur,
JPEG compression, per camera) are applied last and can be switched off.

Pixels (``render``). The default "point" renderer takes the left view straight from the texture at
texel positions and the right view as bilinear samples at the warped, fractional positions. Bilinear
sampling of white noise keeps 62 % of its variance at fraction 0.25 and 50 % at 0.5, so the right
view's sharpness depends on the fractional part of the disparity: a cue no camera has, which a
network can learn to lock onto integer disparities with. In "area" mode both views are images of
one continuous scene, formed the same way:

* each layer's texture is continued between texels along its rows by a band-limited kernel (a
  Lanczos-windowed low-pass, cut-off 0.4 cycles per texel, 8 taps): a band-limited signal looks the
  same, statistically, at every sub-texel offset, which no interpolating kernel (bilinear, cubic)
  achieves on texel-scale detail;
* each pixel integrates that scene over its width: ``supersample`` sub-samples spread evenly across
  the pixel, each z-buffered on its own (occlusion edges become mixed pixels in both views, as in a
  camera), averaged; and over its height with the same kernel along the image columns (rows are
  common to both views, so nothing there depends on disparity; it keeps the views isotropic).

The ground truth is still the left disparity at the pixel centre and the occlusion, layer and
texture maps are those of the pixel centres, exactly as in "point" mode; the same generator state
gives the same scene (geometry, textures, photometry) in both modes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

__all__ = ["SyntheticConfig", "SyntheticScene", "generate_scene"]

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
        render: how pixels are formed (module docstring). "point" (default; rounds one and two): left
            view = texels, right view = bilinear samples, so the right view's sharpness depends on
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
            scikit-image's 18 photographs, round two's bank; docs/textures.md).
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

    def __post_init__(self) -> None:
        if self.height < 8 or self.width < 8:
            raise ValueError(f"image too small: {self.height}x{self.width}")
        if not 0 <= self.min_disparity < self.max_disparity:
            raise ValueError(
                f"need 0 <= min_disparity < max_disparity, got {self.min_disparity}, {self.max_disparity}"
            )
        if not 0 <= self.min_objects <= self.max_objects:
            raise ValueError(f"bad object count range [{self.min_objects}, {self.max_objects}]")
        for name in ("textureless_prob", "repetitive_prob", "blur_prob", "photo_prob", "curved_prob", "jpeg_prob"):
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
        from model.data.photo_sources import normalize_sources

        # a YAML list becomes the validated tuple (unknown names fail here, not in a data worker)
        object.__setattr__(self, "photo_sources", normalize_sources(self.photo_sources))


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


class _Shape(Protocol):
    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray: ...


@dataclass
class _Everywhere:
    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.ones(np.broadcast(x, y).shape, dtype=bool)


@dataclass
class _Ellipse:
    cx: float
    cy: float
    rx: float
    ry: float
    angle: float

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        c, s = np.cos(self.angle), np.sin(self.angle)
        dx, dy = x - self.cx, y - self.cy
        u = (dx * c + dy * s) / self.rx
        v = (-dx * s + dy * c) / self.ry
        return u * u + v * v <= 1.0


@dataclass
class _ConvexPolygon:
    vertices: np.ndarray  # (N, 2) x, y in counter-clockwise order (in image axes: y down)

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        inside = np.ones(np.broadcast(x, y).shape, dtype=bool)
        n = len(self.vertices)
        for i in range(n):
            x0, y0 = self.vertices[i]
            x1, y1 = self.vertices[(i + 1) % n]
            inside &= (x1 - x0) * (y - y0) - (y1 - y0) * (x - x0) >= 0.0
        return inside


@dataclass
class _Blob:
    cx: float
    cy: float
    radius: float
    amps: np.ndarray  # (K,) relative amplitude of harmonic k+2
    phases: np.ndarray  # (K,)

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        dx, dy = x - self.cx, y - self.cy
        theta = np.arctan2(dy, dx)
        r = np.ones_like(theta)
        for k, (a, p) in enumerate(zip(self.amps, self.phases, strict=True)):
            r += a * np.cos((k + 2) * theta + p)
        r *= self.radius
        return dx * dx + dy * dy <= r * r


@dataclass
class _Layer:
    shape: _Shape
    a: float  # disparity d = a + b*x + c*y + e*x^2 + f*y^2 + g*x*y (left pixels)
    b: float
    c: float
    texture: np.ndarray  # float32 (H, Wc, 3) in [0, 1], indexed by left coordinates
    textured: bool
    e: float = 0.0
    f: float = 0.0
    g: float = 0.0

    @property
    def curved(self) -> bool:
        return self.e != 0.0 or self.f != 0.0 or self.g != 0.0

    def disparity(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        d = self.a + self.b * x + self.c * y
        if self.curved:
            d = d + self.e * x * x + self.f * y * y + self.g * x * y
        return np.asarray(d)

    def slope_x(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """∂d/∂x, which must stay below 1 for the right view to be a function of x (and is kept < 1/2)."""
        return np.asarray(self.b + 2.0 * self.e * x + self.g * y)

    def left_x(self, xr: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The left x whose surface point lands on right pixel ``xr`` in row ``y``, and where one exists.

        Solves x - d(x, y) = xr exactly (see the module docstring) on the monotone branch.
        """
        if not self.curved:
            return (xr + self.a + self.c * y) / (1.0 - self.b), np.ones(np.shape(xr), dtype=bool)
        alpha = self.a + self.c * y + self.f * y * y
        one_minus_beta = 1.0 - (self.b + self.g * y)
        rhs = alpha + xr
        disc = one_minus_beta * one_minus_beta - 4.0 * self.e * rhs
        ok = (disc >= 0.0) & (one_minus_beta > 0.0)
        root = np.sqrt(np.maximum(disc, 0.0))
        return 2.0 * rhs / np.where(ok, one_minus_beta + root, 1.0), ok


# ----------------------------------------------------------------------------- textures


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


def _make_texture(rng: np.random.Generator, h: int, w: int, cfg: SyntheticConfig) -> tuple[np.ndarray, bool]:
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


# ----------------------------------------------------------------------------- geometry


def _random_shape(rng: np.random.Generator, h: int, w: int) -> tuple[_Shape, float, float, float]:
    """A random object outline; returns (shape, centre x, centre y, radius) in left pixels."""
    size = min(h, w)
    cx = rng.uniform(-0.05 * w, 1.05 * w)
    cy = rng.uniform(-0.05 * h, 1.05 * h)
    radius = float(np.exp(rng.uniform(np.log(0.06 * size), np.log(0.45 * size))))
    kind = rng.uniform()
    if kind < 0.3:
        ratio = float(np.exp(rng.uniform(-0.8, 0.8)))
        shape: _Shape = _Ellipse(cx, cy, radius * ratio, radius / ratio, rng.uniform(0, np.pi))
    elif kind < 0.65:
        n = int(rng.integers(3, 9))
        angles = np.sort(rng.uniform(0, 2 * np.pi, size=n))
        ratio = float(np.exp(rng.uniform(-0.6, 0.6)))
        verts = np.stack([cx + radius * ratio * np.cos(angles), cy + radius / ratio * np.sin(angles)], 1)
        shape = _ConvexPolygon(verts)
    elif kind < 0.9:
        k = 3
        amps = rng.uniform(0.0, 0.3, size=k) / np.arange(1, k + 1)
        shape = _Blob(cx, cy, radius, amps, rng.uniform(0, 2 * np.pi, size=k))
    else:  # thin pole, near vertical
        half_w = rng.uniform(1.0, 5.0)
        half_len = rng.uniform(0.3, 0.8) * h
        theta = np.pi / 2 + rng.uniform(-0.25, 0.25)
        ux, uy = np.cos(theta), np.sin(theta)
        px, py = -uy, ux
        corners = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
        verts = np.array(
            [
                [cx + s * half_len * ux + t * half_w * px, cy + s * half_len * uy + t * half_w * py]
                for s, t in corners
            ]
        )
        # make the order counter-clockwise in (x right, y down) axes for the half-plane test
        area = 0.5 * np.sum(verts[:, 0] * np.roll(verts[:, 1], -1) - np.roll(verts[:, 0], -1) * verts[:, 1])
        if area < 0:
            verts = verts[::-1]
        shape = _ConvexPolygon(verts)
        radius = half_len
    if isinstance(shape, _ConvexPolygon):
        v = shape.vertices
        area = 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
        if area < 0:
            shape = _ConvexPolygon(v[::-1].copy())
    return shape, cx, cy, radius


def _scene_layers(rng: np.random.Generator, cfg: SyntheticConfig, canvas_w: int) -> list[_Layer]:
    h, w = cfg.height, cfg.width
    dmin, dmax = cfg.min_disparity, cfg.max_disparity
    span = dmax - dmin
    # background: disparity at the top-left corner, plus a vertical (ground-like) and horizontal slope
    far = dmin + span * rng.uniform(0.0, 0.3)
    down = span * rng.uniform(0.0, 0.4) if rng.uniform() < 0.6 else span * rng.uniform(-0.05, 0.1)
    across = span * rng.uniform(-0.15, 0.15)
    c = down / h
    b = float(np.clip(across / w, -0.4, 0.4))
    a = far
    # keep the background within [dmin, dmax) over the whole canvas
    corners = np.array([a + b * x + c * y for x in (0, canvas_w) for y in (0, h)])
    a += max(0.0, dmin - corners.min())
    corners = corners + max(0.0, dmin - corners.min())
    if corners.max() >= dmax:
        scale = (0.6 * span) / max(corners.max() - corners.min(), 1e-6)
        b, c = b * min(scale, 1.0), c * min(scale, 1.0)
        a = dmin + 0.1 * span - min(0.0, b * canvas_w) - min(0.0, c * h)
    tex, textured = _make_texture(rng, h, canvas_w, cfg)
    layers = [_Layer(_Everywhere(), float(a), float(b), float(c), tex, textured)]
    if cfg.curved_prob > 0 and rng.uniform() < cfg.curved_prob:
        x0, y0 = rng.uniform(0, canvas_w), rng.uniform(0, h)
        layers[0] = _curve(rng, layers[0], x0, y0, 0.5 * max(canvas_w, h), cfg, canvas_w)

    n_obj = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))
    for _ in range(n_obj):
        shape, cx, cy, radius = _random_shape(rng, h, w)
        bg = float(layers[0].disparity(cx, cy))
        lo = min(float(bg) + 1.0, dmax - 2.0)
        d_c = rng.uniform(lo, dmin + 0.97 * span) if lo < dmin + 0.97 * span else lo
        # slant limited so the disparity over the object's extent stays within range
        margin = max(0.0, min(d_c - dmin, dmax - 1e-3 - d_c))
        max_slope = min(0.25, margin / max(radius * 1.5, 1.0))
        ob = rng.uniform(-max_slope, max_slope)
        oc = rng.uniform(-max_slope, max_slope)
        oa = d_c - ob * cx - oc * cy
        tex, textured = _make_texture(rng, h, canvas_w, cfg)
        layer = _Layer(shape, float(oa), float(ob), float(oc), tex, textured)
        if cfg.curved_prob > 0 and rng.uniform() < cfg.curved_prob:
            layer = _curve(rng, layer, cx, cy, radius, cfg, canvas_w)
        layers.append(_within_range(layer, cx, cy, cfg))
    return layers


def _within_range(layer: _Layer, cx: float, cy: float, cfg: SyntheticConfig) -> _Layer:
    """Flatten ``layer`` about (cx, cy) until its disparity on the left view's pixels is in range.

    The slant bound above uses the object's nominal radius, which elongated outlines exceed; this
    checks the ground truth itself, on the integer pixel grid where it is reported, and halves the
    slopes and curvatures (keeping d(cx, cy)) until it lies in [min_disparity, max_disparity).
    """
    ys, xs = np.mgrid[0 : cfg.height, 0 : cfg.width].astype(np.float64)
    inside = layer.shape.contains(xs, ys)
    if not inside.any():
        return layer
    xs, ys = xs[inside], ys[inside]
    d_c = float(layer.disparity(cx, cy))
    for _ in range(12):
        d = layer.disparity(xs, ys)
        if d.min() >= cfg.min_disparity and d.max() < cfg.max_disparity:
            return layer
        e, f, g = 0.5 * layer.e, 0.5 * layer.f, 0.5 * layer.g
        # slopes at the centre, halved; then a puts d(cx, cy) back where it was
        bx = 0.5 * (layer.b + 2 * layer.e * cx + layer.g * cy) - 2 * e * cx - g * cy
        by = 0.5 * (layer.c + 2 * layer.f * cy + layer.g * cx) - 2 * f * cy - g * cx
        a = d_c - (bx * cx + by * cy + e * cx * cx + f * cy * cy + g * cx * cy)
        layer = _Layer(layer.shape, a, bx, by, layer.texture, layer.textured, e, f, g)
    flat = float(np.clip(d_c, cfg.min_disparity, cfg.max_disparity - 1e-3))
    return _Layer(layer.shape, flat, 0.0, 0.0, layer.texture, layer.textured)


def _curve(
    rng: np.random.Generator, layer: _Layer, x0: float, y0: float, extent: float, cfg: SyntheticConfig, canvas_w: int
) -> _Layer:
    """``layer`` bent into a quadratic surface around (x0, y0): a bulge, a dent, a cylinder or a saddle.

    The added disparity k1·(x-x0)² + k2·(y-y0)² + k3·(x-x0)·(y-y0) reaches about ``bulge`` px at
    distance ``extent``. The proposal is checked on a 2-px grid of the layer's whole extent over the
    canvas: it must keep the disparity in [min_disparity, max_disparity - 1) and |∂d/∂x| < 0.45, or
    it is halved (four times at most, then the plane is kept), so the right view stays exact.
    """
    span = cfg.max_disparity - cfg.min_disparity
    bulge = span * rng.uniform(0.03, 0.25) * (1.0 if rng.uniform() < 0.5 else -1.0)
    kind = rng.uniform()
    if kind < 0.4:  # sphere-like bulge or dent
        u = np.array([1.0, 1.0, 0.0]) * rng.uniform(0.5, 1.0, size=3)
    elif kind < 0.8:  # cylinder, vertical or horizontal axis
        u = np.array([1.0, 0.0, 0.0]) if rng.uniform() < 0.6 else np.array([0.0, 1.0, 0.0])
    else:  # saddle / twisted
        u = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-1.5, 1.5)])
    k1, k2, k3 = (bulge / max(extent, 4.0) ** 2) * u
    ys, xs = np.mgrid[0 : cfg.height : 2, 0:canvas_w:2].astype(np.float64)
    inside = layer.shape.contains(xs, ys)
    if not inside.any():
        return layer
    xs, ys = xs[inside], ys[inside]
    for _ in range(5):
        cand = _Layer(
            layer.shape,
            a=layer.a + k1 * x0 * x0 + k2 * y0 * y0 + k3 * x0 * y0,
            b=layer.b - 2.0 * k1 * x0 - k3 * y0,
            c=layer.c - 2.0 * k2 * y0 - k3 * x0,
            texture=layer.texture,
            textured=layer.textured,
            e=k1,
            f=k2,
            g=k3,
        )
        d = cand.disparity(xs, ys)
        if (
            d.min() >= cfg.min_disparity
            and d.max() < cfg.max_disparity - 1.0
            and np.abs(cand.slope_x(xs, ys)).max() < 0.45
        ):
            return cand
        k1, k2, k3 = 0.5 * k1, 0.5 * k2, 0.5 * k3
    return layer


def _zbuffer_left(layers: list[_Layer], xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left view z-buffer on disparity at points (xs, ys): (closest disparity float64, layer int16)."""
    best_d = np.full(xs.shape, -np.inf)
    ids = np.zeros(xs.shape, dtype=np.int16)
    for k, layer in enumerate(layers):
        d = layer.disparity(xs, ys)
        closer = layer.shape.contains(xs, ys) & (d > best_d)
        best_d[closer] = d[closer]
        ids[closer] = k
    return best_d, ids


def _zbuffer_right(
    layers: list[_Layer], xs: np.ndarray, ys: np.ndarray, canvas_w: int
) -> tuple[np.ndarray, np.ndarray]:
    """Right view z-buffer at right points (xs, ys) through each layer's exact inverse warp.

    Returns (layer int16, -1 where no layer lands; its left x float64, the texture coordinate).
    """
    best_r = np.full(xs.shape, -np.inf)
    ids = np.full(xs.shape, -1, dtype=np.int16)
    right_xl = np.zeros(xs.shape)
    for k, layer in enumerate(layers):
        xl, exists = layer.left_x(xs, ys)
        d = xl - xs
        closer = exists & layer.shape.contains(xl, ys) & (d > best_r) & (xl <= canvas_w - 1)
        best_r[closer] = d[closer]
        ids[closer] = k
        right_xl[closer] = xl[closer]
    return ids, right_xl


def _bilinear(tex: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample (H, W, C) at float x and integer-valued y (1-D arrays), clamped at the borders."""
    w = tex.shape[1]
    x = np.clip(x, 0.0, w - 1.0)
    x0 = np.floor(x).astype(np.int64)
    x1 = np.minimum(x0 + 1, w - 1)
    fx = (x - x0).astype(np.float32)[:, None]
    yi = y.astype(np.int64)
    return tex[yi, x0] * (1.0 - fx) + tex[yi, x1] * fx


# ----------------------------------------------------------------------------- area rendering

# The continuous texture along a row is sum_k tex[k]·h(x - k) with h a low-pass (cut-off
# _AREA_CUTOFF cycles per texel) windowed by a Lanczos window of _AREA_LOBES lobes. Its spectrum
# ends (but for the window's leakage) before the texel grid's Nyquist frequency 0.5, so it does not
# overlap its copies at ±1 and the field is stationary: for white-noise texels its variance and
# the variance of its 1-px differences vary by 0.2 % and 0.7 % over sub-texel offsets, where
# bilinear interpolation loses 50 % and 75 % at offset 0.5, and Keys' cubic 36 % and 61 %.
# A lower cut-off blurs the views more; 6 taps instead of 8 leak 3.5 %. Positions are resolved to
# 1/_AREA_PHASES texel (a table lookup instead of 8 sincs per sample; the rounding moves a sample by
# at most 0.002 px).
_AREA_CUTOFF = 0.4
_AREA_LOBES = 4
_AREA_PHASES = 256
_AREA_TAPS = np.arange(-_AREA_LOBES + 1, _AREA_LOBES + 1)  # texel offsets from floor(x): -3 … 4
_AREA_PAD = 2 * _AREA_LOBES  # border columns repeated around a texture before sampling it


def _area_kernel(t: np.ndarray) -> np.ndarray:
    """The continuous texture's reconstruction kernel h(t), t in texels (0 for |t| >= lobes)."""
    t = np.asarray(t, dtype=np.float64)
    fc, lobes = _AREA_CUTOFF, _AREA_LOBES
    return np.where(np.abs(t) < lobes, 2.0 * fc * np.sinc(2.0 * fc * t) * np.sinc(t / lobes), 0.0)


def _area_table() -> np.ndarray:
    """(phases, taps) float32 weights of texels floor(x) + _AREA_TAPS for x at each phase of a texel.

    Each row sums to 1, so a flat texture stays flat at every offset.
    """
    phase = np.arange(_AREA_PHASES)[:, None] / _AREA_PHASES
    w = _area_kernel(phase - _AREA_TAPS[None, :])
    return (w / w.sum(axis=1, keepdims=True)).astype(np.float32)


_AREA_TABLE = _area_table()


def _pad_texture(tex: np.ndarray) -> np.ndarray:
    """(H, Wc, C) → (H, Wc + 2·_AREA_PAD, C) with the border columns repeated, for _sample_continuous."""
    return np.pad(tex, ((0, 0), (_AREA_PAD, _AREA_PAD), (0, 0)), mode="edge")


def _sample_continuous(padded: np.ndarray, x: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The band-limited continuous texture at (x, row): (N,) float x in texels, (N,) int rows → (N, C).

    ``padded`` is the texture after :func:`_pad_texture`; beyond its ends the border repeats.
    """
    q = np.rint(x * _AREA_PHASES).astype(np.int64)
    base, phase = np.divmod(q, _AREA_PHASES)
    # the taps of a sample are consecutive texels: one (C, taps) window per sample, gathered at once
    windows = np.lib.stride_tricks.sliding_window_view(padded, len(_AREA_TAPS), axis=1)  # (H, W', C, taps)
    start = np.clip(base + (_AREA_PAD + int(_AREA_TAPS[0])), 0, windows.shape[1] - 1)
    taps = windows[rows, start]  # (N, C, taps)
    return np.matmul(taps, _AREA_TABLE[phase][:, :, None])[..., 0]


def _column_kernel(supersample: int) -> np.ndarray:
    """(2·lobes + 1,) weights: a pixel's integral over its height, the left view's kernel along x.

    Along x a left pixel averages h at its ``supersample`` sub-sample offsets; applying the same
    weights along the columns gives both views the same sharpness in y as in x.
    """
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    k = np.arange(-_AREA_LOBES, _AREA_LOBES + 1)
    g = _area_kernel(offsets[:, None] - k[None, :]).mean(axis=0)
    return (g / g.sum()).astype(np.float32)


def _filter_columns(img: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """(H, W, C) filtered along y with ``kernel`` (odd length), border rows repeated."""
    r = len(kernel) // 2
    pad = np.pad(img, ((r, r), (0, 0), (0, 0)), mode="edge")
    h = img.shape[0]
    out = np.zeros_like(img)
    for i, kv in enumerate(kernel):
        out += kv * pad[i : i + h]
    return out


def _shade(textures: list[np.ndarray], ids: np.ndarray, x: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Continuous-texture colour of each sample: ids, x, rows (...) → (..., 3) float32, 0 where id < 0.

    ``textures`` are the layers' textures after :func:`_pad_texture`.
    """
    out = np.zeros((*ids.shape, 3), dtype=np.float32)
    for k, padded in enumerate(textures):
        sel = ids == k
        if sel.any():
            out[sel] = _sample_continuous(padded, x[sel], rows[sel])
    return out


def _render_area(
    layers: list[_Layer], h: int, w: int, canvas_w: int, supersample: int
) -> tuple[np.ndarray, np.ndarray]:
    """Left and right views, each (h, w, 3) float32 in [0, 1], as pixel-area integrals of one scene.

    Sub-sample j of pixel x lies at x + (j + 1/2)/S - 1/2 in *its own* view (left or right), so a
    right pixel covers the right view's pixel area, whatever the disparity's fraction; each
    sub-sample is z-buffered on its own, then the S are averaged (a box filter over the pixel).
    """
    s = supersample
    offsets = (np.arange(s) + 0.5) / s - 0.5  # (S,) px
    xs = np.broadcast_to(np.arange(w, dtype=np.float64)[None, None, :] + offsets[:, None, None], (s, h, w))
    ys = np.broadcast_to(np.arange(h, dtype=np.float64)[None, :, None], (s, h, w))
    rows = np.broadcast_to(np.arange(h, dtype=np.int64)[None, :, None], (s, h, w))
    _, left_id = _zbuffer_left(layers, xs, ys)
    right_id, right_xl = _zbuffer_right(layers, xs, ys, canvas_w)
    textures = [_pad_texture(layer.texture) for layer in layers]
    column = _column_kernel(s)
    left = _filter_columns(_shade(textures, left_id, xs, rows).mean(axis=0), column)
    right = _filter_columns(_shade(textures, right_id, right_xl, rows).mean(axis=0), column)
    # the kernel's negative lobes overshoot at sharp texture edges; radiance is never negative
    return np.clip(left, 0.0, 1.0), np.clip(right, 0.0, 1.0)


def _photometric(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """Per-camera gain (global and per channel), gamma and Gaussian noise; float in [0, 1]."""
    gain = rng.uniform(0.75, 1.25) * rng.uniform(0.93, 1.07, size=3)
    gamma = float(np.exp(rng.uniform(np.log(0.8), np.log(1.25))))
    out = np.clip(img * gain[None, None, :].astype(np.float32), 0.0, 1.0) ** gamma
    sigma = rng.uniform(0.0, 0.02)
    out = out + rng.standard_normal(out.shape).astype(np.float32) * np.float32(sigma)
    return np.asarray(out, dtype=np.float32)


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    radius = max(1, int(np.ceil(2.5 * sigma)))
    t = np.arange(-radius, radius + 1, dtype=np.float32)
    k = np.exp(-0.5 * (t / sigma) ** 2)
    k /= k.sum()
    pad = np.pad(img, ((radius, radius), (radius, radius), (0, 0)), mode="edge")
    h, w = img.shape[:2]
    # separable: along rows, then along columns. Accumulated into arrays (not builtin sum(), whose
    # int start makes the result's type "array or 0"), in the same order, so the values are unchanged.
    tmp = np.zeros((pad.shape[0], w, img.shape[2]), dtype=np.float32)
    for i, kv in enumerate(k):
        tmp += kv * pad[:, i : i + w]
    out = np.zeros((h, w, img.shape[2]), dtype=np.float32)
    for i, kv in enumerate(k):
        out += kv * tmp[i : i + h]
    return out


def _illumination(rng: np.random.Generator, h: int, w: int, amplitude: float) -> np.ndarray:
    """A smooth multiplicative light field of one camera, (h, w) float32 around 1.

    A linear gradient (light falling off across the view) plus radial vignetting about a random
    centre, each up to ``amplitude``: the two views of a real rig differ by such fields (lens
    vignetting, non-Lambertian surfaces lit from the side).
    """
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    u, v = xx / w - 0.5, yy / h - 0.5
    gx, gy = rng.uniform(-amplitude, amplitude, size=2)
    cx, cy = rng.uniform(-0.2, 0.2, size=2)
    vig = rng.uniform(0.0, amplitude) * ((u - cx) ** 2 + (v - cy) ** 2) * 2.0
    return np.asarray(1.0 + gx * u + gy * v - vig, dtype=np.float32)


def _maybe_jpeg(rng: np.random.Generator, img: np.ndarray, prob: float) -> np.ndarray:
    """JPEG-compress a uint8 RGB view with probability ``prob`` at quality 55-95 (robots send JPEG)."""
    if rng.uniform() >= prob:
        return img
    return _jpeg(img, int(rng.integers(55, 96)))


def _maybe_jpeg_pair(
    rng: np.random.Generator, left: np.ndarray, right: np.ndarray, prob: float
) -> tuple[np.ndarray, np.ndarray]:
    """With probability ``prob``, JPEG-compress both views, at qualities q ~ U{55..95} and q ± 5."""
    if rng.uniform() >= prob:
        return left, right
    quality = int(rng.integers(55, 96))
    quality_r = int(np.clip(quality + int(rng.integers(-5, 6)), 55, 95))
    return _jpeg(left, quality), _jpeg(right, quality_r)


def _jpeg(img: np.ndarray, quality: int) -> np.ndarray:
    """A uint8 (H, W, 3) RGB view after a JPEG round trip at ``quality`` (OpenCV's encoder)."""
    import cv2

    ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else None
    if decoded is None:
        raise RuntimeError("JPEG round trip failed")
    return np.ascontiguousarray(decoded[..., ::-1])


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


@dataclass
class _Views:
    """Both views of a set of layers before any photometric change.

    left, right: float32 (H, W, 3) radiance in [0, 1]; disparity: float32 (H, W) px at the left pixel
    centres; occlusion: bool (H, W); left_id: int16 (H, W) layer at the left pixel centres.
    """

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    occlusion: np.ndarray
    left_id: np.ndarray


def _render_views(layers: list[_Layer], cfg: SyntheticConfig, canvas_w: int) -> _Views:
    """Render ``layers`` (textures ``canvas_w`` wide) at cfg's size, in cfg's ``render`` mode."""
    h, w = cfg.height, cfg.width
    n = len(layers)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)

    # at the pixel centres (the ground truth and the maps, in both modes): the left view's z-buffer
    # on disparity, and the right view's through each layer's exact inverse warp
    best_d, left_id = _zbuffer_left(layers, xx, yy)
    disparity = best_d.astype(np.float32)
    right_id, right_xl = _zbuffer_right(layers, xx, yy, canvas_w)

    if cfg.render == "area":
        left, right = _render_area(layers, h, w, canvas_w, cfg.supersample)
    else:
        left = np.zeros((h, w, 3), dtype=np.float32)
        right = np.zeros((h, w, 3), dtype=np.float32)
        for k in range(n):
            sel = left_id == k
            if sel.any():
                left[sel] = layers[k].texture[:, :w][sel]
            sel_r = right_id == k
            if sel_r.any():
                ys, _ = np.nonzero(sel_r)
                right[sel_r] = _bilinear(layers[k].texture, right_xl[sel_r], ys)

    # occlusion: the right pixels around x - d must show the same layer
    xr = xx - disparity
    x0 = np.floor(xr).astype(np.int64)
    in_view = x0 >= 0
    x0c = np.clip(x0, 0, w - 1)
    x1c = np.clip(x0 + 1, 0, w - 1)
    rows = yy.astype(np.int64)
    same = (right_id[rows, x0c] == left_id) & (right_id[rows, x1c] == left_id)
    occlusion = ~(in_view & same)
    return _Views(left, right, disparity, occlusion, left_id)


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
    layers = _scene_layers(rng, cfg, canvas_w)
    views = _render_views(layers, cfg, canvas_w)
    left, right, left_id = views.left, views.right, views.left_id
    textured_layer = np.array([layer.textured for layer in layers])

    if cfg.photometric:
        if rng.uniform() < cfg.blur_prob:
            sigma = float(rng.uniform(0.3, 0.8))
            sigma_r = sigma * float(rng.uniform(1.0 - cfg.blur_asym, 1.0 + cfg.blur_asym)) if cfg.blur_asym else sigma
            left, right = _blur(left, sigma), _blur(right, sigma_r)
        if cfg.view_light > 0:
            left = left * _illumination(rng, h, w, cfg.view_light)[..., None]
            right = right * _illumination(rng, h, w, cfg.view_light)[..., None]
        left = _photometric(rng, left)
        right = _photometric(rng, right)
    left_u8, right_u8 = _to_uint8(left), _to_uint8(right)
    if cfg.photometric and cfg.jpeg_prob > 0:
        if cfg.jpeg_mode == "paired":
            left_u8, right_u8 = _maybe_jpeg_pair(rng, left_u8, right_u8, cfg.jpeg_prob)
        else:
            left_u8 = _maybe_jpeg(rng, left_u8, cfg.jpeg_prob)
            right_u8 = _maybe_jpeg(rng, right_u8, cfg.jpeg_prob)
    return SyntheticScene(
        left=left_u8,
        right=right_u8,
        disparity=views.disparity,
        occlusion=views.occlusion,
        layers=left_id,
        textured=textured_layer[left_id],
    )
