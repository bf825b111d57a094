"""The node's link to the service, without ROS, against the real front-end over the numpy fake
model (answers identify their pair: disparity = the left image's red channel): only the newest
pair waits for a free slot, answers come in order, a stopped service is reconnected."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from service.client import Frame, StereoResult
from service.ros2.bridge import ConnectionState, Job, ServiceBridge
from service.ros2.config import ServiceConfig
from tests.ros2.support import TcpProxy, wait_for
from tests.service.fakes import fake_server, pair
from tests.service.helpers import ServiceProcess


class Recorder:
    """The bridge's callbacks, recorded."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.results: list[tuple[Job, StereoResult]] = []
        self.skipped: list[str] = []
        self.lost: list[tuple[list[str], str]] = []
        self.states: list[ConnectionState] = []

    def result(self, job: Job, result: StereoResult) -> None:
        with self.lock:
            self.results.append((job, result))

    def skip(self, job: Job) -> None:
        with self.lock:
            self.skipped.append(job.frame.frame_id)

    def lose(self, jobs: list[Job], why: str) -> None:
        with self.lock:
            self.lost.append(([j.frame.frame_id for j in jobs], why))

    def state(self, state: ConnectionState, message: str) -> None:
        with self.lock:
            self.states.append(state)

    def bridge(self, target: str, **kw: object) -> ServiceBridge:
        config = ServiceConfig(target=target, plaintext=True, reconnect_initial_s=0.2, reconnect_max_s=1.0, **kw)  # type: ignore[arg-type]
        return ServiceBridge(config, self.result, self.skip, self.lose, self.state)


def job(i: int) -> Job:
    left, right = pair(i)
    return Job(Frame(left, right, frame_id=str(i), skip_stale=True), context=i)


@pytest.fixture()
def proxy() -> Iterator[TcpProxy]:
    p = TcpProxy()
    try:
        yield p
    finally:
        p.close()


def start(tmp: Path, name: str, delay: str) -> ServiceProcess:
    (tmp / name).mkdir()
    service = fake_server(tmp / name, fake_delay_s=delay, grpc_stream_window="8", max_batch_size="1")
    service.wait_ready()
    return service


def test_only_the_newest_pair_waits_and_answers_come_in_order(tmp_path: Path, proxy: TcpProxy) -> None:
    service = start(tmp_path, "a", delay="0.5")
    proxy.set_upstream(service.grpc_port)
    rec = Recorder()
    bridge = rec.bridge(proxy.target, max_in_flight=1)
    bridge.start()
    try:
        wait_for(lambda: bridge.status().state == ConnectionState.CONNECTED, 60, "never connected")
        bridge.submit(job(0))
        wait_for(lambda: bridge.status().in_flight == 1, 30, "job 0 not sent")
        for i in range(1, 6):  # while job 0 takes 0.5 s at the service
            bridge.submit(job(i))
        wait_for(lambda: len(rec.results) == 2, 60, lambda: f"answers: {[j.context for j, _ in rec.results]}")
        assert rec.skipped == ["1", "2", "3", "4"]  # replaced in the mailbox, never sent
        (j0, r0), (j5, r5) = rec.results
        assert (j0.context, j5.context) == (0, 5) and r0.ok and r5.ok
        assert np.array_equal(r5.disparity, pair(5)[0][..., 0].astype(np.float32))  # its own answer
        assert j5.made < j5.sent < j5.answered and j0.answered <= j5.sent  # one in flight at a time
        status = bridge.status()
        assert (status.in_flight, status.pending, status.weights_id, status.max_disparity) == (0, 0, "fake-weights", 64)
    finally:
        bridge.stop()
        service.stop()
    assert rec.states[-1] == ConnectionState.STOPPED


