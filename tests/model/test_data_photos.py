"""The texture bank (model/data/photos.py): its sources, their photographs, and what never enters it.

A test of an optional source (a Debian wallpaper package) runs where the package is installed; where
it is not, it is skipped, except in CI (``CFNET_TEST_REQUIRE_SYSTEM=1``, after deploy/ci_checks.sh has
installed them), where a missing package fails it (tests/conftest.py's ``require_system``).
"""

from __future__ import annotations

import hashlib
import io
import re
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from model.data import photos
from model.data.photos import (
    DEFAULT_PHOTO_SOURCES,
    PHOTO_FILES,
    PHOTO_SOURCES,
    PhotoFile,
    PhotoSource,
    PhotoSourceMismatchError,
    PhotoSourceMissingError,
    StereoViewError,
    check_not_stereo_view,
    load_photo_bank,
    load_photos,
    normalize_sources,
    photo_texture,
)
from tests.conftest import require_system

REPO = Path(__file__).resolve().parents[2]
COUNTS = {"skimage": 18, "lomiri": 14, "mate": 12, "plasma": 11}
def _need(name: str) -> None:
    source = PHOTO_SOURCES[name]
    try:
        photos._root(source)
    except PhotoSourceMissingError as e:
        require_system(False, f"optional photo source {name!r} is not installed ({e})")


@pytest.fixture
def fresh_cache() -> Iterator[None]:
    """Tests that change the sources must not see (or leave) a bank loaded before."""
    photos._load.cache_clear()
    photos._bank.cache_clear()
    yield
    photos._load.cache_clear()
    photos._bank.cache_clear()


def _fake_source(root: Path, files: dict[str, bytes], name: str = "fake") -> PhotoSource:
    """A source of the given files, with their true hashes (so only the exclusion can refuse them)."""
    root.mkdir(parents=True, exist_ok=True)
    entries = []
    for path, data in files.items():
        (root / path).parent.mkdir(parents=True, exist_ok=True)
        (root / path).write_bytes(data)
        entries.append(PhotoFile(path, hashlib.sha256(data).hexdigest(), "test"))
    return PhotoSource(
        name, "a test source", "nothing to install", pypi=None, debian=None,
        roots=lambda: [root], files=tuple(entries), max_side=None, licence_text="none",
    )  # fmt: skip


def _encode(rgb: np.ndarray, fmt: str = "PNG", **kw: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, fmt, **kw)
    return buf.getvalue()


