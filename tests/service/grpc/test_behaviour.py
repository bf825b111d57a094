"""gRPC behaviour on the real front-end process over a worker running the numpy fake predictor:
order, batching, skipping, per-frame errors, deadlines, overload, cancellation, a killed worker,
bad messages and a draining SIGTERM. The fake's maps identify each pair exactly (disparity is
the left image's red channel) and it logs the marker of every pair it ran."""

from __future__ import annotations

import asyncio
import os
import signal
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from service.client import AsyncStereoClient, Frame, StereoClientError
from service.client.grpc_client import channel_options
from service.wire.messages import image_message
from service.wire.stubs import SERVICE_NAME, pb
from tests.service.fakes import MAX_MESSAGE, fake_server, pair, ran
from tests.service.helpers import ServiceProcess, encode, metric

pytestmark = pytest.mark.anyio


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    proc = fake_server(tmp_path_factory.mktemp("grpc-fake"))
    try:
        proc.wait_ready()
        yield proc
    finally:
        assert proc.stop() == 0, proc.log()


def frame(marker_id: int, **kw: Any) -> Frame:
    left, right = pair(marker_id)
    return Frame(left, right, frame_id=f"f{marker_id}", **kw)


def check_maps(result: Any, marker_id: int) -> None:
    left, right = pair(marker_id)
    assert result.ok, (result.error_code, result.error_message, result.skip_reason)
    assert np.array_equal(result.disparity, left[..., 0].astype(np.float32))
    assert np.array_equal(result.uncertainty, right[..., 1].astype(np.float32))


async def test_stream_answers_every_frame_in_order_in_batches(server: ServiceProcess) -> None:
    async with AsyncStereoClient(server.grpc_target, plaintext=True) as client:
        results = [r async for r in client.stream_predict([frame(i) for i in range(1, 9)])]
    assert [r.frame_id for r in results] == [f"f{i}" for i in range(1, 9)]
    assert [r.index for r in results] == list(range(8))
    for i, r in enumerate(results, start=1):
        check_maps(r, i)
    assert max(r.metadata.batch_size for r in results) > 1
    assert all(r.metadata.request_id.endswith(f":{r.index}") for r in results)


async def wait_ran(server: ServiceProcess, markers: set[int], timeout: float = 120.0) -> None:
    """Wait until the fake model has run every pair of ``markers``."""
    end = time.monotonic() + timeout
    while not markers <= ran(server):
        assert time.monotonic() < end, f"{sorted(markers - ran(server))} did not run within {timeout} s"
        await asyncio.sleep(0.05)


async def wait_batches(server: ServiceProcess, at_least: float) -> None:
    """Wait until ``at_least`` batches have been handed to the worker (counted at dispatch)."""
    await asyncio.to_thread(server.wait_metric, "cfnet_batch_size_count", at_least)


async def test_sequence_batches_as_frames_arrive(server: ServiceProcess) -> None:
    async def frames() -> AsyncIterator[Frame]:
        for i in range(10, 16):
            yield frame(i)
        # Computed while the upload goes on: all six have run before the stream's last frame is
        # even sent (a server that only computed at the end would never get here).
        await wait_ran(server, set(range(10, 16)))
        yield frame(16)

    async with AsyncStereoClient(server.grpc_target, plaintext=True) as client:
        results = await client.predict_sequence(frames())
    assert [r.frame_id for r in results] == [f"f{i}" for i in range(10, 17)]
    for i, r in enumerate(results, start=10):
        check_maps(r, i)
    assert max(r.metadata.batch_size for r in results) > 1
    assert results[-1].metadata.batch_size == 1  # the last frame alone, not 7 at the end


async def test_a_bad_frame_is_answered_and_the_stream_goes_on(server: ServiceProcess) -> None:
    left, right = pair(20)
    bad = [
        Frame(b"not an image", encode(right), frame_id="junk"),
        Frame(left, right[:, :100], frame_id="mismatch"),
        Frame(left[:32], right[:32], frame_id="small"),
        Frame(left, right, frame_id="neg", focal_px=-1.0, baseline_m=0.1),
        Frame(left, right, frame_id="timeout", timeout_s=1e9),
    ]
    frames = [frame(21), *bad, frame(22)]
    async with AsyncStereoClient(server.grpc_target, plaintext=True) as client:
        results = [r async for r in client.stream_predict(frames)]
    assert [r.frame_id for r in results] == [f.frame_id for f in frames]
    check_maps(results[0], 21)
    check_maps(results[-1], 22)
    got = {r.frame_id: (r.status, r.error_code, r.error_reason) for r in results[1:-1]}
    assert got == {
        "junk": ("error", "INVALID_ARGUMENT", "bad_image"),
        "mismatch": ("error", "INVALID_ARGUMENT", "image_size_mismatch"),
        "small": ("error", "INVALID_ARGUMENT", "image_too_small"),
        "neg": ("error", "INVALID_ARGUMENT", "invalid_parameter"),
        "timeout": ("error", "INVALID_ARGUMENT", "invalid_parameter"),
    }
    assert all(r.error_message for r in results[1:-1])


