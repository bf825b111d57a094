"""Pre- and post-processing around the network: normalisation, padding to /32, cropping.

These follow the reference test scripts (ARCHITECTURE.md §10): RGB in [0, 1], ImageNet mean/std,
then zeros (in the normalised space) added at the top and on the right. Unlike the reference
we add no padding when a side is already a multiple of 32, and cropping never returns an empty
map when a pad is 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)
MULTIPLE = 32
MIN_SIDE = 64


def padded_size(n: int, multiple: int = MULTIPLE) -> int:
    """Smallest multiple of ``multiple`` that is ≥ n (n itself when already aligned)."""
    return -(-n // multiple) * multiple


def to_normalized_tensor(images: np.ndarray | torch.Tensor, device: torch.device | str = "cpu") -> torch.Tensor:
    """uint8 images → normalised float32 tensor.

    Accepts H×W (gray), H×W×3, B×H×W or B×H×W×3 uint8 arrays. Gray images are replicated to
    three channels, as PIL's ``convert('RGB')`` does in the reference loaders.
    Returns B×3×H×W: (x/255 − mean)/std per channel.
    """
    t = torch.as_tensor(images)
    if t.dtype != torch.uint8:
        raise TypeError(f"expected uint8 images, got {t.dtype}")
    if t.dim() == 2:  # H×W
        t = t.unsqueeze(0).unsqueeze(-1)
    elif t.dim() == 3 and t.shape[-1] == 3:  # H×W×3
        t = t.unsqueeze(0)
    elif t.dim() == 3:  # B×H×W
        t = t.unsqueeze(-1)
    if t.dim() != 4 or t.shape[-1] not in (1, 3):
        raise ValueError(f"expected H×W, H×W×3, B×H×W or B×H×W×3 images, got shape {tuple(images.shape)}")
    if t.shape[-1] == 1:
        t = t.expand(-1, -1, -1, 3)
    x = t.to(device=device).permute(0, 3, 1, 2).float().div_(255.0)  # B×3×H×W in [0, 1]
    mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return ((x - mean) / std).contiguous()


@dataclass(frozen=True)
class Padding:
    """Rows added at the top and columns added on the right."""

    top: int
    right: int


def pad_top_right(x: torch.Tensor, multiple: int = MULTIPLE) -> tuple[torch.Tensor, Padding]:
    """Zero-pad B×C×H×W at the top and right to multiples of ``multiple``; no pad when aligned."""
    h, w = int(x.shape[-2]), int(x.shape[-1])
    pad = Padding(top=padded_size(h, multiple) - h, right=padded_size(w, multiple) - w)
    if pad.top or pad.right:
        x = F.pad(x, (0, pad.right, pad.top, 0), mode="constant", value=0.0)
    return x, pad


def crop_top_right(x: torch.Tensor, pad: Padding) -> torch.Tensor:
    """Undo :func:`pad_top_right` on a …×H×W tensor (works when either pad is 0)."""
    h, w = int(x.shape[-2]), int(x.shape[-1])
    return x[..., pad.top : h, 0 : w - pad.right]
