"""The engine with real worker processes running a numpy fake predictor (fast, no torch)."""

from __future__ import annotations

import asyncio
import os
import signal
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.engine import Engine, EngineResult
from service.errors import (
    DeadlineExceededError,
    DrainingError,
    NoWorkerReadyError,
    OverloadedError,
    WorkerCrashedError,
)
from service.metrics import Metrics
from service.options import InferenceOptions
from service.settings import Settings
from tests.service.helpers import metric, parse_metrics

FAKE = "tests.service.fakes.predictor"
NO_OPTIONS = InferenceOptions()


def _settings(**overrides: Any) -> Settings:
    base: dict[str, Any] = {
        "allow_random_weights": True,
        "max_batch_size": 4,
        "max_wait_ms": 150,
        "queue_size": 8,
        "worker_threads": 1,
        "warmup_height": 64,
        "warmup_width": 64,
        "shutdown_grace_s": 10,
    }
    base.update(overrides)
    return Settings(**base)


def _pair(marker_id: int, h: int = 64, w: int = 128) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(marker_id)
    left = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    left[0, 0, 0], left[0, 0, 1] = marker_id % 256, marker_id // 256
    right = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    return left, right


@asynccontextmanager
async def running_engine(settings: Settings, **kwargs: Any) -> AsyncIterator[Engine]:
    engine = Engine(settings, Metrics(), predictor_module=FAKE, **kwargs)
    await engine.start()
    try:
        await wait_ready(engine)
        yield engine
    finally:
        await engine.shutdown(grace_s=5)


