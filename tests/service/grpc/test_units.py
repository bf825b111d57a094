"""The gRPC front-end in-process over a fake engine (fast): stubs, conversions, error mapping,
health, reflection, and bytes that are not the request message."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from service.errors import ALL_ERRORS, OverloadedError, ServiceError
from service.grpc import GrpcFrontEnd
from service.grpc.images import decode_frame_images
from service.metrics import Metrics
from service.settings import Settings
from service.wire.messages import image_message, map_array, map_message, mask_array, mask_message
from service.wire.stubs import SERVICE_NAME, pb
from tests.service.fakes import FakeEngine, pair_result
from tests.service.helpers import encode, metric, parse_metrics, random_pair

pytestmark = pytest.mark.anyio


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


def test_every_error_has_a_grpc_status() -> None:
    expected = {
        "bad_image": "INVALID_ARGUMENT",
        "image_size_mismatch": "INVALID_ARGUMENT",
        "image_too_small": "INVALID_ARGUMENT",
        "unsupported_media_type": "INVALID_ARGUMENT",
        "invalid_parameter": "INVALID_ARGUMENT",
        "payload_too_large": "RESOURCE_EXHAUSTED",
        "overloaded": "RESOURCE_EXHAUSTED",
        "no_worker_ready": "UNAVAILABLE",
        "draining": "UNAVAILABLE",
        "worker_crashed": "UNAVAILABLE",
        "deadline_exceeded": "DEADLINE_EXCEEDED",
        "inference_failed": "INTERNAL",
    }
    assert {cls.code: cls.grpc_code for cls in ALL_ERRORS} == expected
    for cls in ALL_ERRORS:
        assert grpc.StatusCode[cls.grpc_code].name == cls.grpc_code


def test_maps_masks_and_raw_images_round_trip() -> None:
    rng = np.random.default_rng(0)
    values = rng.normal(size=(5, 7)).astype(np.float32)
    message = map_message(values)
    assert len(message.data) == 4 * 35 and message.data == values.astype("<f4").tobytes()
    assert np.array_equal(map_array(pb.Map.FromString(message.SerializeToString())), values)
    mask = values > 0
    assert np.array_equal(mask_array(mask_message(mask)), mask)
    left, right = random_pair(64, 96, seed=3)
    gray = left[:, :, 0]
    frame = pb.StereoFrame(left=image_message(gray), right=image_message(encode(right)))
    got_left, got_right = decode_frame_images(frame, 10**6, 10**6)
    assert np.array_equal(got_left, np.repeat(gray[:, :, None], 3, axis=2)) and np.array_equal(got_right, right)
    rgba = np.concatenate([left, np.full((64, 96, 1), 7, np.uint8)], axis=2)
    frame = pb.StereoFrame(left=image_message(rgba), right=image_message(right))
    assert np.array_equal(decode_frame_images(frame, 10**6, 10**6)[0], left)


@pytest.mark.parametrize(
    ("mutate", "code", "words"),
    [
        (lambda f: f.ClearField("right"), "invalid_parameter", "frame.right is missing"),
        (lambda f: f.left.raw.__setattr__("channels", 2), "invalid_parameter", "channels"),
        (lambda f: f.left.raw.__setattr__("data", f.left.raw.data[:-1]), "invalid_parameter", "needs"),
        (lambda f: f.left.raw.__setattr__("width", 95), "invalid_parameter", "needs"),
        (lambda f: f.right.__setattr__("encoded", b"not an image"), "bad_image", "right"),
        (lambda f: f.left.ClearField("raw"), "invalid_parameter", "neither"),
    ],
)
def test_bad_frames_raise_the_engine_errors(mutate: Callable[[Any], None], code: str, words: str) -> None:
    left, right = random_pair(64, 96, seed=4)
    frame = pb.StereoFrame(left=image_message(left), right=image_message(encode(right)))
    mutate(frame)
    with pytest.raises(ServiceError) as info:
        decode_frame_images(frame, 10**6, 10**6)
    assert info.value.code == code and words in info.value.detail


def test_raw_limits_and_mismatch() -> None:
    left, right = random_pair(64, 96, seed=5)
    frame = pb.StereoFrame(left=image_message(left), right=image_message(right[:, :80]))
    with pytest.raises(ServiceError, match="equal sizes") as info:
        decode_frame_images(frame, 10**6, 10**6)
    assert info.value.code == "image_size_mismatch"
    with pytest.raises(ServiceError) as info:
        decode_frame_images(pb.StereoFrame(left=image_message(left), right=image_message(right)), 1000, 10**6)
    assert info.value.code == "payload_too_large"
    small = pb.StereoFrame(left=image_message(left[:32]), right=image_message(right[:32]))
    with pytest.raises(ServiceError) as info:
        decode_frame_images(small, 10**6, 10**6)
    assert info.value.code == "image_too_small"


# ----------------------------------------------------------------------------- in-process server


Front = tuple[GrpcFrontEnd, FakeEngine, Metrics, grpc.aio.Channel]


@pytest.fixture
async def front() -> AsyncIterator[Front]:
    settings = Settings(allow_random_weights=True, host="127.0.0.1", grpc_port=0, grpc_max_message_bytes=1 << 20)
    engine, metrics = FakeEngine(pair_result, settings), Metrics()
    server = GrpcFrontEnd(engine, metrics, settings)
    port = server.bind()
    assert port > 0 and server.port == port
    await server.start()
    channel = grpc.aio.insecure_channel(f"127.0.0.1:{port}")
    try:
        yield server, engine, metrics, channel
    finally:
        await channel.close()
        await server.stop(0)


def _raw_predict(channel: grpc.aio.Channel) -> Any:
    return channel.unary_unary(f"/{SERVICE_NAME}/Predict")  # bytes in, bytes out


def _request() -> bytes:
    left, right = random_pair(64, 96, seed=6)
    frame = pb.StereoFrame(frame_id="x", left=image_message(encode(left)), right=image_message(encode(right)))
    return bytes(pb.PredictRequest(frame=frame).SerializeToString())


async def test_port_zero_predict_and_request_id(front: Front) -> None:
    _, _, metrics, channel = front
    call = _raw_predict(channel)(_request(), metadata=(("x-request-id", "robot-7.42"),))
    response = pb.PredictResponse.FromString(await call)
    assert response.result.status == pb.FRAME_STATUS_OK and response.result.frame_id == "x"
    assert response.result.metadata.request_id == "robot-7.42"
    assert dict(await call.initial_metadata())["x-request-id"] == "robot-7.42"
    samples = parse_metrics(metrics.render().decode())
    assert metric(samples, "cfnet_requests_total", transport="grpc", method="Predict", status="OK") == 1


async def test_response_headers_leave_with_the_answer_not_before_the_work(front: Front) -> None:
    # A proxy (nginx) relays response headers at once; a replica that dies after sending them can
    # only have its stream reset (INTERNAL at the robot). Before them, the proxy can still retry.
    _, engine, _, channel = front
    engine.gate = asyncio.Event()
    call = _raw_predict(channel)(_request(), metadata=(("x-request-id", "robot-9.1"),))
    while len(engine.calls) == 0:  # the model is running
        await asyncio.sleep(0.01)
    with pytest.raises(asyncio.TimeoutError):
        await asyncio.wait_for(asyncio.shield(call.initial_metadata()), timeout=0.5)
    engine.gate.set()
    assert pb.PredictResponse.FromString(await call).result.status == pb.FRAME_STATUS_OK
    assert dict(await call.initial_metadata())["x-request-id"] == "robot-9.1"
    # an error carries the request id in its trailers
    engine.gate, engine.error = None, OverloadedError("queue full", retry_after_s=2.0)
    failed = _raw_predict(channel)(_request(), metadata=(("x-request-id", "robot-9.2"),))
    with pytest.raises(grpc.aio.AioRpcError) as info:
        await failed
    assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert dict(info.value.trailing_metadata())["x-request-id"] == "robot-9.2"


@pytest.mark.parametrize("garbage", [b"\xff\xff\xff\xff", b"\x0a\x05abc", b"\x08"])
async def test_garbage_bytes_get_invalid_argument(front: Front, garbage: bytes) -> None:
    _, engine, _, channel = front
    with pytest.raises(grpc.aio.AioRpcError) as info:
        await _raw_predict(channel)(garbage)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, info.value.details()
    assert "does not parse" in (info.value.details() or "") or "missing" in (info.value.details() or "")
    assert len(engine.calls) == 0
    assert pb.PredictResponse.FromString(await _raw_predict(channel)(_request())).result.status == pb.FRAME_STATUS_OK


async def test_empty_request_is_a_missing_field(front: Front) -> None:
    _, _, _, channel = front
    with pytest.raises(grpc.aio.AioRpcError) as info:
        await _raw_predict(channel)(b"")
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "PredictRequest.frame is missing" in (info.value.details() or "")


@pytest.mark.parametrize("cls", ALL_ERRORS)
async def test_each_engine_error_maps_to_its_status(front: Front, cls: type[ServiceError]) -> None:
    _, engine, metrics, channel = front
    engine.error = cls("boom 42", retry_after_s=3.0) if cls is OverloadedError else cls("boom 42")
    with pytest.raises(grpc.aio.AioRpcError) as info:
        await _raw_predict(channel)(_request())
    error = info.value
    assert error.code() == grpc.StatusCode[cls.grpc_code] and error.details() == "boom 42"
    trailers = dict(error.trailing_metadata() or ())
    assert trailers["cfnet-error"] == cls.code
    if cls is OverloadedError:
        assert trailers["retry-after-s"] == "3" and trailers["grpc-retry-pushback-ms"] == "3000"
    samples = parse_metrics(metrics.render().decode())
    assert metric(samples, "cfnet_requests_total", transport="grpc", method="Predict", status=cls.grpc_code) == 1


async def test_calls_are_admitted_on_arrival_and_released_at_their_end(front: Front) -> None:
    _, engine, metrics, channel = front
    assert pb.PredictResponse.FromString(await _raw_predict(channel)(_request())).result.status == pb.FRAME_STATUS_OK
    frames = [pb.StreamPredictRequest(frame=pb.PredictRequest.FromString(_request()).frame) for _ in range(3)]
    stream = channel.stream_stream(f"/{SERVICE_NAME}/StreamPredict")(f.SerializeToString() for f in frames)
    answers = [pb.StreamPredictResponse.FromString(a).result async for a in stream]
    assert [a.status for a in answers] == [pb.FRAME_STATUS_OK] * 3
    with pytest.raises(grpc.aio.AioRpcError):  # refused before infer: still admitted, and released
        await _raw_predict(channel)(b"\xff\xff")
    await channel.unary_unary(f"/{SERVICE_NAME}/GetModelInfo")(b"")  # not inference: no admission
    assert len(engine.admissions) == 3 and len(engine.calls) == 4  # one per call, not per frame
    end = time.monotonic() + 10  # the interceptor's release runs when the call's task ends
    while engine.open_admissions and time.monotonic() < end:
        await asyncio.sleep(0.02)
    assert engine.open_admissions == 0 and not any(a.open for a in engine.admissions)
    # Draining: a call that arrives now is refused with UNAVAILABLE/draining, the engine untouched.
    engine.draining = True
    for call in (_raw_predict(channel)(_request()), channel.stream_stream(f"/{SERVICE_NAME}/StreamPredict")(iter(()))):
        with pytest.raises(grpc.aio.AioRpcError) as info:
            await call if not hasattr(call, "__aiter__") else [a async for a in call]
        assert info.value.code() == grpc.StatusCode.UNAVAILABLE
        assert dict(info.value.trailing_metadata() or ())["cfnet-error"] == "draining"
    assert len(engine.calls) == 4 and len(engine.admissions) == 3
    samples = parse_metrics(metrics.render().decode())
    assert metric(samples, "cfnet_requests_total", transport="grpc", method="Predict", status="UNAVAILABLE") == 1


async def test_health_follows_the_engine_and_draining(front: Front) -> None:
    _, engine, _, channel = front
    stub = health_pb2_grpc.HealthStub(channel)

    async def status(name: str = "") -> int:
        end = time.monotonic() + 5
        while True:
            value = (await stub.Check(health_pb2.HealthCheckRequest(service=name))).status
            if value == expected or time.monotonic() > end:
                return int(value)
            await asyncio.sleep(0.02)

    expected = health_pb2.HealthCheckResponse.SERVING
    assert await status() == expected and await status(SERVICE_NAME) == expected
    engine.set_ready(False)
    expected = health_pb2.HealthCheckResponse.NOT_SERVING
    assert await status(SERVICE_NAME) == expected
    engine.set_ready(True)
    expected = health_pb2.HealthCheckResponse.SERVING
    assert await status(SERVICE_NAME) == expected
    engine.draining = True
    engine.set_ready(True)
    expected = health_pb2.HealthCheckResponse.NOT_SERVING
    assert await status() == expected and await status(SERVICE_NAME) == expected


async def test_reflection_lists_the_service(front: Front) -> None:
    _, _, _, channel = front
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)

    async def ask() -> AsyncIterator[Any]:
        yield reflection_pb2.ServerReflectionRequest(list_services="")
        yield reflection_pb2.ServerReflectionRequest(file_containing_symbol=SERVICE_NAME)

    answers = [a async for a in stub.ServerReflectionInfo(ask())]
    names = {s.name for s in answers[0].list_services_response.service}
    assert {SERVICE_NAME, "grpc.health.v1.Health"} <= names
    assert answers[1].file_descriptor_response.file_descriptor_proto


async def test_oversize_message_gets_resource_exhausted(front: Front) -> None:
    _, engine, _, channel = front
    big = np.zeros((1024, 1024, 3), np.uint8)  # 3 MiB raw, over the 1 MiB limit of this server
    frame = pb.StereoFrame(left=image_message(big), right=image_message(big))
    with pytest.raises(grpc.aio.AioRpcError) as info:
        await _raw_predict(channel)(pb.PredictRequest(frame=frame).SerializeToString())
    assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert len(engine.calls) == 0
