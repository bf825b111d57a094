"""Inference-only rewrites of a loaded CFNet that keep its numbers up to float rounding.

:func:`optimize_for_inference` returns a copy of the network in which
  * every conv followed by batch norm becomes one conv with the BN folded into its weight and
    bias (eval-mode BN is affine, so this is the same function; the sum is rounded differently);
  * on CPU, every 3D conv and transposed conv runs through oneDNN directly, on channels-last
    (NDHWC) tensors. PyTorch's own dispatch sends 3D convs whose B·C·D·H ≤ 20480 to a slow
    reference kernel (a heuristic written for 2D convs), which is most of CFNet's 1/16, 1/32 and
    cascade convs at batch 1, and all of its transposed convs;
  * on CPU, 2D convs run on channels-last (NHWC) tensors, oneDNN's native layout;
  * the siamese feature extractor runs once on [left; right] instead of twice;
  * Mish uses PyTorch's fused ``F.mish`` kernel instead of three passes.
The parameter-free structure and the cascade are untouched, so the outputs agree with the
reference to float rounding; the cascade's integer planes can turn a last-bit difference into a
plane flip at a few pixels (measured in tests/model/test_fast.py and the README).

The state_dict of the result is not the reference layout: keep the original module for loading
and saving checkpoints, and optimise a copy.
"""

from __future__ import annotations

import copy
import itertools
import logging

import torch
import torch.nn.functional as F
from torch import nn

from model.cfnet import CFNet
from model.layers import Mish

logger = logging.getLogger(__name__)

_CL3D = torch.channels_last_3d


def _onednn_available() -> bool:
    return bool(torch.backends.mkldnn.is_available()) and bool(torch.backends.mkldnn.enabled)


class FastMish(nn.Module):
    """Fused Mish kernel (same function, different rounding)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.mish(x)


def _fold_bn(
    weight: torch.Tensor, bn: nn.modules.batchnorm._BatchNorm, out_dim: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Fold an eval-mode BN into the preceding conv. ``out_dim`` is the weight's output-channel axis."""
    assert bn.running_var is not None and bn.running_mean is not None
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)  # C_out
    shape = [1] * weight.dim()
    shape[out_dim] = -1
    w = weight * scale.view(shape)
    b = bn.bias - bn.running_mean * scale
    return w.detach().clone(), b.detach().clone()


class FusedConv(nn.Module):
    """Conv (2D, 3D or transposed 3D) with a folded BN bias; oneDNN channels-last path for 3D on CPU."""

    def __init__(self, conv: nn.Conv2d | nn.Conv3d | nn.ConvTranspose3d, bn: nn.Module | None) -> None:
        super().__init__()
        self.transposed = isinstance(conv, nn.ConvTranspose3d)
        self.dims = 3 if isinstance(conv, nn.Conv3d | nn.ConvTranspose3d) else 2
        if bn is not None:
            assert isinstance(bn, nn.modules.batchnorm._BatchNorm)
            w, b = _fold_bn(conv.weight, bn, 1 if self.transposed else 0)
        else:
            w = conv.weight.detach().clone()
            b = torch.zeros(w.shape[1] if self.transposed else w.shape[0], dtype=w.dtype, device=w.device)
        w = w.contiguous(memory_format=_CL3D if self.dims == 3 else torch.channels_last)
        self.weight = nn.Parameter(w, requires_grad=False)
        self.bias = nn.Parameter(b, requires_grad=False)
        self.stride: list[int] = [int(v) for v in conv.stride]
        self.padding: list[int] = [int(v) for v in conv.padding]  # never "same"/"valid" in CFNet
        self.dilation: list[int] = [int(v) for v in conv.dilation]
        self.output_padding: list[int] = [int(v) for v in conv.output_padding] if self.transposed else []
        self.groups = conv.groups

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.dims == 3 and x.device.type == "cpu" and x.dtype == torch.float32 and _onednn_available():
            x = x.contiguous(memory_format=_CL3D)
            if self.transposed:
                return torch.ops.mkldnn._convolution_transpose_pointwise(
                    x, self.weight, self.bias, self.padding, self.output_padding, self.stride, self.dilation,
                    self.groups, "none", [], "",
                )
            return torch.ops.aten.mkldnn_convolution(
                x, self.weight, self.bias, self.padding, self.stride, self.dilation, self.groups
            )
        if self.transposed:
            return F.conv_transpose3d(
                x, self.weight, self.bias, self.stride, self.padding, self.output_padding, self.groups, self.dilation
            )
        if self.dims == 3:
            return F.conv3d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)
        if x.device.type == "cpu":
            x = x.contiguous(memory_format=torch.channels_last)  # oneDNN's native 2D layout: no reorders
        return F.conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)


_CONVS = (nn.Conv2d, nn.Conv3d, nn.ConvTranspose3d)
_BNS = (nn.BatchNorm2d, nn.BatchNorm3d)


def _rewrite(module: nn.Module) -> None:
    children = list(module.named_children())
    if isinstance(module, nn.Sequential):
        # conv then BN, wherever the pair stands in the Sequential (convbn, cbr_unit, downsample, …)
        for (name, child), (next_name, nxt) in itertools.pairwise(children):
            if isinstance(child, _CONVS) and isinstance(nxt, _BNS):
                setattr(module, name, FusedConv(child, nxt))
                setattr(module, next_name, nn.Identity())
        children = list(module.named_children())
    for name, child in children:
        if isinstance(child, nn.Conv3d | nn.ConvTranspose3d):
            setattr(module, name, FusedConv(child, None))  # plain 3D convs (fusion stride-2 convs, heads)
        elif isinstance(child, Mish):
            setattr(module, name, FastMish())
        elif not isinstance(child, FusedConv):
            _rewrite(child)


def optimize_for_inference(net: CFNet) -> CFNet:
    """A rewritten eval-mode copy of ``net`` for fast inference (see the module docstring)."""
    fast = copy.deepcopy(net).eval()
    fast.batch_siamese = True
    _rewrite(fast)
    for p in fast.parameters():
        p.requires_grad_(False)
    logger.debug("optimised CFNet for inference: BN folded, oneDNN channels-last 3D convs, fused Mish")
    return fast
