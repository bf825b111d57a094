"""The wire's encoders, the files both the server and the client write: KITTI png16, preview, JSON arrays."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from service.wire import encoders
from tests.service.helpers import random_pair


def test_kitti_png_and_preview() -> None:
    d = np.array([[0.0, 1.0, 10.5], [-2.0, np.nan, 300.0]], dtype=np.float32)
    values = encoders.kitti_png_values(d, valid=np.array([[True, True, False], [True, True, True]]))
    assert values.dtype == np.uint16
    np.testing.assert_array_equal(values, [[0, 256, 0], [0, 0, 65535]])
    decoded = np.asarray(Image.open(io.BytesIO(encoders.encode_png16(values))))
    np.testing.assert_array_equal(decoded, values)
    left, _ = random_pair(64, 96, seed=4)
    preview = Image.open(io.BytesIO(encoders.encode_preview(left, np.random.rand(64, 96), np.random.rand(64, 96))))
    assert preview.size[0] == 3 * 96 and preview.size[1] > 64 and preview.mode == "RGB"


def test_preview_has_colour_bars_in_pixels_and_the_weights_id() -> None:
    h, w = 120, 400
    left = np.full((h, w, 3), 128, np.uint8)
    disparity = np.tile(np.linspace(0, 40, w, dtype=np.float32), (h, 1))  # a ramp 0..40 px
    uncertainty = np.full((h, w), 2.0, np.float32)
    with_id = np.asarray(Image.open(io.BytesIO(encoders.encode_preview(left, disparity, uncertainty, "abc123def456"))))
    without = np.asarray(Image.open(io.BytesIO(encoders.encode_preview(left, disparity, uncertainty))))
    assert with_id.shape[0] > h and with_id.shape[1] == 3 * w
    maps, footer = with_id[:h], with_id[h:]
    np.testing.assert_array_equal(maps[:, :w], left)  # the left image, untouched
    # the disparity panel's colours run along the ramp, as the bar under it does, from 0 to its top
    bar_rows = [r for r in range(footer.shape[0]) if (footer[r, w + 10 : 2 * w - 10].std(axis=0) > 20).mean() > 0.5]
    assert bar_rows, "no colour bar under the disparity"
    bar = footer[bar_rows[len(bar_rows) // 2], w : 2 * w].astype(int)
    ramp = maps[h // 2, w : 2 * w].astype(int)
    # the 99th-percentile top: 0 px maps to the bar's first colour, the ramp's top end to its last
    assert np.abs(ramp[0] - bar[bar.sum(1) < 3 * 250][0]).max() < 40
    assert np.abs(ramp[-1] - bar[bar.sum(1) < 3 * 250][-1]).max() < 40
    # the weights id is drawn under the left image only when given; text is dark on white
    left_footer_with = (with_id[h:, :w] < 100).any(-1).sum()
    left_footer_without = (without[h:, :w] < 100).any(-1).sum()
    assert left_footer_with > left_footer_without > 0
    assert encoders._ticks(40.0) == [0.0, 10.0, 20.0, 30.0, 40.0] and encoders._ticks(2.3) == [0.0, 1.0, 2.0]


def test_json_array_round_trip() -> None:
    a = np.random.default_rng(0).standard_normal((5, 7)).astype(np.float32)
    np.testing.assert_array_equal(encoders.array_from_json(encoders.array_to_json(a)), a)