def test_a_stopped_service_is_reconnected(tmp_path: Path, proxy: TcpProxy) -> None:
    first = start(tmp_path, "first", delay="2.0")
    proxy.set_upstream(first.grpc_port)
    rec = Recorder()
    bridge = rec.bridge(proxy.target, max_in_flight=2)
    bridge.start()
    second = None
    try:
        wait_for(lambda: bridge.status().state == ConnectionState.CONNECTED, 60, "never connected")
        bridge.submit(job(10))
        wait_for(lambda: bridge.status().in_flight == 1, 30, "job 10 not sent")
        proxy.set_upstream(None)  # the connection breaks while job 10 is at the service
        wait_for(lambda: rec.lost, 60, "the frame in flight was not reported lost")
        assert rec.lost[0][0] == ["10"] and "UNAVAILABLE" in rec.lost[0][1]
        wait_for(lambda: bridge.status().state in (ConnectionState.RECONNECTING, ConnectionState.CONNECTING), 30, "?")
        for i in range(11, 31):  # while it is gone: one slot, the newest pair
            bridge.submit(job(i))
        wait_for(lambda: rec.skipped == [str(i) for i in range(11, 30)], 30, lambda: f"skipped {rec.skipped}")
        assert bridge.status().pending == 1 and bridge.status().in_flight == 0
        first.stop()
        second = start(tmp_path, "second", delay="0.0")
        proxy.set_upstream(second.grpc_port)
        wait_for(lambda: rec.results, 120, lambda: f"no answer after the restart; states {rec.states}")
        ((j, r),) = rec.results
        assert j.context == 30 and r.ok and np.array_equal(r.disparity, pair(30)[0][..., 0].astype(np.float32))
        assert bridge.status().connections == 2
        assert rec.states.count(ConnectionState.CONNECTED) == 2
    finally:
        bridge.stop()
        first.stop()
        if second is not None:
            second.stop()


def test_a_frame_unanswered_too_long_is_reported_once_and_a_quick_one_never(tmp_path: Path, proxy: TcpProxy) -> None:
    """on_stall: called from the link's loop when a frame is still unanswered stall_after_s after
    it was sent (the depth status's "stalled"), with two frames in flight (identity, not ==)."""
    service = start(tmp_path, "slow", delay="1.5")
    proxy.set_upstream(service.grpc_port)
    rec = Recorder()
    stalls: list[float] = []
    config = ServiceConfig(target=proxy.target, plaintext=True, max_in_flight=2)
    bridge = ServiceBridge(config, rec.result, rec.skip, rec.lose, rec.state,
                           on_stall=lambda: stalls.append(bridge.status().waiting_s), stall_after_s=0.5)  # fmt: skip
    bridge.start()
    try:
        wait_for(lambda: bridge.status().state == ConnectionState.CONNECTED, 60, "never connected")
        bridge.submit(job(40))
        wait_for(lambda: bridge.status().in_flight == 1, 30, "job 40 not sent")
        bridge.submit(job(41))
        wait_for(lambda: len(rec.results) == 2, 60, "no answers")
        assert len(stalls) == 2 and all(s >= 0.5 for s in stalls), stalls  # each frame once, after 0.5 s
        bridge.stall_after_s = 5.0
        bridge.submit(job(42))
        wait_for(lambda: len(rec.results) == 3, 60, "no third answer")
        assert len(stalls) == 2  # answered within its 5 s: no stall
    finally:
        bridge.stop()
        service.stop()


def test_refused_first_attempts_are_a_start_until_the_grace_ends() -> None:
    """A service started with the node refuses the first attempts: first_connecting stays true
    (the depth status's WARN "connecting") while the link retries, until connect_timeout_s pass
    without a connection; then on_stall tells the node once, and it is false."""
    import socket
    import time

    with socket.create_server(("127.0.0.1", 0)) as probe:
        refused = f"127.0.0.1:{probe.getsockname()[1]}"  # closed again: nothing listens there
    rec = Recorder()
    ends: list[float] = []
    config = ServiceConfig(target=refused, plaintext=True, reconnect_initial_s=0.2, reconnect_max_s=0.4,
                           connect_timeout_s=3.0)  # fmt: skip
    bridge = ServiceBridge(config, rec.result, rec.skip, rec.lose, rec.state,
                           on_stall=lambda: ends.append(time.perf_counter()))  # fmt: skip
    started = time.perf_counter()
    bridge.start()
    try:
        wait_for(lambda: ConnectionState.RECONNECTING in rec.states, 30, "no refused attempt")
        status = bridge.status()
        assert status.connections == 0 and "UNAVAILABLE" in status.last_error, status
        assert status.first_connecting or time.perf_counter() - started >= 3.0
        wait_for(lambda: ends, 30, "the grace's end was not reported")
        assert ends[0] - started >= 3.0 - 0.05 and not bridge.status().first_connecting
        time.sleep(0.5)
        assert len(ends) == 1
    finally:
        bridge.stop()
