"""Stand-ins for the GPU tests: the CUDA predictor's extra surface, and NVML.

Like :class:`tests.service.fakes.predictor.FakePredictor` (disparity = the left image's red channel,
uncertainty = the right image's green channel), plus what ``model.predictor.Predictor`` offers on
CUDA: ``submit`` returns at once and the batch "runs" on a serial device for ``CFNET_FAKE_DELAY_S``
after the previous one; ``device_info`` names a GPU; ``memory_stats`` reports a peak that grows
by 1 MiB a batch. ``CFNET_FAKE_LOG`` gets one line per submission and per result taken
(``submit <markers>`` / ``result <markers>``), so a test can see whether batches overlapped.

:class:`FakeNvml` has the few ``pynvml`` functions service/gpu_metrics.py calls, over one fake GPU.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from types import SimpleNamespace

import numpy as np

from service.metrics import Metrics
from service.workers.messages import GpuDevice, GpuMemory
from service.workers.spec import WorkerSpec
from tests.service.fakes.predictor import FakePrediction, FakePredictor, marker
from tests.service.helpers import parse_metrics

PEAK_BASE = 512 * 2**20
UUID = "GPU-00000000-1111-2222-3333-444444444444"


class _Pending:
    def __init__(self, owner: FakeDevicePredictor, predictions: list[FakePrediction], done_at: float, tag: str):
        self._owner = owner
        self._predictions = predictions
        self._done_at = done_at
        self._tag = tag
        self.prep_s = 0.0
        self.forward_s: float | None = owner.delay

    def ready(self) -> bool:
        return time.monotonic() >= self._done_at

    def result(self) -> list[FakePrediction]:
        time.sleep(max(0.0, self._done_at - time.monotonic()))
        self._owner.note(f"result {self._tag}")
        return self._predictions


class FakeDevicePredictor(FakePredictor):
    def __init__(self, spec: WorkerSpec) -> None:
        super().__init__(spec)
        self._device_free_at = 0.0
        self.batches = 0

    def note(self, line: str) -> None:
        if self.log:
            with open(self.log, "a") as f:
                f.write(line + "\n")

    def submit(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> _Pending:
        predictions = [
            FakePrediction(left[..., 0].astype(np.float32), right[..., 1].astype(np.float32))
            for left, right in zip(lefts, rights, strict=True)
        ]
        tag = " ".join(str(marker(x)) for x in lefts)
        self.note(f"submit {tag}")
        start = max(time.monotonic(), self._device_free_at)  # one device: batches run one after another
        self._device_free_at = start + self.delay
        self.batches += 1
        return _Pending(self, predictions, self._device_free_at, tag)

    def predict_batch(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> list[FakePrediction]:
        return self.submit(lefts, rights).result()

    def device_info(self) -> GpuDevice:
        return GpuDevice(name="Fake GPU", total_memory_bytes=80 * 2**30, uuid=UUID, pci_bus_id="0000:17:00.0")

    def memory_stats(self) -> GpuMemory:
        peak = PEAK_BASE + self.batches * 2**20
        return GpuMemory(allocated_bytes=PEAK_BASE // 2, peak_allocated_bytes=peak, reserved_bytes=peak * 2)


def build_predictor(spec: WorkerSpec) -> FakeDevicePredictor:
    return FakeDevicePredictor(spec)


GPU_NAMES = ("cfnet_gpu_memory_used_bytes", "cfnet_gpu_memory_total_bytes", "cfnet_gpu_utilization_ratio",
             "cfnet_gpu_worker_peak_allocated_bytes")  # fmt: skip
GIB = 2**30


class FakeNvml:
    """The few pynvml functions the collector calls, over a dict of fake GPUs."""

    class NVMLError(Exception):
        pass

    def __init__(self, init_error: Exception | None = None, utilization: bool = True) -> None:
        self.init_error = init_error
        self.utilization = utilization
        self.inits = 0
        self.gpus = {UUID: ("0000:17:00.0", 30 * GIB, 80 * GIB, 37)}

    def nvmlInit(self) -> None:  # noqa: N802 - pynvml's names
        self.inits += 1
        if self.init_error is not None:
            raise self.init_error

    def nvmlDeviceGetHandleByUUID(self, uuid: str) -> str:  # noqa: N802
        if uuid not in self.gpus:
            raise self.NVMLError(f"no GPU {uuid}")
        return uuid

    def nvmlDeviceGetHandleByPciBusId(self, bus: str) -> str:  # noqa: N802
        for uuid, (pci, *_rest) in self.gpus.items():
            if pci == bus:
                return uuid
        raise self.NVMLError(f"no GPU at {bus}")

    def nvmlDeviceGetMemoryInfo(self, handle: str) -> SimpleNamespace:  # noqa: N802
        _, used, total, _ = self.gpus[handle]
        return SimpleNamespace(used=used, total=total, free=total - used)

    def nvmlDeviceGetUtilizationRates(self, handle: str) -> SimpleNamespace:  # noqa: N802
        if not self.utilization:
            raise self.NVMLError("Not Supported")
        return SimpleNamespace(gpu=self.gpus[handle][3], memory=10)


def gpu_samples(metrics: Metrics) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    return {k: v for k, v in parse_metrics(metrics.render().decode()).items() if k[0] in GPU_NAMES}
