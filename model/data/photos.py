"""Surface textures cut from natural photographs, for FlyingThings-style synthetic scenes.

The 1/f noise of :mod:`model.data.synthetic` has the right spectrum but none of the structure of
photographs (edges, text, regular man-made patterns, saturated colour regions, specular spots).
FlyingThings3D textures its flying objects and backgrounds with crops of photographs; we do the
same with photographs that installed packages ship, so nothing is downloaded at run time.

The bank is a list of named sources (:data:`PHOTO_SOURCES`), each a package and the files of it
that are photographs, with the sha256 of every file as the pinned package version ships it:

* ``skimage`` (the default, 18 photographs): scikit-image's ``skimage/data``, the bank of round two;
* ``lomiri`` (14): Debian ``lomiri-wallpapers-16.04``, photographs by named photographers (CC);
* ``mate`` (12): the nature set of Debian ``mate-backgrounds``;
* ``plasma`` (11): the photographs among Debian ``plasma-workspace-wallpapers``.

Sources other than ``skimage`` are opt-in (``sources=`` here, the generator's config upstream). A
requested source that is not installed raises :class:`PhotoSourceMissingError` naming what to install; a
file whose bytes differ from the pinned version's raises :class:`PhotoSourceMismatchError` (the bank,
hence the training stream, would silently change). Drawings, renders, logos and synthetic figures
are left out of every source; so is every view of a real stereo pair with ground truth: each
photograph goes through :func:`check_not_stereo_view` as it is loaded (names of the Middlebury,
KITTI and ETH3D layouts, the motorcycle files' hashes, and a content comparison with both
motorcycle views, our real-image test), and a hit refuses the whole bank. docs/textures.md lists
every file with its photographer and licence.

A texture is a random similarity transform of one photograph (scale, rotation, mirror, shift),
resampled without aliasing, with a random colour transform (hue rotation, saturation, contrast,
brightness; grey photographs get a colour cast). It is painted in left-image coordinates by the
scene generator, so both views see the same surface.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import itertools
import re
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

__all__ = [
    "DEFAULT_PHOTO_SOURCES",
    "PHOTO_FILES",
    "PHOTO_SOURCES",
    "Photo",
    "PhotoFile",
    "PhotoSource",
    "PhotoSourceMismatchError",
    "PhotoSourceMissingError",
    "StereoViewError",
    "check_not_stereo_view",
    "load_photo_bank",
    "load_photos",
    "normalize_sources",
    "photo_texture",
]


class PhotoSourceMissingError(RuntimeError):
    """A requested photo source's package is not installed (the message names it)."""


class PhotoSourceMismatchError(RuntimeError):
    """An installed file differs from the pinned package version's: the bank would change."""


class StereoViewError(ValueError):
    """A view of a real stereo pair with ground truth (motorcycle, Middlebury, KITTI, ETH3D)."""


@dataclass(frozen=True)
class PhotoFile:
    """One photograph of a source: its path under the source's root, sha256 of its bytes, licence."""

    path: str
    sha256: str
    licence: str


@dataclass(frozen=True)
class PhotoSource:
    """A package that ships photographs, and which of its files are used.

    Attributes:
        name: the source's name in ``sources=`` and the config.
        package: what ships it and the version the hashes are of, for messages and docs.
        install: how to install it (named in :class:`PhotoSourceMissingError`).
        pypi: the PyPI distribution that provides it (None: none does).
        debian: the Debian package that provides it (None: none does).
        roots: candidate directories, in order; the first that exists is the source's root.
        files: the photographs, in bank order.
        max_side: the longer side is reduced to this (area averaging) as a photograph is loaded;
            None keeps the shipped size (scikit-image's, unchanged since round two).
        licence_text: where the licence texts live on an installed system.
    """

    name: str
    package: str
    install: str
    pypi: str | None
    debian: str | None
    roots: Callable[[], list[Path]]
    files: tuple[PhotoFile, ...]
    max_side: int | None
    licence_text: str


class Photo(NamedTuple):
    """A loaded photograph: float32 (H, W, 3) RGB in [0, 1] (grey ones as three equal channels)."""

    source: str
    path: str
    image: np.ndarray


def _package_dir(module: str, *sub: str) -> list[Path]:
    """The directory of an installed Python package (found without importing it), joined with sub."""
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return []
    if spec is None or not spec.submodule_search_locations:
        return []
    return [Path(loc).joinpath(*sub) for loc in spec.submodule_search_locations]


