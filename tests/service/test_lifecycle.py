"""The front-end process's life: ports it binds itself and reports, and a drain that finishes
every request the server had begun to receive (HTTP and gRPC), over the numpy fake model."""

from __future__ import annotations

import asyncio
import http.client
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest

from service.server import write_port_file
from service.wire.messages import image_message
from service.wire.stubs import SERVICE_NAME, pb
from tests.service.fakes import FAKE_SERVER, fake_server, pair, ran
from tests.service.helpers import BASE_ENV, REPO, ServiceProcess, encode, load_npz, metric, pair_files

DRAINING_LOG = "draining: refusing new requests"


def _frame(marker_id: int) -> pb.StereoFrame:
    left, right = pair(marker_id)
    return pb.StereoFrame(frame_id=f"f{marker_id}", left=image_message(left), right=image_message(right))


def _predict_request(marker_id: int) -> bytes:
    return bytes(pb.PredictRequest(frame=_frame(marker_id)).SerializeToString())


def _sequence_request(marker_id: int) -> bytes:
    return bytes(pb.PredictSequenceRequest(frame=_frame(marker_id)).SerializeToString())


def _disparity(result: pb.FrameResult) -> np.ndarray:
    return np.frombuffer(result.disparity.data, "<f4").reshape(result.disparity.height, result.disparity.width)


