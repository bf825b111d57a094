"""Balancing over replicas from the client: a target that names two servers spreads unary calls
over both (round_robin), stopping one server while calls flow costs no call, and UNAVAILABLE is
retried with back-off (the service config's retry policy), on the next replica and with the
whole request replayed. The servers are the real front-end over the numpy fake predictor (its
disparity is the left image's red channel) and, for the retries, an in-process gRPC server
that answers UNAVAILABLE on purpose."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest

from service.client import Frame, StereoClient, StereoClientError
from service.client.grpc_client import channel_options
from service.wire.messages import map_message
from service.wire.stubs import SERVICE_NAME, pb
from tests.service.fakes import fake_server, pair
from tests.service.helpers import ServiceProcess, metric

pytestmark = pytest.mark.slow


def predict_calls(server: ServiceProcess) -> float:
    """Predict calls this server answered OK (its own metrics)."""
    return metric(server.metrics(), "cfnet_requests_total", transport="grpc", method="Predict", status="OK")


def _start_two(root: Path) -> list[ServiceProcess]:
    procs = []
    for i in range(2):
        (root / f"s{i}").mkdir()
        procs.append(fake_server(root / f"s{i}", fake_delay_s="0.05"))
    for proc in procs:
        proc.wait_ready()
    return procs


@pytest.fixture(scope="module")
def servers(tmp_path_factory: pytest.TempPathFactory) -> Iterator[list[ServiceProcess]]:
    """Two replicas for the tests that leave them running."""
    procs = _start_two(tmp_path_factory.mktemp("replicas"))
    try:
        yield procs
    finally:
        for proc in procs:
            assert proc.stop() == 0, proc.log()


@pytest.fixture
def doomed(tmp_path: Path) -> Iterator[list[ServiceProcess]]:
    """Two replicas of which the test stops one."""
    procs = _start_two(tmp_path)
    try:
        yield procs
    finally:
        for proc in procs:
            proc.stop()


def ipv4_target(servers: list[ServiceProcess]) -> str:
    return "ipv4:" + ",".join(s.grpc_target for s in servers)


def check(result: Any, marker: int) -> None:
    assert result.ok, result
    assert np.array_equal(result.disparity, pair(marker)[0][..., 0].astype(np.float32))


def test_calls_reach_both_replicas(servers: list[ServiceProcess]) -> None:
    before = [predict_calls(s) for s in servers]
    with StereoClient(ipv4_target(servers), plaintext=True) as client:
        for i in range(12):
            check(client.predict(Frame(*pair(400 + i), frame_id=str(i)), timeout=60), 400 + i)
    served = [predict_calls(s) - b for s, b in zip(servers, before, strict=True)]
    # round robin over both once both connected (the first call or two may find one still connecting)
    assert sum(served) == 12 and min(served) >= 3, f"Predict calls per server: {served}"
    # pick_first sends everything to one
    before = [predict_calls(s) for s in servers]
    with StereoClient(ipv4_target(servers), plaintext=True, load_balancing="pick_first") as client:
        for i in range(4):
            check(client.predict(Frame(*pair(420 + i)), timeout=60), 420 + i)
    served = [predict_calls(s) - b for s, b in zip(servers, before, strict=True)]
    assert sorted(served) == [0, 4], served


def test_dns_target_resolves_and_answers(servers: list[ServiceProcess]) -> None:
    port = servers[0].grpc_target.rsplit(":", 1)[1]
    # localhost may resolve to ::1 as well, where nothing listens: round robin uses what connects
    with StereoClient(f"dns:///localhost:{port}", plaintext=True) as client:
        for i in range(3):
            check(client.predict(Frame(*pair(430 + i)), timeout=60), 430 + i)


def test_stopping_one_replica_costs_no_unary_call(doomed: list[ServiceProcess]) -> None:
    """Calls flow from two threads; one server gets SIGTERM and drains: calls in flight finish,
    its GOAWAY takes it out of the round robin before new calls are sent (no retry is even
    needed for this; the retry policy covers the replicas that answer UNAVAILABLE, below)."""
    servers = doomed
    stopped, survivor = servers
    results: list[tuple[int, Any]] = []
    errors: list[BaseException] = []
    done = threading.Event()

    def caller(client: StereoClient, start: int) -> None:
        i = start
        while not done.is_set():
            try:
                results.append((i, client.predict(Frame(*pair(i), frame_id=str(i)), timeout=60)))
            except StereoClientError as exc:
                errors.append(exc)
            i += 2

    with StereoClient(ipv4_target(servers), plaintext=True) as client, ThreadPoolExecutor(2) as pool:
        jobs = [pool.submit(caller, client, start) for start in (500, 501)]
        end = time.monotonic() + 60
        while len(results) < 10 and time.monotonic() < end:
            time.sleep(0.05)
        assert predict_calls(stopped) > 0 and predict_calls(survivor) > 0  # both were serving
        assert stopped.stop() == 0, stopped.log()
        after_stop = len(results)
        before = predict_calls(survivor)
        while len(results) < after_stop + 10 and time.monotonic() < end:
            time.sleep(0.05)
        done.set()
        for job in jobs:
            job.result(timeout=120)
    assert not errors, errors
    assert len(results) >= after_stop + 10, (len(results), after_stop)
    for marker, result in results:
        check(result, marker)
    assert predict_calls(survivor) - before >= 10


# ----------------------------------------------------------------------------- the retry policy


class FlakyServer:
    """An in-process gRPC server whose Predict answers UNAVAILABLE ``failures`` times per frame
    id before answering OK: the client's retry policy is seen from the server side."""

    def __init__(self, failures: int, code: grpc.StatusCode = grpc.StatusCode.UNAVAILABLE) -> None:
        self.failures = failures
        self.code = code
        self.attempts: dict[str, int] = {}
        self.sizes: list[int] = []
        self.server = grpc.server(ThreadPoolExecutor(max_workers=2), options=channel_options())
        handler = grpc.unary_unary_rpc_method_handler(
            self._predict,
            request_deserializer=pb.PredictRequest.FromString,
            response_serializer=pb.PredictResponse.SerializeToString,
        )
        self.server.add_generic_rpc_handlers([grpc.method_handlers_generic_handler(SERVICE_NAME, {"Predict": handler})])
        self.port = self.server.add_insecure_port("127.0.0.1:0")
        self.server.start()

    def _predict(self, request: Any, context: grpc.ServicerContext) -> Any:
        frame_id = request.frame.frame_id
        self.attempts[frame_id] = self.attempts.get(frame_id, 0) + 1
        self.sizes.append(request.ByteSize())
        if self.attempts[frame_id] <= self.failures:
            context.abort(self.code, "not now")
        zeros = np.zeros((64, 64), np.float32)
        result = pb.FrameResult(
            frame_id=frame_id, status=pb.FRAME_STATUS_OK, disparity=map_message(zeros), uncertainty=map_message(zeros)
        )
        return pb.PredictResponse(result=result)

    def close(self) -> None:
        self.server.stop(grace=None)


