"""The scene's geometry: object outlines, layers with a disparity surface, and the random stack of
layers of one scene (a background plane and foreground objects, some curved).

A layer's disparity is d(x, y) = a + b·x + c·y + e·x² + f·y² + g·x·y in left pixels: a slanted
plane, or (``curved_prob``) a gently curved surface. Along a row y it is a quadratic
d = α + β·x + e·x² with α = a + c·y + f·y², β = b + g·y, so the warp into the right view,
x_r = x - d(x, y), is inverted in closed form on the branch where it is monotone (1 - ∂d/∂x > 0):

    x = 2·(α + x_r) / ((1 - β) + sqrt((1 - β)² - 4·e·(α + x_r)))

which is (x_r + α)/(1 - β) for a plane. Every layer's right view is therefore evaluated through its
exact inverse (:mod:`model.data.synthetic.render`): no holes and no splatting. Curvatures are
bounded so that |∂d/∂x| < 1/2 wherever a layer exists.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from model.data.synthetic.config import SyntheticConfig
from model.data.synthetic.textures import make_texture

__all__ = [
    "Blob",
    "ConvexPolygon",
    "Ellipse",
    "Everywhere",
    "Foliage",
    "Layer",
    "Scaled",
    "Shape",
    "curve",
    "foliage",
    "scene_layers",
]


class Shape(Protocol):
    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray: ...


@dataclass
class Everywhere:
    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.ones(np.broadcast(x, y).shape, dtype=bool)


@dataclass
class Ellipse:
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
class ConvexPolygon:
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
class Blob:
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
class Scaled:
    """``shape`` scaled by ``factor`` about (cx, cy): how the "fill" layout makes near objects big."""

    shape: Shape
    cx: float
    cy: float
    factor: float

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.shape.contains(self.cx + (x - self.cx) / self.factor, self.cy + (y - self.cy) / self.factor)


#: sub-pixel resolution of a rasterised outline (:class:`Foliage`): 1/8 px
_RASTER = 8


@dataclass
class Foliage:
    """Thin branches and clusters of small leaves, rasterised once at 1/8 px.

    ``mask`` is bool (H·8, W·8) over the canvas; a point (x, y) is inside when its 1/8-px cell is.
    The renderers ask for integer rows and sub-pixel columns, and the outline is far too fragmented
    (hundreds of leaves) for a per-primitive test at every sub-sample.
    """

    mask: np.ndarray

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        rows, cols = self.mask.shape
        xi = np.floor(x * _RASTER + 0.5).astype(np.int64)
        yi = np.floor(y * _RASTER + 0.5).astype(np.int64)
        inside = (xi >= 0) & (xi < cols) & (yi >= 0) & (yi < rows)
        out = np.zeros(x.shape, dtype=bool)
        out[inside] = self.mask[yi[inside], xi[inside]]
        return out


def foliage(rng: np.random.Generator, cx: float, cy: float, radius: float, h: int, canvas_w: int) -> Foliage:
    """A plant around (cx, cy) of about ``radius`` px: 2-5 branches from a stem, leaves along them.

    Branches are random walks 1-3 px wide; leaves are ellipses of 1.5-6 px half-axes, so gaps of a
    few pixels let the background show through everywhere: the large, fragmented occlusions of
    foliage and fences in front of a far wall.
    """
    import cv2

    s = _RASTER
    mask = np.zeros((h * s, canvas_w * s), dtype=np.uint8)
    shift = 3  # cv2's fixed-point sub-pixel bits: coordinates are given in 1/8 of a mask cell

    def pt(x: float, y: float) -> tuple[int, int]:
        return round(x * s * (1 << shift)), round(y * s * (1 << shift))

    base_x, base_y = cx + rng.uniform(-0.3, 0.3) * radius, cy + rng.uniform(0.3, 1.0) * radius
    leaf_scale = float(rng.uniform(2.0, 7.0))
    for _ in range(int(rng.integers(2, 6))):
        x, y = base_x, base_y
        angle = -np.pi / 2 + rng.uniform(-1.0, 1.0)
        width = float(rng.uniform(1.0, 3.0))
        step = max(2.0, radius / 8.0)
        for _ in range(int(rng.integers(6, 14))):
            angle += rng.uniform(-0.5, 0.5)
            nx, ny = x + step * np.cos(angle), y + step * np.sin(angle)
            cv2.line(mask, pt(x, y), pt(nx, ny), 1, max(1, round(width * s)), cv2.LINE_8, shift)
            for _ in range(int(rng.integers(2, 8))):
                lx, ly = nx + rng.normal(0, step * 0.6), ny + rng.normal(0, step * 0.6)
                axes = (leaf_scale * rng.uniform(0.6, 1.2), leaf_scale * rng.uniform(0.3, 0.7))
                cv2.ellipse(
                    mask,
                    pt(lx, ly),
                    (int(axes[0] * s * (1 << shift)), int(axes[1] * s * (1 << shift))),
                    float(rng.uniform(0, 180)),
                    0,
                    360,
                    1,
                    -1,
                    cv2.LINE_8,
                    shift,
                )
            x, y = nx, ny
            width *= 0.85
    return Foliage(mask.astype(bool))


@dataclass
class Layer:
    shape: Shape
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


def _random_shape(rng: np.random.Generator, h: int, w: int) -> tuple[Shape, float, float, float]:
    """A random object outline; returns (shape, centre x, centre y, radius) in left pixels."""
    size = min(h, w)
    cx = rng.uniform(-0.05 * w, 1.05 * w)
    cy = rng.uniform(-0.05 * h, 1.05 * h)
    radius = float(np.exp(rng.uniform(np.log(0.06 * size), np.log(0.45 * size))))
    kind = rng.uniform()
    if kind < 0.3:
        ratio = float(np.exp(rng.uniform(-0.8, 0.8)))
        shape: Shape = Ellipse(cx, cy, radius * ratio, radius / ratio, rng.uniform(0, np.pi))
    elif kind < 0.65:
        n = int(rng.integers(3, 9))
        angles = np.sort(rng.uniform(0, 2 * np.pi, size=n))
        ratio = float(np.exp(rng.uniform(-0.6, 0.6)))
        verts = np.stack([cx + radius * ratio * np.cos(angles), cy + radius / ratio * np.sin(angles)], 1)
        shape = ConvexPolygon(verts)
    elif kind < 0.9:
        k = 3
        amps = rng.uniform(0.0, 0.3, size=k) / np.arange(1, k + 1)
        shape = Blob(cx, cy, radius, amps, rng.uniform(0, 2 * np.pi, size=k))
    else:  # thin pole, near vertical
        half_w = rng.uniform(1.0, 5.0)
        half_len = rng.uniform(0.3, 0.8) * h
        theta = np.pi / 2 + rng.uniform(-0.25, 0.25)
        ux, uy = np.cos(theta), np.sin(theta)
        px, py = -uy, ux
        corners = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
        verts = np.array(
            [[cx + s * half_len * ux + t * half_w * px, cy + s * half_len * uy + t * half_w * py] for s, t in corners]
        )
        # make the order counter-clockwise in (x right, y down) axes for the half-plane test
        area = 0.5 * np.sum(verts[:, 0] * np.roll(verts[:, 1], -1) - np.roll(verts[:, 0], -1) * verts[:, 1])
        if area < 0:
            verts = verts[::-1]
        shape = ConvexPolygon(verts)
        radius = half_len
    if isinstance(shape, ConvexPolygon):
        v = shape.vertices
        area = 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
        if area < 0:
            shape = ConvexPolygon(v[::-1].copy())
    return shape, cx, cy, radius


def scene_layers(rng: np.random.Generator, cfg: SyntheticConfig, canvas_w: int) -> list[Layer]:
    h, w = cfg.height, cfg.width
    dmin, dmax = cfg.min_disparity, cfg.max_disparity
    span = dmax - dmin
    if cfg.fill_prob >= 1.0 or (cfg.fill_prob > 0 and rng.uniform() < cfg.fill_prob):
        return _fill_layers(rng, cfg, canvas_w)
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
    tex, textured = make_texture(rng, h, canvas_w, cfg)
    layers = [Layer(Everywhere(), float(a), float(b), float(c), tex, textured)]
    if cfg.curved_prob > 0 and rng.uniform() < cfg.curved_prob:
        x0, y0 = rng.uniform(0, canvas_w), rng.uniform(0, h)
        layers[0] = curve(rng, layers[0], x0, y0, 0.5 * max(canvas_w, h), cfg, canvas_w)

    _add_objects(rng, cfg, canvas_w, layers, fill=False)
    return layers


def _fill_layers(rng: np.random.Generator, cfg: SyntheticConfig, canvas_w: int) -> list[Layer]:
    """The "fill" layout: disparities spread over the whole range, near things big.

    The background is a ground plane from far (top row) to near (bottom row) seven times in ten,
    otherwise a wall at any depth of the range's lower 80 %; objects are then scaled by
    0.6 + 1.4·(d - min)/(max - min) about their centre, so the nearest are about three times the
    size of the farthest, as in a real view, and the near end of the range covers many pixels.
    """
    h = cfg.height
    dmin, dmax = cfg.min_disparity, cfg.max_disparity
    span = dmax - dmin
    if rng.uniform() < 0.7:
        far = dmin + span * rng.uniform(0.0, 0.15)
        near = dmin + span * rng.uniform(0.5, 0.97)
    else:
        far = dmin + span * rng.uniform(0.0, 0.8)
        near = far + span * rng.uniform(-0.05, 0.1)
    c = (near - far) / h
    b = span * rng.uniform(-0.1, 0.1) / canvas_w
    corners = np.array([far + b * x + c * y for x in (0, canvas_w) for y in (0, h)])
    a = far + max(0.0, dmin - corners.min())
    corners = corners + (a - far)
    if corners.max() >= dmax:  # the sideways slope pushed a corner out of range: drop it
        b, a = 0.0, min(a, dmin + 0.97 * span - max(0.0, c * h))
    tex, textured = make_texture(rng, h, canvas_w, cfg)
    layers = [Layer(Everywhere(), float(a), float(b), float(c), tex, textured)]
    if cfg.curved_prob > 0 and rng.uniform() < cfg.curved_prob:
        x0, y0 = rng.uniform(0, canvas_w), rng.uniform(0, h)
        layers[0] = curve(rng, layers[0], x0, y0, 0.5 * max(canvas_w, h), cfg, canvas_w)
    _add_objects(rng, cfg, canvas_w, layers, fill=True)
    return layers


def _add_objects(
    rng: np.random.Generator, cfg: SyntheticConfig, canvas_w: int, layers: list[Layer], fill: bool
) -> None:
    """Append `min_objects`..`max_objects` foreground layers, each in front of the background;
    ``fill``: scaled with their disparity (the "fill" layout)."""
    h, w = cfg.height, cfg.width
    dmin, dmax = cfg.min_disparity, cfg.max_disparity
    span = dmax - dmin
    n_obj = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))
    for _ in range(n_obj):
        shape, cx, cy, radius = _random_shape(rng, h, w)
        bg = float(layers[0].disparity(cx, cy))
        lo = min(float(bg) + 1.0, dmax - 2.0)
        d_c = rng.uniform(lo, dmin + 0.97 * span) if lo < dmin + 0.97 * span else lo
        if fill:
            factor = 0.6 + 1.4 * (d_c - dmin) / span
            shape, radius = Scaled(shape, cx, cy, factor), radius * factor
        if cfg.foliage_prob > 0 and rng.uniform() < cfg.foliage_prob:
            shape = foliage(rng, cx, cy, radius, h, canvas_w)
        # slant limited so the disparity over the object's extent stays within range
        margin = max(0.0, min(d_c - dmin, dmax - 1e-3 - d_c))
        max_slope = min(0.25, margin / max(radius * 1.5, 1.0))
        ob = rng.uniform(-max_slope, max_slope)
        oc = rng.uniform(-max_slope, max_slope)
        oa = d_c - ob * cx - oc * cy
        tex, textured = make_texture(rng, h, canvas_w, cfg)
        layer = Layer(shape, float(oa), float(ob), float(oc), tex, textured)
        if cfg.curved_prob > 0 and rng.uniform() < cfg.curved_prob:
            layer = curve(rng, layer, cx, cy, radius, cfg, canvas_w)
        layers.append(_within_range(layer, cx, cy, cfg))


def _within_range(layer: Layer, cx: float, cy: float, cfg: SyntheticConfig) -> Layer:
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
        layer = Layer(layer.shape, a, bx, by, layer.texture, layer.textured, e, f, g)
    flat = float(np.clip(d_c, cfg.min_disparity, cfg.max_disparity - 1e-3))
    return Layer(layer.shape, flat, 0.0, 0.0, layer.texture, layer.textured)


def curve(
    rng: np.random.Generator, layer: Layer, x0: float, y0: float, extent: float, cfg: SyntheticConfig, canvas_w: int
) -> Layer:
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
        cand = Layer(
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
