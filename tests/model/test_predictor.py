"""The inference API: uint8 in, float32 maps out, padding, batching, errors."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from model.cfnet import CFNet
from model.checkpoint import save_checkpoint
from model.config import CFNetConfig
from model.maps import StereoMaps
from model.predictor import InputError, Predictor, PredictorConfig
from model.preprocess import pad_top_right, to_normalized_tensor

CFG = PredictorConfig(max_disparity=64, allow_random_weights=True, seed=0)


@pytest.fixture(scope="module")
def predictor() -> Predictor:
    return Predictor(CFG)


def _pair(h: int, w: int, shift: int = 5, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    right = rng.integers(0, 256, (h, w + shift, 3), dtype=np.uint8)
    return np.ascontiguousarray(right[:, shift:]), np.ascontiguousarray(right[:, :w])


def test_outputs_shape_dtype_and_crop(predictor: Predictor) -> None:
    left, right = _pair(70, 130)
    out = predictor.predict(left, right)
    for a in (
        out.disparity,
        out.uncertainty,
        out.disparity_s3,
        out.uncertainty_s3,
        out.disparity_s4,
        out.uncertainty_s4,
    ):
        assert a.shape == (70, 130) and a.dtype == np.float32 and np.isfinite(a).all()
    assert (out.uncertainty >= 0).all()
    # Same as padding by hand and cropping the network's output (bottom-left block of the padded map).
    lt, pad = pad_top_right(to_normalized_tensor(left))
    rt, _ = pad_top_right(to_normalized_tensor(right))
    with torch.inference_mode():
        full = predictor.model.infer(lt, rt)
    assert pad.top == 26 and pad.right == 30
    assert np.array_equal(full.disparity[0, 26:, :130].numpy(), out.disparity)
    assert np.array_equal(full.uncertainty[0, 26:, :130].numpy(), out.uncertainty)


def test_aligned_input_gets_no_padding(predictor: Predictor) -> None:
    left, right = _pair(64, 128)
    out = predictor.predict(left, right)
    with torch.inference_mode():
        full = predictor.model.infer(to_normalized_tensor(left), to_normalized_tensor(right))
    assert np.array_equal(full.disparity[0].numpy(), out.disparity)


def test_single_pair_is_bit_reproducible(predictor: Predictor) -> None:
    left, right = _pair(64, 160, seed=4)
    a, b = predictor.predict(left, right), predictor.predict(left, right)
    assert np.array_equal(a.disparity, b.disparity) and np.array_equal(a.uncertainty, b.uncertainty)
    fresh = Predictor(CFG).predict(left, right)  # same seed → same random weights → same bits
    assert np.array_equal(a.disparity, fresh.disparity)


def test_batch_equals_one_by_one_within_measured_rounding(predictor: Predictor) -> None:
    pairs = [_pair(96, 160, shift=s, seed=s) for s in (3, 6, 9, 12)]
    batch = predictor.predict_batch([p[0] for p in pairs], [p[1] for p in pairs])
    diffs = np.stack([np.abs(b.disparity - predictor.predict(*p).disparity) for b, p in zip(batch, pairs, strict=True)])
    assert diffs.mean() <= 0.05, diffs.mean()
    assert (diffs > 1.0).mean() <= 0.01, (diffs > 1.0).mean()
    stacked = predictor.predict(np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs]))
    assert stacked.disparity.shape == (4, 96, 160)
    assert np.array_equal(stacked.disparity[2], batch[2].disparity)


def test_gray_input_matches_replicated_rgb(predictor: Predictor) -> None:
    left, right = _pair(64, 128, seed=2)
    gl, gr = left[..., 0], right[..., 0]
    a = predictor.predict(gl, gr)
    b = predictor.predict(np.repeat(gl[..., None], 3, -1), np.repeat(gr[..., None], 3, -1))
    assert np.array_equal(a.disparity, b.disparity)


@pytest.mark.parametrize(
    ("left", "right", "match"),
    [
        (np.zeros((64, 63, 3), np.uint8), np.zeros((64, 63, 3), np.uint8), "at least 64"),
        (np.zeros((64, 64, 3), np.float32), np.zeros((64, 64, 3), np.float32), "uint8"),
        (np.zeros((64, 64, 3), np.uint8), np.zeros((64, 96, 3), np.uint8), "differ"),
        (np.zeros((64, 64, 4), np.uint8), np.zeros((64, 64, 4), np.uint8), "RGBA"),
        (np.zeros((1, 1, 64, 64, 3), np.uint8), np.zeros((1, 1, 64, 64, 3), np.uint8), "H×W"),
    ],
)
def test_bad_inputs_raise_input_error(predictor: Predictor, left: np.ndarray, right: np.ndarray, match: str) -> None:
    with pytest.raises(InputError, match=match):
        predictor.predict(left, right)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="random"):
        PredictorConfig()
    with pytest.raises(ValueError, match="CUDA"):
        PredictorConfig(allow_random_weights=True, precision="fp16")  # bf16 runs on CPUs too (the fast path)
    with pytest.raises(ValueError, match="multiple of 32"):
        PredictorConfig(allow_random_weights=True, max_disparity=100)


def test_checkpoint_gives_weights_id(tmp_path: Path) -> None:
    torch.manual_seed(7)
    net = CFNet(CFNetConfig(max_disparity=64))
    wid = save_checkpoint(tmp_path / "w.ckpt", net)
    # optimize=False runs the reference op sequence, so it must give the network's own bits.
    p = Predictor(PredictorConfig(max_disparity=64, checkpoint=str(tmp_path / "w.ckpt"), optimize=False))
    assert p.weights_id == wid and not p.random_weights
    left, right = _pair(64, 128)
    with torch.inference_mode():
        ref = net.eval().infer(to_normalized_tensor(left), to_normalized_tensor(right))
    assert np.array_equal(p.predict(left, right).disparity, ref.disparity[0].numpy())


# ----------------------------------------------------------------------------- CUDA (``-m gpu``)
#
# Skipped without a GPU. bench/gpu_check.sh runs them on a lent one (CFNET_TEST_DEVICE picks the
# device, cuda by default). The CPU side of the runner is tested in tests/model/test_cuda_runner.py.

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
GPU_DEVICE = os.environ.get("CFNET_TEST_DEVICE", "cuda") if torch.cuda.is_available() else "cuda"
MAPS = ("disparity", "uncertainty", "disparity_s3", "uncertainty_s3", "disparity_s4", "uncertainty_s4")


def _gpu(precision: str = "fp32", **kw: Any) -> Predictor:
    cfg = PredictorConfig(max_disparity=64, allow_random_weights=True, seed=0, device=GPU_DEVICE, **kw)
    return Predictor(dataclasses.replace(cfg, precision=precision))  # type: ignore[arg-type]


def _bits_equal(a: StereoMaps, b: StereoMaps) -> bool:
    return all(np.array_equal(getattr(a, m), getattr(b, m)) for m in MAPS)


def _batches() -> list[tuple[list[np.ndarray], list[np.ndarray]]]:
    """Three batches over two padded shapes: mixed sizes (96×160), gray, a batch of one (64×128)."""
    a, b, c = _pair(70, 130, seed=1), _pair(90, 150, shift=7, seed=2), _pair(96, 160, seed=3)
    gray = _pair(64, 128, seed=4)
    return [([a[0], b[0], c[0]], [a[1], b[1], c[1]]), ([gray[0][..., 0]], [gray[1][..., 0]]), ([b[0]], [b[1]])]


@pytest.mark.gpu
@needs_cuda
def test_cuda_matches_cpu_and_reduced_precisions_run() -> None:
    left, right = _pair(96, 192)
    cpu = Predictor(CFG).predict(left, right)
    gpu = _gpu().predict(left, right)
    assert np.abs(cpu.disparity_s4 - gpu.disparity_s4).max() < 1e-2
    for prec in ("bf16", "fp16"):
        p = _gpu(prec)
        assert p.precision == prec and p.runner is not None
        out = p.predict(left, right)
        assert out.disparity.dtype == np.float32 and np.isfinite(out.disparity).all()
        # bf16: the fast path's mixed precision (no autocast); fp16: autocast
        assert p.runner.autocast == (None if prec == "bf16" else torch.float16)


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("precision", ["fp32", "bf16", "fp16"])
def test_cuda_runner_gives_the_plain_paths_bits(precision: str) -> None:
    """predict_batch on CUDA (uint8 staging, table normalisation, streams) against the plain path
    (normalise and pad on the CPU, ``.to(device)``, one forward, ``.cpu()``) on the same batches."""
    p = _gpu(precision)
    assert p.runner is not None and not p.runner.graphs
    for lefts, rights in _batches():
        staged = p.predict_batch(lefts, rights)
        plain = p._predict_pairs(p._batch_arrays(lefts, rights))
        assert len(staged) == len(plain) and all(_bits_equal(s, q) for s, q in zip(staged, plain, strict=True))
    assert p.runner.keys() == [(3, 96, 160), (1, 64, 128), (1, 96, 160)]


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("precision", ["fp32", "bf16", "fp16"])
def test_cuda_graphs_replay_the_eager_bits(precision: str) -> None:
    eager, graphed = _gpu(precision), _gpu(precision, cuda_graphs=True)
    assert graphed.runner is not None and graphed.runner.graphs
    for _ in range(2):  # the second round replays graphs captured in the first
        for lefts, rights in _batches():
            want = eager.predict_batch(lefts, rights)
            got = graphed.predict_batch(lefts, rights)
            assert all(_bits_equal(g, w) for g, w in zip(got, want, strict=True))
    stats = graphed.runner.stats
    assert stats.capture_failures == {}, stats.capture_failures
    assert stats.captures == 3 and stats.graph_replays == 6 and stats.eager_batches == 0
    assert set(graphed.runner.graph_keys()) == {(3, 96, 160), (1, 64, 128), (1, 96, 160)}


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("graphs", [False, True])
def test_overlapped_submissions_give_the_sequential_results(graphs: bool) -> None:
    """Batch k+1 submitted before batch k's results are taken (what the worker does with two
    batches in hand): each gets its own staging slot and its own results, in order."""
    p = _gpu(cuda_graphs=graphs)
    batches = _batches()
    want = [p.predict_batch(*b) for b in batches]
    pending = [p.submit(*b) for b in (*batches, batches[0])]
    assert p.runner is not None and p.runner.slots((3, 96, 160)) == 2  # two in flight at once
    got = [q.result() for q in pending]
    for g, w in zip(got, [*want, want[0]], strict=True):
        assert all(_bits_equal(a, b) for a, b in zip(g, w, strict=True))
    assert all(q.forward_s is not None and q.forward_s > 0 for q in pending)


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cuda_forward_has_no_host_synchronisation(precision: str) -> None:
    p = _gpu(precision)
    left, right = _pair(96, 160, seed=5)
    lt = to_normalized_tensor(left).to(p.device)
    rt = to_normalized_tensor(right).to(p.device)
    with torch.inference_mode():
        p.model.infer(lt, rt)  # first call: cuDNN/cuBLAS handles and workspaces
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        with torch.inference_mode():
            out = p.model.infer(lt, rt)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert bool(torch.isfinite(out.disparity).all())


@pytest.mark.gpu
@needs_cuda
def test_cuda_memory_stats_device_info_and_ieee_fp32() -> None:
    p = _gpu()
    p.predict_batch(*_batches()[0])
    stats = p.memory_stats()
    assert stats is not None and stats.peak_allocated_bytes >= stats.allocated_bytes > 0
    assert stats.reserved_bytes >= stats.allocated_bytes
    info = p.device_info()
    assert info is not None and str(info.uuid).startswith(("GPU-", "MIG-")) and info.total_memory_bytes > 2**30
    assert not torch.backends.cudnn.allow_tf32 and not torch.backends.cuda.matmul.allow_tf32


def test_batch_of_one_padded_shape_with_different_sizes(predictor: Predictor) -> None:
    a, b = _pair(70, 130, seed=1), _pair(90, 150, shift=7, seed=2)  # both pad to 96×160
    batch = predictor.predict_batch([a[0], b[0]], [a[1], b[1]])
    assert batch[0].disparity.shape == (70, 130) and batch[1].disparity.shape == (90, 150)
    for got, pair in zip(batch, (a, b), strict=True):
        alone = predictor.predict(*pair).disparity
        d = np.abs(got.disparity - alone)
        assert d.mean() <= 0.05 and (d > 1).mean() <= 0.01
    with pytest.raises(InputError, match="padded shape"):
        predictor.predict_batch([a[0], _pair(100, 130)[0]], [a[1], _pair(100, 130)[1]])


def test_checkpoint_metadata_sets_max_disparity_and_activation(tmp_path: Path) -> None:
    net = CFNet(CFNetConfig(max_disparity=64, activation="relu"))
    meta = {"trained_max_disparity": 64, "activation": "relu"}
    save_checkpoint(tmp_path / "w.pt", net, extra={"cfnet": meta}, dtype=torch.float16)
    p = Predictor(PredictorConfig(max_disparity=None, activation=None, checkpoint=str(tmp_path / "w.pt")))
    assert (p.max_disparity, p.activation, p.model.config.activation) == (64, "relu", "relu")
    explicit = Predictor(PredictorConfig(max_disparity=128, activation=None, checkpoint=str(tmp_path / "w.pt")))
    assert explicit.max_disparity == 128  # an explicit setting wins over the metadata
    plain = tmp_path / "plain.pt"
    torch.save(net.state_dict(), plain)  # no metadata (like the authors' files): the reference defaults
    assert Predictor(PredictorConfig(max_disparity=None, activation=None, checkpoint=str(plain))).max_disparity == 256
