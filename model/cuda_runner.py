"""Batches of one padded shape through CFNet with staged copies, side streams and CUDA graphs.

:class:`BatchRunner` is what :class:`model.predictor.Predictor` runs batches through on a CUDA
device (``predict_batch`` and ``submit``). Per *key*, a batch size and a padded shape
``(B, H, W)``, it keeps

* staging **slots** (one per batch in flight: one, or two when the caller overlaps batches),
  each with the batch's uint8 images 2×B×H×W×3 and its six output maps 6×B×H×W float32 in pinned
  (page-locked) host memory, their device copies and the normalised device input 2×B×3×H×W,
  allocated on the key's first batch and reused for every later one;
* with ``graphs=True``, one **CUDA graph** of ``CFNet.infer`` captured on the key's first batch
  (after two eager warm-up passes on the compute stream), reading a static input and writing a
  static output, then replayed. If the capture fails, the key runs eagerly from then on and the
  log says why. At most :data:`MAX_GRAPHS` graphs are kept (least recently used dropped).

The images travel as bytes (a quarter of the float32 input) and are normalised on the device by
a lookup table of 3×256 float32 values computed once on the CPU by
:func:`model.preprocess.to_normalized_tensor` itself, so the device holds exactly the values the
CPU path would compute (the function is elementwise per channel and byte value); the padding is
then zeroed, as ``pad_top_right`` pads.

Three CUDA streams of the runner's own carry a batch: *upload* (pinned bytes → device,
non-blocking, then the table lookup and the zero padding), *compute* (waits on the upload; the
eager forward, or copy into the graph's static input + replay + copy out of its static output)
and *download* (waits on the compute; device maps → pinned host maps, non-blocking).
:meth:`BatchRunner.submit` only writes the bytes into pinned memory and enqueues this; it returns a
:class:`PendingBatch` whose :meth:`~PendingBatch.result` waits for the download and crops each pair
back to its own size. So when a caller submits batch k+1 before it takes the result of batch k,
batch k+1's host copy, upload and normalisation run while batch k computes, and batch k's download
and cropping run while batch k+1 computes (service/workers/process.py does this when the engine
hands it two batches, ``batches_per_worker`` ≥ 2). With one batch at a time nothing crosses
batches: the copies then add to the forward (per 384×1248 pair 2.9 MB up and 11.5 MB down).

Numerics: the eager path runs exactly the operations of ``Predictor._forward`` on the same input
values, so its outputs are bit-for-bit those of the plain path. A CUDA graph replays the kernels
its capture recorded on the same input values, so in fp32 it also gives the eager bits (cuDNN's
heuristic algorithm choice is fixed per shape unless ``torch.backends.cudnn.benchmark`` is on,
which the predictor leaves off). The ``gpu``-marked tests in tests/model/test_predictor.py check
both. Capture is legal because ``CFNet.infer`` has no host synchronisation: the cascade's
hypothesis planes are data-dependent *values* in tensors of fixed shapes, and the path has no
``.item()``, ``nonzero`` or data-dependent Python branch (tests/model/test_cuda_runner.py checks
the operator stream on the CPU; a ``gpu`` test runs it under ``torch.cuda.set_sync_debug_mode``).

On a CPU (``device="cpu"``) the same bookkeeping runs synchronously without streams, pinned memory
or graphs: the tests use that to check the keying, slot reuse, normalisation and cropping without
a GPU. The predictor itself keeps its plain CPU path.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from model.cfnet import CFNet
from model.maps import StereoMaps
from model.preprocess import Padding, crop_top_right, padded_size, to_normalized_tensor

logger = logging.getLogger(__name__)

__all__ = ["MAX_GRAPHS", "BatchRunner", "PendingBatch", "RunnerStats", "normalization_table"]

#: Most CUDA graphs kept at once. Each holds its own activation memory (about the eager peak of its
#: key), and a service sees a handful of keys: its cameras' padded sizes times batch sizes 1..max.
MAX_GRAPHS = 16
#: Eager passes on the compute stream before a capture: the first initialises cuDNN/cuBLAS handles
#: and workspaces, the second runs with everything cached, as the capture will.
WARMUP_PASSES = 2
#: Output maps per pair, in StereoMaps' field order.
N_MAPS = 6

Key = tuple[int, int, int]  # (batch, padded height, padded width)


def _fields(o: StereoMaps[torch.Tensor]) -> tuple[torch.Tensor, ...]:
    return (o.disparity, o.uncertainty, o.disparity_s3, o.uncertainty_s3, o.disparity_s4, o.uncertainty_s4)


def normalization_table() -> torch.Tensor:
    """3×256 float32: ``to_normalized_tensor``'s value of byte v in channel c, computed by it."""
    values = np.repeat(np.arange(256, dtype=np.uint8)[None, :, None], 3, axis=2)  # a 1×256 RGB image
    return to_normalized_tensor(values)[0, :, 0, :].contiguous()  # 3×256


