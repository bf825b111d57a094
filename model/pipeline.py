"""What every predictor does around its network: check the pairs, batch, pad, run, crop, assemble.

:class:`PairPipeline` is the base of :class:`model.predictor.Predictor` (torch) and
:class:`model.backends.ExportedPredictor` (ONNX Runtime, OpenVINO). The only part they write
themselves is :meth:`PairPipeline.run_network`: a padded, normalised float32 batch in, the six maps
of the network out. Everything else is here, once:

* the input check (:func:`as_batch`: uint8 H×W, H×W×3, B×H×W or B×H×W×3, each side at least the
  network's minimum) and the batch rule (pairs of one padded shape);
* the normalisation, (x/255 − mean)/std per channel in float32, in the operations and order of
  :func:`model.preprocess.to_normalized_tensor`, so the bits agree with the torch one;
* the padding: each image is written into the crop region (:func:`cfnet_geometry.crop`) of a
  zero batch of its padded shape, so it is padded at the top and on the right exactly as
  ``model.preprocess.pad_top_right`` pads, alone, and the same ``crop`` takes its maps back out;
* :meth:`PairPipeline.submit` with its :class:`PendingPredictions` (a CPU batch is run at
  submission; a CUDA predictor overrides :meth:`PairPipeline._submit_pairs`).

It imports numpy and :mod:`cfnet_geometry` only, never torch: the worker of the ``onnxruntime``
and ``openvino`` backends never loads it.
"""

from __future__ import annotations

import abc
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from cfnet_geometry import Padding, crop, padded_size
from model.maps import StereoMaps

__all__ = [
    "DeviceInfo",
    "InputError",
    "InputSpec",
    "MemoryStats",
    "PairPipeline",
    "PendingPredictions",
    "as_batch",
    "normalize",
]

#: A validated pair: left and right uint8 b×H×W×C (C = 1 or 3) of equal shape.
Pair = tuple[np.ndarray, np.ndarray]


class InputError(ValueError):
    """Images the predictor cannot take (dtype, shape, size)."""


@dataclass(frozen=True)
class InputSpec:
    """What a network takes: sides padded to multiples of ``multiple`` px, each at least
    ``min_side`` px before padding, RGB normalised as (x/255 − mean)/std per channel."""

    multiple: int
    min_side: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]


@dataclass(frozen=True)
class DeviceInfo:
    """The GPU a predictor runs on: its name, NVML-style ``uuid`` ("GPU-…"), ``pci_bus_id``
    ("dddd:bb:dd.0") where the runtime reports them, and its memory, bytes."""

    name: str
    total_memory_bytes: int
    uuid: str | None = None
    pci_bus_id: str | None = None


@dataclass(frozen=True)
class MemoryStats:
    """A GPU allocator's bytes: held for tensors now, their peak since the process started, reserved."""

    allocated_bytes: int
    peak_allocated_bytes: int
    reserved_bytes: int


def as_batch(x: object, name: str, min_side: int, error: type[InputError] = InputError) -> np.ndarray:
    """Validate uint8 H×W, H×W×3, B×H×W or B×H×W×3 and return B×H×W×C (C = 1 or 3); raises ``error``."""
    if not isinstance(x, np.ndarray):
        raise error(f"{name} must be a numpy array, got {type(x).__name__}")
    if x.dtype != np.uint8:
        raise error(f"{name} must be uint8, got {x.dtype}")
    if x.ndim == 3 and x.shape[-1] == 4:
        raise error(f"{name} has 4 channels (RGBA?), shape {x.shape}: send H×W×3 RGB or H×W gray")
    if x.ndim == 2:
        x = x[None, :, :, None]
    elif x.ndim == 3:
        x = x[None] if x.shape[-1] == 3 else x[..., None]
    elif x.ndim != 4 or x.shape[-1] not in (1, 3):
        raise error(f"{name} must be H×W, H×W×3, B×H×W or B×H×W×3, got shape {x.shape}")
    h, w = x.shape[1], x.shape[2]
    if h < min_side or w < min_side:
        raise error(f"{name} is {h}×{w}; each side must be at least {min_side} px")
    return x