# ---------------------------------------------------------------------------------------------------
# The sources. Every list was made by looking at each file: photographs only (no drawings, renders,
# logos, gradients or synthetic figures). Hashes: the files of the package version named in `package`.

# skimage/data files used as texture sources (the bank of round two, unchanged). Excluded on purpose:
# motorcycle_left/right.png (the test pair), horse.png (a binary silhouette), logo.png, phantom.png,
# chessboard_*.png (drawings), microaneurysms.png (102×102, too small), and the non-image files.
# color.png is a rendered colour wheel, not a photograph: kept, so that the default bank stays round
# two's; a later default should drop it.
_SKIMAGE = (
    PhotoFile(
        "astronaut.png",
        "88431cd9653ccd539741b555fb0a46b61558b301d4110412b5bc28b5e3ea6cb5",
        "public domain (NASA; no known restrictions)",
    ),
    PhotoFile("brick.png", "7966caf324f6ba843118d98f7a07746d22f6a343430add0233eca5f6eaaa8fcf", "CC0-1.0 (CC0Textures)"),
    PhotoFile(
        "camera.png", "b0793d2adda0fa6ae899c03989482bff9a42d3d5690fc7e3648f2795d730c23a", "CC0-1.0 (Lav Varshney)"
    ),
    PhotoFile("cell.png", "8d23a7fb81f7cc877cd09f330357fc7f595651306e84e17252f6e0a1b3f61515", "CC0-1.0"),
    PhotoFile(
        "chelsea.png",
        "596aa1e7cb875eb79f437e310381d26b338a81c2da23439704a73c4651e8c4bb",
        "CC0-1.0 (Stefan van der Walt)",
    ),
    PhotoFile(
        "clock_motion.png",
        "f029226b28b642e80113d86622e9b215ee067a0966feaf5e60604a1e05733955",
        "public domain (Stefan van der Walt)",
    ),
    PhotoFile(
        "coffee.png", "cc02f8ca188b167c775a7101b5d767d1e71792cf762c33d6fa15a4599b5a8de7", "CC0-1.0 (Rachel Michetti)"
    ),
    PhotoFile("coins.png", "f8d773fc9cfa6f4d8e5942dc34d0a0788fcaed2a4fefbbed0aef5398d7ef4cba", "no known restrictions"),
    PhotoFile(
        "color.png",
        "7d2df993de2b4fa2a78e04e5df8050f49a9c511aa75e59ab3bd56ac9c98aef7e",
        "not stated (scikit-image: BSD-3-Clause)",
    ),
    PhotoFile("grass.png", "b6b6022426b38936c43a4ac09635cd78af074e90f42ffa8227ac8b7452d39f89", "CC0-1.0 (CC0Textures)"),
    PhotoFile(
        "gravel.png", "c48615b451bf1e606fbd72c0aa9f8cc0f068ab7111ef7d93bb9b0f2586440c12", "CC0-1.0 (CC0Textures)"
    ),
    PhotoFile(
        "hubble_deep_field.jpg",
        "3a19c5dd8a927a9334bb1229a6d63711b1c0c767fb27e2286e7c84a3e2c2f5f4",
        "public domain (NASA)",
    ),
    PhotoFile("ihc.png", "f8dd1aa387ddd1f49d8ad13b50921b237df8e9b262606d258770687b0ef93cef", "no known restrictions"),
    PhotoFile(
        "moon.png",
        "78739619d11f7eb9c165bb5d2efd4772cee557812ec847532dbb1d92ef71f577",
        "not stated (scikit-image: BSD-3-Clause)",
    ),
    PhotoFile(
        "page.png",
        "341a6f0a61557662b02734a9b6e56ec33a915b2c41886b97509dedf2a43b47a3",
        "not stated (scikit-image: BSD-3-Clause)",
    ),
    PhotoFile("retina.jpg", "38a07f36f27f095e818aea7b96d34202c05176d30253c66733f2e00379e9e0e6", "CC0-1.0 (Wikimedia)"),
    PhotoFile(
        "rocket.jpg", "c2dd0de7c538df8d111e479619b129464d0269d0ae5fd18ca91d33a7fdfea95c", "public domain (SpaceX)"
    ),
    PhotoFile("text.png", "bd84aa3a6e3c9887850d45d606c96b2e59433fbef50338570b63c319e668e6d1", "public domain"),
)

