"""Views of real stereo pairs with ground truth never enter the texture bank.

Every photograph goes through :func:`check_not_stereo_view` as :mod:`model.data.photos` loads it:
the names of the Middlebury, KITTI and ETH3D layouts, the motorcycle files' hashes, and a content
comparison with both motorcycle views (our real-image test), which catches re-encoded, resized,
recoloured, grey and cut copies. A hit refuses the whole bank. The comparison reads the views from
scikit-image's data folder; without them it cannot run, so nothing loads
(:class:`~model.data.photo_sources.PhotoSourceMissingError`).
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import re

import cv2
import numpy as np

from model.data.photo_sources import PhotoSourceMissingError, package_dir

__all__ = ["StereoViewError", "check_not_stereo_view"]


class StereoViewError(ValueError):
    """A view of a real stereo pair with ground truth (motorcycle, Middlebury, KITTI, ETH3D)."""


# file and file-layout names of the real stereo benchmarks: the motorcycle pair, Middlebury's (im0/im1,
# im2/im6, view0-6, disp*; tsukuba and aloe, which OpenCV's samples ship), KITTI's image_2/image_3 and
# colored_0/colored_1 folders, ETH3D's im0/im1
_STEREO_NAME = re.compile(
    r"motorcycle|middlebury|kitti|eth3d|tsukuba|aloe[lr_.]|"
    r"(^|[/:])(im[0-8]|view[0-6]|disp[0-8]?|left|right)\.\w+$|"
    r"(^|[/:])(image_[23]|colored_[01])/",
    re.IGNORECASE,
)
# sha256 of the files skimage/data/motorcycle_left.png and motorcycle_right.png (scikit-image 0.26.0)
_STEREO_FILE_SHA256 = frozenset(
    {
        "db18e9c4157617403c3537a6ba355dfeafe9a7eabb6b9b94cb33f6525dd49179",
        "5fc913ae870e42a4b662314bc904d1786bcad8e2f0b9b67dba5a229406357797",
    }
)
# sha256 of their decoded pixels (uint8, 500×741×3, C order): skimage.data.stereo_motorcycle()
_STEREO_PIXEL_SHA256 = frozenset(
    {
        "ca829467c1d4f427da9c4862ba43829da6ac90afe1f75735e95dba9e3fd9620b",
        "ae44d83f55e66623c7985499fd2f1685a56023e442e66eca89b3457dd46b17af",
    }
)
_STEREO_VIEW_FILES = ("motorcycle_left.png", "motorcycle_right.png")
# Content comparison: grey thumbnails, zero-mean and unit-norm, of the views' windows (each side cut
# by 0, 7.5, 15 or 22.5 %, mirrored too: 1024 windows) against the image cut to each window's aspect ratio.
_THUMB = (32, 24)
_CUTS = (0.0, 0.075, 0.15, 0.225)
_SAME_VIEW_NCC = 0.8  # copies of a view (re-encoded, resized, grey, recoloured, cut): > 0.85 measured
_SHRINK = 256  # images are first reduced to this longer side (the comparison needs no more)


def _grey(rgb: np.ndarray) -> np.ndarray:
    g = rgb.astype(np.float32)
    return g.mean(axis=2) if g.ndim == 3 else g


def _thumbnail(grey: np.ndarray) -> np.ndarray:
    """The comparison's signature of a grey image: a zero-mean, unit-norm thumbnail."""
    t = cv2.resize(grey, _THUMB, interpolation=cv2.INTER_AREA).ravel()
    t -= t.mean()
    return t / (float(np.linalg.norm(t)) + 1e-6)


def _shrink(grey: np.ndarray) -> np.ndarray:
    h, w = grey.shape
    s = _SHRINK / max(h, w)
    if s >= 1.0:
        return grey
    return cv2.resize(grey, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)


@functools.lru_cache(maxsize=1)
def _stereo_windows() -> dict[float, np.ndarray]:
    """Thumbnails of the motorcycle views' windows, by aspect ratio, read from scikit-image's files."""
    from PIL import Image

    roots = [r for r in package_dir("skimage", "data") if r.is_dir()]
    windows: dict[float, list[np.ndarray]] = {}
    for name in _STEREO_VIEW_FILES:
        path = next((r / name for r in roots if (r / name).is_file()), None)
        if path is None:
            raise PhotoSourceMissingError(
                f"the stereo-view exclusion compares every photograph with the motorcycle pair's views, "
                f"which scikit-image ships ({name}): pip install scikit-image (the [train] extra)"
            )
        with Image.open(path) as im:
            grey = _shrink(_grey(np.asarray(im.convert("RGB"))))
        h, w = grey.shape
        for view in (grey, grey[:, ::-1]):
            for left, right, top, bottom in itertools.product(_CUTS, repeat=4):
                x0, x1 = round(left * w), w - round(right * w)
                y0, y1 = round(top * h), h - round(bottom * h)
                aspect = round((x1 - x0) / (y1 - y0), 3)
                windows.setdefault(aspect, []).append(_thumbnail(np.ascontiguousarray(view[y0:y1, x0:x1])))
    return {aspect: np.stack(t) for aspect, t in windows.items()}


def check_not_stereo_view(name: str, rgb: np.ndarray | None, file_sha256: str | None = None) -> None:
    """Raise :class:`StereoViewError` if ``name``/``rgb`` (uint8 or [0, 1] float, H×W[×3]) is a stereo test view.

    Three tests, any one refuses: the name (the motorcycle files, the Middlebury, KITTI and ETH3D
    names and layouts), the hash of the file or of its decoded pixels (the motorcycle views), and the
    content: the image is compared with every window of both motorcycle views (mirrored too) of a
    similar aspect ratio, which catches re-encoded, resized, recoloured, grey and cut copies. With
    ``rgb=None`` only the name and the file hash are checked (before a file is decoded).
    """
    if _STEREO_NAME.search(name):
        raise StereoViewError(f"{name}: the name of a stereo benchmark's view; such views never enter the bank")
    if file_sha256 is not None and file_sha256 in _STEREO_FILE_SHA256:
        raise StereoViewError(f"{name}: a view of the motorcycle stereo pair (file hash)")
    if rgb is None:
        return
    if rgb.dtype == np.uint8:
        pixels = hashlib.sha256(np.ascontiguousarray(rgb).tobytes()).hexdigest()
        if pixels in _STEREO_PIXEL_SHA256:
            raise StereoViewError(f"{name}: a view of the motorcycle stereo pair (pixel hash)")
    grey = _shrink(_grey(rgb))
    h, w = grey.shape
    for aspect, thumbs in _stereo_windows().items():
        if abs(w / h / aspect - 1.0) > 0.1:
            continue
        # the image's centre at the window's aspect ratio
        cw, ch = min(w, round(h * aspect)), min(h, round(w / aspect))
        x0, y0 = (w - cw) // 2, (h - ch) // 2
        ncc = float((thumbs @ _thumbnail(np.ascontiguousarray(grey[y0 : y0 + ch, x0 : x0 + cw]))).max())
        if ncc > _SAME_VIEW_NCC:
            raise StereoViewError(f"{name}: the content of a motorcycle view (correlation {ncc:.3f})")
