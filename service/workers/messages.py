"""The messages of the pipe between the front-end and a worker process (typed, small, picklable).

Images and maps never travel here: they are in shared memory (:mod:`service.workers.shm`), and a
:class:`RunBatch` carries only the slot's name and the :class:`~service.workers.shm.BatchLayout`.

* worker -> front-end: :class:`Loaded` (with the :class:`LoadedModel`), :class:`Ready`,
  :class:`Fatal`, then per batch :class:`BatchDone` or :class:`BatchFailed`;
* front-end -> worker: :class:`RunBatch`, :class:`Stop`.

A CUDA worker reports its GPU (:class:`GpuDevice`, so the front-end finds it in NVML) when loaded
and its allocator's bytes (:class:`GpuMemory`) when ready and with every batch; a CPU worker
reports neither. A worker on adapted weights reports their :class:`WeightsLineage` when loaded.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, Protocol

from service.workers.shm import BatchLayout


class DeviceReport(Protocol):
    """What a predictor's ``device_info()`` reports of its GPU (``model.pipeline.DeviceInfo``)."""

    @property
    def name(self) -> str: ...

    @property
    def total_memory_bytes(self) -> int: ...

    @property
    def uuid(self) -> str | None: ...

    @property
    def pci_bus_id(self) -> str | None: ...


class MemoryReport(Protocol):
    """What a predictor's ``memory_stats()`` reports of its GPU allocator, bytes (``model.pipeline.MemoryStats``)."""

    @property
    def allocated_bytes(self) -> int: ...

    @property
    def peak_allocated_bytes(self) -> int: ...

    @property
    def reserved_bytes(self) -> int: ...


@dataclass(frozen=True)
class GpuDevice:
    """A CUDA device's identity: name, NVML-style uuid, PCI bus id, memory (bytes)."""

    name: str
    total_memory_bytes: int
    uuid: str | None = None
    pci_bus_id: str | None = None

    @classmethod
    def from_report(cls, report: DeviceReport | None) -> GpuDevice | None:
        """The predictor's ``device_info()`` as the pipe carries it; None for None (a CPU)."""
        if report is None:
            return None
        return cls(report.name, report.total_memory_bytes, report.uuid, report.pci_bus_id)

    def identity(self) -> dict[str, str]:
        """What NVML looks a device up by (``uuid`` and/or ``pci_bus_id``), for the GPU gauges."""
        return {k: v for k, v in (("uuid", self.uuid), ("pci_bus_id", self.pci_bus_id)) if v}


@dataclass(frozen=True)
class GpuMemory:
    """The worker's CUDA allocator, bytes."""

    allocated_bytes: int
    peak_allocated_bytes: int
    reserved_bytes: int

    @classmethod
    def from_report(cls, report: MemoryReport | None) -> GpuMemory | None:
        """The predictor's ``memory_stats()`` as the pipe carries it; None for None (a CPU)."""
        if report is None:
            return None
        return cls(report.allocated_bytes, report.peak_allocated_bytes, report.reserved_bytes)


@dataclass(frozen=True)
class HeldoutScore:
    """Adapted weights' label-free score on the held-out recordings (lower is better).

    photometric: mean SSIM + L1 reconstruction error of the left view from the right; lr_inconsistent:
    % of pixels whose left- and right-view disparities disagree by more than 1 px; sgbm_disagree: % of
    StereoSGBM's confident pixels missed by more than 2 px, of ``sgbm_pixels``; ``pairs`` scored.
    """

    photometric: float
    lr_inconsistent: float
    sgbm_disagree: float
    sgbm_pixels: int
    pairs: int

    @classmethod
    def from_report(cls, report: Mapping[str, Any]) -> HeldoutScore:
        return cls(
            photometric=float(report["photometric"]),
            lr_inconsistent=float(report["lr_inconsistent"]),
            sgbm_disagree=float(report["sgbm_disagree"]),
            sgbm_pixels=int(report["sgbm_pixels"]),
            pairs=int(report["pairs"]),
        )


