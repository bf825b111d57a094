"""PFM and KITTI PNG readers/writers round-trip, with the formats' conventions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from model.data.io import read_disparity, read_image, read_kitti_disparity, read_pfm, write_kitti_disparity, write_pfm


@pytest.mark.parametrize("little", [True, False])
@pytest.mark.parametrize("shape", [(5, 7), (4, 6, 3)])
def test_pfm_round_trip(tmp_path: Path, little: bool, shape: tuple[int, ...]) -> None:
    a = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    a.flat[0] = np.inf
    p = tmp_path / "x.pfm"
    write_pfm(p, a, little_endian=little)
    b = read_pfm(p)
    assert b.dtype == np.float32 and b.shape == a.shape
    np.testing.assert_array_equal(a, b)


def test_pfm_is_stored_bottom_row_first_and_scale_sign_is_endianness(tmp_path: Path) -> None:
    a = np.arange(6, dtype=np.float32).reshape(2, 3)  # top row 0 1 2, bottom row 3 4 5
    p = tmp_path / "x.pfm"
    write_pfm(p, a, little_endian=False)
    raw = p.read_bytes()
    header, rest = raw.split(b"\n", 3)[:3], raw.split(b"\n", 3)[3]
    assert header == [b"Pf", b"3 2", b"1.0"]
    np.testing.assert_array_equal(np.frombuffer(rest, ">f4"), [3, 4, 5, 0, 1, 2])
    # a hand-made little-endian file
    q = tmp_path / "y.pfm"
    q.write_bytes(b"Pf\n2 1\n-1.0\n" + np.array([1.5, -2.0], "<f4").tobytes())
    np.testing.assert_array_equal(read_pfm(q), [[1.5, -2.0]])


def test_pfm_rejects_other_files(tmp_path: Path) -> None:
    p = tmp_path / "bad.pfm"
    p.write_bytes(b"P6\n2 2\n255\n")
    with pytest.raises(ValueError, match="not a PFM"):
        read_pfm(p)
    t = tmp_path / "short.pfm"
    t.write_bytes(b"Pf\n4 4\n-1.0\n" + b"\0" * 8)
    with pytest.raises(ValueError, match="truncated"):
        read_pfm(t)


def test_kitti_png_round_trip(tmp_path: Path) -> None:
    d = np.array([[0.0, 1.0, 12.34], [255.5, np.inf, -3.0]], np.float32)
    p = tmp_path / "d.png"
    write_kitti_disparity(p, d)
    raw = np.asarray(Image.open(p))
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(raw, [[0, 256, round(12.34 * 256)], [round(255.5 * 256), 0, 0]])
    back = read_kitti_disparity(p)
    np.testing.assert_allclose(back, [[0, 1, round(12.34 * 256) / 256], [255.5, 0, 0]], atol=1e-6)
    np.testing.assert_array_equal(read_disparity(p), back)


def test_read_disparity_sets_inf_invalid(tmp_path: Path) -> None:
    p = tmp_path / "d.pfm"
    write_pfm(p, np.array([[np.inf, 2.5], [np.nan, 7.0]], np.float32))
    np.testing.assert_array_equal(read_disparity(p), [[0, 2.5], [0, 7.0]])
    with pytest.raises(ValueError, match="unknown disparity format"):
        read_disparity(tmp_path / "d.tif")


def test_read_image_gray_becomes_three_channels(tmp_path: Path) -> None:
    g = (np.arange(12, dtype=np.uint8) * 20).reshape(3, 4)
    Image.fromarray(g, mode="L").save(tmp_path / "g.png")
    img = read_image(tmp_path / "g.png")
    assert img.shape == (3, 4, 3) and img.dtype == np.uint8
    for c in range(3):
        np.testing.assert_array_equal(img[..., c], g)