def normalize(
    images: np.ndarray, mean: Sequence[float], std: Sequence[float], out: np.ndarray | None = None
) -> np.ndarray:
    """B×H×W×C uint8 (C = 1 or 3; gray is replicated to RGB) → B×3×H×W float32, (x/255 − mean)/std.

    Written into ``out`` (a B×3×H×W float32 array or view) when given, else into a new array.
    The operations and their order are model.preprocess.to_normalized_tensor's, so the bits agree.
    """
    if images.shape[-1] == 1:
        images = np.broadcast_to(images, (*images.shape[:-1], 3))
    if out is None:
        out = np.empty((images.shape[0], 3, images.shape[1], images.shape[2]), np.float32)
    out[...] = images.transpose(0, 3, 1, 2)  # B×3×H×W, exact in float32
    out /= np.float32(255.0)
    out -= np.asarray(mean, dtype=np.float32).reshape(1, 3, 1, 1)
    out /= np.asarray(std, dtype=np.float32).reshape(1, 3, 1, 1)
    return out


def padded_batch(images: Sequence[np.ndarray], spec: InputSpec) -> tuple[np.ndarray, list[Padding]]:
    """b_i×H_i×W_i×C uint8 arrays of one padded shape → the normalised, zero-padded ΣB×3×H×W float32
    batch and each image's :class:`~cfnet_geometry.Padding` (top, right), in batch order."""
    h, w = (padded_size(int(n), spec.multiple) for n in images[0].shape[1:3])
    batch = np.zeros((sum(int(x.shape[0]) for x in images), 3, h, w), np.float32)
    pads: list[Padding] = []
    i = 0
    for x in images:
        n = int(x.shape[0])
        pad = Padding(top=h - int(x.shape[1]), right=w - int(x.shape[2]))
        normalize(x, spec.mean, spec.std, out=crop(batch[i : i + n], pad))
        pads.extend([pad] * n)
        i += n
    return batch, pads


class PendingPredictions(Protocol):
    """A batch started by :meth:`PairPipeline.submit`."""

    #: host seconds the submission took; the forward's own seconds once :meth:`result` returned
    prep_s: float
    forward_s: float | None

    def ready(self) -> bool:
        """True when :meth:`result` would not wait."""
        ...

    def result(self) -> list[StereoMaps[np.ndarray]]:
        """Wait for the batch (once): the maps of each image, (H, W) float32, px."""
        ...


class DonePredictions:
    """A batch that ran at submission: its results ready."""

    def __init__(self, predictions: list[StereoMaps[np.ndarray]], seconds: float) -> None:
        self._predictions: list[StereoMaps[np.ndarray]] | None = predictions
        self.prep_s = 0.0
        self.forward_s: float | None = seconds

    def ready(self) -> bool:
        return True

    def result(self) -> list[StereoMaps[np.ndarray]]:
        if self._predictions is None:
            raise RuntimeError("the result of this batch was already taken")
        out, self._predictions = self._predictions, None
        return out


