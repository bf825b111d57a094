"""sensor_msgs images as the service's uint8 pixels (cfnet_recordings.images): one conversion for
live topics and recordings."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from cfnet_recordings.images import BadImageError, UnusableEncodingError, compressed_image, image_array, raw_image
from tests.service.helpers import encode


def image_msg(pixels: np.ndarray, encoding: str, bigendian: bool = False, **override: Any) -> SimpleNamespace:
    data = pixels.astype(">u2" if bigendian else "<u2") if pixels.dtype == np.uint16 else pixels
    h, w = pixels.shape[:2]
    fields = dict(height=h, width=w, encoding=encoding, is_bigendian=int(bigendian), step=data.nbytes // h,
                  data=np.ascontiguousarray(data).tobytes())  # fmt: skip
    fields.update(override)
    return SimpleNamespace(**fields)


@pytest.mark.parametrize(
    "encoding, make",
    [
        ("rgb8", lambda rng: rng.integers(0, 256, (6, 7, 3), dtype=np.uint8)),
        ("bgr8", lambda rng: rng.integers(0, 256, (6, 7, 3), dtype=np.uint8)),
        ("rgba8", lambda rng: rng.integers(0, 256, (6, 7, 4), dtype=np.uint8)),
        ("bgra8", lambda rng: rng.integers(0, 256, (6, 7, 4), dtype=np.uint8)),
        ("mono8", lambda rng: rng.integers(0, 256, (6, 7), dtype=np.uint8)),
        ("mono16", lambda rng: rng.integers(0, 65536, (6, 7), dtype=np.uint16)),
    ],
)
@pytest.mark.parametrize("bigendian", [False, True])
def test_images_convert_to_rgb_or_gray(encoding: str, make: Any, bigendian: bool) -> None:
    pixels = make(np.random.default_rng(3))
    got = image_array(image_msg(pixels, encoding, bigendian))
    assert got.dtype == np.uint8 and got.flags.c_contiguous
    if encoding == "mono16":
        expected = (pixels >> 8).astype(np.uint8)
    elif encoding.startswith("bgr"):
        expected = pixels[:, :, [2, 1, 0]]
    else:
        expected = pixels[..., :3] if pixels.ndim == 3 else pixels
    assert np.array_equal(got, expected)
    image = raw_image(image_msg(pixels, encoding, bigendian))
    assert (image.height, image.width) == (6, 7) and np.array_equal(image.payload, expected)


def test_padded_rows_are_cropped() -> None:
    pixels = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    padded = np.zeros((4, 20), dtype=np.uint8)
    padded[:, :15] = pixels.reshape(4, 15)
    msg = SimpleNamespace(height=4, width=5, encoding="rgb8", is_bigendian=0, step=20, data=padded.tobytes())
    assert np.array_equal(image_array(msg), pixels)


@pytest.mark.parametrize(
    "override, match",
    [
        ({"step": 20}, "step 20 is less than"),
        ({"data": b"\x00" * 100}, "data has 100 bytes"),
        ({"data": b"\x00" * 127}, "data has 127 bytes"),
        ({"height": 0}, "empty image"),
    ],
)
def test_bad_images_are_refused(override: dict[str, Any], match: str) -> None:
    msg = image_msg(np.zeros((4, 8, 3), dtype=np.uint8), "rgb8", **override)
    with pytest.raises(BadImageError, match=match):
        image_array(msg)


@pytest.mark.parametrize("encoding", ["yuv422", "bayer_rggb8", "32FC1", "16SC1", ""])
def test_unusable_encodings_are_named(encoding: str) -> None:
    with pytest.raises(UnusableEncodingError, match=repr(encoding)):
        image_array(image_msg(np.zeros((4, 4, 2), dtype=np.uint8), encoding))


def test_compressed_images_keep_their_bytes_and_give_their_size() -> None:
    rgb = np.random.default_rng(0).integers(0, 256, (9, 13, 3), dtype=np.uint8)
    png = encode(rgb)
    image = compressed_image(SimpleNamespace(format="rgb8; png compressed bgr8", data=png))
    assert (image.height, image.width, image.encoded) == (9, 13, png)
    assert image.payload == png and np.array_equal(image.rgb(), rgb) and np.array_equal(image.array(), rgb)
    gray = compressed_image(SimpleNamespace(format="jpeg", data=encode(rgb[:, :, 0], "JPEG")))
    assert gray.rgb().shape == (9, 13, 3) and gray.array().shape == (9, 13)
    with pytest.raises(UnusableEncodingError, match="depth map"):
        compressed_image(SimpleNamespace(format="16UC1; compressedDepth png", data=png))
    with pytest.raises(BadImageError, match="not a readable PNG/JPEG"):
        compressed_image(SimpleNamespace(format="jpeg", data=png[:40]))
    with pytest.raises(UnusableEncodingError, match="is BMP"):
        compressed_image(SimpleNamespace(format="bmp", data=encode(rgb, "BMP")))
