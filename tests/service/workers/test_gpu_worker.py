"""The workers' side of the GPU work: a worker that reports a GPU (tests/service/fakes/device_predictor.py)
feeds the front-end's GPU gauges, and a worker whose predictor can ``submit`` takes a second batch
while the first runs (``batches_per_worker`` 2); a real CPU worker exports no GPU series; on CUDA
(``-m gpu``) the real predictor and the real NVML give every GPU gauge."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.engine import Engine
from service.metrics import Metrics
from service.options import InferenceOptions
from service.settings import Settings
from tests.service.fakes import device_predictor as fake_device_predictor
from tests.service.fakes.device_predictor import GIB, FakeNvml, gpu_samples
from tests.service.helpers import metric, parse_metrics


def _settings(**overrides: Any) -> Settings:
    base: dict[str, Any] = {
        "allow_random_weights": True,
        "max_batch_size": 1,
        "max_wait_ms": 0,
        "queue_size": 8,
        "worker_threads": 1,
        "warmup_height": 64,
        "warmup_width": 64,
        "shutdown_grace_s": 10,
    }
    base.update(overrides)
    return Settings(**base)


@asynccontextmanager
async def _engine(settings: Settings, metrics: Metrics, module: str, timeout: float = 180.0) -> AsyncIterator[Engine]:
    engine = Engine(settings, metrics, predictor_module=module)
    await engine.start()
    try:
        end = time.monotonic() + timeout
        while not engine.ready:
            assert time.monotonic() < end, f"engine not ready: {engine.model_info().workers}"
            await asyncio.sleep(0.02)
        yield engine
    finally:
        await engine.shutdown(grace_s=10)


def _pair(marker_id: int, h: int = 64, w: int = 128) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(marker_id)
    left = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    left[0, 0, 0], left[0, 0, 1] = marker_id % 256, marker_id // 256
    return left, rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)


FAKE_DEVICE = "tests.service.fakes.device_predictor"


@pytest.mark.parametrize("batches_per_worker", [1, 2])
def test_a_second_batch_is_submitted_while_the_first_runs(
    batches_per_worker: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = tmp_path / "order.txt"
    monkeypatch.setenv("CFNET_FAKE_LOG", str(log))
    monkeypatch.setenv("CFNET_FAKE_DELAY_S", "0.8")
    settings = _settings(batches_per_worker=batches_per_worker)

    async def run() -> list[Any]:
        async with _engine(settings, Metrics(nvml=FakeNvml()), FAKE_DEVICE) as engine:
            log.write_text("")  # forget the warm-up
            pairs = [_pair(1), _pair(2)]
            first = asyncio.ensure_future(engine.infer(*pairs[0], InferenceOptions(), time.monotonic() + 60))
            await asyncio.sleep(0.05)  # 1 is dispatched first
            second = engine.infer(*pairs[1], InferenceOptions(), time.monotonic() + 60)
            results = await asyncio.gather(first, second)
            for (left, right), r in zip(pairs, results, strict=True):
                np.testing.assert_array_equal(r.disparity, left[..., 0].astype(np.float32))
                np.testing.assert_array_equal(r.uncertainty, right[..., 1].astype(np.float32))
            return results

    results = asyncio.run(run())
    order = log.read_text().split("\n")[:4]
    if batches_per_worker == 2:
        assert order == ["submit 1", "submit 2", "result 1", "result 2"]
        # the second batch waited behind the first on the "device": its inference time is its own
        assert results[1].inference_s < 1.4 * 0.8
    else:
        assert order == ["submit 1", "result 1", "submit 2", "result 2"]


def test_a_gpu_worker_feeds_the_gpu_gauges_and_they_go_with_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CFNET_FAKE_DELAY_S", "0.05")
    monkeypatch.delenv("CFNET_FAKE_LOG", raising=False)
    metrics = Metrics(nvml=FakeNvml())

    async def run() -> None:
        async with _engine(_settings(), metrics, FAKE_DEVICE) as engine:
            samples = gpu_samples(metrics)
            # after the warm-up batch: 1 batch, 513 MiB peak; NVML read for the worker's device label
            assert metric(samples, "cfnet_gpu_worker_peak_allocated_bytes", device="cpu", worker="0") == 513 * 2**20
            assert metric(samples, "cfnet_gpu_memory_used_bytes", device="cpu") == 30 * GIB
            for i in range(3):
                await engine.infer(*_pair(i), InferenceOptions(), time.monotonic() + 60)
            samples = gpu_samples(metrics)
            assert metric(samples, "cfnet_gpu_worker_peak_allocated_bytes", device="cpu", worker="0") == 516 * 2**20
            loaded = engine.workers[0].loaded
            assert loaded is not None and loaded.gpu is not None and loaded.gpu.uuid == fake_device_predictor.UUID

    asyncio.run(run())
    assert gpu_samples(metrics) == {} and metrics.gpu.devices == []


def test_a_cpu_service_runs_without_gpu_series() -> None:
    """The real predictor on the CPU: results, and no cfnet_gpu_* samples (only their HELP lines)."""
    metrics = Metrics()  # the real pynvml if installed: never opened, nothing is watched

    async def run() -> None:
        async with _engine(_settings(max_disparity=64), metrics, "model.predictor") as engine:
            r = await engine.infer(*_pair(3), InferenceOptions(), time.monotonic() + 300)
            assert r.disparity.shape == (64, 128) and np.isfinite(r.disparity).all()
            loaded = engine.workers[0].loaded
            assert loaded is not None and loaded.gpu is None and engine.model_info().cuda_graphs is False

    asyncio.run(run())
    assert gpu_samples(metrics) == {} and metrics.gpu.devices == []
    assert metric(parse_metrics(metrics.render().decode()), "cfnet_batch_size_count") >= 1


@pytest.mark.gpu
def test_a_cuda_worker_exports_every_gpu_gauge() -> None:
    torch = pytest.importorskip("torch")
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    pytest.importorskip("pynvml")
    metrics = Metrics()

    async def run() -> None:
        settings = _settings(max_disparity=64, devices=["cuda:0"], batches_per_worker=2, cuda_graphs=True)
        async with _engine(settings, metrics, "model.predictor") as engine:
            pairs = [_pair(i) for i in range(4)]
            results = await asyncio.gather(
                *[engine.infer(lt, rt, InferenceOptions(), time.monotonic() + 300) for lt, rt in pairs]
            )
            assert all(r.device.startswith("cuda") and np.isfinite(r.disparity).all() for r in results)
            samples = gpu_samples(metrics)
            used = metric(samples, "cfnet_gpu_memory_used_bytes", device="cuda:0")
            total = metric(samples, "cfnet_gpu_memory_total_bytes", device="cuda:0")
            util = samples[("cfnet_gpu_utilization_ratio", (("device", "cuda:0"),))]
            peak = metric(samples, "cfnet_gpu_worker_peak_allocated_bytes", device="cuda:0", worker="0")
            assert 0 < peak < used < total and 0.0 <= util <= 1.0
            loaded = engine.workers[0].loaded
            assert loaded is not None and loaded.gpu is not None
            assert (loaded.gpu.uuid or "").startswith(("GPU-", "MIG-"))

    asyncio.run(run())
