"""Both views of a stack of layers: z-buffered on disparity (larger = closer), so occlusions are exact
and the left view's disparity is exact at every pixel; left pixels whose surface point is hidden in
the right view (or falls outside it) are flagged as occluded.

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
texture maps are those of the pixel centres, exactly as in "point" mode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.data.synthetic.config import SyntheticConfig
from model.data.synthetic.geometry import Layer

__all__ = ["Views", "render_views"]


def _zbuffer_left(layers: list[Layer], xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left view z-buffer on disparity at points (xs, ys): (closest disparity float64, layer int16)."""
    best_d = np.full(xs.shape, -np.inf)
    ids = np.zeros(xs.shape, dtype=np.int16)
    for k, layer in enumerate(layers):
        d = layer.disparity(xs, ys)
        closer = layer.shape.contains(xs, ys) & (d > best_d)
        best_d[closer] = d[closer]
        ids[closer] = k
    return best_d, ids


def _zbuffer_right(layers: list[Layer], xs: np.ndarray, ys: np.ndarray, canvas_w: int) -> tuple[np.ndarray, np.ndarray]:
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


def _render_area(layers: list[Layer], h: int, w: int, canvas_w: int, supersample: int) -> tuple[np.ndarray, np.ndarray]:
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


@dataclass
class Views:
    """Both views of a set of layers before any photometric change.

    left, right: float32 (H, W, 3) radiance in [0, 1]; disparity: float32 (H, W) px at the left pixel
    centres; occlusion: bool (H, W); left_id: int16 (H, W) layer at the left pixel centres.
    """

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    occlusion: np.ndarray
    left_id: np.ndarray


def render_views(layers: list[Layer], cfg: SyntheticConfig, canvas_w: int) -> Views:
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
    return Views(left, right, disparity, occlusion, left_id)
