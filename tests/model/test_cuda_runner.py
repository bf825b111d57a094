"""The CUDA batch runner's device-independent part, on the CPU: byte normalisation, padding, staging
buffers kept per padded shape and batch size, cropping, and the host-sync-free forward that makes
CUDA graph capture legal. The CUDA side (streams, pinned memory, graphs) is tested in
tests/model/test_predictor.py under the ``gpu`` marker."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from model.cuda_runner import BatchRunner, normalization_table
from model.predictor import InputError, Prediction, Predictor, PredictorConfig
from model.preprocess import to_normalized_tensor

CFG = PredictorConfig(max_disparity=64, allow_random_weights=True, seed=0)
MAPS = ("disparity", "uncertainty", "disparity_s3", "uncertainty_s3", "disparity_s4", "uncertainty_s4")


@pytest.fixture(scope="module")
def predictor() -> Predictor:
    return Predictor(CFG)


def _img(shape: tuple[int, ...], seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def _same(a: Prediction, b: Prediction) -> bool:
    return all(np.array_equal(getattr(a, m), getattr(b, m)) for m in MAPS)


def test_normalization_table_gives_to_normalized_tensor_bits() -> None:
    table = normalization_table()
    assert table.shape == (3, 256) and table.dtype == torch.float32
    offset = torch.tensor([0, 256, 512])
    for shape in [(2, 37, 101, 3), (1, 64, 64, 3)]:
        x = _img(shape, 1)
        got = table.view(-1)[torch.from_numpy(x).long() + offset].permute(0, 3, 1, 2)
        assert torch.equal(got, to_normalized_tensor(x))
    # the table is not a constant: each channel has its own mean and std
    assert not torch.equal(table[0], table[1]) and float(table[0, 0]) == pytest.approx(-0.485 / 0.229)


def test_runner_gives_the_plain_paths_bits_for_mixed_sizes_gray_and_sub_batches(predictor: Predictor) -> None:
    # 70×130 RGB, a 90×150 gray pair and a stacked pair of 96×160, all padded to 96×160
    lefts = [_img((70, 130, 3), 2), _img((90, 150), 3), _img((2, 96, 160, 3), 4)]
    rights = [_img((70, 130, 3), 5), _img((90, 150), 6), _img((2, 96, 160, 3), 7)]
    plain = predictor.predict_batch(lefts, rights)
    runner = BatchRunner(predictor.model, "cpu")
    got = runner.submit(predictor._batch_arrays(lefts, rights), Prediction).result()
    assert [g.disparity.shape for g in got] == [(70, 130), (90, 150), (96, 160), (96, 160)]
    assert len(got) == len(plain) == 4 and all(_same(a, b) for a, b in zip(got, plain, strict=True))
    assert runner.keys() == [(4, 96, 160)]


def test_buffers_are_kept_per_padded_shape_and_batch_size(predictor: Predictor) -> None:
    runner = BatchRunner(predictor.model, "cpu")
    big = ([_img((96, 160, 3), 8)], [_img((96, 160, 3), 9)])
    small = ([_img((70, 130, 3), 10)], [_img((70, 130, 3), 11)])
    first = runner.submit(predictor._batch_arrays(*big), Prediction)
    buffer = runner._slots[(1, 96, 160)][0].host_u8.data_ptr()
    first.result()
    # same key: the same staging slot, whose padding area still holds the big image's bytes; the
    # padding must come out as zeros all the same (the plain path pads with zeros)
    again = runner.submit(predictor._batch_arrays(*small), Prediction).result()[0]
    assert runner._slots[(1, 96, 160)][0].host_u8.data_ptr() == buffer and runner.slots((1, 96, 160)) == 1
    assert _same(again, predictor.predict_batch(*small)[0])
    # two batches of one key in flight hold two slots; a new batch size is a new key
    a = runner.submit(predictor._batch_arrays(*big), Prediction)
    b = runner.submit(predictor._batch_arrays(*small), Prediction)
    assert runner.slots((1, 96, 160)) == 2 and a.ready() and b.ready()
    assert _same(b.result()[0], again) and a.result()[0].disparity.shape == (96, 160)
    runner.submit(predictor._batch_arrays(big[0] * 2, big[1] * 2), Prediction).result()
    assert runner.keys() == [(1, 96, 160), (2, 96, 160)] and runner.stats.slots_allocated == 3
    assert runner.stats.batches == 5 and runner.stats.eager_batches == 5 and runner.stats.graph_replays == 0
    with pytest.raises(RuntimeError, match="already taken"):
        a.result()


def test_runner_refuses_two_padded_shapes(predictor: Predictor) -> None:
    runner = BatchRunner(predictor.model, "cpu")
    pairs = [(_img((1, 64, 64, 3), 0), _img((1, 64, 64, 3), 1)), (_img((1, 96, 64, 3), 0), _img((1, 96, 64, 3), 1))]
    with pytest.raises(ValueError, match="one padded shape"):
        runner.submit(pairs, Prediction)
    assert runner.stats.batches == 0


def test_cuda_graphs_are_refused_on_a_cpu_with_a_log_line(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO):
        p = Predictor(PredictorConfig(max_disparity=64, allow_random_weights=True, seed=0, cuda_graphs=True))
    assert p.runner is None and "cuda_graphs has no effect on cpu" in caplog.text
    assert not BatchRunner(p.model, "cpu", graphs=True).graphs
    assert p.memory_stats() is None and p.device_info() == {}


def test_submit_on_a_cpu_runs_at_once_and_equals_predict_batch(predictor: Predictor) -> None:
    left, right = _img((64, 128, 3), 12), _img((64, 128, 3), 13)
    pending = predictor.submit([left], [right])
    assert pending.ready() and pending.forward_s is not None and pending.forward_s > 0
    assert _same(pending.result()[0], predictor.predict_batch([left], [right])[0])
    with pytest.raises(RuntimeError, match="already taken"):
        pending.result()
    with pytest.raises(InputError, match="padded shape"):
        predictor.submit([left, _img((100, 128, 3), 0)], [right, _img((100, 128, 3), 1)])


class _OpLog(TorchDispatchMode):
    """Records every ATen op, boolean-mask indexing (a hidden ``nonzero``) and conversions that
    name a device (a copy to the host would wait for the GPU)."""

    def __init__(self) -> None:
        super().__init__()
        self.ops: list[str] = []
        self.bool_indexing = 0
        self.device_moves = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
        kwargs = kwargs or {}
        name = str(func.overloadpacket.__name__)
        self.ops.append(name)
        if name in ("index", "index_put", "index_put_"):
            indices = args[1] if len(args) > 1 else []
            self.bool_indexing += sum(1 for t in indices if t is not None and t.dtype == torch.bool)
        if name in ("to", "_to_copy", "copy_"):
            named = [*args[1:], *kwargs.values()]
            self.device_moves += sum(1 for v in named if isinstance(v, torch.device | str) and v != "contiguous")
        return func(*args, **kwargs)


# Ops that wait for the device to read a value back (``.item()``, ``bool(tensor)``, a shape that
# depends on values): any of them in the forward makes CUDA graph capture illegal.
_HOST_SYNC_OPS = {"_local_scalar_dense", "item", "is_nonzero", "nonzero", "nonzero_static", "masked_select",
                  "unique", "_unique", "_unique2", "unique_dim", "unique_consecutive", "repeat_interleave",
                  "equal", "allclose", "argwhere"}  # fmt: skip


@pytest.mark.parametrize(("activation", "dtype"), [("mish", torch.float32), ("relu", torch.bfloat16)])
def test_the_forward_has_no_host_synchronisation(
    activation: str, dtype: torch.dtype, monkeypatch: pytest.MonkeyPatch
) -> None:
    from model import fast
    from model.cfnet import CFNet
    from model.config import CFNetConfig
    from model.fast import optimize_for_inference

    torch.manual_seed(0)
    net = optimize_for_inference(CFNet(CFNetConfig(64, activation)).eval(), dtype)  # type: ignore[arg-type]
    x = to_normalized_tensor(_img((2, 64, 128, 3), 14))
    log = _OpLog()
    # no direct oneDNN calls: the convolutions take the F.conv path that CUDA takes
    monkeypatch.setattr(fast, "_onednn_available", lambda: False)
    with torch.inference_mode(), log:
        out = net.infer(x[:1], x[1:])
    assert out.disparity.shape == (1, 64, 128) and bool(torch.isfinite(out.disparity).all())
    assert {"conv2d", "conv3d", "conv_transpose3d", "index_select"} <= set(log.ops), sorted(set(log.ops))
    assert "_convolution_pointwise" not in log.ops  # (what the CPU fast path calls otherwise)
    assert _HOST_SYNC_OPS.isdisjoint(log.ops), sorted(_HOST_SYNC_OPS & set(log.ops))
    assert log.bool_indexing == 0 and log.device_moves == 0