_LOMIRI = (
    PhotoFile(
        "Bridge_by_Sander_Klootwijk.jpg",
        "bd86b081f9975e2b83527f71e49b9271a8ab40885428395969d9f7d834d7f050",
        "CC-BY-SA-4.0 (Sander Klootwijk, 2018)",
    ),
    PhotoFile(
        "Dragonfly_by_Bolly.jpg",
        "af5af17841009732def24b09bb1e669a1b09d2b4bdeee7812c371101c30d2bb3",
        'CC-BY-SA-4.0 ("Bolly", 2018)',
    ),
    PhotoFile(
        "Picture_0B_by_freespace.jpg",
        "c8c0ab18e48d9e0419fe42881112137f3afafc27dfddc29ec3a6d54c56d225ad",
        'CC-BY-4.0 (Trevor "Freespace", 2018)',
    ),
    PhotoFile(
        "Picture_1A_by_freespace.jpg",
        "89e86af38d04daaef975665dc2127e9fa76f0fd68f4eea105a2d0ae3390b010b",
        'CC-BY-4.0 (Trevor "Freespace", 2018)',
    ),
    PhotoFile(
        "Wine_by_Jakkub_Mede.jpg",
        "d2e96e6d4da40dd804b3d0ce295e94de04a2d7d9b6785d42cd9d92ba58bced74",
        "CC-BY-4.0 (Jakub Mede, 2018)",
    ),
    PhotoFile(
        "aitzgorri_by_Aitzol_Berasategi.jpg",
        "66268e7b48f8854d36a28765fac6e23ec1aee251daa6da1f64715f201020ad36",
        "CC-BY-4.0 (Aitzol Berasategi, 2018)",
    ),
    PhotoFile(
        "analogpattern_by_Peter_Nerlich.jpg",
        "15372488a192b2be2eafc67bd3ed31cbfca19abe3929e925607fcbc9cb4d4202",
        "CC-BY-SA-4.0 (Peter Nerlich, 2018)",
    ),
    PhotoFile(
        "free_by_Peter_Nerlich.jpg",
        "85a5453c2fed514c75973016f3d862aca62eb7ca087618822469274ac1092373",
        "CC-BY-SA-4.0 (Peter Nerlich, 2018)",
    ),
    PhotoFile(
        "friends_by_Aitzol_Berasategi.jpg",
        "cc40e313c74e421edffe3403def413c16878ce14661cce7ec5915baeab35538d",
        "CC-BY-4.0 (Aitzol Berasategi, 2018)",
    ),
    PhotoFile(
        "greentock_by_Peter_Nerlich.jpg",
        "e7b20e2db9dcd6e2b278ca55873c2110b35d89cd38b04d0b18728726888e6889",
        "CC-BY-SA-4.0 (Peter Nerlich, 2018)",
    ),
    PhotoFile(
        "life_by_Aitzol_Berasategi.jpg",
        "4c119350ead80201fe256850c3d316309ddfb4bdf10b235ce982dcde0c667c05",
        "CC-BY-4.0 (Aitzol Berasategi, 2018)",
    ),
    PhotoFile(
        "picosdeeuropa_by_Aitzol_Berasategi.jpg",
        "414d0072b2f6f2c555deafeaef6e45c4fed6fa9ad26eba6560ca8803959cf97a",
        "CC-BY-4.0 (Aitzol Berasategi, 2018)",
    ),
    PhotoFile(
        "seeding_by_Clements_Engelhardt.jpg",
        "a5634d1ab5e41a3568e92d4a894a500c92b891f9ff734e50bd224d6e185a605f",
        "CC0-1.0 (Clemens Engelhardt, 2018)",
    ),
    PhotoFile(
        "sunset_by_Aitzol_Berasategi.jpg",
        "474dab6a4b9f94dc76c29dfe30e9f5db4af0fd2e33fe5d695f8152b371efca18",
        "CC-BY-4.0 (Aitzol Berasategi, 2018)",
    ),
)

