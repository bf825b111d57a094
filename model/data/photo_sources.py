"""The texture bank's registry: which installed packages ship photographs, which of their files are
used, the sha256 of each as the pinned package version ships it, and its licence.

* ``skimage`` (the default, 18 photographs): scikit-image's ``skimage/data``, the bank of configs/photo_cpu.yaml;
* ``lomiri`` (14): Debian ``lomiri-wallpapers-16.04``, photographs by named photographers (CC);
* ``mate`` (12): the nature set of Debian ``mate-backgrounds``;
* ``plasma`` (11): the photographs among Debian ``plasma-workspace-wallpapers``;
* ``opencv`` (18, **held out**): the photographs among Debian ``opencv-doc``'s sample data. No
  training recipe may use it (:func:`training_sources`, checked by :class:`model.train.TrainConfig`):
  it textures the held-out "new camera" domain, whose scores must not have seen its photographs.

Sources other than ``skimage`` are opt-in (``sources=`` in :mod:`model.data.photos`, the
generator's ``photo_sources`` upstream). Only data lives here (and the names' validation): loading,
the pinned-hash check and the textures are :mod:`model.data.photos`, the refusal of stereo views
:mod:`model.data.stereo_exclusion`. docs/textures.md lists every file with its photographer and
licence.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "DEFAULT_PHOTO_SOURCES",
    "PHOTO_FILES",
    "PHOTO_SOURCES",
    "PhotoFile",
    "PhotoSource",
    "PhotoSourceMismatchError",
    "PhotoSourceMissingError",
    "normalize_sources",
    "package_dir",
    "training_sources",
]


class PhotoSourceMissingError(RuntimeError):
    """A requested photo source's package is not installed (the message names it)."""


class PhotoSourceMismatchError(RuntimeError):
    """An installed file differs from the pinned package version's: the bank would change."""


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
            None keeps the shipped size (scikit-image's photographs, which configs/photo_cpu.yaml's stream
            was drawn from at that size).
        licence_text: where the licence texts live on an installed system.
        held_out: for evaluation only: a training stream must never draw from it.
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
    held_out: bool = False


def package_dir(module: str, *sub: str) -> list[Path]:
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

# skimage/data files used as texture sources (configs/photo_cpu.yaml's bank: its stream reproduces only
# with exactly these). Excluded on purpose:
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


def _opencv(name: str, sha256: str) -> PhotoFile:
    return PhotoFile(name, sha256, "BSD-3-Clause (OpenCV's data/*, Debian's copyright file)")


# opencv-doc's samples/data, photographs only. Left out: aloe*, tsukuba and rubberwhale (Middlebury
# stereo and flow frames), left*/right*.jpg (a stereo calibration rig), HappyFish and the logos
# (drawings), smarties (a render), and the text, digit and chessboard figures.
_OPENCV = (
    _opencv("aero1.jpg", "d9a69191f6e3642ea361bc3c62e677b2f40fe6534b78da540f4155e0734b59ef"),
    _opencv("aero3.jpg", "1c407146f8762b3b14a7953ff9bc4c01ed64c467d7277122e769bf7e816017a4"),
    _opencv("apple.jpg", "e86879de3d9a807dedc742a8f464f39e6b74bbb531a1fba3583155d94997d1cd"),
    _opencv("baboon.jpg", "1a1dd18d78eec44420af3b0b7f08ee3d41c982916cae3ce203d7ff35d754cc0f"),
    _opencv("basketball1.png", "ba06f6701f7260998b430c39b6557f775497e6ce7b1a74f0b7ea6af371bf54a6"),
    _opencv("board.jpg", "4c9a24ba67138ad5486d550f586cc5dd1161be112f1c1bea336d6c550cdf255f"),
    _opencv("building.jpg", "742a1baad62ac82e91e718e77eedf7e85c2eddc4badfb8c87c6cbc86c45a8b07"),
    _opencv("butterfly.jpg", "34a99716b78ded10eae87b4880de739d3e68cc7dd1a96812bb28f469d5eeaea8"),
    _opencv("ela_original.jpg", "b55798b35e2dcb24675f0865a2442d0e4887eeb6aff322ecb1968d936cc23e7f"),
    _opencv("fruits.jpg", "9c031d80a1c52da5eca790db896baffec6a7e52bf786cdb7bbfca5c7f880e6a1"),
    _opencv("graf1.png", "1504b769303c7bde00fa578eeaad3c68e02aceabeb1242e556f1f8d19e4bdea5"),
    _opencv("home.jpg", "23b8cf46a1965d0ec33459b875aed43187802834db49e0daa9fa2cc842e9d8d2"),
    _opencv("leuvenA.jpg", "b2977cdbd9fb3f94dadd6f76cf586d145676deb8a22b5f0f42149d21c058c09f"),
    _opencv("licenseplate_motion.jpg", "ea6fa9cea75df91bec656d1d3b903111a9c0708c6a3b88f405a5156de38ff9d6"),
    _opencv("messi5.jpg", "1d570e49654e84c7a943918537bd9e5e1ef82920152e147c834006e235be97c9"),
    _opencv("orange.jpg", "152c20d2f380ac985de25e474e1a5f06ed34b932191342099b8272a63a15a079"),
    _opencv("squirrel_cls.jpg", "20bb6e8ae96918a36c9886b6d48e54eedeb3948591e1485c206bc1dc60c8dc8b"),
    _opencv("stuff.jpg", "21cd00afbdd0727f445dd91c0a09633e6345ed5b05a3d2355453a1f3c314c6c5"),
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
            roots=lambda: package_dir("skimage", "data"),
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
        PhotoSource(
            "opencv",
            "Debian opencv-doc 4.6.0+dfsg-12",
            "apt-get install --no-install-recommends opencv-doc",
            pypi=None,
            debian="opencv-doc",
            roots=lambda: [Path("/usr/share/doc/opencv-doc/examples/data")],
            files=_OPENCV,
            max_side=None,
            licence_text="/usr/share/doc/opencv-doc/copyright (Files: data/*)",
            held_out=True,
        ),
    )
}

DEFAULT_PHOTO_SOURCES: tuple[str, ...] = ("skimage",)

# the default bank's file names, in bank order
PHOTO_FILES: tuple[str, ...] = tuple(f.path for f in _SKIMAGE)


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


def training_sources(sources: Iterable[str] | str) -> tuple[str, ...]:
    """:func:`normalize_sources` for a training stream: a held-out source is refused (ValueError)."""
    names = normalize_sources(sources)
    held = [n for n in names if PHOTO_SOURCES[n].held_out]
    if held:
        raise ValueError(
            f"photo source(s) {held} are held out for evaluation (the new-camera domain): "
            "no training stream may draw from them"
        )
    return names
