"""Dataset readers on tiny folders laid out as the datasets ship."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from model.data import (
    ETH3DDataset,
    KittiDataset,
    ListFileDataset,
    MiddleburyDataset,
    MotorcycleDataset,
    SceneFlowDataset,
    build_dataset,
    write_kitti_disparity,
    write_pfm,
)

RNG = np.random.default_rng(0)


def _img(path: Path, h: int = 8, w: int = 12, gray: bool = False) -> np.ndarray:
    path.parent.mkdir(parents=True, exist_ok=True)
    a = RNG.integers(0, 256, size=(h, w) if gray else (h, w, 3), dtype=np.uint8)
    Image.fromarray(a).save(path)
    return a


def _disp(h: int = 8, w: int = 12) -> np.ndarray:
    return RNG.uniform(1, 20, size=(h, w)).astype(np.float32)


def test_sceneflow_layout(tmp_path: Path) -> None:
    lefts = {}
    for split in ("TRAIN", "TEST"):
        base = tmp_path / "frames_finalpass" / split / "A" / "0000"
        lefts[split] = _img(base / "left" / "0006.png")
        _img(base / "right" / "0006.png")
        d = _disp()
        (tmp_path / "disparity" / split / "A" / "0000" / "left").mkdir(parents=True)
        write_pfm(tmp_path / "disparity" / split / "A" / "0000" / "left" / "0006.pfm", d)
    ds = SceneFlowDataset(tmp_path, split="TRAIN")
    assert len(ds) == 1
    s = ds[0]
    np.testing.assert_array_equal(s.left, lefts["TRAIN"])
    assert s.disparity is not None and s.disparity.shape == (8, 12)
    assert "TRAIN" in s.name
    assert len(SceneFlowDataset(tmp_path)) == 2


@pytest.mark.parametrize("year", [2012, 2015])
def test_kitti_layout(tmp_path: Path, year: int) -> None:
    names = ("image_2", "image_3", "disp_occ_0") if year == 2015 else ("colored_0", "colored_1", "disp_occ")
    d = _disp()
    d[0, 0] = 0
    for i in range(2):
        left = _img(tmp_path / "training" / names[0] / f"00000{i}_10.png")
        _img(tmp_path / "training" / names[0] / f"00000{i}_11.png")  # the next frame is not a stereo pair
        _img(tmp_path / "training" / names[1] / f"00000{i}_10.png")
        (tmp_path / "training" / names[2]).mkdir(parents=True, exist_ok=True)
        write_kitti_disparity(tmp_path / "training" / names[2] / f"00000{i}_10.png", d)
    ds = KittiDataset(tmp_path, year=year)
    assert len(ds) == 2
    s = ds[1]
    np.testing.assert_array_equal(s.left, left)
    assert s.disparity is not None
    np.testing.assert_allclose(s.disparity, np.round(d * 256) / 256, atol=1e-6)
    assert not s.valid[0, 0] and s.valid[1, 1]


def test_middlebury_half_resolution(tmp_path: Path) -> None:
    scene = tmp_path / "Motorcycle-perfect"
    _img(scene / "im0.png", 16, 20)
    _img(scene / "im1.png", 16, 20)
    d = _disp(16, 20)
    d[4, 6] = np.inf
    write_pfm(scene / "disp0.pfm", d)
    full = MiddleburyDataset(tmp_path, half_resolution=False)[0]
    half = MiddleburyDataset(tmp_path, half_resolution=True)[0]
    assert full.left.shape == (16, 20, 3) and half.left.shape == (8, 10, 3)
    assert full.disparity is not None and half.disparity is not None
    assert full.disparity[4, 6] == 0  # inf is invalid
    # nearest sampling at half size, values halved: each half-res value is half some full-res value
    assert set(np.round(half.disparity.ravel() * 2, 4)) <= set(np.round(full.disparity.ravel(), 4))


def test_eth3d_gray_and_separate_gt(tmp_path: Path) -> None:
    gray = _img(tmp_path / "two_view_training" / "delivery_area_1l" / "im0.png", gray=True)
    _img(tmp_path / "two_view_training" / "delivery_area_1l" / "im1.png", gray=True)
    (tmp_path / "two_view_training_gt" / "delivery_area_1l").mkdir(parents=True)
    write_pfm(tmp_path / "two_view_training_gt" / "delivery_area_1l" / "disp0GT.pfm", _disp())
    s = ETH3DDataset(tmp_path)[0]
    assert s.left.shape == (8, 12, 3)
    np.testing.assert_array_equal(s.left[..., 1], gray)
    assert s.disparity is not None


def test_list_file(tmp_path: Path) -> None:
    _img(tmp_path / "a" / "l.png")
    _img(tmp_path / "a" / "r.png")
    write_kitti_disparity(tmp_path / "a" / "d.png", _disp())
    (tmp_path / "pairs.txt").write_text("# my robot\na/l.png a/r.png a/d.png\na/l.png a/r.png  # no GT\n\n")
    ds = ListFileDataset(tmp_path / "pairs.txt")
    assert len(ds) == 2
    assert ds[0].disparity is not None and ds[1].disparity is None
    (tmp_path / "bad.txt").write_text("a/l.png\n")
    with pytest.raises(ValueError, match="expected 'left right"):
        ListFileDataset(tmp_path / "bad.txt")
    (tmp_path / "missing.txt").write_text("a/l.png a/nope.png\n")
    with pytest.raises(FileNotFoundError, match="nope"):
        ListFileDataset(tmp_path / "missing.txt")


def test_empty_folder_is_an_error(tmp_path: Path) -> None:
    (tmp_path / "training" / "image_2").mkdir(parents=True)
    with pytest.raises(ValueError, match="no stereo pairs"):
        KittiDataset(tmp_path)
    with pytest.raises(FileNotFoundError):
        KittiDataset(tmp_path / "nowhere")


def test_build_dataset_concat_and_repeat() -> None:
    spec = {
        "type": "concat",
        "parts": [
            {"type": "synthetic", "length": 2, "height": 16, "width": 32, "max_disparity": 8},
            {"type": "synthetic", "length": 3, "height": 16, "width": 32, "max_disparity": 8, "seed": 5, "repeat": 2},
        ],
    }
    ds = build_dataset(spec)
    assert len(ds) == 8
    np.testing.assert_array_equal(ds[2].left, ds[5].left)  # the repeated part
    assert ds[0].name != ds[2].name
    with pytest.raises(ValueError, match="unknown dataset type"):
        build_dataset({"type": "imagenet"})


def test_motorcycle_downscaled() -> None:
    full = MotorcycleDataset()[0]
    small = MotorcycleDataset(scale=0.25)[0]
    assert full.left.shape == (500, 741, 3)
    assert full.disparity is not None and small.disparity is not None
    assert 0.8 < full.valid.mean() < 1.0 and np.isfinite(full.disparity).all()
    assert small.left.shape == (125, 185, 3)
    assert small.disparity.max() == pytest.approx(full.disparity.max() * 185 / 741, rel=0.02)