_MATE = (
    PhotoFile(
        "Aqua.jpg", "5c30118205982da441bf7e6a1ada636a8a0be879408140b3148280c665ed6bce", "GPL-2+ (Charles Barbin, 2008)"
    ),
    PhotoFile(
        "Blinds.jpg",
        "f7aac0dcc2e06d0491643e84df3da1d9db7c4610f58806a880d56e074799f600",
        "GPL-2+ (Lennart Poettering, Andrea Cimitan, 2008)",
    ),
    PhotoFile(
        "Dune.jpg",
        "8a67c2cb0be8c46b70c237311a4fa4d2b4ac7d39568135384787801fa5cc9a91",
        "GPL-2+ (Marco Cogoni 2007, Hylke Bons 2008)",
    ),
    PhotoFile(
        "FreshFlower.jpg",
        "972b0a0c4e5e3fa93f4f244fc84bc64b121a5eac3aaa5856f1308c1f38a02f8e",
        "GPL-2+ (Jens Ansorg, 2005)",
    ),
    PhotoFile(
        "Garden.jpg",
        "d3095ee09d425ef23d27155412136cf14fc3c9af76ca58b452f55e23da324e78",
        "GPL-2+ (Charles Barbin, 2008)",
    ),
    PhotoFile(
        "GreenMeadow.jpg",
        "8fa0de0aa4089f7319c9fb7a6d006d4cab6023e8c8853731557cff53567b4832",
        "GPL-2+ (Timothy Schellhase 2005, Lapo Calamandrei 2008)",
    ),
    PhotoFile(
        "LadyBird.jpg",
        "e35a9a4126ef969c90b29c038058c5a575a20eadd84106a37bf1fa9931e7b61d",
        "GPL-2+ (Charles Barbin, 2008)",
    ),
    PhotoFile(
        "RainDrops.jpg",
        "3e4ea9671c28c90a86cf67b3db9daf18c4741587c596333a7529ca589aaa0c16",
        'GPL-2+ ("blackcombwhistler07", 2008)',
    ),
    PhotoFile(
        "Storm.jpg", "77ca53077831d3237f73393a91fc879158abc046d852941c26e90de336356957", "GPL-2+ (Sergey Nazarov, 2008)"
    ),
    PhotoFile(
        "TwoWings.jpg",
        "665e5abf8a5399070a91a9a8e455fe071e5b61697ff78fdeda4e9843ef545aeb",
        "GPL-2+ (Charles Barbin, Hylke Bons, 2008)",
    ),
    PhotoFile(
        "Wood.jpg",
        "19c78500ac00a622e19907ab9cc7d06d46fe08c4a6142759a84195696150ec07",
        "GPL-2+ (Jean-François Fortin Tam, 2008)",
    ),
    PhotoFile(
        "YellowFlower.jpg",
        "254da96256acb7add685679775a04d1e4a5bc8cd13e5a5a3d61351ce198a5306",
        "GPL-2+ (Charles Barbin, 2008)",
    ),
)


def _plasma(wallpaper: str, sha256: str, author: str) -> PhotoFile:
    return PhotoFile(f"{wallpaper}/contents/images/2560x1600.jpg", sha256, f"GPL-2+ / LGPL-3 ({author})")


_PLASMA = (
    _plasma("BytheWater", "c272434ef39f2abf1ed48a15a8910088020f3165329a5092f3940ec9464bc05f", "Maciej Wiklo"),
    _plasma("ColdRipple", "05bef6722fc0ed81292cceb3ed026c38d17e510f3c84be7d68610c2b1a723c3f", "Risto Saukonpää"),
    _plasma("ColorfulCups", "6e0f3a72feb5a4a9fec191b77e34874c3c69e2d93040deb3f07773e73385023d", "Dmitri Popov"),
    _plasma("DarkestHour", "8e3703fae3a3c217b1fc2b399b706cd3720584268d071ba153e4809daa55f1ce", "Risto Saukonpää"),
    _plasma("EveningGlow", "586682dcb362b9f620068f10138f87d0d3649939aef238adc5807cb951976a7a", "Ian Hex"),
    _plasma("FallenLeaf", "95603a6560c7e8d50e0e03b3f4adbe39c5258c72528e74e4ecaea1daf4e499de", "Martin Klapetek"),
    _plasma("Grey", "88c31d8944b7e6935d1b9a296654c692f0772cb512491713eb30a972a604c0ed", "Sigi Sagi"),
    _plasma("Kite", "bdca288ce296a981e80659c021cf707caddc702c0c8d4247e60bd618476d47f8", "Risto Saukonpää"),
    _plasma("OneStandsOut", "cb507baf1dafdcae362264f3aba9483ed4be5f6c9fdd770f0ec0920c6d9e80fd", "Risto Saukonpää"),
    _plasma("Path", "7477457d7f17b736259f1b021864778ad4ba802cf3214e6728181ff29126bba8", "Risto Saukonpää"),
    _plasma("summer_1am", "c868b50789591dd42910153c768053f1ba0a98cb36bbfc2b7a96a1045d0477f8", "Risto Saukonpää"),
)