async def test_garbage_and_missing_fields_inside_a_stream(server: ServiceProcess) -> None:
    left, right = pair(23)
    good = pb.StreamPredictRequest(
        frame=pb.StereoFrame(frame_id="ok", left=image_message(left), right=image_message(right))
    )
    wrong_shape = pb.StreamPredictRequest(frame=pb.StereoFrame(frame_id="shape", left=image_message(left)))
    wrong_shape.frame.right.raw.height, wrong_shape.frame.right.raw.width = 64, 128
    wrong_shape.frame.right.raw.channels, wrong_shape.frame.right.raw.data = 3, b"\x00" * 100
    messages = [b"\xff\xfe garbage", pb.StreamPredictRequest().SerializeToString(), wrong_shape.SerializeToString()]
    messages.append(good.SerializeToString())
    async with grpc.aio.insecure_channel(server.grpc_target) as channel:
        call = channel.stream_stream(f"/{SERVICE_NAME}/StreamPredict")(iter(messages))
        answers = [pb.StreamPredictResponse.FromString(a).result async for a in call]
        assert await call.code() == grpc.StatusCode.OK
    assert [a.index for a in answers] == [0, 1, 2, 3]
    assert [a.status for a in answers] == [pb.FRAME_STATUS_ERROR] * 3 + [pb.FRAME_STATUS_OK]
    assert {a.error.code for a in answers[:3]} == {grpc.StatusCode.INVALID_ARGUMENT.value[0]}
    assert "does not parse" in answers[0].error.message and "frame is missing" in answers[1].error.message
    assert "needs" in answers[2].error.message


async def test_unary_garbage_oversize_and_missing(server: ServiceProcess) -> None:
    async with grpc.aio.insecure_channel(server.grpc_target, options=channel_options(8 * MAX_MESSAGE)) as channel:
        predict = channel.unary_unary(f"/{SERVICE_NAME}/Predict")
        for payload in (b"\x0a\xff\xff\xff\xff\x0f", b"", b"\x0a\x00"):
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await predict(payload)
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (payload, info.value.details())
        big = np.zeros((800, 1000, 3), np.uint8)  # 2.4 MB each: over the 2 MiB message limit
        request = pb.PredictRequest(frame=pb.StereoFrame(left=image_message(big), right=image_message(big)))
        with pytest.raises(grpc.aio.AioRpcError) as info:
            await predict(request.SerializeToString())
        assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    async with AsyncStereoClient(server.grpc_target, plaintext=True) as client:
        check_maps(await client.predict(frame(24)), 24)


async def test_skip_policy_skips_only_when_outpaced(server: ServiceProcess) -> None:
    before = server.metrics()
    async with AsyncStereoClient(server.grpc_target, plaintext=True) as client:
        fast = [r async for r in client.stream_predict([frame(i, skip_stale=True) for i in range(30, 46)])]
        assert [r.index for r in fast] == list(range(16))
        skipped = [r for r in fast if r.status == "skipped"]
        assert skipped and all("stale" in r.skip_reason for r in skipped)
        assert fast[-1].ok  # the newest frame is never stale
        for r in fast:
            if r.ok:
                check_maps(r, int(r.frame_id[1:]))
        assert not (ran(server) & {int(r.frame_id[1:]) for r in skipped})  # skipped never reached the model

        # In lock-step (next frame only after the answer) nothing is ever skipped.
        answered: asyncio.Queue[None] = asyncio.Queue()

        async def paced() -> AsyncIterator[Frame]:
            for i in range(50, 55):
                yield frame(i, skip_stale=True)
                await answered.get()

        slow = []
        async for r in client.stream_predict(paced()):
            slow.append(r)
            answered.put_nowait(None)
    assert [r.status for r in slow] == ["ok"] * 5
    after = server.metrics()
    counted = metric(
        after, "cfnet_skipped_frames_total", transport="grpc", method="StreamPredict", reason="stale"
    ) - metric(before, "cfnet_skipped_frames_total", transport="grpc", method="StreamPredict", reason="stale")
    assert counted == len(skipped)


