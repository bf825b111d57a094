"""GPU gauges read from NVML at each scrape, for the GPUs the service's workers run on.

The front-end never imports torch, so it cannot ask CUDA which GPU ``cuda:0`` is. Each CUDA
worker reports its GPU's NVML identity when it has loaded (``Predictor.device_info()``: the UUID,
else the PCI bus id), and the engine passes it to :meth:`NvmlCollector.watch`. At each scrape the
collector reads, per watched device (label ``device``, the service's own name such as ``cuda:0``):

* ``cfnet_gpu_memory_used_bytes`` and ``cfnet_gpu_memory_total_bytes``: the whole GPU's memory as
  the driver counts it (every process on it, and CUDA contexts, included);
* ``cfnet_gpu_utilization_ratio``: the share of the driver's last sample period (1/6 s to 1 s) in
  which a kernel ran on the GPU, 0 to 1 (NVML's percentage / 100; not reported for MIG slices).

Without a CUDA worker nothing is watched and the three families have no samples (Prometheus sees
no series); the same when the ``nvidia-ml-py`` package (module ``pynvml``, the ``[gpu]`` extra) or
the driver's NVML library is missing, which is logged once. Reads that fail are skipped and logged
once per device and error.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterator, Mapping
from typing import Any

from prometheus_client.core import GaugeMetricFamily, Metric

logger = logging.getLogger(__name__)

__all__ = ["NvmlCollector"]

_FAMILIES = (
    ("cfnet_gpu_memory_used_bytes", "GPU memory in use on the worker's device, all processes (NVML), bytes."),
    ("cfnet_gpu_memory_total_bytes", "GPU memory of the worker's device (NVML), bytes."),
    ("cfnet_gpu_utilization_ratio", "Share of the last NVML sample period in which a kernel ran on the device, 0-1."),
)


class NvmlCollector:
    """A Prometheus collector of NVML readings for the watched devices (see the module docstring).

    ``nvml`` is the ``pynvml`` module, or a stand-in with its functions (tests); by default
    ``pynvml`` is imported, and NVML initialised, when the first device is read.
    """

    def __init__(self, nvml: Any | None = None) -> None:
        self._nvml = nvml
        self._ready = False
        self._unavailable: str | None = None
        self._devices: dict[str, dict[str, Any]] = {}
        self._handles: dict[str, Any] = {}
        self._warned: set[tuple[str, str]] = set()
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ what to read

    def watch(self, device: str, identity: Mapping[str, Any]) -> None:
        """Read ``device`` (the service's name for it) from now on; ``identity`` is what its
        worker reported: ``uuid`` and/or ``pci_bus_id`` (``Predictor.device_info()``)."""
        with self._lock:
            ident = {k: identity[k] for k in ("uuid", "pci_bus_id", "name") if identity.get(k)}
            if self._devices.get(device) != ident:
                self._devices[device] = ident
                self._handles.pop(device, None)

    def unwatch(self, device: str) -> None:
        with self._lock:
            self._devices.pop(device, None)
            self._handles.pop(device, None)

    @property
    def devices(self) -> list[str]:
        with self._lock:
            return sorted(self._devices)

    @property
    def unavailable(self) -> str | None:
        """Why NVML cannot be read (None while it can, or before the first read)."""
        return self._unavailable

    # ------------------------------------------------------------------ collector protocol

    def describe(self) -> list[Metric]:
        return list(_families())

    def collect(self) -> Iterator[Metric]:
        used, total, util = _families()
        with self._lock:
            watched = list(self._devices.items())
        for device, ident in watched:
            nvml, handle = self._handle(device, ident)
            if handle is None:
                continue
            try:
                memory = nvml.nvmlDeviceGetMemoryInfo(handle)
                used.add_metric([device], float(memory.used))
                total.add_metric([device], float(memory.total))
            except Exception as exc:
                self._warn_once(device, "memory", exc)
            try:
                util.add_metric([device], float(nvml.nvmlDeviceGetUtilizationRates(handle).gpu) / 100.0)
            except Exception as exc:  # NotSupported on MIG slices
                self._warn_once(device, "utilization", exc)
        yield used
        yield total
        yield util

    # ------------------------------------------------------------------ NVML

    def _library(self) -> Any | None:
        if self._ready:
            return self._nvml
        if self._unavailable is not None:
            return None
        try:
            if self._nvml is None:
                import pynvml

                self._nvml = pynvml
            self._nvml.nvmlInit()
        except Exception as exc:  # ImportError, or NVMLError_LibraryNotFound / DriverNotLoaded
            self._unavailable = f"{type(exc).__name__}: {exc}"
            logger.warning(
                "GPU metrics are off: NVML cannot be read (%s); install the [gpu] extra "
                "(nvidia-ml-py) and run with the NVIDIA driver's libnvidia-ml",
                self._unavailable,
            )
            return None
        self._ready = True
        return self._nvml

    def _handle(self, device: str, ident: Mapping[str, Any]) -> tuple[Any, Any]:
        nvml = self._library()
        if nvml is None:
            return None, None
        with self._lock:
            if device in self._handles:
                return nvml, self._handles[device]
        handle, errors = None, []
        # the UUID names the GPU whatever CUDA_VISIBLE_DEVICES / CUDA_DEVICE_ORDER did to the indices
        for key, lookup in (("uuid", "nvmlDeviceGetHandleByUUID"), ("pci_bus_id", "nvmlDeviceGetHandleByPciBusId")):
            if ident.get(key):
                try:
                    handle = getattr(nvml, lookup)(str(ident[key]))
                    break
                except Exception as exc:
                    errors.append(f"{key} {ident[key]}: {type(exc).__name__}: {exc}")
        if handle is None:
            reason = "; ".join(errors) or "the worker reported no uuid or PCI bus id"
            self._warn_once(device, "lookup", RuntimeError(reason))
            return nvml, None
        with self._lock:
            if device in self._devices:
                self._handles[device] = handle
        return nvml, handle

    def _warn_once(self, device: str, what: str, exc: BaseException) -> None:
        key = (device, f"{what}:{type(exc).__name__}")
        if key not in self._warned:
            self._warned.add(key)
            logger.warning("GPU metrics of %s: cannot read %s (%s: %s)", device, what, type(exc).__name__, exc)


def _families() -> tuple[GaugeMetricFamily, GaugeMetricFamily, GaugeMetricFamily]:
    used, total, util = (GaugeMetricFamily(name, doc, labels=["device"]) for name, doc in _FAMILIES)
    return used, total, util
