"""What never enters the texture bank (model/data/stereo_exclusion.py): views of real stereo pairs with
ground truth, under their own names or others, re-encoded, resized, recoloured or cut."""

from __future__ import annotations

import hashlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from model.data import photos, stereo_exclusion
from model.data.photos import (
    PHOTO_SOURCES,
    PhotoFile,
    PhotoSourceMissingError,
    StereoViewError,
    check_not_stereo_view,
    load_photo_bank,
    load_photos,
    photo_texture,
)
from tests.model.data.fakes import encode, fake_source, texture_like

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
        "same pixels, re-encoded": encode(right, compress_level=1),
        "JPEG quality 40": encode(left, "JPEG", quality=40),
        "grey, half size": encode(grey_half),
        "mirrored, 10 % cut": encode(np.ascontiguousarray(right[:, ::-1][:, 74:])),
        "colours swapped, 15 % cut at the top": encode(np.ascontiguousarray(left[75:, :, ::-1])),
        "shifted by a disparity": encode(np.ascontiguousarray(right[:, 30:])),
    }


@pytest.mark.parametrize("variant", list(_variants()))
def test_motorcycle_views_are_refused_under_other_names(
    variant: str, tmp_path: Path, fresh_cache: None, monkeypatch
) -> None:
    name = "holiday.jpg" if "JPEG" in variant else "holiday.png"
    src = fake_source(tmp_path, {name: _variants()[variant]})
    monkeypatch.setitem(PHOTO_SOURCES, "fake", src)
    with pytest.raises(StereoViewError, match="motorcycle"):
        load_photos(["skimage", "fake"])
    with pytest.raises(StereoViewError):
        photo_texture(np.random.default_rng(0), 16, 16, sources=["fake"])


def test_the_content_check_needs_and_cannot_skip_the_views(tmp_path: Path, fresh_cache: None, monkeypatch) -> None:
    """Without scikit-image's motorcycle files the check cannot run, so nothing loads."""
    src = fake_source(tmp_path, {"a.png": encode(texture_like(0))})
    monkeypatch.setitem(PHOTO_SOURCES, "fake", src)
    real = stereo_exclusion.package_dir
    monkeypatch.setattr(stereo_exclusion, "package_dir", lambda m, *s: [] if m == "skimage" else real(m, *s))
    stereo_exclusion._stereo_windows.cache_clear()
    try:
        with pytest.raises(PhotoSourceMissingError, match="motorcycle"):
            load_photos("fake")
    finally:
        monkeypatch.setattr(stereo_exclusion, "package_dir", real)
        stereo_exclusion._stereo_windows.cache_clear()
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
    check_not_stereo_view("noise.png", texture_like(7, 500, 741))
    check_not_stereo_view("noise.png", texture_like(8, 500, 741).astype(np.float32) / 255)
    with pytest.raises(StereoViewError):
        check_not_stereo_view("x.png", left.astype(np.float32) / 255)  # float copies too
    for p in load_photos():
        check_not_stereo_view(p.path, p.image)
