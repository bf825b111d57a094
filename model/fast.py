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
import functools
import itertools
import logging

import torch
import torch.nn.functional as F
from torch import nn

from model.cfnet import CFNet
from model.layers import Mish

logger = logging.getLogger(__name__)

_CL3D = torch.channels_last_3d
# dtypes whose 3D convs go to oneDNN directly on a CPU (bf16 runs on AMX / AVX-512-BF16 there)
_ONEDNN_DTYPES = (torch.float32, torch.bfloat16)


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
    """Conv (2D, 3D or transposed 3D) with a folded BN bias; oneDNN channels-last path for 3D on CPU.

    ``dtype`` is the precision the conv computes in (its weights are stored in it): the input is
    cast to it, and the output comes out in it. BN is folded in fp32 before the cast.
    """

    def __init__(
        self,
        conv: nn.Conv2d | nn.Conv3d | nn.ConvTranspose3d,
        bn: nn.Module | None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        self.transposed = isinstance(conv, nn.ConvTranspose3d)
        self.dims = 3 if isinstance(conv, nn.Conv3d | nn.ConvTranspose3d) else 2
        if bn is not None:
            assert isinstance(bn, nn.modules.batchnorm._BatchNorm)
            w, b = _fold_bn(conv.weight, bn, 1 if self.transposed else 0)
        else:
            w = conv.weight.detach().clone()
            if conv.bias is not None:
                b = conv.bias.detach().clone()
            else:
                b = torch.zeros(w.shape[1] if self.transposed else w.shape[0], dtype=w.dtype, device=w.device)
        w = w.to(dtype).contiguous(memory_format=_CL3D if self.dims == 3 else torch.channels_last)
        self.weight = nn.Parameter(w, requires_grad=False)
        self.bias = nn.Parameter(b.to(dtype), requires_grad=False)
        self.stride: list[int] = [int(v) for v in conv.stride]
        self.padding: list[int] = [int(v) for v in conv.padding]  # never "same"/"valid" in CFNet
        self.dilation: list[int] = [int(v) for v in conv.dilation]
        self.output_padding: list[int] = [int(v) for v in conv.output_padding] if self.transposed else []
        self.groups = conv.groups
        #: oneDNN post-op fused into the conv: "none" or "relu" (set by :func:`_fuse_relu`)
        self.post_op = "none"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        cpu = x.device.type == "cpu"
        if cpu and x.dtype in _ONEDNN_DTYPES and _onednn_available():
            # one pass for the cast and the layout change (oneDNN's native channels-last)
            x = x.to(self.weight.dtype, memory_format=_CL3D if self.dims == 3 else torch.channels_last)
            if self.transposed:
                return torch.ops.mkldnn._convolution_transpose_pointwise(
                    x,
                    self.weight,
                    self.bias,
                    self.padding,
                    self.output_padding,
                    self.stride,
                    self.dilation,
                    self.groups,
                    self.post_op,
                    [],
                    "",
                )
            if self.dims == 3 or self.post_op != "none":
                return torch.ops.mkldnn._convolution_pointwise(
                    x,
                    self.weight,
                    self.bias,
                    self.padding,
                    self.stride,
                    self.dilation,
                    self.groups,
                    self.post_op,
                    [],
                    "",
                )
            return F.conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)
        if x.dtype != self.weight.dtype:
            x = x.to(self.weight.dtype)
        if self.transposed:
            y = F.conv_transpose3d(
                x, self.weight, self.bias, self.stride, self.padding, self.output_padding, self.groups, self.dilation
            )
        elif self.dims == 3:
            y = F.conv3d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)
        else:
            y = F.conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)
        return F.relu(y) if self.post_op == "relu" else y


