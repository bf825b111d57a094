"""Overload, deadlines, a killed worker and a draining SIGTERM, on the real service."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from tests.service.helpers import ServiceProcess, metric, pair_files, random_pair


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    proc = ServiceProcess(
        tmp_path_factory.mktemp("resilience") / "service.log",
        max_batch_size="1",
        max_wait_ms="0",
        queue_size="2",
        warmup_height="64",
        warmup_width="64",
    )
    try:
        proc.wait_ready()
        yield proc
    finally:
        assert proc.stop() == 0, proc.log()


def post(client: httpx.Client, pair: tuple[np.ndarray, np.ndarray], **data: object) -> httpx.Response:
    return client.post("/disparity", files=pair_files(*pair), data={k: str(v) for k, v in data.items()})


BATCHES = "cfnet_batch_size_count"  # counted when a batch is handed to a worker


def test_overload_gets_429_with_retry_after(server: ServiceProcess) -> None:
    before = server.metrics()
    pairs = [random_pair(64, 64, seed=i) for i in range(8)]
    with ThreadPoolExecutor(9) as pool:
        # The worker is busy with a big frame (seconds) while 8 small ones arrive: the queue
        # (2) takes two of them, the others are refused, however slow or fast the machine is.
        busy = pool.submit(post, server.client, random_pair(256, 512, seed=9), timeout_s=120)
        server.wait_metric(BATCHES, metric(before, BATCHES) + 1)
        responses = list(pool.map(lambda p: post(server.client, p, timeout_s=120), pairs))
        assert busy.result().status_code == 200
    statuses = sorted(r.status_code for r in responses)
    assert set(statuses) <= {200, 429} and statuses.count(200) >= 2 and statuses.count(429) >= 1, statuses
    for r in responses:
        if r.status_code == 429:
            assert r.json()["error"] == "overloaded" and int(r.headers["retry-after"]) >= 1
    assert post(server.client, pairs[0]).status_code == 200
    after = server.metrics()
    rejected = metric(after, "cfnet_overload_rejections_total") - metric(before, "cfnet_overload_rejections_total")
    assert rejected == statuses.count(429)


def test_expired_deadline_gets_504(server: ServiceProcess) -> None:
    before = server.metrics()
    with ThreadPoolExecutor(2) as pool:
        # Big enough to keep the worker busy for seconds however fast the forward pass gets.
        busy = pool.submit(post, server.client, random_pair(256, 512, seed=1), timeout_s=120)
        server.wait_metric(BATCHES, metric(before, BATCHES) + 1)  # the first request is in the worker now
        late = post(server.client, random_pair(64, 64, seed=2), timeout_s=0.3)
        assert late.status_code == 504, late.text
        assert late.json()["error"] == "deadline_exceeded"
        assert busy.result().status_code == 200
    assert post(server.client, random_pair(64, 64, seed=3)).status_code == 200
    after = server.metrics()
    assert metric(after, "cfnet_deadline_expired_total") - metric(before, "cfnet_deadline_expired_total") == 1


def test_killed_worker_fails_fast_then_the_service_recovers(server: ServiceProcess) -> None:
    (old_pid,) = server.worker_pids()
    batches = metric(server.metrics(), BATCHES)
    with ThreadPoolExecutor(1) as pool:
        job = pool.submit(post, server.client, random_pair(256, 512, seed=4), timeout_s=120)
        server.wait_metric(BATCHES, batches + 1)  # in the worker (a 256x512 forward takes seconds here)
        killed = time.monotonic()
        os.kill(old_pid, signal.SIGKILL)
        r = job.result(timeout=120)
    assert r.status_code == 503, r.text
    assert r.json()["error"] == "worker_crashed"
    # Fails at once, not at its deadline (120 s): generous for a busy machine, far below that.
    assert time.monotonic() - killed < 20.0
    assert server.client.get("/readyz").status_code == 503
    refused = post(server.client, random_pair(64, 64, seed=5))
    assert refused.status_code == 503 and refused.json()["error"] == "no_worker_ready"
    server.wait_ready(timeout=300)
    (new_pid,) = server.worker_pids()
    assert new_pid != old_pid
    assert post(server.client, random_pair(64, 64, seed=6)).status_code == 200
    samples = server.metrics()
    assert metric(samples, "cfnet_worker_restarts_total", device="cpu") == 1
    assert metric(samples, "cfnet_workers_ready") == 1


def test_sigterm_under_load_finishes_every_accepted_request(tmp_path_factory: pytest.TempPathFactory) -> None:
    proc = ServiceProcess(
        tmp_path_factory.mktemp("sigterm") / "service.log", max_batch_size="2", max_wait_ms="50", queue_size="16"
    )
    try:
        proc.wait_ready()
        n = 5
        with ThreadPoolExecutor(n) as pool:
            # Seconds of work each, so that all n are still in flight when SIGTERM arrives; the
            # deadline is the longest allowed, as the batches run one after another.
            jobs = [pool.submit(post, proc.client, random_pair(192, 384, seed=40 + i), timeout_s=120) for i in range(n)]
            proc.wait_metric("cfnet_requests_in_flight", n)
            proc.proc.send_signal(signal.SIGTERM)
            end = time.monotonic() + 60
            with httpx.Client(base_url=proc.url, timeout=10) as fresh:
                while True:  # readiness goes off as soon as the signal is handled
                    try:
                        status: int | None = fresh.get("/readyz").status_code
                    except httpx.TransportError:
                        status = None  # no longer listening: also not ready
                    if status in (None, 503):
                        break
                    assert status == 200 and time.monotonic() < end, status
                    time.sleep(0.02)
            responses = [job.result(timeout=600) for job in jobs]
        assert [r.status_code for r in responses] == [200] * n, [r.text for r in responses]
        assert proc.proc.wait(timeout=120) == 0
        assert "draining" in proc.log()
    finally:
        proc.stop()
