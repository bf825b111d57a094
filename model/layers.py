"""Building blocks of CFNet, with the reference's module nesting so state_dict keys match.

Every conv has ``bias=False`` and is followed by batch norm, exactly as in the authors'
``models/submodule.py``; the nesting (``Sequential(Sequential(conv, bn), act)``) is what gives
the manifest's keys such as ``conv1.0.0.weight``. Activations carry no parameters, so the Mish
and ReLU variants share one layout (ARCHITECTURE.md §12).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from model.config import Activation

#: A size: a plain int, or a ``torch.SymInt`` while ``torch.export`` traces with dynamic shapes.
SymIntLike = int | torch.SymInt


def mish(x: torch.Tensor) -> torch.Tensor:
    """Mish written as the reference writes it (``x * tanh(softplus(x))``).

    ``F.mish`` computes the same function with a fused kernel whose last-bit rounding differs;
    the cascade's integer planes can turn such a bit into a plane flip, so we keep the formula.
    """
    return x * torch.tanh(F.softplus(x))


def mish_one_exp(x: torch.Tensor) -> torch.Tensor:
    """Mish through one exponential: tanh(log(1 + eˣ)) = n / (n + 2) with n = eˣ(eˣ + 2).

    The same function. Exported graphs use it (``Mish.one_exp``): ONNX Runtime's Softplus and
    Tanh kernels are approximations (max error 2.2e-6 on N(0, 4²) inputs, against 0.7e-6 for
    PyTorch's formula), its Exp is closer (1.4e-6), and on the authors' fixture this removes the
    integer-plane flips that ONNX Runtime's Softplus/Tanh rounding caused (docs/export.md). Above
    20 the result is x, as softplus's threshold makes it in the reference (and eˣ stays finite).
    """
    e = torch.exp(torch.clamp(x, max=20.0))
    n = e * (e + 2.0)
    return torch.where(x > 20.0, x, x * n / (n + 2.0))


class Mish(nn.Module):
    """Module form of :func:`mish` (no parameters); :func:`mish_one_exp` when ``one_exp`` is set."""

    def __init__(self) -> None:
        super().__init__()
        self.one_exp = False  # set by CFNet.set_export_friendly

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return mish_one_exp(x) if self.one_exp else mish(x)


def make_act(activation: Activation) -> nn.Module:
    """The activation module of a variant: Mish, or in-place ReLU as in ``models/relu/``."""
    return Mish() if activation == "mish" else nn.ReLU(inplace=True)


def convbn(cin: int, cout: int, kernel: int, stride: int, pad: int) -> nn.Sequential:
    """2D conv (no bias) + BatchNorm2d; keys ``0.weight`` and ``1.*``."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel_size=kernel, stride=stride, padding=pad, bias=False),
        nn.BatchNorm2d(cout),
    )


def convbn_3d(cin: int, cout: int, kernel: int, stride: int, pad: int) -> nn.Sequential:
    """3D conv (no bias) + BatchNorm3d."""
    return nn.Sequential(
        nn.Conv3d(cin, cout, kernel_size=kernel, stride=stride, padding=pad, bias=False),
        nn.BatchNorm3d(cout),
    )


def deconvbn_3d(cin: int, cout: int) -> nn.Sequential:
    """Stride-2 transposed 3D conv (k3, p1, output_padding 1, no bias) + BatchNorm3d: doubles D, H, W."""
    return nn.Sequential(
        nn.ConvTranspose3d(cin, cout, 3, padding=1, output_padding=1, stride=2, bias=False),
        nn.BatchNorm3d(cout),
    )