async def wait_ready(engine: Engine, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while not engine.ready:
        assert time.monotonic() < end, f"engine not ready: {engine.model_info().workers}"
        await asyncio.sleep(0.02)


def _deadline(seconds: float = 30.0) -> float:
    return time.monotonic() + seconds


async def _infer(engine: Engine, marker_id: int, h: int = 64, w: int = 128, **kw: Any) -> EngineResult:
    left, right = _pair(marker_id, h, w)
    result = await engine.infer(left, right, kw.pop("options", NO_OPTIONS), kw.pop("deadline", _deadline()))
    np.testing.assert_array_equal(result.disparity, left[..., 0].astype(np.float32))
    np.testing.assert_array_equal(result.uncertainty, right[..., 1].astype(np.float32))
    return result


@pytest.fixture(autouse=True)
def _fake_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CFNET_FAKE_DELAY_S", "0.3")
    monkeypatch.delenv("CFNET_FAKE_FAIL_BUILD", raising=False)
    monkeypatch.delenv("CFNET_FAKE_LOG", raising=False)


def test_same_shapes_batch_and_shapes_never_mix() -> None:
    async def run() -> None:
        async with running_engine(_settings()) as engine:
            # 64×128, 64×100 and 64×120 share the padded shape 64×128; 96×128 does not.
            jobs = [_infer(engine, 0), _infer(engine, 1, 64, 100), _infer(engine, 2, 64, 120)] + [
                _infer(engine, 10 + i, 96, 128) for i in range(2)
            ]
            results = await asyncio.gather(*jobs)
            small, large = results[:3], results[3:]
            assert {r.batch_size for r in small} == {3} and len({r.batch_id for r in small}) == 1
            assert {r.batch_size for r in large} == {2} and len({r.batch_id for r in large}) == 1
            assert small[0].batch_id != large[0].batch_id
            assert all(r.weights_id == "fake-weights" and r.random_weights for r in results)
            samples = parse_metrics(engine.metrics.render().decode())
            assert metric(samples, "cfnet_batch_size_count") == 2
            assert metric(samples, "cfnet_batch_size_sum") == 5
            assert metric(samples, "cfnet_batch_ipc_seconds_count") == 2
            assert metric(samples, "cfnet_workers_ready") == 1

    asyncio.run(run())


def test_options_add_depth_and_mask() -> None:
    async def run() -> None:
        async with running_engine(_settings(max_wait_ms=0)) as engine:
            options = InferenceOptions.create(focal_px=100.0, baseline_m=0.5, max_uncertainty=128.0)
            r = await _infer(engine, 1, options=options)
            assert r.depth is not None and r.valid is not None
            np.testing.assert_array_equal(r.valid, r.uncertainty <= 128.0)
            d = r.disparity
            want = np.where((d > 0) & r.valid, np.float32(50.0) / np.where(d > 0, d, 1), 0).astype(np.float32)
            np.testing.assert_array_equal(r.depth, want)

    asyncio.run(run())


def test_cancelled_and_expired_requests_never_reach_the_model(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    log = tmp_path / "seen.txt"
    monkeypatch.setenv("CFNET_FAKE_LOG", str(log))
    monkeypatch.setenv("CFNET_FAKE_DELAY_S", "0.6")

    async def run() -> None:
        async with running_engine(_settings(max_batch_size=1, max_wait_ms=0)) as engine:
            first = asyncio.ensure_future(_infer(engine, 1))
            await asyncio.sleep(0.1)  # 1 is in the worker now
            expiring = asyncio.ensure_future(_infer(engine, 2, deadline=_deadline(0.2)))
            cancelled = asyncio.ensure_future(_infer(engine, 3))
            last = asyncio.ensure_future(_infer(engine, 4))
            await asyncio.sleep(0.05)
            cancelled.cancel()
            with pytest.raises(DeadlineExceededError):
                await expiring
            await first
            await last
            assert cancelled.cancelled()
            samples = parse_metrics(engine.metrics.render().decode())
            assert metric(samples, "cfnet_deadline_expired_total") == 1

    asyncio.run(run())
    seen = [int(m) for line in log.read_text().split("\n") if line for m in line.split()]
    # the warm-up pair runs first; then only the two requests that were still wanted
    assert seen[1:] == [1, 4]


def test_overload_is_refused_with_a_retry_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CFNET_FAKE_DELAY_S", "0.8")

    async def run() -> None:
        async with running_engine(_settings(max_batch_size=1, max_wait_ms=0, queue_size=2)) as engine:
            running = asyncio.ensure_future(_infer(engine, 1))
            await asyncio.sleep(0.1)
            queued = [asyncio.ensure_future(_infer(engine, 2 + i)) for i in range(2)]
            await asyncio.sleep(0.05)
            with pytest.raises(OverloadedError) as info:
                await _infer(engine, 9)
            assert info.value.retry_after_s is not None and info.value.retry_after_s >= 1
            await asyncio.gather(running, *queued)
            await _infer(engine, 10)  # and it keeps serving
            samples = parse_metrics(engine.metrics.render().decode())
            assert metric(samples, "cfnet_overload_rejections_total") == 1

    asyncio.run(run())


def test_killed_worker_fails_its_requests_fast_and_is_replaced(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CFNET_FAKE_DELAY_S", "3.0")

    async def run() -> None:
        async with running_engine(_settings(max_wait_ms=0)) as engine:
            worker = engine.workers[0]
            old_pid = worker.pid
            assert old_pid is not None
            job = asyncio.ensure_future(_infer(engine, 1))
            await asyncio.sleep(0.3)
            t0 = time.monotonic()
            os.kill(old_pid, signal.SIGKILL)
            with pytest.raises(WorkerCrashedError, match="died"):
                await job
            assert time.monotonic() - t0 < 1.0
            assert not engine.ready
            with pytest.raises(NoWorkerReadyError):
                await _infer(engine, 2)
            monkeypatch.setenv("CFNET_FAKE_DELAY_S", "0.1")
            await wait_ready(engine)
            assert worker.pid != old_pid and worker.restarts == 1
            await _infer(engine, 3)
            samples = parse_metrics(engine.metrics.render().decode())
            assert metric(samples, "cfnet_worker_restarts_total", device="cpu") == 1

    asyncio.run(run())


def test_batches_go_to_the_least_loaded_worker(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CFNET_FAKE_DELAY_S", "0.5")

    async def run() -> None:
        async with running_engine(_settings(devices="cpu,cpu", max_batch_size=1, max_wait_ms=0)) as engine:
            while not all(w.ready for w in engine.workers):
                await asyncio.sleep(0.02)
            t0 = time.monotonic()
            results = await asyncio.gather(*[_infer(engine, i) for i in range(4)])
            assert sorted(r.worker_index for r in results) == [0, 0, 1, 1]
            assert time.monotonic() - t0 < 1.8  # two at a time, not four in a row

    asyncio.run(run())


def test_drain_finishes_queued_requests_then_refuses(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CFNET_FAKE_DELAY_S", "0.3")

    async def run() -> None:
        engine = Engine(_settings(max_batch_size=2, max_wait_ms=5000), Metrics(), predictor_module=FAKE)
        await engine.start()
        await wait_ready(engine)
        jobs = [asyncio.ensure_future(_infer(engine, i)) for i in range(3)]
        await asyncio.sleep(0.05)
        shutdown = asyncio.ensure_future(engine.shutdown())
        await asyncio.sleep(0)
        assert not engine.ready
        with pytest.raises(DrainingError):
            await _infer(engine, 9)
        results = await asyncio.gather(*jobs)  # the drain skips the 5 s window
        assert sorted(r.batch_size for r in results) == [1, 2, 2]
        await shutdown
        assert all(w.process is not None and not w.process.is_alive() for w in engine.workers)

    asyncio.run(run())


def test_a_request_admitted_before_the_drain_runs_through_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CFNET_FAKE_DELAY_S", "0.1")

    async def run() -> None:
        engine = Engine(_settings(), Metrics(), predictor_module=FAKE)
        await engine.start()
        await wait_ready(engine)
        admission = engine.admit()  # the transport began to receive it; its body is still arriving
        assert engine.admitted == 1
        engine.begin_drain()
        assert not engine.ready and engine.draining
        with pytest.raises(DrainingError):
            engine.admit()  # a new request
        with pytest.raises(DrainingError):
            await _infer(engine, 8)  # one that was never admitted
        shutdown = asyncio.ensure_future(engine.shutdown())
        await asyncio.sleep(0.5)
        assert not shutdown.done()  # waits for the admitted request
        left, right = _pair(7)
        with admission:
            result = await engine.infer(left, right, NO_OPTIONS, _deadline(), "late-body", admission)
        np.testing.assert_array_equal(result.disparity, left[..., 0].astype(np.float32))
        assert not admission.open and engine.admitted == 0
        admission.release()  # idempotent
        assert engine.admitted == 0
        with pytest.raises(DrainingError):  # a released admission admits nothing more
            await engine.infer(left, right, NO_OPTIONS, _deadline(), "again", admission)
        await asyncio.wait_for(shutdown, 30)
        assert all(w.process is not None and not w.process.is_alive() for w in engine.workers)

    asyncio.run(run())


def test_a_worker_that_cannot_build_its_predictor_stops_the_service(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CFNET_FAKE_FAIL_BUILD", "1")
    fatal: list[str] = []

    async def run() -> None:
        engine = Engine(_settings(), Metrics(), predictor_module=FAKE, on_fatal=fatal.append)
        await engine.start()
        try:
            end = time.monotonic() + 30
            while not fatal and time.monotonic() < end:
                await asyncio.sleep(0.05)
            assert fatal and "fake checkpoint missing" in fatal[0]
            assert engine.model_info().workers[0].state == "failed"
            with pytest.raises(NoWorkerReadyError):
                await _infer(engine, 1)
        finally:
            await engine.shutdown(grace_s=1)

    asyncio.run(run())