async def test_deadlines_drop_queued_frames_before_the_model(server: ServiceProcess) -> None:
    before = server.metrics()
    async with AsyncStereoClient(server.grpc_target, plaintext=True) as client:
        busy = asyncio.ensure_future(client.predict(frame(60)))
        await wait_batches(server, metric(before, "cfnet_batch_size_count") + 1)  # frame 60 is in the worker now
        # Both expire while queued behind frame 60: the frame's timeout_s and the call's own gRPC deadline.
        late = await asyncio.gather(
            client.predict(frame(61, timeout_s=0.1)), client.predict(frame(62), timeout=0.1), return_exceptions=True
        )
        assert all(isinstance(e, StereoClientError) and e.code == "DEADLINE_EXCEEDED" for e in late), late
        assert isinstance(late[0], StereoClientError) and late[0].reason == "deadline_exceeded"
        check_maps(await busy, 60)
        # Frame 63 queues after 61 and 62 (one shape, first in first out): had they not been
        # dropped, they would have run by the time it is answered.
        check_maps(await client.predict(frame(63)), 63)
        assert {60, 63} <= ran(server) and not ({61, 62} & ran(server))
    after = server.metrics()
    assert metric(after, "cfnet_deadline_expired_total") - metric(before, "cfnet_deadline_expired_total") >= 1


async def test_cancelled_call_frees_its_queued_frames(server: ServiceProcess) -> None:
    async with AsyncStereoClient(server.grpc_target, plaintext=True) as client:
        batches = metric(await asyncio.to_thread(server.metrics), "cfnet_batch_size_count")
        busy = asyncio.ensure_future(client.predict(frame(70)))
        await wait_batches(server, batches + 1)  # frame 70 is in the worker for DELAY_S

        async def consume() -> None:
            async for _ in client.stream_predict([frame(i) for i in (71, 72, 73)]):
                pass

        stream = asyncio.ensure_future(consume())
        await asyncio.to_thread(server.wait_metric, "cfnet_queue_depth", 3)  # queued behind frame 70
        stream.cancel()
        await asyncio.gather(stream, return_exceptions=True)
        check_maps(await busy, 70)
        samples = server.metrics()
        assert metric(samples, "cfnet_queue_depth") == 0
        check_maps(await client.predict(frame(74)), 74)  # would run after 71-73 had they stayed queued
        assert {70, 74} <= ran(server) and not ({71, 72, 73} & ran(server))


async def test_overload_gets_resource_exhausted_with_retry_hint(server: ServiceProcess) -> None:
    async with AsyncStereoClient(server.grpc_target, plaintext=True) as client:
        outcomes = await asyncio.gather(*(client.predict(frame(80 + i)) for i in range(20)), return_exceptions=True)
        errors = [o for o in outcomes if isinstance(o, BaseException)]
        assert errors and len(errors) < 20
        for e in errors:
            assert isinstance(e, StereoClientError), repr(e)
            assert e.code == "RESOURCE_EXHAUSTED" and e.reason == "overloaded" and e.retry_after_s >= 1
        check_maps(await client.predict(frame(79)), 79)


async def test_model_info_matches_http(server: ServiceProcess) -> None:
    async with AsyncStereoClient(server.grpc_target, plaintext=True) as client:
        info = await client.model_info()
    http = server.client.get("/v1/model").json()
    assert set(http) - {"checkpoint", "warning"} <= set(info), set(http) - set(info)
    keys = ("architecture", "weights_id", "random_weights", "devices", "ready", "draining", "precision", "backend")
    for key in (*keys, "precision_requested", "cuda_graphs"):
        assert info[key] == http[key], key
    assert info["precision_note"] == (http["precision_note"] or "")
    assert info["max_disparity"] == http["max_disparity"] == 64
    assert info["batching"]["max_batch_size"] == http["batching"]["max_batch_size"] == 4
    assert info["workers"][0]["pid"] == http["workers"][0]["pid"]
    assert info["limits"]["max_message_bytes"] == MAX_MESSAGE and info["limits"]["stream_window"] == 4
    samples = server.metrics()
    assert metric(samples, "cfnet_requests_total", transport="grpc", method="GetModelInfo", status="OK") >= 1
    assert metric(samples, "cfnet_stream_frames_total", transport="grpc", method="StreamPredict", status="OK") >= 8


async def _health(channel: grpc.aio.Channel) -> int:
    stub = health_pb2_grpc.HealthStub(channel)
    return int((await stub.Check(health_pb2.HealthCheckRequest(service=SERVICE_NAME), timeout=30)).status)