# wallpapers are 1.3-5.3k pixels wide: reduced on load to about the size of scikit-image's photographs
# (0.4-1.4k), so that a 128×256 canvas at the texture scales (0.35-1.8 photo pixels per pixel) sees
# structure rather than a blurred patch of sky, and a worker holds ~5 MB per photograph, not ~100 MB
_WALLPAPER_SIDE = 768

PHOTO_SOURCES: dict[str, PhotoSource] = {
    s.name: s
    for s in (
        PhotoSource(
            "skimage",
            "scikit-image 0.26.0 (PyPI)",
            "pip install scikit-image (the [train] extra)",
            pypi="scikit-image",
            debian=None,
            roots=lambda: _package_dir("skimage", "data"),
            files=_SKIMAGE,
            max_side=None,
            licence_text="the docstrings of skimage.data's functions; scikit-image is BSD-3-Clause",
        ),
        PhotoSource(
            "lomiri",
            "Debian lomiri-wallpapers-16.04 20.04.0-2",
            "apt-get install lomiri-wallpapers-16.04",
            pypi=None,
            debian="lomiri-wallpapers-16.04",
            roots=lambda: [Path("/usr/share/backgrounds")],
            files=_LOMIRI,
            max_side=_WALLPAPER_SIDE,
            licence_text="/usr/share/doc/lomiri-wallpapers-16.04/copyright",
        ),
        PhotoSource(
            "mate",
            "Debian mate-backgrounds 1.26.0-1",
            "apt-get install mate-backgrounds",
            pypi=None,
            debian="mate-backgrounds",
            roots=lambda: [Path("/usr/share/backgrounds/mate/nature")],
            files=_MATE,
            max_side=_WALLPAPER_SIDE,
            licence_text="/usr/share/doc/mate-backgrounds/copyright",
        ),
        PhotoSource(
            "plasma",
            "Debian plasma-workspace-wallpapers 4:5.27.5-2",
            "apt-get install plasma-workspace-wallpapers",
            pypi=None,
            debian="plasma-workspace-wallpapers",
            roots=lambda: [Path("/usr/share/wallpapers")],
            files=_PLASMA,
            max_side=_WALLPAPER_SIDE,
            licence_text="/usr/share/doc/plasma-workspace-wallpapers/copyright; each wallpaper's metadata.json",
        ),
    )
}

DEFAULT_PHOTO_SOURCES: tuple[str, ...] = ("skimage",)

# the default bank's file names (kept for callers of round two)
PHOTO_FILES: tuple[str, ...] = tuple(f.path for f in _SKIMAGE)


# ---------------------------------------------------------------------------------------------------
# Views of real stereo pairs with ground truth never enter the bank.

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

    roots = [r for r in _package_dir("skimage", "data") if r.is_dir()]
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


# ---------------------------------------------------------------------------------------------------
# Loading.


def normalize_sources(sources: Iterable[str] | str) -> tuple[str, ...]:
    """Validated source names in :data:`PHOTO_SOURCES`' order (so a config's order does not matter)."""
    names = (sources,) if isinstance(sources, str) else tuple(sources)
    if not names:
        raise ValueError("photo sources: need at least one")
    unknown = [n for n in names if n not in PHOTO_SOURCES]
    if unknown:
        raise ValueError(f"unknown photo source(s) {unknown}; known: {', '.join(PHOTO_SOURCES)}")
    if len(set(names)) != len(names):
        raise ValueError(f"photo sources named twice: {list(names)}")
    return tuple(n for n in PHOTO_SOURCES if n in names)


def _root(source: PhotoSource) -> Path:
    """The source's directory; :class:`PhotoSourceMissingError` when its package is not installed."""
    candidates = source.roots()
    for root in candidates:
        if all((root / f.path).is_file() for f in source.files):
            return root
    looked = ", ".join(str(r) for r in candidates) or "no installed package"
    raise PhotoSourceMissingError(
        f"photo source {source.name!r} needs {source.package}: {source.install} (looked in {looked})"
    )