def big_frame(frame_id: str) -> Frame:
    """1.5 MB of raw pixels: more than gRPC's default retry buffer (256 KiB)."""
    rng = np.random.default_rng(0)
    return Frame(rng.integers(0, 256, (512, 512, 3), np.uint8), rng.integers(0, 256, (512, 512, 3), np.uint8), frame_id)


def test_unavailable_is_retried_with_the_request_replayed() -> None:
    flaky = FlakyServer(failures=2)
    try:
        target = f"127.0.0.1:{flaky.port}"
        with StereoClient(target, plaintext=True) as client:  # 3 attempts by default
            assert client.predict(big_frame("a"), timeout=60).ok
        assert flaky.attempts["a"] == 3 and len(set(flaky.sizes)) == 1 and flaky.sizes[0] > 1_500_000
        with StereoClient(target, plaintext=True, max_attempts=1) as client, pytest.raises(StereoClientError) as info:
            client.predict(big_frame("b"), timeout=60)
        assert info.value.code == "UNAVAILABLE" and flaky.attempts["b"] == 1
        # why the client sizes the retry buffer: with gRPC's default a big request is not replayed
        options = [o for o in channel_options() if o[0] != "grpc.per_rpc_retry_buffer_size"]
        with grpc.insecure_channel(target, options=options) as channel:
            call = channel.unary_unary(
                f"/{SERVICE_NAME}/Predict", request_serializer=pb.PredictRequest.SerializeToString,
                response_deserializer=pb.PredictResponse.FromString,
            )  # fmt: skip
            from service.wire.messages import frame_message

            with pytest.raises(grpc.RpcError) as raw:
                call(pb.PredictRequest(frame=frame_message(big_frame("c"))), timeout=60)
        assert raw.value.code() == grpc.StatusCode.UNAVAILABLE and flaky.attempts["c"] == 1
    finally:
        flaky.close()


def test_a_server_side_cancel_is_retried() -> None:
    # what a stopping replica gives a call that reached it as its gRPC server stopped
    flaky = FlakyServer(failures=1, code=grpc.StatusCode.CANCELLED)
    try:
        with StereoClient(f"127.0.0.1:{flaky.port}", plaintext=True) as client:
            assert client.predict(big_frame("x"), timeout=60).ok
        assert flaky.attempts["x"] == 2
        # other failures are the caller's to see: an invalid frame is not resent
        invalid = FlakyServer(failures=1, code=grpc.StatusCode.INVALID_ARGUMENT)
        try:
            with StereoClient(f"127.0.0.1:{invalid.port}", plaintext=True) as client, pytest.raises(StereoClientError):
                client.predict(big_frame("y"), timeout=60)
            assert invalid.attempts["y"] == 1
        finally:
            invalid.close()
    finally:
        flaky.close()


def test_a_replica_answering_unavailable_costs_no_call(servers: list[ServiceProcess]) -> None:
    """One replica answers every Predict with UNAVAILABLE (as one with no worker ready does):
    with the retry policy each such call is retried on the next replica; without it, it fails."""
    broken = FlakyServer(failures=10**6)
    try:
        target = f"ipv4:127.0.0.1:{broken.port},{servers[0].grpc_target}"
        before = predict_calls(servers[0])
        with StereoClient(target, plaintext=True) as client:
            for i in range(6):
                check(client.predict(Frame(*pair(600 + i), frame_id=f"r{i}"), timeout=60), 600 + i)
        assert predict_calls(servers[0]) - before == 6
        assert sum(broken.attempts.values()) >= 1, "round robin never tried the broken replica"
        failed = 0
        with StereoClient(target, plaintext=True, max_attempts=1) as client:
            for i in range(6):
                try:
                    client.predict(Frame(*pair(610 + i), frame_id=f"n{i}"), timeout=60)
                except StereoClientError as exc:
                    assert exc.code == "UNAVAILABLE"
                    failed += 1
        assert failed >= 2, f"{failed} of 6 calls failed without retries"
    finally:
        broken.close()