def _wait_for_log(proc: ServiceProcess, text: str, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while text not in proc.log():
        assert time.monotonic() < end, f"{text!r} not in the log after {timeout} s:\n{proc.log()}"
        assert proc.proc.poll() is None or text in proc.log(), proc.log()
        time.sleep(0.02)


def _wait_until(condition: Callable[[], bool], timeout: float = 120.0) -> None:
    end = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < end, f"not true after {timeout} s"
        time.sleep(0.02)


# ----------------------------------------------------------------------------- ports


def test_port_file_is_replaced_whole(tmp_path: Path) -> None:
    path = tmp_path / "ports.json"
    write_port_file(path, {"pid": 1, "http_port": 80})
    write_port_file(path, {"pid": os.getpid(), "http_port": 8080, "grpc_port": 50051})
    assert json.loads(path.read_text()) == {"pid": os.getpid(), "http_port": 8080, "grpc_port": 50051}
    assert [p.name for p in tmp_path.iterdir()] == ["ports.json"]  # no temporary file left behind


def test_servers_started_together_bind_distinct_ports_and_answer(tmp_path: Path) -> None:
    """Several servers, all on port 0, started at the same moment: each binds its own ports."""
    dirs = [tmp_path / f"s{i}" for i in range(4)]
    for folder in dirs:
        folder.mkdir()
    procs: list[ServiceProcess] = []
    try:
        procs.extend(fake_server(folder, fake_delay_s="0.05") for folder in dirs)  # no wait in between
        for proc in procs:
            proc.wait_ready()
        ports = [p for proc in procs for p in (proc.port, proc.grpc_port)]
        assert len(set(ports)) == len(ports) and all(p > 0 for p in ports), ports
        for i, proc in enumerate(procs):
            reported = json.loads(proc.port_file.read_text())
            want = {"pid": proc.pid, "host": "127.0.0.1", "http_port": proc.port, "grpc_port": proc.grpc_port}
            assert reported == want
            assert f"listening: HTTP 127.0.0.1:{proc.port}, gRPC 127.0.0.1:{proc.grpc_port}" in proc.log()
            left, right = pair(200 + i)
            r = proc.client.post("/disparity", files=pair_files(left, right))
            assert r.status_code == 200, r.text
            np.testing.assert_array_equal(load_npz(r.content)["disparity"], left[..., 0].astype(np.float32))
            with grpc.insecure_channel(proc.grpc_target) as channel:  # bytes in, bytes out
                reply = channel.unary_unary(f"/{SERVICE_NAME}/Predict")(_predict_request(210 + i), timeout=120)
            result = pb.PredictResponse.FromString(reply).result
            assert result.status == pb.FRAME_STATUS_OK and result.frame_id == f"f{210 + i}", result
            np.testing.assert_array_equal(_disparity(result), pair(210 + i)[0][..., 0].astype(np.float32))
        for i, proc in enumerate(procs):  # each answer came from that server's own worker (+ its warm-up)
            assert ran(proc) & {m for j in range(len(procs)) for m in (200 + j, 210 + j)} == {200 + i, 210 + i}
    finally:
        codes = [proc.stop() for proc in procs]
    assert codes == [0] * len(procs), [proc.log() for proc in procs]
    assert not any(proc.port_file.exists() for proc in procs)  # removed at exit


def test_an_unwritable_port_file_stops_the_server(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CFNET_")}
    env.update(BASE_ENV, CFNET_HTTP_PORT="0", CFNET_GRPC_PORT="0", CFNET_HOST="127.0.0.1", PYTHONPATH=str(REPO))
    env.update(CFNET_PORT_FILE=str(tmp_path / "missing-dir" / "ports.json"), CFNET_WARMUP_WIDTH="64")
    done = subprocess.run(
        [sys.executable, *FAKE_SERVER], cwd=REPO, env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 1, done.stdout + done.stderr
    assert re.search(r"cannot write the port file .*missing-dir/ports\.json", done.stdout + done.stderr)


# ----------------------------------------------------------------------------- drain


def _multipart(left: np.ndarray, right: np.ndarray, boundary: str) -> bytes:
    parts = []
    for name, image in (("left", left), ("right", right)):
        head = (
            f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="{name}.png"\r\n'
            "Content-Type: image/png\r\n\r\n"
        )
        parts.append(head.encode() + encode(image) + b"\r\n")
    return b"".join(parts) + f"--{boundary}--\r\n".encode()


def test_sigterm_while_a_body_is_still_arriving_finishes_that_request(tmp_path: Path) -> None:
    """The request's headers and half its body reached the server before SIGTERM; the rest
    arrives after the drain began. It was accepted, so it is answered (not 503 draining)."""
    proc = fake_server(tmp_path, fake_delay_s="0.1")
    conn: http.client.HTTPConnection | None = None
    try:
        proc.wait_ready()
        left, right = pair(300)
        boundary = "cfnet-slow-upload"
        body = _multipart(left, right, boundary)
        half = len(body) // 2
        conn = http.client.HTTPConnection("127.0.0.1", proc.port, timeout=120)
        conn.putrequest("POST", "/disparity")
        conn.putheader("Content-Type", f"multipart/form-data; boundary={boundary}")
        conn.putheader("Content-Length", str(len(body)))
        conn.putheader("X-Request-ID", "slow-upload")
        conn.endheaders(body[:half])
        end = time.monotonic() + 60
        while metric(proc.metrics(), "cfnet_requests_in_flight") < 1:  # the app has the request
            assert time.monotonic() < end, "the slow upload never reached the app"
            time.sleep(0.02)
        proc.proc.send_signal(signal.SIGTERM)
        _wait_for_log(proc, DRAINING_LOG)
        assert "finishing 1 accepted" in proc.log()
        # Meanwhile a new request is refused: 503 draining, or no longer listening at all.
        late_left, late_right = pair(301)
        with httpx.Client(base_url=proc.url, timeout=30) as fresh:
            for path, files in (("/readyz", None), ("/disparity", pair_files(late_left, late_right))):
                try:
                    r = fresh.get(path) if files is None else fresh.post(path, files=files)
                except httpx.TransportError:
                    continue
                assert r.status_code == 503, (path, r.status_code, r.text)
                assert r.json()["error"] == ("not_ready" if files is None else "draining"), r.text
        conn.send(body[half:])
        response = conn.getresponse()
        content = response.read()
        assert response.status == 200, content
        assert response.getheader("X-Request-ID") == "slow-upload"
        arrays = load_npz(content)
        np.testing.assert_array_equal(arrays["disparity"], left[..., 0].astype(np.float32))
        np.testing.assert_array_equal(arrays["uncertainty"], right[..., 1].astype(np.float32))
        assert proc.proc.wait(timeout=120) == 0, proc.log()
        assert ran(proc) & {300, 301} == {300}  # the late request never reached the model
    finally:
        if conn is not None:
            conn.close()
        proc.stop()


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.mark.anyio
async def test_sigterm_finishes_a_sequence_call_that_arrived_before_it(tmp_path: Path) -> None:
    """A PredictSequence call reached the server before SIGTERM, its frames come after the drain
    began: the call was accepted, so every frame is answered, while a new call is refused."""
    proc = fake_server(tmp_path, fake_delay_s="0.1")
    try:
        await asyncio.to_thread(proc.wait_ready)
        async with grpc.aio.insecure_channel(proc.grpc_target) as channel:
            call = channel.stream_unary(f"/{SERVICE_NAME}/PredictSequence")()
            # the handler runs (admitted) once its first frame has run; headers come only with the answer
            await call.write(_sequence_request(400))
            await asyncio.to_thread(_wait_until, lambda: 400 in ran(proc))
            proc.proc.send_signal(signal.SIGTERM)
            await asyncio.to_thread(_wait_for_log, proc, DRAINING_LOG)
            assert "finishing 1 accepted" in proc.log()
            predict = channel.unary_unary(f"/{SERVICE_NAME}/Predict")
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await predict(_predict_request(401), timeout=30)
            # Refused by the draining server itself (it serves on until the admitted call ends),
            # with the status robots retry elsewhere, not grpc's CANCELLED of a stopping server.
            assert info.value.code() == grpc.StatusCode.UNAVAILABLE, info.value
            assert dict(info.value.trailing_metadata() or ())["cfnet-error"] == "draining"
            for marker_id in (402, 403):  # sent after the drain began
                await call.write(_sequence_request(marker_id))
            await call.done_writing()
            response = pb.PredictSequenceResponse.FromString(await asyncio.wait_for(call, 120))
        assert [r.frame_id for r in response.results] == ["f400", "f402", "f403"]
        assert [r.status for r in response.results] == [pb.FRAME_STATUS_OK] * 3, response.results
        for result, marker_id in zip(response.results, (400, 402, 403), strict=True):
            np.testing.assert_array_equal(_disparity(result), pair(marker_id)[0][..., 0].astype(np.float32))
        assert await asyncio.to_thread(proc.proc.wait, 120) == 0, proc.log()
        assert ran(proc) & {400, 401, 402, 403} == {400, 402, 403}
    finally:
        await asyncio.to_thread(proc.stop)


def test_sigterm_turns_readiness_off_then_serves_for_the_shutdown_delay(tmp_path: Path) -> None:
    """shutdown_delay_s: readiness (HTTP and gRPC health) goes off at SIGTERM, but requests that
    still come while load balancers catch up are served, over HTTP and gRPC; only then the drain
    refuses new ones."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    proc = fake_server(tmp_path, fake_delay_s="0.05", shutdown_delay_s="10")
    try:
        proc.wait_ready()
        channel = grpc.insecure_channel(proc.grpc_target)
        health = health_pb2_grpc.HealthStub(channel)
        predict = channel.unary_unary(f"/{SERVICE_NAME}/Predict")
        check = health_pb2.HealthCheckRequest(service=SERVICE_NAME)
        assert health.Check(check, timeout=30).status == health_pb2.HealthCheckResponse.SERVING
        t_signal = time.monotonic()
        proc.proc.send_signal(signal.SIGTERM)
        with httpx.Client(base_url=proc.url, timeout=30) as client:
            _wait_until(lambda: client.get("/readyz").status_code == 503, timeout=30)
            assert "shutting down" in client.get("/readyz").json()["detail"]
            assert health.Check(check, timeout=30).status == health_pb2.HealthCheckResponse.NOT_SERVING
            # still served: a new HTTP request and a new gRPC call after the signal
            left, right = pair(310)
            r = client.post("/disparity", files=pair_files(left, right))
            assert r.status_code == 200, r.text
            np.testing.assert_array_equal(load_npz(r.content)["disparity"], left[..., 0].astype(np.float32))
            answer = pb.PredictResponse.FromString(predict(_predict_request(311), timeout=30))
            assert answer.result.status == pb.FRAME_STATUS_OK
            assert time.monotonic() - t_signal < 10, "the checks took longer than the delay: inconclusive"
            assert DRAINING_LOG not in proc.log()
            _wait_for_log(proc, DRAINING_LOG, timeout=60)  # then the drain refuses
            try:
                late = client.post("/disparity", files=pair_files(*pair(312)))
                assert late.status_code == 503 and late.json()["error"] == "draining", late.text
            except httpx.TransportError:
                pass  # or no longer listening at all
        channel.close()
        assert proc.proc.wait(timeout=120) == 0, proc.log()
        assert ran(proc) & {310, 311, 312} == {310, 311}
    finally:
        proc.stop()


def test_grpc_listens_only_once_a_worker_is_ready(tmp_path: Path) -> None:
    """During the warm-up HTTP answers (readiness 503, metrics) but gRPC is not listening yet: a
    starting or restarted replica refuses gRPC connections, which proxies resend elsewhere,
    rather than answering UNAVAILABLE inside a 200 response that no proxy can resend."""
    proc = fake_server(tmp_path, fake_delay_s="6")  # the warm-up forward takes 6 s
    try:
        _wait_for_log(proc, "HTTP listening on", timeout=120)
        found = re.search(r"HTTP listening on 127\.0\.0\.1:(\d+)", proc.log())
        assert found, proc.log()
        warming = httpx.get(f"http://127.0.0.1:{found.group(1)}/readyz", timeout=30, trust_env=False)
        if DRAINING_LOG not in proc.log() and "ready on" not in proc.log():
            assert warming.status_code == 503, warming.text
            assert "gRPC listening" not in proc.log() and not proc.port_file.exists()
        proc.wait_ready()
        log = proc.log()
        assert log.index("worker 0 ready on") < log.index("gRPC listening on"), log
        with grpc.insecure_channel(proc.grpc_target) as channel:
            answer = channel.unary_unary(f"/{SERVICE_NAME}/Predict")(_predict_request(320), timeout=60)
        assert pb.PredictResponse.FromString(answer).result.status == pb.FRAME_STATUS_OK
    finally:
        proc.stop()


def test_the_lifecycle_goes_through_its_states_in_order(tmp_path: Path) -> None:
    """service.server.Lifecycle: starting -> serving (gRPC listens) -> leaving (the shutdown delay)
    -> draining -> stopped, each once, as its log says."""
    proc = fake_server(tmp_path, fake_delay_s="0.05", shutdown_delay_s="1")
    try:
        proc.wait_ready()
        proc.proc.send_signal(signal.SIGTERM)
        assert proc.proc.wait(timeout=120) == 0, proc.log()
        moves = re.findall(r"lifecycle: (\w+) -> (\w+)", proc.log())
        assert moves == [("starting", "serving"), ("serving", "leaving"), ("leaving", "draining"),
                         ("draining", "stopped")], proc.log()  # fmt: skip
    finally:
        proc.stop()