def _load_file(source: PhotoSource, root: Path, f: PhotoFile) -> np.ndarray:
    from PIL import Image

    data = (root / f.path).read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    name = f"{source.name}:{f.path}"
    # before the pinned-hash check: a listed file is refused as a stereo view whatever its hash
    check_not_stereo_view(name, None, digest)
    if digest != f.sha256:
        raise PhotoSourceMismatchError(
            f"{root / f.path} differs from {source.package}'s (sha256 {digest}, expected {f.sha256}): the "
            f"texture bank would change; install that version ({source.install})"
        )
    with Image.open(root / f.path) as im:
        if source.max_side is not None and im.format == "JPEG":
            # decode at the smallest DCT scale that still covers the target size (faster, same result
            # for a given Pillow/libjpeg-turbo), then area averaging to the target
            scale = source.max_side / max(im.size)
            im.draft(im.mode, (max(1, round(im.size[0] * scale)), max(1, round(im.size[1] * scale))))
        # grey photographs become three equal channels; colour ones lose any alpha channel
        rgb = np.asarray(im.convert("RGB"))
    check_not_stereo_view(name, rgb, digest)
    img = rgb.astype(np.float32) / 255.0
    if source.max_side is not None and max(img.shape[:2]) > source.max_side:
        scale = source.max_side / max(img.shape[:2])
        size = (max(8, round(img.shape[1] * scale)), max(8, round(img.shape[0] * scale)))
        img = np.clip(cv2.resize(img, size, interpolation=cv2.INTER_AREA), 0.0, 1.0)
    return np.ascontiguousarray(img, dtype=np.float32)


@functools.lru_cache(maxsize=4)
def _load(sources: tuple[str, ...]) -> tuple[Photo, ...]:
    # every source is located before any is read, so a missing one fails fast
    roots = {name: _root(PHOTO_SOURCES[name]) for name in sources}
    bank = []
    for name in sources:
        source = PHOTO_SOURCES[name]
        bank += [Photo(name, f.path, _load_file(source, roots[name], f)) for f in source.files]
    return tuple(bank)


def load_photos(sources: Iterable[str] | str = DEFAULT_PHOTO_SOURCES) -> tuple[Photo, ...]:
    """The photographs of ``sources`` with their source and path, in :data:`PHOTO_SOURCES`' order.

    Loaded once per process and set of sources (DataLoader workers each load their own copy: ~70 MB
    for scikit-image's, ~5 MB per wallpaper). Raises :class:`PhotoSourceMissingError`,
    :class:`PhotoSourceMismatchError` or :class:`StereoViewError`.
    """
    return _load(normalize_sources(sources))


def load_photo_bank(sources: Iterable[str] | str = DEFAULT_PHOTO_SOURCES) -> tuple[np.ndarray, ...]:
    """The texture photographs as float32 (H, W, 3) RGB in [0, 1]; grey ones repeated to 3 channels.

    The default is scikit-image's 18 photographs, exactly as in round two.
    """
    return _bank(normalize_sources(sources))


@functools.lru_cache(maxsize=4)
def _bank(sources: tuple[str, ...]) -> tuple[np.ndarray, ...]:
    return tuple(p.image for p in _load(sources))


# ---------------------------------------------------------------------------------------------------
# Textures.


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


def photo_texture(
    rng: np.random.Generator, height: int, width: int, sources: Iterable[str] | str = DEFAULT_PHOTO_SOURCES
) -> np.ndarray:
    """A (height, width, 3) float32 texture in [0, 1] cut from a random photograph of ``sources``.

    Every photograph of the bank is equally likely. Scale: a photograph pixel covers 1/0.35 … 1/1.8
    texture pixels (log-uniform), so both minified detail and magnified, blurrier surfaces appear;
    rotation: any angle half of the time, within ±20° otherwise (man-made surfaces are often
    upright); mirrored half of the time; reflected at the borders where the transformed photograph
    does not cover the canvas. With the default sources the stream is round two's, draw for draw.
    """
    bank = load_photo_bank(sources)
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


def _skimage_data_dir() -> Path:
    """scikit-image's data directory (the default source's root)."""
    return _root(PHOTO_SOURCES["skimage"])


def main(argv: list[str] | None = None) -> int:
    """``python -m model.data.photos [SOURCE ...]``: load the sources (default: all), one line each."""
    names = (argv if argv is not None else sys.argv[1:]) or list(PHOTO_SOURCES)
    status = 0
    for name in normalize_sources(names):
        source = PHOTO_SOURCES[name]
        try:
            photos = load_photos((name,))
            sizes = sorted(max(p.image.shape[:2]) for p in photos)
            line = f"{name}: {len(photos)} photograph(s), {sizes[0]}-{sizes[-1]} px, from {source.package}"
        except (PhotoSourceMissingError, PhotoSourceMismatchError, StereoViewError) as e:
            line, status = f"{name}: {type(e).__name__}: {e}", 1
        sys.stdout.write(line + "\n")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
