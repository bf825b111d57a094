"""What each camera does to its view after the scene is rendered: gain, gamma and noise (Gaussian, and
signal-dependent shot noise), a slight blur (``blur_asym`` apart between the views), a smooth
illumination field of its own (``view_light``), the lens's vignetting, a Bayer mosaic demosaiced,
and JPEG compression (``jpeg_prob``, per view or paired). All of it can be switched off
(``photometric=False``) to test geometry."""

from __future__ import annotations

import numpy as np

__all__ = [
    "bayer_demosaic",
    "blur",
    "gain_gamma_noise",
    "illumination",
    "jpeg",
    "lens_vignetting",
    "maybe_jpeg",
    "maybe_jpeg_pair",
    "to_uint8",
]


def gain_gamma_noise(
    rng: np.random.Generator,
    img: np.ndarray,
    gamma_range: tuple[float, float] = (0.8, 1.25),
    noise_range: tuple[float, float] = (0.0, 0.02),
    shot_noise: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """Per-camera gain (global and per channel), gamma and noise; float (H, W, 3) in [0, 1] in and out.

    Gamma is log-uniform in ``gamma_range``; Gaussian noise σ uniform in ``noise_range``; with
    ``shot_noise`` (k uniform in it, drawn only when its upper end is > 0) a signal-dependent term of
    variance k·v is added as a photon-limited sensor has. The defaults draw exactly what the function drew
    before the ranges were settings, so existing recipes' streams reproduce.
    """
    gain = rng.uniform(0.75, 1.25) * rng.uniform(0.93, 1.07, size=3)
    gamma = float(np.exp(rng.uniform(np.log(gamma_range[0]), np.log(gamma_range[1]))))
    out = np.clip(img * gain[None, None, :].astype(np.float32), 0.0, 1.0) ** gamma
    sigma = rng.uniform(*noise_range)
    out = out + rng.standard_normal(out.shape).astype(np.float32) * np.float32(sigma)
    if shot_noise[1] > 0:
        k = rng.uniform(*shot_noise)
        signal = np.clip(out, 0.0, 1.0)
        out = out + rng.standard_normal(out.shape).astype(np.float32) * np.sqrt(np.float32(k) * signal)
    return np.asarray(out, dtype=np.float32)


def lens_vignetting(h: int, w: int, strength: float) -> np.ndarray:
    """A lens's radial falloff 1 - strength·r⁴, (h, w) float32, r = 1 at the image corners.

    Unlike :func:`illumination` (a random field per view), this is the optics of the camera: centred,
    smooth and nearly the same in both views of a rig.
    """
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    u = (xx - (w - 1) / 2.0) / ((w - 1) / 2.0 if w > 1 else 1.0)
    v = (yy - (h - 1) / 2.0) / ((h - 1) / 2.0 if h > 1 else 1.0)
    r2 = (u * u + v * v) / 2.0
    return np.asarray(1.0 - strength * r2 * r2, dtype=np.float32)


def bayer_demosaic(img: np.ndarray) -> np.ndarray:
    """A uint8 (H, W, 3) RGB view sampled through an RGGB Bayer mosaic and demosaiced bilinearly.

    A raw camera keeps one colour per photosite and interpolates the other two: colour fringes at
    edges and a loss of chroma resolution that no rendered view has.
    """
    import cv2

    h, w = img.shape[:2]
    mosaic = np.empty((h, w), dtype=np.uint8)
    mosaic[0::2, 0::2] = img[0::2, 0::2, 0]  # R
    mosaic[0::2, 1::2] = img[0::2, 1::2, 1]  # G
    mosaic[1::2, 0::2] = img[1::2, 0::2, 1]  # G
    mosaic[1::2, 1::2] = img[1::2, 1::2, 2]  # B
    # OpenCV names Bayer patterns by the second row's first two pixels: RGGB is its "BayerBG"
    return np.ascontiguousarray(cv2.cvtColor(mosaic, cv2.COLOR_BayerBG2RGB))


def blur(img: np.ndarray, sigma: float) -> np.ndarray:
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


def illumination(rng: np.random.Generator, h: int, w: int, amplitude: float) -> np.ndarray:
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


def maybe_jpeg(rng: np.random.Generator, img: np.ndarray, prob: float) -> np.ndarray:
    """JPEG-compress a uint8 RGB view with probability ``prob`` at quality 55-95 (robots send JPEG)."""
    if rng.uniform() >= prob:
        return img
    return jpeg(img, int(rng.integers(55, 96)))


def maybe_jpeg_pair(
    rng: np.random.Generator, left: np.ndarray, right: np.ndarray, prob: float
) -> tuple[np.ndarray, np.ndarray]:
    """With probability ``prob``, JPEG-compress both views, at qualities q ~ U{55..95} and q ± 5."""
    if rng.uniform() >= prob:
        return left, right
    quality = int(rng.integers(55, 96))
    quality_r = int(np.clip(quality + int(rng.integers(-5, 6)), 55, 95))
    return jpeg(left, quality), jpeg(right, quality_r)


def jpeg(img: np.ndarray, quality: int) -> np.ndarray:
    """A uint8 (H, W, 3) RGB view after a JPEG round trip at ``quality`` (OpenCV's encoder)."""
    import cv2

    ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else None
    if decoded is None:
        raise RuntimeError("JPEG round trip failed")
    return np.ascontiguousarray(decoded[..., ::-1])


def to_uint8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
