"""Procedural stereo scenes with exact ground-truth disparity (numpy only, fast enough to feed training).

A scene is a stack of planar layers seen by a rectified stereo pair:

* a **background plane** covering the whole view, slanted (often like a ground plane: disparity
  growing towards the bottom);
* several **foreground objects** (ellipses, convex polygons, star-shaped blobs, thin poles), each a
  slanted plane at its own depth, occluding what lies behind.

Each layer carries a texture painted in left-image coordinates: 1/f^a noise (natural images have
roughly a 1/f amplitude spectrum), sometimes thresholded into blotches; some layers are nearly
textureless, some repetitive (stripes, checkers), to include the hard cases of stereo matching.

Rendering. A layer's disparity is d(x, y) = a + b·x + c·y in left pixels. Its warp into the right
view, x_r = x - d(x, y) = (1 - b)·x - a - c·y, is affine along each row, so the forward warp of every
layer is evaluated through its exact inverse x = (x_r + a + c·y) / (1 - b): no holes and no splatting.
Both views are composited with a z-buffer on disparity (larger = closer), so occlusions are exact and
the left view's disparity is exact at every pixel. Left pixels whose surface point is hidden in the
right view (or falls outside it) are flagged in ``occlusion``. Photometric differences between the
views (gain, gamma, noise, per camera) are applied last and can be switched off.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

__all__ = ["SyntheticConfig", "SyntheticScene", "generate_scene"]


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
        blur_prob: probability of a slight Gaussian blur (same for both views; only if photometric).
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

    def __post_init__(self) -> None:
        if self.height < 8 or self.width < 8:
            raise ValueError(f"image too small: {self.height}x{self.width}")
        if not 0 <= self.min_disparity < self.max_disparity:
            raise ValueError(
                f"need 0 <= min_disparity < max_disparity, got {self.min_disparity}, {self.max_disparity}"
            )
        if not 0 <= self.min_objects <= self.max_objects:
            raise ValueError(f"bad object count range [{self.min_objects}, {self.max_objects}]")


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
    a: float  # disparity plane d = a + b*x + c*y (left pixels)
    b: float
    c: float
    texture: np.ndarray  # float32 (H, Wc, 3) in [0, 1], indexed by left coordinates
    textured: bool

    def disparity(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        return np.asarray(self.a + self.b * x + self.c * y)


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
        layers.append(_Layer(shape, float(oa), float(ob), float(oc), tex, textured))
    return layers


def _bilinear(tex: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample (H, W, C) at float x and integer-valued y (1-D arrays), clamped at the borders."""
    w = tex.shape[1]
    x = np.clip(x, 0.0, w - 1.0)
    x0 = np.floor(x).astype(np.int64)
    x1 = np.minimum(x0 + 1, w - 1)
    fx = (x - x0).astype(np.float32)[:, None]
    yi = y.astype(np.int64)
    return tex[yi, x0] * (1.0 - fx) + tex[yi, x1] * fx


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
    tmp = sum(k[i] * pad[:, i : i + img.shape[1]] for i in range(len(k)))
    return np.asarray(sum(k[i] * tmp[i : i + img.shape[0]] for i in range(len(k))), dtype=np.float32)


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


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
    n = len(layers)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)

    # left view: z-buffer on disparity over layers evaluated at the pixel grid
    best_d = np.full((h, w), -np.inf)
    left_id = np.zeros((h, w), dtype=np.int16)
    for k, layer in enumerate(layers):
        d = layer.disparity(xx, yy)
        closer = layer.shape.contains(xx, yy) & (d > best_d)
        best_d[closer] = d[closer]
        left_id[closer] = k
    disparity = best_d.astype(np.float32)

    # right view: each layer's exact inverse warp x_l = (x_r + a + c*y) / (1 - b), z-buffered
    best_r = np.full((h, w), -np.inf)
    right_id = np.full((h, w), -1, dtype=np.int16)
    right_xl = np.zeros((h, w))
    for k, layer in enumerate(layers):
        xl = (xx + layer.a + layer.c * yy) / (1.0 - layer.b)
        d = xl - xx
        closer = layer.shape.contains(xl, yy) & (d > best_r) & (xl <= canvas_w - 1)
        best_r[closer] = d[closer]
        right_id[closer] = k
        right_xl[closer] = xl[closer]

    left = np.zeros((h, w, 3), dtype=np.float32)
    right = np.zeros((h, w, 3), dtype=np.float32)
    textured_layer = np.array([layer.textured for layer in layers])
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

    if cfg.photometric:
        if rng.uniform() < cfg.blur_prob:
            sigma = float(rng.uniform(0.3, 0.8))
            left, right = _blur(left, sigma), _blur(right, sigma)
        left = _photometric(rng, left)
        right = _photometric(rng, right)
    return SyntheticScene(
        left=_to_uint8(left),
        right=_to_uint8(right),
        disparity=disparity,
        occlusion=occlusion,
        layers=left_id,
        textured=textured_layer[left_id],
    )