@dataclass
class RunnerStats:
    """What the runner did so far (tests and benchmarks read it)."""

    batches: int = 0
    graph_replays: int = 0
    eager_batches: int = 0
    captures: int = 0
    capture_s: float = 0.0
    capture_failures: dict[Key, str] = field(default_factory=dict)
    slots_allocated: int = 0


class _Slot:
    """Staging buffers of one batch in flight for one key."""

    def __init__(self, key: Key, device: torch.device) -> None:
        b, h, w = key
        cuda = device.type == "cuda"
        self.host_u8 = torch.empty((2, b, h, w, 3), dtype=torch.uint8, pin_memory=cuda)
        self.host_out = torch.empty((N_MAPS, b, h, w), dtype=torch.float32, pin_memory=cuda)
        self.host_u8_np = self.host_u8.numpy()  # shares memory: the images are written through it
        # On a CPU the "device" copies are the host buffers themselves: nothing to copy.
        self.dev_u8 = torch.empty_like(self.host_u8, device=device) if cuda else self.host_u8
        self.dev_out = torch.empty_like(self.host_out, device=device) if cuda else self.host_out
        self.dev_in = torch.empty((2, b, 3, h, w), dtype=torch.float32, device=device)
        self.busy = False
        if cuda:
            self.compute_start = torch.cuda.Event(enable_timing=True)
            self.computed = torch.cuda.Event(enable_timing=True)
            self.uploaded = torch.cuda.Event()
            self.downloaded = torch.cuda.Event()


@dataclass
class _Graph:
    """A captured forward of one key: static input 2×B×3×H×W, static output 6×B×H×W."""

    graph: torch.cuda.CUDAGraph
    static_in: torch.Tensor
    static_out: torch.Tensor


class PendingBatch:
    """A submitted batch. :meth:`result` waits for it (once) and returns one result per image."""

    def __init__(
        self,
        runner: BatchRunner,
        slot: _Slot,
        pads: list[Padding],
        make: Callable[..., Any],
        prep_s: float,
        cpu_forward_s: float | None,
    ) -> None:
        self._runner = runner
        self._slot = slot
        self._pads = pads
        self._make = make
        self._done = False
        #: host seconds spent copying the images into pinned memory and enqueueing the work
        self.prep_s = prep_s
        #: seconds of the forward itself, set by :meth:`result`: on CUDA the compute stream's time
        #: from the batch's start to its end (not the time it waited behind another batch)
        self.forward_s: float | None = cpu_forward_s

    def ready(self) -> bool:
        """True when :meth:`result` would not wait (the download finished)."""
        if self._done or self._runner.device.type != "cuda":
            return True
        return bool(self._slot.downloaded.query())

    def result(self) -> list[Any]:
        """Wait for the batch; ``make(*six (H, W) float32 arrays)`` per image, cropped to its size."""
        if self._done:
            raise RuntimeError("the result of this batch was already taken")
        slot = self._slot
        try:
            if self._runner.device.type == "cuda":
                slot.downloaded.synchronize()
                self.forward_s = slot.compute_start.elapsed_time(slot.computed) / 1000.0
            out = slot.host_out
            # copies, not views: the pinned buffer is reused by the key's next batch
            return [
                self._make(*(np.array(crop_top_right(out[m, i], pad).numpy(), dtype=np.float32) for m in range(N_MAPS)))
                for i, pad in enumerate(self._pads)
            ]
        finally:
            self._done = True
            slot.busy = False