@dataclass(frozen=True)
class AdaptationLoss:
    """One loss an adaptation ran with: its weight and its unweighted mean over the first and the
    last logged window of steps."""

    name: str
    weight: float
    first: float
    last: float


@dataclass(frozen=True)
class WeightsLineage:
    """How adapted weights were made (``python -m model.adapt``), as their file records it.

    The weights file's ``cfnet.lineage`` entry, read by the worker from its predictor's checkpoint
    metadata (``model.checkpoint.WeightsLineage`` writes it): the parent weights, the recordings'
    sha256 and what they were, the pairs adapted on and held out, the steps, the losses, the
    held-out scores of the parent and of these weights, and the whole recipe (``settings``, the
    keys of ``configs/adapt/*.yaml``).
    """

    parent_weights_id: str
    recordings_sha256: str
    recordings: str
    pairs: int
    heldout_pairs: int
    steps: int
    losses: tuple[AdaptationLoss, ...]
    heldout_before: HeldoutScore
    heldout_after: HeldoutScore
    settings: dict[str, Any]

    @classmethod
    def from_report(cls, report: Mapping[str, Any] | None) -> WeightsLineage | None:
        """The ``lineage`` mapping of a weights file's metadata; None when there is none."""
        if not report:
            return None
        return cls(
            parent_weights_id=str(report["parent_weights_id"]),
            recordings_sha256=str(report["recordings_sha256"]),
            recordings=str(report["recordings"]),
            pairs=int(report["pairs"]),
            heldout_pairs=int(report["heldout_pairs"]),
            steps=int(report["steps"]),
            losses=tuple(
                AdaptationLoss(str(name), float(v["weight"]), float(v["first"]), float(v["last"]))
                for name, v in report["losses"].items()
            ),
            heldout_before=HeldoutScore.from_report(report["heldout_before"]),
            heldout_after=HeldoutScore.from_report(report["heldout_after"]),
            settings=dict(report["settings"]),
        )


@dataclass(frozen=True)
class LoadedModel:
    """What a worker reports once it has built its predictor: the model it runs, and where."""

    weights_id: str
    random_weights: bool
    device: str
    max_disparity: int | None
    activation: str | None
    #: the precision that runs (a CPU without native bf16 falls back to fp32) and why
    precision: str
    precision_note: str | None
    backend: str
    pid: int
    threads: int
    load_s: float
    gpu: GpuDevice | None = None
    #: for adapted weights, how they were made; None for any other weights
    lineage: WeightsLineage | None = None


# ----------------------------------------------------------------------------- worker -> front-end


@dataclass(frozen=True)
class Loaded:
    """The predictor is built (the warm-up pass comes next)."""

    model: LoadedModel


@dataclass(frozen=True)
class Ready:
    """The warm-up pass ran: the worker takes batches from now on."""

    warmup_s: float
    gpu_memory: GpuMemory | None = None


@dataclass(frozen=True)
class Fatal:
    """The predictor cannot be built; the worker exits with ``EXIT_FATAL`` and is not restarted."""

    message: str


@dataclass(frozen=True)
class BatchDone:
    """A batch's maps are in its shared-memory slot."""

    batch_id: int
    #: the batch's forward time (its own share when two batches overlapped), s
    predict_s: float
    #: the worker's reads and writes of the slot, s
    worker_io_s: float
    gpu_memory: GpuMemory | None = None


@dataclass(frozen=True)
class BatchFailed:
    """A batch the predictor refused (``input``: a ValueError) or failed on (``runtime``)."""

    batch_id: int
    kind: Literal["input", "runtime"]
    message: str


WorkerMessage = Loaded | Ready | Fatal | BatchDone | BatchFailed


# ----------------------------------------------------------------------------- front-end -> worker


@dataclass(frozen=True)
class RunBatch:
    """Run the pairs laid out in slot ``slot_name``; ``live_slots`` are the slots that still exist
    (the worker unmaps any other it has attached)."""

    batch_id: int
    slot_name: str
    layout: BatchLayout
    live_slots: tuple[str, ...]


@dataclass(frozen=True)
class Stop:
    """Finish the batches in hand, then exit."""


FrontEndMessage = RunBatch | Stop