class PairPipeline(abc.ABC):
    """uint8 image pairs in, float32 maps of the input's size out, around :meth:`run_network`.

    A subclass sets :attr:`input_spec` (and the identity attributes below) in its ``__init__`` and
    implements :meth:`run_network`. Errors in the images raise :attr:`input_error` (a subclass of
    :class:`InputError`). Thread-safety: call from one thread at a time.
    """

    #: what the network takes (multiple, minimum side, normalisation)
    input_spec: InputSpec
    #: the error raised for images the network cannot take
    input_error: type[InputError] = InputError
    weights_id: str
    random_weights: bool
    device: str
    max_disparity: int
    activation: str
    #: the precision that runs, and why it differs from the one asked for (None when it does not)
    precision: str
    precision_note: str | None = None
    #: adapted weights' lineage (the weights file's ``cfnet.lineage``, model.adapt's), None for others
    lineage: Mapping[str, Any] | None = None

    @abc.abstractmethod
    def run_network(self, left: np.ndarray, right: np.ndarray) -> StereoMaps[np.ndarray]:
        """Normalised, padded B×3×H×W float32 batches → the network's six B×H×W float32 maps, px."""

    # -- the predictor interface

    def padded_shape(self, h: int, w: int) -> tuple[int, int]:
        """The network's input size for an h×w image (each side up to a multiple of the network's)."""
        return padded_size(h, self.input_spec.multiple), padded_size(w, self.input_spec.multiple)

    def predict(self, left: np.ndarray, right: np.ndarray) -> StereoMaps[np.ndarray]:
        """One pair (H×W×3 / H×W uint8) or a batch of equal size (B×H×W×3 / B×H×W) → the six maps,
        (H, W) or (B, H, W) float32, px.

        Raises :attr:`input_error` for a wrong dtype or shape, unequal sizes or a side under the minimum.
        """
        single = isinstance(left, np.ndarray) and (left.ndim == 2 or (left.ndim == 3 and left.shape[-1] == 3))
        lb, rb = self._as_batch(left, "left"), self._as_batch(right, "right")
        if lb.shape[:3] != rb.shape[:3]:
            raise self.input_error(f"left {lb.shape[1:3]} and right {rb.shape[1:3]} differ in size or batch")
        (maps,) = self._run_pairs([(lb, rb)])
        return maps[0] if single else maps

    def predict_batch(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> list[StereoMaps[np.ndarray]]:
        """Pairs of one padded shape run as one batch → the maps of each image ((H, W) each).

        Pairs may differ in size as long as :meth:`padded_shape` agrees: each is padded on its own
        (top and right, exactly as when it runs alone) and cropped back with its own padding.
        Raises :attr:`input_error` when the padded shapes differ or a pair is invalid.
        """
        return self.submit(lefts, rights).result()

    def submit(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> PendingPredictions:
        """:meth:`predict_batch` in two steps: start the batch now, take its results later.

        Here the batch runs at submission and the result is ready at once; a CUDA predictor
        returns before its forward ran (see :meth:`model.predictor.Predictor._submit_pairs`).
        Raises :attr:`input_error` like :meth:`predict_batch`, at submission.
        """
        return self._submit_pairs(self._batch_arrays(lefts, rights))

    def device_info(self) -> DeviceInfo | None:
        """The GPU this predictor runs on; None on a CPU."""
        return None

    def memory_stats(self) -> MemoryStats | None:
        """The GPU allocator's bytes; None on a CPU."""
        return None

    # -- the pipeline

    def _as_batch(self, x: object, name: str) -> np.ndarray:
        return as_batch(x, name, self.input_spec.min_side, self.input_error)

    def _batch_arrays(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> list[Pair]:
        """Validate a batch: (left, right) B×H×W×C uint8 arrays of one padded shape, or :attr:`input_error`."""
        if len(lefts) != len(rights) or not lefts:
            raise self.input_error(f"need as many left as right images (>0), got {len(lefts)} and {len(rights)}")
        lb = [self._as_batch(x, "left") for x in lefts]
        rb = [self._as_batch(x, "right") for x in rights]
        for i, (a, b) in enumerate(zip(lb, rb, strict=True)):
            if a.shape[:3] != b.shape[:3]:
                raise self.input_error(f"pair {i}: left {a.shape[1:3]} and right {b.shape[1:3]} differ in size")
        padded = {self.padded_shape(int(x.shape[1]), int(x.shape[2])) for x in lb}
        if len(padded) != 1:
            raise self.input_error(f"a batch needs one padded shape, got {sorted(padded)}")
        return list(zip(lb, rb, strict=True))

    def _submit_pairs(self, pairs: Sequence[Pair]) -> PendingPredictions:
        """Run a validated batch now (a CUDA predictor starts it on its streams instead)."""
        t0 = time.perf_counter()
        return DonePredictions(self._predict_pairs(pairs), time.perf_counter() - t0)

    def _predict_pairs(self, pairs: Sequence[Pair]) -> list[StereoMaps[np.ndarray]]:
        """A validated batch through the plain pipeline → the maps of each image, (H, W) each."""
        per_pair = zip(self._run_pairs(pairs), pairs, strict=True)
        return [maps[i] for maps, (left, _) in per_pair for i in range(len(left))]

    def _run_pairs(self, pairs: Sequence[Pair]) -> list[StereoMaps[np.ndarray]]:
        """Validated pairs → each pair's maps, b_i×H_i×W_i (views of the network's output).

        Gray and RGB may mix: each image is normalised to three channels and padded alone.
        """
        left, pads = padded_batch([a for a, _ in pairs], self.input_spec)
        right, _ = padded_batch([b for _, b in pairs], self.input_spec)
        maps = self.run_network(left, right).fields()
        out: list[StereoMaps[np.ndarray]] = []
        i = 0
        for a, _ in pairs:
            n, pad = int(a.shape[0]), pads[i]
            out.append(StereoMaps(*(crop(m[i : i + n], pad) for m in maps)))
            i += n
        return out
