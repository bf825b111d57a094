"""Inference-only rewrites keep the reference's numbers up to float rounding."""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from model.cfnet import CFNet
from model.config import CFNetConfig
from model.fast import FusedConv, optimize_for_inference
from tests.model.fakes import fixture_failures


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
    """All convs through oneDNN reach what every CPU reaches on the fixture (FIXTURE_EVERY_CPU).

    Measured on the 2-core AMD EPYC (AVX2) with 2 threads (the fixture's): final output within
    1.4e-4 px, 1/4 stage 1.1e-3, 1/8 stage 3.2e-3 of the fixture, the tolerant tier (the remainder
    is this CPU's 2D-conv rounding in the features); with 1 thread 0.27 % of the final pixels move
    by more than 0.05 px. The tier is logged, not asserted: on this fixture it depends on the CPU.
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
    failures = fixture_failures(report, "the fast path (fp32)")
    assert not failures, failures


# ----------------------------------------------------------------------------- bf16 on CPUs

needs_native_bf16 = pytest.mark.skipif(
    not __import__("model.precision", fromlist=["x"]).cpu_bf16_native(),
    reason="this CPU has no AMX / AVX-512-BF16 (the bf16 fast path would be emulated)",
)
needs_bf16_kernels = pytest.mark.skipif(
    not __import__("model.precision", fromlist=["x"]).cpu_bf16_kernels(),
    reason="oneDNN has no bf16 convolution on this CPU (AVX2 only, or ONEDNN_MAX_CPU_ISA below AVX-512): "
    "the fast path's bf16 forward cannot run; its layout and the start-up refusal are tested instead",
)


def test_bf16_fast_path_layout_and_precision_policy() -> None:
    """What optimize_for_inference builds for bf16, on every CPU (no forward pass)."""
    torch.manual_seed(0)
    net = CFNet(CFNetConfig(max_disparity=64, activation="relu")).eval()
    fast = optimize_for_inference(net, torch.bfloat16)
    convs = [m for m in fast.modules() if isinstance(m, FusedConv)]
    heads_last = {id(h[len(h) - 1]) for n, h in fast.named_children() if "classif" in n}
    # every conv computes in bf16 except the score convs at the end of the output heads
    assert len(heads_last) == 9
    for m in convs:
        assert m.weight.dtype == (torch.float32 if id(m) in heads_last else torch.bfloat16)
    assert sum(m.post_op == "relu" for m in convs) > 50  # ReLU runs as a oneDNN post-op
    # no ReLU is left right after a conv in a Sequential (those left follow residual additions)
    from model.fast import _last_conv

    for m in fast.modules():
        if isinstance(m, nn.Sequential):
            kids = list(m.children())
            assert not any(isinstance(b, nn.ReLU) and _last_conv(a) is not None for a, b in itertools.pairwise(kids))
    with pytest.raises(ValueError, match="float32 or bfloat16"):
        optimize_for_inference(net, torch.float16)


@needs_bf16_kernels
def test_bf16_fast_path_returns_fp32_maps() -> None:
    torch.manual_seed(0)
    fast = optimize_for_inference(CFNet(CFNetConfig(max_disparity=64, activation="relu")).eval(), torch.bfloat16)
    x = torch.randn(1, 3, 64, 128)
    with torch.inference_mode():
        out = fast.infer(x, x.roll(-3, -1))
    # the maps that leave the network are fp32 (soft-argmin, variance and upsampling ran in fp32)
    assert all(t.dtype == torch.float32 for t in (out.disparity, out.uncertainty, out.disparity_s4))
    assert all(bool(torch.isfinite(t).all()) for t in (out.disparity, out.uncertainty))


def test_bf16_tiers_follow_onednn_cap(monkeypatch: pytest.MonkeyPatch) -> None:
    """ONEDNN_MAX_CPU_ISA=AVX2 (what an AMX machine runs to take the AVX2 kernels) means no bf16
    at all: not native, no kernels; a forced bf16 is refused at start-up with the reason, and
    fp32 runs when it is only asked for. Holds on every CPU."""
    from model.precision import cpu_bf16_kernels, cpu_bf16_native
    from model.predictor import resolve_precision

    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    assert not cpu_bf16_native() and not cpu_bf16_kernels()
    with pytest.raises(ValueError, match="no bf16 convolution on this CPU"):
        resolve_precision("bf16", "cpu", force=True)
    precision, note = resolve_precision("bf16", "cpu")
    assert precision == "fp32" and note is not None and "fp32 runs" in note
    assert resolve_precision("auto", "cpu")[0] == "fp32"
    # native implies kernels, whatever the CPU
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA")
    assert cpu_bf16_kernels() or not cpu_bf16_native()


def test_channels_last_cascade_volume_equals_the_reference() -> None:
    from model import cost_volume as cv
    from model.fast import cascade_volume_channels_last

    g = torch.Generator().manual_seed(3)
    B, H, W = 2, 16, 40
    lg, rg = (torch.randn(B, 80, H, W, generator=g).contiguous(memory_format=torch.channels_last) for _ in range(2))
    lc, rc = torch.randn(B, 6, H, W, generator=g), torch.randn(B, 6, H, W, generator=g)
    # integer planes reaching past both image borders, so the zero-row masking is exercised
    samples = torch.randint(-3, 50, (B, 12, H, W), generator=g).float().sort(1).values
    ref = cv.build_cascade_volume(lg, rg, lc, rc, samples, 20)
    got = cascade_volume_channels_last(lg, rg, lc, rc, samples, 20)
    assert got.shape == ref.shape and got.is_contiguous(memory_format=torch.channels_last_3d)
    assert torch.allclose(got, ref, atol=1e-6, rtol=0)
    assert (ref[:, 20 + 6 : 20 + 12] == 0).float().mean() > 0.05  # some warps fell outside
    half = cascade_volume_channels_last(lg, rg, lc, rc, samples, 20, out_dtype=torch.bfloat16)
    assert half.dtype == torch.bfloat16 and torch.allclose(half.float(), ref, atol=0.02, rtol=0.01)


@needs_native_bf16
def test_bf16_fast_path_keeps_the_real_pair_within_the_stated_accuracy() -> None:
    """Shipped weights on the motorcycle pair at half size: bf16 EPE within 0.05 px of fp32."""
    from model.checkpoint import load_checkpoint, load_into
    from model.data.datasets import MotorcycleDataset
    from model.metrics import error_counts
    from model.preprocess import crop_top_right, pad_top_right, to_normalized_tensor

    ck = load_checkpoint("weights/cfnet_synthetic.fp16.pt")
    meta = ck.extra["cfnet"]
    net = CFNet(CFNetConfig(int(meta["trained_max_disparity"]), meta["activation"])).eval()
    load_into(net, ck.state_dict)
    s = MotorcycleDataset(scale=0.5)[0]
    lp, pad = pad_top_right(to_normalized_tensor(s.left[None]))
    rp, _ = pad_top_right(to_normalized_tensor(s.right[None]))
    maps = {}
    for dtype in (torch.float32, torch.bfloat16):
        with torch.inference_mode():
            out = optimize_for_inference(net, dtype).infer(lp, rp)
        maps[dtype] = crop_top_right(out.disparity, pad)[0].numpy()
    assert s.disparity is not None
    valid = s.disparity > 0
    epe = {k: error_counts(v, s.disparity, valid).metrics()["epe"] for k, v in maps.items()}
    delta = np.abs(maps[torch.bfloat16] - maps[torch.float32])
    assert abs(epe[torch.bfloat16] - epe[torch.float32]) < 0.05, epe
    assert float(delta.mean()) < 0.5 and float((delta > 1).mean()) < 0.1, (delta.mean(), (delta > 1).mean())


def test_bf16_falls_back_to_fp32_without_native_support(monkeypatch: pytest.MonkeyPatch) -> None:
    from model.predictor import Predictor, PredictorConfig, resolve_precision

    assert resolve_precision("fp32", "cpu") == ("fp32", None)
    # oneDNN capped below bf16 (its own variable): the detection follows it
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    precision, note = resolve_precision("bf16", "cpu")
    assert precision == "fp32" and note is not None and "slower than fp32" in note
    assert resolve_precision("auto", "cpu")[0] == "fp32"
    # forced: oneDNN capped just below native bf16 still has emulated bf16 kernels where the CPU
    # has AVX-512 (or AVX-NE-CONVERT), and none on an AVX2-only CPU, where it is refused up front
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX512_CORE_VNNI")
    monkeypatch.setattr("model.precision._cpu_flags", lambda: set())  # no AVX-NE-CONVERT: AVX-512 decides
    if torch.cpu._is_avx512_supported():
        forced, why = resolve_precision("bf16", "cpu", force=True)
        assert forced == "bf16" and why is not None and "emulated" in why
    else:
        with pytest.raises(ValueError, match="no bf16 convolution on this CPU"):
            resolve_precision("bf16", "cpu", force=True)
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    p = Predictor(PredictorConfig(max_disparity=64, precision="bf16", allow_random_weights=True, num_threads=1))
    assert p.precision == "fp32" and p.precision_note
    assert all(m.weight.dtype == torch.float32 for m in p.model.modules() if isinstance(m, FusedConv))
    with pytest.raises(ValueError, match="fp16 needs a CUDA device"):
        PredictorConfig(precision="fp16", allow_random_weights=True)


@needs_native_bf16
def test_predictor_runs_bf16_where_native() -> None:
    from model.predictor import Predictor, PredictorConfig

    for asked in ("bf16", "auto"):
        p = Predictor(PredictorConfig(max_disparity=64, precision=asked, allow_random_weights=True, num_threads=1))
        assert p.precision == "bf16" and p.precision_note is None
        # no process-wide float state is touched (flushing denormals would change every other
        # fp32 computation of the process, e.g. a reference predictor's in a test)
        assert float(torch.tensor([1e-39]) * 1.0) != 0.0
        rng = np.random.default_rng(0)
        left = rng.integers(0, 256, (70, 100, 3), dtype=np.uint8)
        out = p.predict(left, np.roll(left, -2, axis=1))
        assert out.disparity.shape == (70, 100) and out.disparity.dtype == np.float32
        assert np.isfinite(out.uncertainty).all()
