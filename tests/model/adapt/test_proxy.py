"""SGBM proxy labels: right where kept, none in an occluded band, the left-right check on its own."""

from __future__ import annotations

import numpy as np
import pytest

from model.adapt.proxy import ProxyLabeler, left_right_agreement


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """uint8 (h, w, 3) random texture, a little smoothed so that SGBM matches it sub-pixel."""
    import cv2

    noise = rng.random((h, w, 3)).astype(np.float32) * 255
    return np.clip(cv2.GaussianBlur(noise, (0, 0), 0.8), 0, 255).astype(np.uint8)


def _step_scene(h: int = 96, w: int = 192, d_bg: int = 6, d_fg: int = 18) -> tuple[np.ndarray, ...]:
    """A background at d_bg with a nearer square at d_fg (columns 100-139, rows 20-75): left, right,
    ground truth and the mask of the background pixels the square hides from the right camera."""
    rng = np.random.default_rng(3)
    bg, fg = _texture(rng, h, w + d_fg), _texture(rng, h, w + d_fg)
    rows, cols = slice(20, 76), slice(100, 140)
    square = np.zeros((h, w), bool)
    square[rows, cols] = True
    left = bg[:, :w].copy()
    left[square] = fg[:, :w][square]
    right = bg[:, d_bg : w + d_bg].copy()  # right(x) = bg(x + d_bg)
    for x in range(100, 140):
        right[rows, x - d_fg] = fg[rows, x]  # the nearer square lands d_fg to the left
    gt = np.where(square, float(d_fg), float(d_bg)).astype(np.float32)
    hidden = np.zeros((h, w), bool)
    hidden[rows, 100 - (d_fg - d_bg) : 100] = True
    return left, right, gt, hidden


def test_labels_are_right_where_kept_and_absent_where_occluded() -> None:
    left, right, gt, hidden = _step_scene()
    labels = ProxyLabeler(max_disparity=32)(left, right)
    kept = labels > 0
    assert labels.dtype == np.float32 and labels.shape == gt.shape
    # a dense share of the matchable area (right of SGBM's unmatched 32 columns) is labelled ...
    assert kept[:, 40:].mean() > 0.7
    assert not kept[:, :32].any()
    # ... and the labels are right: within 1 px of the truth nearly everywhere, 0.5 px mostly
    err = np.abs(labels[kept] - gt[kept])
    assert (err <= 1.0).mean() > 0.99 and (err <= 0.5).mean() > 0.95
    # the background the square hides from the right camera gets (almost) no label; its rim (one
    # pixel: the band's ends touch the square's edge, which SGBM's window fattens) aside
    inner = hidden.copy()
    inner[:22], inner[74:], inner[:, :89], inner[:, 99:] = False, False, False, False
    assert inner.sum() == 52 * 10 and kept[inner].mean() < 0.03
    assert kept[hidden].mean() < 0.1
    # a looser check keeps more, never fewer
    assert (ProxyLabeler(max_disparity=32, uniqueness_ratio=5, lr_max_px=3.0)(left, right) > 0).sum() >= kept.sum()


def test_left_right_agreement_by_hand() -> None:
    left = np.array([[0.0, 1.0, 2.0, 2.0, 5.0]], np.float32)
    right = np.array([[1.0, 1.0, 2.5, 0.0, 0.0]], np.float32)
    # x=1 → right col 0 (1 vs 1 ok); x=2 → col 0 (2 vs 1, off by 1: ok at 1 px); x=3 → col 1
    # (2 vs 1: ok); x=4 → col -1: outside; x=0: no disparity
    assert left_right_agreement(left, right, 1.0).tolist() == [[False, True, True, True, False]]
    assert left_right_agreement(left, right, 0.5).tolist() == [[False, True, False, False, False]]


def test_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="odd block_size"):
        ProxyLabeler(block_size=4)
    with pytest.raises(ValueError, match="uniqueness_ratio"):
        ProxyLabeler(uniqueness_ratio=120)