class BasicBlock(nn.Module):
    """PSMNet residual block: conv-bn-act, conv-bn, plus a shortcut; no activation after the sum."""

    def __init__(self, cin: int, cout: int, stride: int, activation: Activation) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(convbn(cin, cout, 3, stride, 1), make_act(activation))
        self.conv2 = convbn(cout, cout, 3, 1, 1)
        self.downsample: nn.Module | None = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(
                nn.Conv2d(cin, cout, kernel_size=1, stride=stride, bias=False), nn.BatchNorm2d(cout)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv2(self.conv1(x))
        if self.downsample is not None:
            x = self.downsample(x)
        return out + x


class ConvBNAct(nn.Module):
    """HSMNet's ``conv2DBatchNormRelu`` (1×1 conv + BN + act); the attribute name gives ``cbr_unit.*`` keys."""

    def __init__(self, channels: int, activation: Activation) -> None:
        super().__init__()
        # The reference uses Mish here even in its ReLU-named class; the relu variant swaps it.
        self.cbr_unit = nn.Sequential(
            nn.Conv2d(channels, channels, kernel_size=1, stride=1, padding=0, bias=False),
            nn.BatchNorm2d(channels),
            make_act(activation),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.cbr_unit(x)


def spp_windows(h: int, w: int) -> list[tuple[int, int]]:
    """Average-pool windows (= strides) of the four SPP paths for a 1/32 map of h×w (§3.2).

    ``np.linspace(2, min(h, w), 4, dtype=int)`` floors; the list is reversed so path 0 gets the
    smallest window. Raises ValueError when min(h, w) < 2 (the reference crashes there).
    """
    if min(h, w) < 2:
        raise ValueError(f"the 1/32 feature map must be at least 2×2, got {h}×{w} (input < 64 px)")
    sizes = [(int(h / p), int(w / p)) for p in np.linspace(2, min(h, w), 4, dtype=int)]
    return sizes[::-1]


def spp_windows_symbolic(h: SymIntLike, w: SymIntLike) -> list[tuple[SymIntLike, SymIntLike]]:
    """:func:`spp_windows` in integer arithmetic only, so it also runs on ``torch.export``'s symbolic sizes.

    linspace(2, m, 4) at j = 0…3 is 2 + j·(m−2)/3, and its floor is 2 + (j·(m−2)) // 3 exactly (the
    fractional part j·r/3 of a non-integer is at least 1/3 from an integer, far above float
    rounding); int(h / p) is h // p for positive integers. tests/model/test_cfnet.py checks both
    forms agree on every map up to 96×96. The caller guarantees min(h, w) ≥ 2.
    """
    m = torch.sym_min(h, w)
    ps = [2 + (j * (m - 2)) // 3 for j in range(4)]
    return [(h // p, w // p) for p in ps][::-1]


def avg_pool_by_reshape(x: torch.Tensor, kh: SymIntLike, kw: SymIntLike) -> torch.Tensor:
    """``F.avg_pool2d(x, (kh, kw), stride=(kh, kw))`` (no padding, floor mode) for a window that may be symbolic.

    ONNX's AveragePool takes its window as a constant attribute; here the window follows the input
    size, so the pooled cells are a reshape of the covered block followed by a mean.
    x: B×C×h×w → B×C×(h // kh)×(w // kw). Same values up to the summation order of each cell.
    """
    B, C, h, w = x.shape
    oh, ow = h // kh, w // kw
    block = x.narrow(2, 0, oh * kh).narrow(3, 0, ow * kw)  # the rows and columns the windows cover
    return block.reshape(B, C, oh, kh, ow, kw).mean(dim=(3, 5))


class PyramidPooling(nn.Module):
    """Size-dependent SPP with sum fusion (HSMNet "icnet" mode): act((x + Σ 0.25·path_j) / 2).

    Shapes: x B×512×h×w → B×512×h×w.
    """

    def __init__(self, channels: int, activation: Activation) -> None:
        super().__init__()
        self.path_module_list = nn.ModuleList([ConvBNAct(channels, activation) for _ in range(4)])
        self.merge_act = make_act(activation)  # parameter-free: adds no state_dict keys
        # Set by model.export: windows from symbolic sizes, pooling by reshape + mean (same values up
        # to the summation order), so that one exported graph serves every input size.
        self.export_friendly = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[2], x.shape[3]
        pp_sum = x
        for j, module in enumerate(self.path_module_list):
            if self.export_friendly:
                kh, kw = spp_windows_symbolic(h, w)[j]
                out = avg_pool_by_reshape(x, kh, kw)
            else:
                window = spp_windows(int(h), int(w))[j]
                out = F.avg_pool2d(x, window, stride=window, padding=0)
            out = module(out)
            out = F.interpolate(out, size=(h, w), mode="bilinear", align_corners=False)
            pp_sum = pp_sum + 0.25 * out
        return self.merge_act(pp_sum / 2.0)


def feature_head(cin: int, mid: int, cout: int, activation: Activation) -> nn.Sequential:
    """3×3 conv-bn-act then a plain 1×1 conv (keys ``0.0``, ``0.1``, ``2``)."""
    return nn.Sequential(
        convbn(cin, mid, 3, 1, 1),
        make_act(activation),
        nn.Conv2d(mid, cout, kernel_size=1, padding=0, stride=1, bias=False),
    )


def conv3d_pair(cin: int, cout: int, activation: Activation, final_act: bool) -> nn.Sequential:
    """Two 3×3×3 conv-bn layers with an activation after the first (and the second if ``final_act``)."""
    layers: list[nn.Module] = [convbn_3d(cin, cout, 3, 1, 1), make_act(activation), convbn_3d(cout, cout, 3, 1, 1)]
    if final_act:
        layers.append(make_act(activation))
    return nn.Sequential(*layers)


def output_head(channels: int, activation: Activation) -> nn.Sequential:
    """``classif``: conv-bn-act then a plain Conv3d to one channel. Out: B×1×D×H×W scores."""
    return nn.Sequential(
        convbn_3d(channels, channels, 3, 1, 1),
        make_act(activation),
        nn.Conv3d(channels, 1, kernel_size=3, padding=1, stride=1, bias=False),
    )


class Hourglass3d(nn.Module):
    """Stacked 3D hourglass (``hourglass`` in the reference). B×C×D×H×W → same; D, H, W divisible by 4."""

    def __init__(self, c: int, activation: Activation) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(convbn_3d(c, 2 * c, 3, 2, 1), make_act(activation))
        self.conv2 = nn.Sequential(convbn_3d(2 * c, 2 * c, 3, 1, 1), make_act(activation))
        self.conv3 = nn.Sequential(convbn_3d(2 * c, 4 * c, 3, 2, 1), make_act(activation))
        self.conv4 = nn.Sequential(convbn_3d(4 * c, 4 * c, 3, 1, 1), make_act(activation))
        self.conv5 = deconvbn_3d(4 * c, 2 * c)
        self.conv6 = deconvbn_3d(2 * c, c)
        self.redir1 = convbn_3d(c, c, 1, 1, 0)
        self.redir2 = convbn_3d(2 * c, 2 * c, 1, 1, 0)
        self.merge_act = make_act(activation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        conv1 = self.conv1(x)  # B×2C×D/2×H/2×W/2
        conv2 = self.conv2(conv1)
        conv3 = self.conv3(conv2)  # B×4C×D/4×H/4×W/4
        conv4 = self.conv4(conv3)
        conv5 = self.merge_act(self.conv5(conv4) + self.redir2(conv2))
        return self.merge_act(self.conv6(conv5) + self.redir1(x))


class HourglassUp(nn.Module):
    """The fusion encoder–decoder (``hourglassup``) of §4.3: fuses the 1/8, 1/16 and 1/32 volumes.

    Inputs: x B×C×D×H×W (1/8), f5 B×2C×D/2×H/2×W/2 (1/16), f6 B×2C×D/4×H/4×W/4 (1/32).
    Output: B×C×D×H×W. ``combine3`` and ``redir3`` exist only so checkpoints load; they never run.
    """

    def __init__(self, c: int, activation: Activation) -> None:
        super().__init__()
        self.conv1 = nn.Conv3d(c, 2 * c, kernel_size=3, stride=2, padding=1, bias=False)
        self.conv2 = nn.Sequential(convbn_3d(2 * c, 2 * c, 3, 1, 1), make_act(activation))
        self.conv3 = nn.Conv3d(2 * c, 4 * c, kernel_size=3, stride=2, padding=1, bias=False)
        self.conv4 = nn.Sequential(convbn_3d(4 * c, 4 * c, 3, 1, 1), make_act(activation))
        self.conv8 = deconvbn_3d(4 * c, 2 * c)
        self.conv9 = deconvbn_3d(2 * c, c)
        self.combine1 = nn.Sequential(convbn_3d(4 * c, 2 * c, 3, 1, 1), make_act(activation))
        self.combine2 = nn.Sequential(convbn_3d(6 * c, 4 * c, 3, 1, 1), make_act(activation))
        self.combine3 = nn.Sequential(convbn_3d(6 * c, 4 * c, 3, 1, 1), make_act(activation))
        self.redir1 = convbn_3d(c, c, 1, 1, 0)
        self.redir2 = convbn_3d(2 * c, 2 * c, 1, 1, 0)
        self.redir3 = convbn_3d(4 * c, 4 * c, 1, 1, 0)
        self.merge_act = make_act(activation)

    def forward(self, x: torch.Tensor, f5: torch.Tensor, f6: torch.Tensor) -> torch.Tensor:
        conv1 = self.conv1(x)  # B×2C×D/2×H/2×W/2, no BN, no activation
        conv1 = self.combine1(torch.cat((conv1, f5), dim=1))
        conv2 = self.conv2(conv1)
        conv3 = self.conv3(conv2)  # B×4C×D/4×H/4×W/4
        conv3 = self.combine2(torch.cat((conv3, f6), dim=1))
        conv4 = self.conv4(conv3)
        conv8 = self.merge_act(self.conv8(conv4) + self.redir2(conv2))
        return self.merge_act(self.conv9(conv8) + self.redir1(x))