class BatchRunner:
    """Runs batches of uint8 image pairs of one padded shape through ``model`` on one device.

    ``model`` is the network that runs (eval mode, on ``device``); ``autocast`` the dtype of a
    ``torch.autocast`` around the forward, or None. ``graphs`` asks for CUDA graphs (CUDA only; on
    a CPU it is ignored with a log line). Call from one thread at a time.
    """

    def __init__(
        self,
        model: CFNet,
        device: str | torch.device,
        autocast: torch.dtype | None = None,
        graphs: bool = False,
        max_graphs: int = MAX_GRAPHS,
    ) -> None:
        self.model = model
        self.device = torch.device(device)
        cuda = self.device.type == "cuda"
        if cuda and self.device.index is None:
            self.device = torch.device("cuda", torch.cuda.current_device())
        self.autocast = autocast
        if graphs and not cuda:
            logger.info("CUDA graphs asked for on %s: they exist on CUDA devices only, running eagerly", self.device)
        self.graphs = graphs and cuda
        self.max_graphs = max_graphs
        self.stats = RunnerStats()
        self._slots: dict[Key, list[_Slot]] = {}
        self._graphs: OrderedDict[Key, _Graph] = OrderedDict()
        self._eager_keys: set[Key] = set()  # keys whose capture failed
        # flat 768-entry table, and the offset of each channel's 256 entries (for a B×H×W×3 index)
        self._table = normalization_table().view(-1).to(self.device)
        self._channel_offset = torch.tensor([0, 256, 512], dtype=torch.int32, device=self.device)
        if cuda:
            with torch.cuda.device(self.device):
                self.upload_stream = torch.cuda.Stream(self.device)
                self.compute_stream = torch.cuda.Stream(self.device)
                self.download_stream = torch.cuda.Stream(self.device)

    # ------------------------------------------------------------------ introspection

    def keys(self) -> list[Key]:
        """Keys with staging buffers, in the order they were first seen."""
        return list(self._slots)

    def slots(self, key: Key) -> int:
        """Staging slots held for ``key`` (as many as its batches ever in flight at once)."""
        return len(self._slots.get(key, []))

    def graph_keys(self) -> list[Key]:
        """Keys with a captured graph, least recently used first."""
        return list(self._graphs)

    # ------------------------------------------------------------------ running

    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        if self.autocast is None:
            return contextlib.nullcontext()
        # no weight-cast cache: a graph must not capture casts whose memory autocast frees at exit
        return torch.autocast(self.device.type, dtype=self.autocast, cache_enabled=False)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        """2×B×3×H×W → the six float32 maps stacked, 6×B×H×W (on the current stream)."""
        with self._autocast():
            out = self.model.infer(x[0], x[1])
        return torch.stack([t.float() for t in _fields(out)])

    def _normalize(self, slot: _Slot, pads: Sequence[Padding]) -> None:
        """dev_u8 2×B×H×W×3 bytes → dev_in 2×B×3×H×W normalised, zero in each image's padding."""
        index = slot.dev_u8.to(torch.int32) + self._channel_offset  # 2×B×H×W×3 into the flat table
        slot.dev_in.copy_(self._table[index].permute(0, 1, 4, 2, 3))
        w = slot.dev_in.shape[-1]
        for i, pad in enumerate(pads):
            if pad.top:
                slot.dev_in[:, i, :, : pad.top, :].zero_()
            if pad.right:
                slot.dev_in[:, i, :, :, w - pad.right :].zero_()

    def _slot(self, key: Key) -> _Slot:
        for slot in self._slots.setdefault(key, []):
            if not slot.busy:
                slot.busy = True
                return slot
        slot = _Slot(key, self.device)
        slot.busy = True
        self._slots[key].append(slot)
        self.stats.slots_allocated += 1
        return slot

    def submit(self, pairs: Sequence[tuple[np.ndarray, np.ndarray]], make: Callable[..., Any]) -> PendingBatch:
        """Enqueue one batch; on CUDA it returns before the forward runs.

        ``pairs``: (left, right) uint8 arrays b_i×H_i×W_i×C (C = 1 or 3, left and right of a pair
        equal in shape), all of one padded shape (each side up to a multiple of 32); each image is
        padded at the top and right on its own, as ``pad_top_right`` pads. ``make`` builds one
        image's result from its six cropped (H_i, W_i) float32 maps. Raises ValueError when the
        padded shapes differ.
        """
        t0 = time.perf_counter()
        for left, right in pairs:
            if left.ndim != 4 or left.shape[-1] not in (1, 3) or left.shape != right.shape or left.dtype != np.uint8:
                raise ValueError(f"expected equal uint8 b×H×W×C pairs (C = 1 or 3), got {left.shape} {left.dtype} "
                                 f"and {right.shape} {right.dtype}")  # fmt: skip
        shapes = {(padded_size(int(a.shape[1])), padded_size(int(a.shape[2]))) for a, _ in pairs}
        if len(shapes) != 1:
            raise ValueError(f"a batch needs one padded shape, got {sorted(shapes)}")
        (h, w), b = shapes.pop(), sum(int(a.shape[0]) for a, _ in pairs)
        key: Key = (b, h, w)
        pads: list[Padding] = []
        with torch.inference_mode(), self._device():
            slot = self._slot(key)
            try:
                i = 0
                for left, right in pairs:
                    n, ih, iw = (int(v) for v in left.shape[:3])
                    pad = Padding(top=h - ih, right=w - iw)
                    slot.host_u8_np[0, i : i + n, pad.top :, :iw] = left  # gray (C = 1) broadcasts to RGB
                    slot.host_u8_np[1, i : i + n, pad.top :, :iw] = right
                    pads.extend([pad] * n)
                    i += n
                cpu_forward_s = None
                if self.device.type == "cuda":
                    self._enqueue(key, slot, pads)
                else:
                    self._normalize(slot, pads)
                    t1 = time.perf_counter()
                    slot.dev_out.copy_(self._forward(slot.dev_in))
                    cpu_forward_s = time.perf_counter() - t1
                    self.stats.eager_batches += 1
            except BaseException:
                slot.busy = False
                raise
        self.stats.batches += 1
        return PendingBatch(self, slot, pads, make, time.perf_counter() - t0, cpu_forward_s)

    def _device(self) -> contextlib.AbstractContextManager[Any]:
        return torch.cuda.device(self.device) if self.device.type == "cuda" else contextlib.nullcontext()

    def _enqueue(self, key: Key, slot: _Slot, pads: Sequence[Padding]) -> None:
        up, comp, down = self.upload_stream, self.compute_stream, self.download_stream
        with torch.cuda.stream(up):
            slot.dev_u8.copy_(slot.host_u8, non_blocking=True)
            self._normalize(slot, pads)
            slot.uploaded.record(up)
        graph = self._graph_for(key, slot) if self.graphs and key not in self._eager_keys else None
        with torch.cuda.stream(comp):
            comp.wait_event(slot.uploaded)
            slot.compute_start.record(comp)
            if graph is not None:
                graph.static_in.copy_(slot.dev_in)
                graph.graph.replay()
                slot.dev_out.copy_(graph.static_out)
                self.stats.graph_replays += 1
            else:
                slot.dev_out.copy_(self._forward(slot.dev_in))
                self.stats.eager_batches += 1
            slot.computed.record(comp)
        with torch.cuda.stream(down):
            down.wait_event(slot.computed)
            slot.host_out.copy_(slot.dev_out, non_blocking=True)
            slot.downloaded.record(down)

    def _graph_for(self, key: Key, slot: _Slot) -> _Graph | None:
        """The key's graph, captured now if it has none (None when the capture fails)."""
        graph = self._graphs.get(key)
        if graph is not None:
            self._graphs.move_to_end(key)
            return graph
        t0 = time.perf_counter()
        try:
            graph = self._capture(slot)
        except Exception as exc:  # whatever broke the capture: log it and run this key eagerly
            reason = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
            self.stats.capture_failures[key] = reason
            self._eager_keys.add(key)
            logger.warning("CUDA graph capture failed for batch %d at %d×%d; it runs eagerly: %s", *key, reason)
            with contextlib.suppress(Exception):
                torch.cuda.synchronize(self.device)
            return None
        while len(self._graphs) >= self.max_graphs:
            old, _ = self._graphs.popitem(last=False)
            torch.cuda.synchronize(self.device)  # nothing may still replay what is freed
            logger.info("dropped the CUDA graph of batch %d at %d×%d (at most %d kept)", *old, self.max_graphs)
        self._graphs[key] = graph
        self.stats.captures += 1
        self.stats.capture_s += time.perf_counter() - t0
        logger.info("captured a CUDA graph for batch %d at %d×%d in %.2f s", *key, time.perf_counter() - t0)
        return graph

    def _capture(self, slot: _Slot) -> _Graph:
        """Warm up on ``slot``'s input, then capture the forward on the compute stream."""
        comp = self.compute_stream
        static_in = torch.empty_like(slot.dev_in)
        with torch.cuda.stream(comp):
            comp.wait_event(slot.uploaded)
            static_in.copy_(slot.dev_in)
            for _ in range(WARMUP_PASSES):
                self._forward(static_in)
        comp.synchronize()
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph, stream=comp):
            static_out = self._forward(static_in)
        return _Graph(graph, static_in, static_out)

    def release(self) -> None:
        """Drop every buffer and graph (after the device finished with them)."""
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self._graphs.clear()
        self._slots.clear()
        self._eager_keys.clear()
