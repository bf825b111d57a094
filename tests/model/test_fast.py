"""Inference-only rewrites keep the reference's numbers up to float rounding."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from model.cfnet import CFNet
from model.config import CFNetConfig
from model.fast import FusedConv, optimize_for_inference


def _bn(c: int, dims: int, seed: int) -> nn.Module:
    g = torch.Generator().manual_seed(seed)
    bn = nn.BatchNorm3d(c) if dims == 3 else nn.BatchNorm2d(c)
    with torch.no_grad():
        bn.weight.copy_(1 + 0.1 * torch.randn(c, generator=g))
        bn.bias.copy_(0.1 * torch.randn(c, generator=g))
        bn.running_mean.copy_(0.1 * torch.randn(c, generator=g))
        bn.running_var.copy_(torch.rand(c, generator=g) + 0.5)
    return bn.eval()


@pytest.mark.parametrize(
    ("conv", "shape"),
    [
        (nn.Conv2d(8, 16, 3, 2, 1, bias=False), (2, 8, 12, 20)),
        (nn.Conv3d(8, 16, 3, 1, 1, bias=False), (1, 8, 6, 8, 10)),
        (nn.Conv3d(8, 16, 1, 1, 0, bias=False), (1, 8, 4, 8, 8)),
        (nn.ConvTranspose3d(16, 8, 3, padding=1, output_padding=1, stride=2, bias=False), (1, 16, 3, 4, 5)),
    ],
)
def test_fused_conv_equals_conv_then_bn(conv: nn.Module, shape: tuple[int, ...]) -> None:
    torch.manual_seed(0)
    dims = len(shape) - 2
    out_c = conv.out_channels  # type: ignore[union-attr]
    bn = _bn(out_c, dims, 1)
    x = torch.randn(shape)
    with torch.no_grad():
        ref = bn(conv(x))
        got = FusedConv(conv, bn)(x)  # type: ignore[arg-type]
    assert got.shape == ref.shape
    assert torch.allclose(got, ref, atol=1e-5, rtol=1e-5)


def test_optimized_network_agrees_with_reference(shared_dir: Path) -> None:
    sys.path.insert(0, str(shared_dir))
    from check_fixture import fill_model

    net = CFNet()
    fill_model(net)
    net.eval()
    fast = optimize_for_inference(net)
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in fast.modules())
    fx = np.load(shared_dir / "public_fixture.npz")
    left, right = torch.from_numpy(fx["p96x160__left"]), torch.from_numpy(fx["p96x160__right"])
    with torch.inference_mode():
        ref, got = net.infer(left, right), fast.infer(left, right)
    assert (ref.disparity_s4 - got.disparity_s4).abs().max() < 1e-2  # continuous stage: rounding only
    for name in ("disparity", "disparity_s3", "uncertainty"):
        d = (getattr(ref, name) - getattr(got, name)).abs()
        assert d.mean() <= 0.05, (name, d.mean())
        assert (d > 1).float().mean() <= 0.01, (name, (d > 1).float().mean())
    # The original keeps the reference layout (for checkpoints) and was not modified.
    assert any(isinstance(m, nn.BatchNorm3d) for m in net.modules())


def test_optimized_relu_variant_runs() -> None:
    torch.manual_seed(0)
    net = CFNet(CFNetConfig(max_disparity=64, activation="relu")).eval()
    fast = optimize_for_inference(net)
    x = torch.randn(1, 3, 64, 128)
    with torch.inference_mode():
        a, b = net.infer(x, x.flip(-1)), fast.infer(x, x.flip(-1))
    assert torch.isfinite(b.disparity).all()
    assert (a.disparity_s4 - b.disparity_s4).abs().max() < 1e-2


def test_optimized_network_passes_the_authors_fixture(shared_dir: Path) -> None:
    """All convs through oneDNN reproduce the authors' outputs without a single plane flip here.

    Measured on the 2-core AVX2 VM with 2 threads (the fixture's): final output within 1.4e-4 px,
    1/4 stage 1.1e-3, 1/8 stage 3.2e-3 of the fixture (the remainder is this CPU's 2D-conv rounding in
    the features); with 1 thread 0.27 % of the final pixels move by more than 0.05 px.
    """
    sys.path.insert(0, str(shared_dir))
    from check_fixture import check_against_fixture, fill_model

    net = CFNet()
    fill_model(net)
    fast = optimize_for_inference(net.eval())

    def infer(_: CFNet, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = fast.infer(left, right)
        return out.disparity, out.disparity_s3, out.disparity_s4

    report = check_against_fixture(net, infer, str(shared_dir / "public_fixture.npz"), fill=False)
    assert report["passed"], report["failures"]
    for stats in report["cases"].values():
        assert stats["out0_disp_s2_final"]["frac_gt_0.05"] <= 0.005, stats
        assert stats["out2_disp_s4"]["max_abs"] <= 1e-2, stats