async def test_killed_worker_gives_unavailable_health_follows_restart(server: ServiceProcess) -> None:
    serving, not_serving = health_pb2.HealthCheckResponse.SERVING, health_pb2.HealthCheckResponse.NOT_SERVING
    (old_pid,) = server.worker_pids()
    # max_attempts=1: this test watches the UNAVAILABLE answers themselves, which a retry would hide
    client = AsyncStereoClient(server.grpc_target, plaintext=True, max_attempts=1)
    async with client, grpc.aio.insecure_channel(server.grpc_target) as ch:
        assert await _health(ch) == serving
        batches = metric(await asyncio.to_thread(server.metrics), "cfnet_batch_size_count")
        job = asyncio.ensure_future(client.predict(frame(90)))
        await wait_batches(server, batches + 1)  # frame 90 is in the worker
        os.kill(old_pid, signal.SIGKILL)
        with pytest.raises(StereoClientError) as info:
            await job
        assert info.value.code == "UNAVAILABLE" and info.value.reason in ("worker_crashed", "no_worker_ready")
        assert await _health(ch) == not_serving
        with pytest.raises(StereoClientError) as info:
            await client.predict(frame(91))
        assert info.value.code == "UNAVAILABLE" and info.value.reason == "no_worker_ready"
        end = time.monotonic() + 180
        while await _health(ch) != serving:
            assert time.monotonic() < end, server.log()
            await asyncio.sleep(0.1)
        check_maps(await client.predict(frame(92)), 92)
    assert server.worker_pids() != [old_pid]


async def test_sigterm_finishes_in_flight_calls_then_ends_streams(tmp_path: Path) -> None:
    proc = fake_server(tmp_path, fake_delay_s="0.5")
    try:
        proc.wait_ready()
        async with AsyncStereoClient(proc.grpc_target, plaintext=True) as client:
            keep_open = asyncio.Event()

            async def frames() -> AsyncIterator[Frame]:
                for i in (100, 101, 102):
                    yield frame(i)
                await keep_open.wait()  # the robot keeps streaming (never half-closes)

            results: list[Any] = []

            async def consume() -> None:
                async for r in client.stream_predict(frames()):
                    results.append(r)

            stream = asyncio.ensure_future(consume())
            unary = asyncio.ensure_future(client.predict(frame(103)))
            # All four frames reached the server (in flight: decoding, queued or running).
            await asyncio.to_thread(proc.wait_metric, "cfnet_requests_in_flight", 4)
            proc.proc.send_signal(signal.SIGTERM)
            with pytest.raises(StereoClientError) as info:
                await asyncio.wait_for(stream, 120)
            assert info.value.code == "UNAVAILABLE" and info.value.reason == "draining"
            assert [r.frame_id for r in results] == ["f100", "f101", "f102"] and all(r.ok for r in results)
            check_maps(await unary, 103)
            keep_open.set()
        assert proc.proc.wait(timeout=120) == 0
        log = proc.log()
        assert "gRPC health: NOT_SERVING (draining)" in log and "gRPC stopped" in log
    finally:
        proc.stop()
    with pytest.raises(httpx.TransportError):
        httpx.get(proc.url + "/healthz", timeout=1)


def test_connections_age_out_without_cutting_streams(tmp_path: Path) -> None:
    """grpc_max_connection_age_s: the server GOAWAYs old connections (so dns:/// clients re-resolve
    and reach new replicas) but lets an open StreamPredict run on; new calls open a new connection."""
    import threading

    proc = fake_server(tmp_path, fake_delay_s="0.05", grpc_max_connection_age_s="1")
    try:
        proc.wait_ready()
        states: list[grpc.ChannelConnectivity] = []
        channel = grpc.insecure_channel(proc.grpc_target, options=channel_options())
        channel.subscribe(states.append, try_to_connect=False)
        info = channel.unary_unary(f"/{SERVICE_NAME}/GetModelInfo")
        assert pb.GetModelInfoResponse.FromString(info(pb.GetModelInfoRequest().SerializeToString(), timeout=60))
        second_sent = threading.Event()

        def frames() -> Iterator[bytes]:
            for i, pause in ((200, 0.0), (201, 3.0)):  # the second frame comes after the connection's age
                time.sleep(pause)
                left, right = pair(i)
                msg = pb.StreamPredictRequest(
                    frame=pb.StereoFrame(frame_id=str(i), left=image_message(left), right=image_message(right))
                )
                if i == 201:
                    second_sent.set()
                yield msg.SerializeToString()

        stream = channel.stream_stream(f"/{SERVICE_NAME}/StreamPredict")
        answers = [pb.StreamPredictResponse.FromString(a).result for a in stream(frames(), timeout=120)]
        assert second_sent.is_set()
        assert [a.frame_id for a in answers] == ["200", "201"]
        assert all(a.status == pb.FRAME_STATUS_OK for a in answers), answers
        # the aged connection went away once its stream ended: the channel left READY (round_robin
        # reconnects at once: READY -> CONNECTING/IDLE -> READY), and calls still work
        ready = grpc.ChannelConnectivity.READY
        deadline = time.monotonic() + 60
        while not any(s != ready for s in states[states.index(ready) :]):
            assert time.monotonic() < deadline, states
            time.sleep(0.05)
        assert pb.GetModelInfoResponse.FromString(info(pb.GetModelInfoRequest().SerializeToString(), timeout=60))
        channel.close()
    finally:
        assert proc.stop() == 0, proc.log()
