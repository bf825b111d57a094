"""The colour maps: the KITTI devkit's error colours at their thresholds."""

from __future__ import annotations

import numpy as np

from model.evaluate import error_colors


def test_error_colors_thresholds() -> None:
    gt = np.array([[10.0, 10.0, 0.0]])
    img = error_colors(np.array([[10.0, 70.0, 5.0]]), gt)  # min(60 / 3, 20 * 60 / 10) = 20: top bin
    assert tuple(img[0, 0]) == (49, 54, 149) and tuple(img[0, 1]) == (165, 0, 38) and tuple(img[0, 2]) == (0, 0, 0)
