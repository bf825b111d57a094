"""The inference API: uint8 in, float32 maps out, padding, batching, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from model.cfnet import CFNet
from model.checkpoint import save_checkpoint
from model.config import CFNetConfig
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
    for a in (out.disparity, out.uncertainty, out.disparity_s3, out.uncertainty_s3, out.disparity_s4,
              out.uncertainty_s4):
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
        PredictorConfig(allow_random_weights=True, precision="bf16")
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


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu_and_autocast_runs() -> None:
    left, right = _pair(96, 192)
    cpu = Predictor(CFG).predict(left, right)
    gpu = Predictor(PredictorConfig(max_disparity=64, allow_random_weights=True, device="cuda")).predict(left, right)
    assert np.abs(cpu.disparity_s4 - gpu.disparity_s4).max() < 1e-2
    for prec in ("bf16", "fp16"):
        out = Predictor(
            PredictorConfig(max_disparity=64, allow_random_weights=True, device="cuda", precision=prec)  # type: ignore[arg-type]
        ).predict(left, right)
        assert out.disparity.dtype == np.float32 and np.isfinite(out.disparity).all()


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
