"""Normalisation, padding and cropping."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.preprocess import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    crop_top_right,
    pad_top_right,
    padded_size,
    to_normalized_tensor,
)


def test_normalisation_values() -> None:
    img = np.zeros((2, 3, 3), np.uint8)
    img[0, 0] = (255, 0, 51)
    x = to_normalized_tensor(img)
    assert x.shape == (1, 3, 2, 3) and x.dtype == torch.float32
    assert x[0, 0, 0, 0].item() == pytest.approx((1.0 - IMAGENET_MEAN[0]) / IMAGENET_STD[0])
    assert x[0, 2, 0, 0].item() == pytest.approx((0.2 - IMAGENET_MEAN[2]) / IMAGENET_STD[2])
    assert x[0, 1, 1, 1].item() == pytest.approx(-IMAGENET_MEAN[1] / IMAGENET_STD[1])


def test_gray_is_replicated_to_three_channels() -> None:
    gray = np.random.default_rng(0).integers(0, 256, (5, 7), dtype=np.uint8)
    rgb = np.repeat(gray[..., None], 3, axis=-1)
    assert torch.equal(to_normalized_tensor(gray), to_normalized_tensor(rgb))
    assert to_normalized_tensor(np.stack([gray, gray])).shape == (2, 3, 5, 7)


def test_rejects_non_uint8() -> None:
    with pytest.raises(TypeError):
        to_normalized_tensor(np.zeros((4, 4, 3), np.float32))


@pytest.mark.parametrize(("n", "expected"), [(64, 64), (65, 96), (95, 96), (96, 96), (375, 384), (1242, 1248)])
def test_padded_size(n: int, expected: int) -> None:
    assert padded_size(n) == expected


@pytest.mark.parametrize(("h", "w"), [(64, 64), (65, 97), (375, 1242), (100, 128), (128, 100)])
def test_pad_crop_round_trip(h: int, w: int) -> None:
    x = torch.randn(2, 3, h, w)
    padded, pad = pad_top_right(x)
    assert padded.shape[-2] % 32 == 0 and padded.shape[-1] % 32 == 0
    assert pad.top == padded_size(h) - h and pad.right == padded_size(w) - w
    # Zeros on top and right, the image at the bottom-left.
    assert torch.equal(padded[..., pad.top :, :w], x)
    assert (padded[..., : pad.top, :] == 0).all() and (padded[..., :, w:] == 0).all()
    assert torch.equal(crop_top_right(padded, pad), x)
    # Cropping works on B×H×W maps too and never comes back empty.
    assert crop_top_right(padded[:, 0], pad).shape == (2, h, w)
