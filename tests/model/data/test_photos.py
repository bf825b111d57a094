"""Loading the texture bank (model/data/photos.py): its sources' photographs, textures from them, and
what a missing or changed source does.

A test of an optional source (a Debian wallpaper package) runs where the package is installed; where
it is not, it is skipped, except in CI (``CFNET_TEST_REQUIRE_SYSTEM=1``, after deploy/ci_checks.sh has
installed them), where a missing package fails it (tests/fakes.py's ``require_system``).
"""

from __future__ import annotations

import re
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
    PhotoSourceMismatchError,
    PhotoSourceMissingError,
    load_photo_bank,
    load_photos,
    photo_texture,
)
from tests.model.data.fakes import COUNTS, encode, fake_source, need_source, source_installed, texture_like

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


@pytest.mark.parametrize("name", list(COUNTS))
def test_each_source_loads(name: str) -> None:
    need_source(name)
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
    available = [n for n in PHOTO_SOURCES if n != "skimage" and source_installed(n)]
    if not available:
        pytest.skip("no optional photo source installed")
    other = available[0]
    bank = load_photos([other, "skimage"])  # the config's order does not matter
    assert [p.source for p in bank] == ["skimage"] * COUNTS["skimage"] + [other] * COUNTS[other]
    assert load_photos(["skimage", other]) is bank
    tex = photo_texture(np.random.default_rng(0), 48, 64, sources=[other, "skimage"])
    assert tex.shape == (48, 64, 3) and tex.dtype == np.float32


def test_textures_come_from_the_requested_sources(tmp_path: Path, fresh_cache: None, monkeypatch) -> None:
    src = fake_source(tmp_path, {"red.png": encode(np.full((200, 300, 3), (255, 0, 0), np.uint8))})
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
    src = fake_source(tmp_path, {"a.png": encode(texture_like(0)), "b.png": encode(texture_like(1))})
    (tmp_path / "b.png").unlink()
    monkeypatch.setitem(PHOTO_SOURCES, "fake", src)
    with pytest.raises(PhotoSourceMissingError, match="nothing to install"):
        load_photos("fake")


def test_a_changed_file_is_refused(tmp_path: Path, fresh_cache: None, monkeypatch) -> None:
    src = fake_source(tmp_path, {"a.png": encode(texture_like(0))})
    (tmp_path / "a.png").write_bytes(encode(texture_like(1)))  # another version of the package
    monkeypatch.setitem(PHOTO_SOURCES, "fake", src)
    with pytest.raises(PhotoSourceMismatchError, match="texture bank would change"):
        load_photos("fake")
