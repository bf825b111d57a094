"""The GPU gauges read from NVML (service/gpu_metrics.py): against a stand-in NVML, and against the
real ``pynvml`` on a machine without a GPU (no samples, one log line). The workers' side, and a
real CUDA worker (``-m gpu``), are in tests/service/test_gpu_worker.py."""

from __future__ import annotations

import logging

import pytest

from service.gpu_metrics import NvmlCollector
from service.metrics import Metrics
from tests.service.fakes import device_predictor as fake_device_predictor
from tests.service.fakes.device_predictor import GIB, FakeNvml, gpu_samples
from tests.service.helpers import metric

# ----------------------------------------------------------------------------- the collector


def test_nvml_gauges_of_a_watched_device_by_uuid_then_by_pci_bus_id() -> None:
    nvml = FakeNvml()
    metrics = Metrics(nvml=nvml)
    assert gpu_samples(metrics) == {} and nvml.inits == 0  # nothing watched: NVML not even opened
    metrics.gpu.watch("cuda:0", {"uuid": fake_device_predictor.UUID, "name": "Fake GPU"})
    samples = gpu_samples(metrics)
    assert samples == {
        ("cfnet_gpu_memory_used_bytes", (("device", "cuda:0"),)): 30 * GIB,
        ("cfnet_gpu_memory_total_bytes", (("device", "cuda:0"),)): 80 * GIB,
        ("cfnet_gpu_utilization_ratio", (("device", "cuda:0"),)): pytest.approx(0.37),
    }
    # no UUID (an older torch): the PCI bus id finds the same GPU; an unknown one finds none
    metrics.gpu.watch("cuda:1", {"pci_bus_id": "0000:17:00.0"})
    metrics.gpu.watch("cuda:2", {"uuid": "GPU-unknown"})
    samples = gpu_samples(metrics)
    assert metric(samples, "cfnet_gpu_memory_used_bytes", device="cuda:1") == 30 * GIB
    assert ("cfnet_gpu_memory_used_bytes", (("device", "cuda:2"),)) not in samples
    assert nvml.inits == 1
    metrics.gpu.unwatch("cuda:0")
    metrics.gpu.unwatch("cuda:1")
    assert gpu_samples(metrics) == {} and metrics.gpu.devices == ["cuda:2"]


def test_utilization_not_supported_keeps_the_memory_gauges(caplog: pytest.LogCaptureFixture) -> None:
    metrics = Metrics(nvml=FakeNvml(utilization=False))  # a MIG slice
    metrics.gpu.watch("cuda:0", {"uuid": fake_device_predictor.UUID})
    with caplog.at_level(logging.WARNING):
        for _ in range(3):
            samples = gpu_samples(metrics)
    assert {k[0] for k in samples} == {"cfnet_gpu_memory_used_bytes", "cfnet_gpu_memory_total_bytes"}
    assert caplog.text.count("cannot read utilization") == 1  # logged once, not at every scrape


def test_without_nvml_the_gauges_have_no_samples(caplog: pytest.LogCaptureFixture) -> None:
    nvml = FakeNvml(init_error=OSError("NVML Shared Library Not Found"))
    metrics = Metrics(nvml=nvml)
    metrics.gpu.watch("cuda:0", {"uuid": fake_device_predictor.UUID})
    with caplog.at_level(logging.WARNING):
        assert gpu_samples(metrics) == {} and gpu_samples(metrics) == {}
    assert nvml.inits == 1 and "NVML Shared Library Not Found" in str(metrics.gpu.unavailable)
    assert caplog.text.count("GPU metrics are off") == 1
    # the families are still declared (HELP/TYPE), as a labelled gauge without children is
    assert "# TYPE cfnet_gpu_memory_used_bytes gauge" in metrics.render().decode()


def test_the_real_pynvml_on_a_machine_without_a_gpu() -> None:
    """Here there is no NVIDIA driver: whether pynvml is installed or not, no samples and a reason."""
    try:
        import pynvml

        pynvml.nvmlInit()
    except Exception:
        pass
    else:
        pytest.skip("this machine has a working NVML (the gpu test below covers it)")
    collector = NvmlCollector()
    collector.watch("cuda:0", {"uuid": "GPU-00000000-0000-0000-0000-000000000000"})
    families = list(collector.collect())
    assert [f.name for f in families] == ["cfnet_gpu_memory_used_bytes", "cfnet_gpu_memory_total_bytes",
                                          "cfnet_gpu_utilization_ratio"]  # fmt: skip
    assert all(f.samples == [] for f in families) and collector.unavailable