def cascade_volume_channels_last(
    left_gw: torch.Tensor,
    right_gw: torch.Tensor,
    left_cat: torch.Tensor,
    right_cat: torch.Tensor,
    samples: torch.Tensor,
    num_groups: int,
    out_dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """The cascade volume of :func:`model.cost_volume.build_cascade_volume`, built channels-last.

    Same inputs and values ([gwc (G) | left concat | warped right concat | d_n], zero where
    x - d_n falls outside the right image); returns B×(G + 2·Cc + 1)×N×H×W in ``channels_last_3d``
    memory (N, H, W, C order), the layout the following oneDNN 3D conv reads, in ``out_dtype``
    (default: the features' dtype).

    The reference gathers each channel plane along W through a B×C×N×H×W int64 index and then
    masks a copy. Here the right features are read as rows of C contiguous values (the fast path's
    2D convs produce NHWC maps, so this view is free): one row index per (b, n, y, x), invalid
    positions pointing at an appended zero row, so the warp is a copy of contiguous vectors and
    the mask costs nothing. Only the group-wise mean's summation order differs (rounding).
    """
    B, Cg, H, W = right_gw.shape
    Cc = right_cat.shape[1]
    N = samples.shape[1]
    G = num_groups
    if Cg % G != 0:
        raise ValueError(f"{Cg} channels do not split into {G} groups")
    dtype = out_dtype or left_gw.dtype
    x = torch.arange(W, device=samples.device, dtype=samples.dtype).view(1, 1, 1, W)
    src = x - samples  # B×N×H×W, integer-valued
    valid = (src >= 0) & (src <= W - 1)
    rows = (torch.arange(B * H, device=samples.device).view(B, 1, H, 1) * W).expand(B, N, H, W)
    zero_row = B * H * W
    index = torch.where(valid, rows + src.clamp(0, W - 1).long(), zero_row).reshape(-1)  # B·N·H·W

    def warp(feat: torch.Tensor) -> torch.Tensor:
        c = feat.shape[1]
        table = torch.cat((feat.permute(0, 2, 3, 1).reshape(B * H * W, c), feat.new_zeros(1, c)), 0)
        return table.index_select(0, index).view(B, N, H, W, c)

    left_nhwc = left_gw.permute(0, 2, 3, 1).unsqueeze(1)  # B×1×H×W×Cg
    gwc = (warp(right_gw) * left_nhwc).view(B, N, H, W, G, Cg // G).mean(dim=-1)  # B×N×H×W×G
    vol = torch.empty((B, N, H, W, G + 2 * Cc + 1), dtype=dtype, device=left_gw.device)
    vol[..., :G] = gwc
    vol[..., G : G + Cc] = left_cat.permute(0, 2, 3, 1).unsqueeze(1)
    vol[..., G + Cc : G + 2 * Cc] = warp(right_cat)
    vol[..., G + 2 * Cc] = samples
    return vol.permute(0, 4, 1, 2, 3)  # logical B×C×N×H×W, memory N, H, W, C: channels_last_3d


_CONVS = (nn.Conv2d, nn.Conv3d, nn.ConvTranspose3d)
_BNS = (nn.BatchNorm2d, nn.BatchNorm3d)


class FeaturesIn(nn.Module):
    """Runs the feature extractor and returns its maps in ``dtype``.

    With bf16 convs the features come out in bf16; the cost volumes are built from them in fp32
    (products summed over 8-320 channels, then the integer warp of the cascade), so that the
    matching scores keep fp32 precision before the 3D convs round them again.
    """

    def __init__(self, inner: nn.Module, dtype: torch.dtype) -> None:
        super().__init__()
        self.inner = inner
        self.dtype = dtype

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        out: dict[str, torch.Tensor] = self.inner(x)
        return {k: v.to(self.dtype) for k, v in out.items()}


def _last_conv(module: nn.Module) -> FusedConv | None:
    """The FusedConv that produces ``module``'s output, if it is one (possibly inside a Sequential)."""
    if isinstance(module, FusedConv):
        return module
    if isinstance(module, nn.Sequential):
        for child in reversed(list(module.children())):
            if not isinstance(child, nn.Identity):
                return _last_conv(child)
    return None


def _rewrite(module: nn.Module, dtype: torch.dtype) -> None:
    children = list(module.named_children())
    if isinstance(module, nn.Sequential):
        # conv then BN, wherever the pair stands in the Sequential (convbn, cbr_unit, downsample, …)
        for (name, child), (next_name, nxt) in itertools.pairwise(children):
            if isinstance(child, _CONVS) and isinstance(nxt, _BNS):
                setattr(module, name, FusedConv(child, nxt, dtype))
                setattr(module, next_name, nn.Identity())
        children = list(module.named_children())
    for name, child in children:
        if isinstance(child, nn.Conv3d | nn.ConvTranspose3d):
            setattr(module, name, FusedConv(child, None, dtype))  # plain 3D convs (fusion stride-2 convs, heads)
        elif isinstance(child, nn.Conv2d) and dtype != torch.float32:
            setattr(module, name, FusedConv(child, None, dtype))  # the feature heads' last convs
        elif isinstance(child, Mish):
            setattr(module, name, FastMish())
        elif not isinstance(child, FusedConv):
            _rewrite(child, dtype)
    if isinstance(module, nn.Sequential):
        # [conv(-bn)] then ReLU: a oneDNN post-op instead of a second pass over the output
        children = list(module.named_children())
        for (_, child), (next_name, nxt) in itertools.pairwise(children):
            conv = _last_conv(child)
            if isinstance(nxt, nn.ReLU) and conv is not None and conv.post_op == "none":
                conv.post_op = "relu"
                setattr(module, next_name, nn.Identity())


def _output_heads(net: CFNet) -> list[nn.Sequential]:
    """The ``classif`` heads whose last conv turns a 3D feature volume into matching scores."""
    return [m for n, m in net.named_children() if "classif" in n and isinstance(m, nn.Sequential)]


def optimize_for_inference(
    net: CFNet, dtype: torch.dtype = torch.float32, volume_dtype: torch.dtype = torch.float32
) -> CFNet:
    """A rewritten eval-mode copy of ``net`` for fast inference (see the module docstring).

    ``dtype`` torch.bfloat16 makes the mixed-precision CPU fast path: every conv of the feature
    extractor and of the 3D aggregation computes in bf16 on channels-last tensors with BN folded
    (oneDNN uses AMX / AVX-512-BF16 for them); the feature maps return to fp32 before the cost
    volumes (dense and cascade) are built; the last conv of each output head runs in fp32 on its
    bf16 input, so the scores that the softmax, soft-argmin, variance and the integer cascade
    planes see are fp32 (8 bits of mantissa would move a softmax by several % per logit unit).
    """
    if dtype not in (torch.float32, torch.bfloat16):
        raise ValueError(f"the fast path computes in float32 or bfloat16, not {dtype}")
    fast = copy.deepcopy(net).eval()
    fast.batch_siamese = True
    fast.cascade_volume = functools.partial(cascade_volume_channels_last, out_dtype=dtype)
    heads = _output_heads(fast)
    _rewrite(fast, dtype)
    if dtype != torch.float32:
        for head in heads:
            last = head[len(head) - 1]
            assert isinstance(last, FusedConv)
            last.weight.data = last.weight.data.float()
            last.bias.data = last.bias.data.float()
        fast.feature_extraction = FeaturesIn(fast.feature_extraction, volume_dtype)  # type: ignore[assignment]
    for p in fast.parameters():
        p.requires_grad_(False)
    logger.debug("optimised CFNet for inference (%s): BN folded, oneDNN channels-last 3D convs, fused Mish", dtype)
    return fast
