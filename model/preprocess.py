"""Pre- and post-processing around the network: normalisation, padding to /32, cropping.

These follow the reference test scripts (ARCHITECTURE.md §10): RGB in [0, 1], ImageNet mean/std,
then zeros (in the normalised space) added at the top and on the right. Unlike the reference
we add no padding when a side is already a multiple of 32, and cropping never returns an empty
map when a pad is 0. The geometry (the multiple, the minimum side, the pad and the crop) is
:mod:`cfnet_geometry`'s, shared with the service and the exported-model backends.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from cfnet_geometry import MIN_SIDE, Padding, crop, padded_size
from cfnet_geometry import PAD_MULTIPLE as MULTIPLE

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "MIN_SIDE",
    "MULTIPLE",
    "Padding",
    "crop_top_right",
    "pad_top_right",
    "padded_size",
    "to_normalized_tensor",
]

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)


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


def pad_top_right(x: torch.Tensor, multiple: int = MULTIPLE) -> tuple[torch.Tensor, Padding]:
    """Zero-pad B×C×H×W at the top and right to multiples of ``multiple``; no pad when aligned."""
    pad = Padding.of(int(x.shape[-2]), int(x.shape[-1]), multiple)
    if pad.top or pad.right:
        x = F.pad(x, (0, pad.right, pad.top, 0), mode="constant", value=0.0)
    return x, pad


def crop_top_right(x: torch.Tensor, pad: Padding) -> torch.Tensor:
    """Undo :func:`pad_top_right` on a …×H×W tensor (works when either pad is 0)."""
    return crop(x, pad)