def _texture_like(seed: int, h: int = 300, w: int = 400) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.uniform(0, 255, (h // 10, w // 10, 3)).repeat(10, 0).repeat(10, 1)).astype(np.uint8)


# ------------------------------------------------------------------------------------------------ sources


def test_default_bank_is_round_twos() -> None:
    """The default: scikit-image's 18 photographs, read exactly as round two read them."""
    assert DEFAULT_PHOTO_SOURCES == ("skimage",)
    assert len(PHOTO_FILES) == 18 and tuple(f.path for f in PHOTO_SOURCES["skimage"].files) == PHOTO_FILES
    bank = load_photo_bank()
    assert load_photo_bank(["skimage"]) is bank and load_photo_bank("skimage") is bank
    root = photos._skimage_data_dir()
    for name, photo in zip(PHOTO_FILES, bank, strict=True):
        with Image.open(root / name) as im:
            expected = np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0
        np.testing.assert_array_equal(photo, expected)


def test_the_registry() -> None:
    assert {n: len(s.files) for n, s in PHOTO_SOURCES.items()} == COUNTS
    assert sum(COUNTS.values()) - COUNTS["skimage"] == 37
    for name, source in PHOTO_SOURCES.items():
        assert source.name == name and source.install and source.package and source.licence_text
        assert source.pypi is not None or source.debian is not None
        paths = [f.path for f in source.files]
        assert len(set(paths)) == len(paths)
        for f in source.files:
            assert re.fullmatch(r"[0-9a-f]{64}", f.sha256) and f.licence
            check_not_stereo_view(f"{name}:{f.path}", None, f.sha256)  # no listed name or file is refused
    hashes = [f.sha256 for s in PHOTO_SOURCES.values() for f in s.files]
    assert len(set(hashes)) == len(hashes), "the same photograph in two sources"


def test_docs_list_every_photograph() -> None:
    doc = (REPO / "docs" / "textures.md").read_text()
    for source in PHOTO_SOURCES.values():
        assert f"`{source.name}`" in doc
        for f in source.files:
            assert (f.path.split("/")[0] if "/" in f.path else f.path) in doc, f.path


@pytest.mark.parametrize("name", list(COUNTS))
def test_each_source_loads(name: str) -> None:
    _need(name)
    source = PHOTO_SOURCES[name]
    loaded = load_photos((name,))
    assert [p.path for p in loaded] == [f.path for f in source.files]
    assert {p.source for p in loaded} == {name}
    for p in loaded:
        img = p.image
        assert img.dtype == np.float32 and img.ndim == 3 and img.shape[2] == 3 and img.flags.c_contiguous
        assert float(img.min()) >= 0.0 and float(img.max()) <= 1.0
        assert min(img.shape[:2]) >= 170 and max(img.shape[:2]) <= (source.max_side or 1500), (p.path, img.shape)
        assert float(img.std()) > 0.02, p.path  # not a flat image
    if source.max_side is not None:
        assert max(max(p.image.shape[:2]) for p in loaded) == source.max_side  # wallpapers are reduced


def test_several_sources_in_one_bank_in_registry_order() -> None:
    available = [n for n in PHOTO_SOURCES if n != "skimage" and _available(n)]
    if not available:
        pytest.skip("no optional photo source installed")
    other = available[0]
    bank = load_photos([other, "skimage"])  # the config's order does not matter
    assert [p.source for p in bank] == ["skimage"] * COUNTS["skimage"] + [other] * COUNTS[other]
    assert load_photos(["skimage", other]) is bank
    tex = photo_texture(np.random.default_rng(0), 48, 64, sources=[other, "skimage"])
    assert tex.shape == (48, 64, 3) and tex.dtype == np.float32


def _available(name: str) -> bool:
    try:
        photos._root(PHOTO_SOURCES[name])
    except PhotoSourceMissingError:
        return False
    return True


def test_source_names_are_checked() -> None:
    assert normalize_sources("skimage") == ("skimage",)
    assert normalize_sources(["mate", "lomiri", "skimage"]) == ("skimage", "lomiri", "mate")
    for bad in ([], ["skimage", "skimage"], ["flickr"]):
        with pytest.raises(ValueError, match="photo source"):
            normalize_sources(bad)
    with pytest.raises(ValueError, match="known: skimage"):
        photo_texture(np.random.default_rng(0), 8, 8, sources=("imagenet",))


def test_textures_come_from_the_requested_sources(tmp_path: Path, fresh_cache: None, monkeypatch) -> None:
    src = _fake_source(tmp_path, {"red.png": _encode(np.full((200, 300, 3), (255, 0, 0), np.uint8))})
    monkeypatch.setitem(PHOTO_SOURCES, "fake", src)
    assert [p.path for p in load_photos("fake")] == ["red.png"]
    tex = photo_texture(np.random.default_rng(3), 32, 40, sources=("fake",))
    assert tex.shape == (32, 40, 3) and float(tex.std(axis=(0, 1)).max()) < 1e-5  # one flat colour
    # the default stream does not depend on what else was loaded
    a = photo_texture(np.random.default_rng(5), 32, 40)
    b = photo_texture(np.random.default_rng(5), 32, 40, sources=["skimage"])
    np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------------------------------------ missing, changed


@pytest.mark.parametrize(
    ("name", "hint"),
    [
        ("lomiri", "apt-get install lomiri-wallpapers-16.04"),
        ("mate", "apt-get install mate-backgrounds"),
        ("plasma", "apt-get install plasma-workspace-wallpapers"),
    ],
)
def test_a_missing_source_names_its_package(
    name: str, hint: str, tmp_path: Path, fresh_cache: None, monkeypatch
) -> None:
    monkeypatch.setitem(PHOTO_SOURCES, name, replace(PHOTO_SOURCES[name], roots=lambda: [tmp_path / "nothing"]))
    with pytest.raises(PhotoSourceMissingError, match=re.escape(hint)):
        load_photo_bank(("skimage", name))
    with pytest.raises(PhotoSourceMissingError, match=re.escape(PHOTO_SOURCES[name].package)):
        photo_texture(np.random.default_rng(0), 8, 8, sources=(name,))


def test_a_partly_installed_source_is_missing(tmp_path: Path, fresh_cache: None, monkeypatch) -> None:
    src = _fake_source(tmp_path, {"a.png": _encode(_texture_like(0)), "b.png": _encode(_texture_like(1))})
    (tmp_path / "b.png").unlink()
    monkeypatch.setitem(PHOTO_SOURCES, "fake", src)
    with pytest.raises(PhotoSourceMissingError, match="nothing to install"):
        load_photos("fake")


def test_a_changed_file_is_refused(tmp_path: Path, fresh_cache: None, monkeypatch) -> None:
    src = _fake_source(tmp_path, {"a.png": _encode(_texture_like(0))})
    (tmp_path / "a.png").write_bytes(_encode(_texture_like(1)))  # another version of the package
    monkeypatch.setitem(PHOTO_SOURCES, "fake", src)
    with pytest.raises(PhotoSourceMismatchError, match="texture bank would change"):
        load_photos("fake")


# ------------------------------------------------------------------------------------- the stereo exclusion


def _motorcycle() -> tuple[np.ndarray, np.ndarray]:
    from skimage.data import stereo_motorcycle

    left, right, _ = stereo_motorcycle()
    return left, right


@pytest.mark.parametrize("view", ["motorcycle_left.png", "motorcycle_right.png"])
def test_the_motorcycle_files_are_refused_even_when_listed(view: str, fresh_cache: None, monkeypatch) -> None:
    root = photos._skimage_data_dir()
    data = (root / view).read_bytes()
    entry = PhotoFile(view, hashlib.sha256(data).hexdigest(), "test")  # listed with its true hash
    sk = PHOTO_SOURCES["skimage"]
    monkeypatch.setitem(PHOTO_SOURCES, "skimage", replace(sk, files=(*sk.files, entry)))
    with pytest.raises(StereoViewError, match="stereo"):
        load_photo_bank()


def _variants() -> dict[str, bytes]:
    left, right = _motorcycle()
    grey_half = np.asarray(Image.fromarray(left).convert("L").resize((370, 250), Image.Resampling.BOX))
    return {
        "same file": (photos._skimage_data_dir() / "motorcycle_left.png").read_bytes(),
        "same pixels, re-encoded": _encode(right, compress_level=1),
        "JPEG quality 40": _encode(left, "JPEG", quality=40),
        "grey, half size": _encode(grey_half),
        "mirrored, 10 % cut": _encode(np.ascontiguousarray(right[:, ::-1][:, 74:])),
        "colours swapped, 15 % cut at the top": _encode(np.ascontiguousarray(left[75:, :, ::-1])),
        "shifted by a disparity": _encode(np.ascontiguousarray(right[:, 30:])),
    }


@pytest.mark.parametrize("variant", list(_variants()))
def test_motorcycle_views_are_refused_under_other_names(
    variant: str, tmp_path: Path, fresh_cache: None, monkeypatch
) -> None:
    name = "holiday.jpg" if "JPEG" in variant else "holiday.png"
    src = _fake_source(tmp_path, {name: _variants()[variant]})
    monkeypatch.setitem(PHOTO_SOURCES, "fake", src)
    with pytest.raises(StereoViewError, match="motorcycle"):
        load_photos(["skimage", "fake"])
    with pytest.raises(StereoViewError):
        photo_texture(np.random.default_rng(0), 16, 16, sources=["fake"])


def test_the_content_check_needs_and_cannot_skip_the_views(tmp_path: Path, fresh_cache: None, monkeypatch) -> None:
    """Without scikit-image's motorcycle files the check cannot run, so nothing loads."""
    src = _fake_source(tmp_path, {"a.png": _encode(_texture_like(0))})
    monkeypatch.setitem(PHOTO_SOURCES, "fake", src)
    real = photos._package_dir
    monkeypatch.setattr(photos, "_package_dir", lambda m, *s: [] if m == "skimage" else real(m, *s))
    photos._stereo_windows.cache_clear()
    try:
        with pytest.raises(PhotoSourceMissingError, match="motorcycle"):
            load_photos("fake")
    finally:
        monkeypatch.setattr(photos, "_package_dir", real)
        photos._stereo_windows.cache_clear()
    assert len(load_photos("fake")) == 1  # with the views back, an unrelated image passes


@pytest.mark.parametrize(
    "name",
    [
        "motorcycle_left.png",
        "fake:Motorcycle-perfect/im1.png",
        "MiddEval3/trainingH/Adirondack/im0.png",
        "middlebury/teddy/im2.ppm",
        "data_scene_flow/training/image_2/000000_10.png",
        "data_stereo_flow/training/colored_0/000000_10.png",
        "KITTI/2015/000001.png",
        "eth3d/delivery_area_1l/im1.png",
        "samples/data/aloeL.jpg",
        "tsukuba_r.png",
        "scene/view5.png",
        "scene/disp1.png",
        "left.png",
    ],
)
def test_stereo_benchmark_names_are_refused(name: str) -> None:
    with pytest.raises(StereoViewError, match="stereo benchmark"):
        check_not_stereo_view(name, None)


def test_unrelated_photographs_pass_and_the_bank_is_far_from_the_views() -> None:
    left, _ = _motorcycle()
    check_not_stereo_view("noise.png", _texture_like(7, 500, 741))
    check_not_stereo_view("noise.png", _texture_like(8, 500, 741).astype(np.float32) / 255)
    with pytest.raises(StereoViewError):
        check_not_stereo_view("x.png", left.astype(np.float32) / 255)  # float copies too
    for p in load_photos():
        check_not_stereo_view(p.path, p.image)
