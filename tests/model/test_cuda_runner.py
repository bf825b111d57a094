"""The CUDA batch runner's device-independent part, on the CPU: byte normalisation, padding, staging
buffers kept per padded shape and batch size, cropping, and the host-sync-free forward that makes
CUDA graph capture legal. The CUDA side (streams, pinned memory, graphs) is tested in
tests/model/test_predictor.py under the ``gpu`` marker."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from model.cuda_runner import BatchRunner, normalization_table
from model.maps import StereoMaps
from model.predictor import InputError, Predictor, PredictorConfig
from model.preprocess import to_normalized_tensor

CFG = PredictorConfig(max_disparity=64, allow_random_weights=True, seed=0)
MAPS = ("disparity", "uncertainty", "disparity_s3", "uncertainty_s3", "disparity_s4", "uncertainty_s4")


@pytest.fixture(scope="module")
def predictor() -> Predictor:
    return Predictor(CFG)


def _img(shape: tuple[int, ...], seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def _same(a: StereoMaps, b: StereoMaps) -> bool:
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
    got = runner.submit(predictor._batch_arrays(lefts, rights), StereoMaps).result()
    assert [g.disparity.shape for g in got] == [(70, 130), (90, 150), (96, 160), (96, 160)]
    assert len(got) == len(plain) == 4 and all(_same(a, b) for a, b in zip(got, plain, strict=True))
    assert runner.keys() == [(4, 96, 160)]


def test_buffers_are_kept_per_padded_shape_and_batch_size(predictor: Predictor) -> None:
    runner = BatchRunner(predictor.model, "cpu")
    big = ([_img((96, 160, 3), 8)], [_img((96, 160, 3), 9)])
    small = ([_img((70, 130, 3), 10)], [_img((70, 130, 3), 11)])
    first = runner.submit(predictor._batch_arrays(*big), StereoMaps)
    buffer = runner._slots[(1, 96, 160)][0].host_u8.data_ptr()
    first.result()
    # same key: the same staging slot, whose padding area still holds the big image's bytes; the
    # padding must come out as zeros all the same (the plain path pads with zeros)
    again = runner.submit(predictor._batch_arrays(*small), StereoMaps).result()[0]
    assert runner._slots[(1, 96, 160)][0].host_u8.data_ptr() == buffer and runner.slots((1, 96, 160)) == 1
    assert _same(again, predictor.predict_batch(*small)[0])
    # two batches of one key in flight hold two slots; a new batch size is a new key
    a = runner.submit(predictor._batch_arrays(*big), StereoMaps)
    b = runner.submit(predictor._batch_arrays(*small), StereoMaps)
    assert runner.slots((1, 96, 160)) == 2 and a.ready() and b.ready()
    assert _same(b.result()[0], again) and a.result()[0].disparity.shape == (96, 160)
    runner.submit(predictor._batch_arrays(big[0] * 2, big[1] * 2), StereoMaps).result()
    assert runner.keys() == [(1, 96, 160), (2, 96, 160)] and runner.stats.slots_allocated == 3
    assert runner.stats.batches == 5 and runner.stats.eager_batches == 5 and runner.stats.graph_replays == 0
    with pytest.raises(RuntimeError, match="already taken"):
        a.result()


def test_runner_refuses_two_padded_shapes(predictor: Predictor) -> None:
    runner = BatchRunner(predictor.model, "cpu")
    pairs = [(_img((1, 64, 64, 3), 0), _img((1, 64, 64, 3), 1)), (_img((1, 96, 64, 3), 0), _img((1, 96, 64, 3), 1))]
    with pytest.raises(ValueError, match="one padded shape"):
        runner.submit(pairs, StereoMaps)
    assert runner.stats.batches == 0


def test_cuda_graphs_are_refused_on_a_cpu_with_a_log_line(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO):
        p = Predictor(PredictorConfig(max_disparity=64, allow_random_weights=True, seed=0, cuda_graphs=True))
    assert p.runner is None and "cuda_graphs has no effect on cpu" in caplog.text
    assert not BatchRunner(p.model, "cpu", graphs=True).graphs
    assert p.memory_stats() is None and p.device_info() is None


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


# ----------------------------------------------------------------------------- the CUDA branches, with stand-ins
#
# No GPU here: these drive the runner's CUDA code (streams, events, capture, replay, fallback,
# eviction) with stand-ins for torch.cuda's streams, events and graphs, on CPU tensors. A stream
# that is told to wait for an event nobody recorded fails the test, so the order of the three
# streams' work is checked; the numbers are the plain path's. The real thing: the ``gpu`` tests.


class _Event:
    def __init__(self, enable_timing: bool = False) -> None:
        self.recorded = False

    def record(self, stream: object = None) -> None:
        self.recorded = True

    def query(self) -> bool:
        return self.recorded

    def synchronize(self) -> None:
        assert self.recorded, "synchronize on an event that was never recorded"

    def elapsed_time(self, other: _Event) -> float:
        assert self.recorded and other.recorded
        return 2.0  # ms


class _Stream:
    def __init__(self, device: object = None) -> None:
        self.waited: list[_Event] = []

    def wait_event(self, event: _Event) -> None:
        assert event.recorded, "a stream waits for an event that was never recorded"
        self.waited.append(event)

    def synchronize(self) -> None:
        pass


class _Graph:
    def __init__(self) -> None:
        self.replay_fn: Any = None

    def replay(self) -> None:
        self.replay_fn()


@pytest.fixture
def fake_cuda(monkeypatch: pytest.MonkeyPatch, predictor: Predictor) -> Callable[..., BatchRunner]:
    """A factory of runners that take their CUDA branches on CPU tensors."""
    from model import cuda_runner

    monkeypatch.setattr(torch.cuda, "Event", _Event)
    monkeypatch.setattr(torch.cuda, "Stream", _Stream)
    monkeypatch.setattr(torch.cuda, "CUDAGraph", _Graph)
    monkeypatch.setattr(torch.cuda, "graph", lambda graph, stream=None, **kw: contextlib.nullcontext())
    monkeypatch.setattr(torch.cuda, "stream", lambda stream: contextlib.nullcontext())
    monkeypatch.setattr(torch.cuda, "synchronize", lambda *a, **k: None)

    class Slot(cuda_runner._Slot):
        def __init__(self, key: tuple[int, int, int], device: torch.device) -> None:
            super().__init__(key, torch.device("cpu"))
            self.dev_u8, self.dev_out = torch.empty_like(self.host_u8), torch.empty_like(self.host_out)
            self.compute_start, self.computed, self.uploaded, self.downloaded = (_Event() for _ in range(4))

    monkeypatch.setattr(cuda_runner, "_Slot", Slot)
    capture = cuda_runner.BatchRunner._capture

    def recording_capture(self: BatchRunner, slot: Any) -> Any:
        graph = capture(self, slot)  # warm-up passes and the "captured" forward run for real
        graph.graph.replay_fn = lambda: graph.static_out.copy_(self._forward(graph.static_in))
        return graph

    monkeypatch.setattr(cuda_runner.BatchRunner, "_capture", recording_capture)

    def make(graphs: bool, max_graphs: int = 16) -> BatchRunner:
        runner = BatchRunner(predictor.model, "cpu", graphs=False, max_graphs=max_graphs)
        runner.device = SimpleNamespace(type="cuda")  # type: ignore[assignment]
        runner.graphs = graphs
        runner.upload_stream, runner.compute_stream, runner.download_stream = _Stream(), _Stream(), _Stream()
        runner._device = contextlib.nullcontext  # type: ignore[method-assign]
        return runner

    return make


def _batch(h: int, w: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(_img((1, h, w, 3), seed), _img((1, h, w, 3), seed + 1))]


@pytest.mark.parametrize("graphs", [False, True])
def test_cuda_branches_give_the_plain_bits_in_stream_order(
    graphs: bool, fake_cuda: Callable[..., BatchRunner], predictor: Predictor
) -> None:
    runner = fake_cuda(graphs)
    batch = _batch(70, 130, 20)
    want = predictor.predict_batch([batch[0][0][0]], [batch[0][1][0]])[0]
    first = runner.submit(batch, StereoMaps)
    second = runner.submit(batch, StereoMaps)  # in flight together: a second slot
    assert runner.slots((1, 96, 160)) == 2 and first.ready() and second.ready()
    assert _same(first.result()[0], want) and _same(second.result()[0], want)
    assert first.forward_s == pytest.approx(0.002)  # from the compute stream's events
    # compute waited for each upload; download for each compute
    assert len(runner.compute_stream.waited) >= 2 and len(runner.download_stream.waited) == 2  # type: ignore[attr-defined]
    if graphs:
        assert runner.stats.captures == 1 and runner.stats.graph_replays == 2 and runner.stats.eager_batches == 0
        assert runner.graph_keys() == [(1, 96, 160)]
    else:
        assert runner.stats.eager_batches == 2 and runner.graph_keys() == []


def test_a_failed_capture_runs_the_key_eagerly_and_says_why(
    fake_cuda: Callable[..., BatchRunner],
    predictor: Predictor,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    from model import cuda_runner

    def broken(self: BatchRunner, slot: Any) -> Any:
        raise RuntimeError("operation not permitted when stream is capturing\nmore detail")

    runner = fake_cuda(True)
    monkeypatch.setattr(cuda_runner.BatchRunner, "_capture", broken)
    batch = _batch(64, 64, 22)
    with caplog.at_level(logging.WARNING):
        got = [runner.submit(batch, StereoMaps).result()[0] for _ in range(2)]
    want = predictor.predict_batch([batch[0][0][0]], [batch[0][1][0]])[0]
    assert all(_same(g, want) for g in got)
    reason = "RuntimeError: operation not permitted when stream is capturing"  # the first line only
    assert runner.stats.capture_failures == {(1, 64, 64): reason}
    assert runner.stats.eager_batches == 2 and runner.graph_keys() == []  # no second try
    assert caplog.text.count("CUDA graph capture failed for batch 1 at 64×64") == 1


def test_graphs_beyond_the_limit_drop_the_least_recently_used(fake_cuda: Callable[..., BatchRunner]) -> None:
    runner = fake_cuda(True, max_graphs=2)
    for h, w, seed in ((64, 64, 30), (64, 96, 31), (64, 64, 32), (96, 64, 33)):
        runner.submit(_batch(h, w, seed), StereoMaps).result()
    # 64×64 was used again after 64×96, so 64×96 went when 96×64 came
    assert runner.graph_keys() == [(1, 64, 64), (1, 96, 64)] and runner.stats.captures == 3
    assert runner.stats.graph_replays == 4
