"""The real service (``python -m service``, CFNet on random weights) through a real HTTP client."""

from __future__ import annotations

import io
import json
import struct
import subprocess
import sys
import zlib
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from PIL import Image

from service.wire.encoders import array_from_json
from tests.service.helpers import (
    REPO,
    ServiceProcess,
    encode,
    load_npz,
    metric,
    pair_files,
    random_pair,
)

MAX_PIXELS = 200_000
MAX_UPLOAD = 2 * 1024 * 1024
POST = "POST /disparity"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, backend_settings: dict[str, str]) -> Iterator[ServiceProcess]:
    proc = ServiceProcess(
        tmp_path_factory.mktemp("http") / "service.log",
        **backend_settings,  # every test here runs once per backend (tests/service/conftest.py)
        max_batch_size="4",
        max_wait_ms="1500",  # generous: the concurrent uploads must meet in one window on a busy machine
        queue_size="16",
        max_image_pixels=str(MAX_PIXELS),
        max_upload_bytes=str(MAX_UPLOAD),
    )
    try:
        proc.wait_ready()
        yield proc
    finally:
        assert proc.stop() == 0, proc.log()


@pytest.fixture(scope="module")
def predictor(backend_predictor: Any) -> Any:
    """The predictor the service runs, built in this process with the same config and threads."""
    return backend_predictor


def post(server: ServiceProcess, left: np.ndarray, right: np.ndarray, **data: Any) -> httpx.Response:
    headers = {"X-Request-ID": data.pop("request_id")} if "request_id" in data else {}
    return server.client.post(
        "/disparity", files=pair_files(left, right), data={k: str(v) for k, v in data.items()}, headers=headers
    )


def test_npz_is_bit_equal_to_the_predictor(server: ServiceProcess, predictor: Any) -> None:
    left, right = random_pair(64, 128, seed=1)
    r = post(server, left, right, request_id="test-npz-1")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/x-npz"
    assert r.headers["x-request-id"] == "test-npz-1"
    assert r.headers["x-cfnet-batch-size"] == "1"
    assert r.headers["x-cfnet-weights-id"] == predictor.weights_id == "random-seed0"
    assert r.headers["x-cfnet-random-weights"] == "true" and "RANDOM" in r.headers["x-cfnet-warning"]
    assert r.headers["x-cfnet-image-size"] == "128x64"
    for key in ("queue-wait-s", "inference-s", "ipc-s", "total-s"):
        assert float(r.headers[f"x-cfnet-{key}"]) >= 0
    arrays = load_npz(r.content)
    assert sorted(arrays) == ["disparity", "uncertainty"]
    want = predictor.predict(left, right)
    for name in ("disparity", "uncertainty"):
        assert arrays[name].dtype == np.float32 and arrays[name].shape == (64, 128)
        np.testing.assert_array_equal(arrays[name], getattr(want, name))
    generated = post(server, left, right).headers["x-request-id"]
    assert len(generated) == 32


def test_json_png_preview_depth_and_mask(server: ServiceProcess, predictor: Any) -> None:
    left, right = random_pair(64, 128, seed=2)
    want = predictor.predict(left, right)
    threshold = float(np.median(want.uncertainty))
    r = post(server, left, right, format="json", focal_px=720.0, baseline_m=0.54, max_uncertainty=threshold)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["height"] == 64 and body["width"] == 128 and body["batch_size"] == 1
    assert body["weights_id"] == "random-seed0" and body["random_weights"] is True and body["warning"]
    assert set(body["timings"]) == {"queue_wait_s", "inference_s", "ipc_s", "total_s"}
    d, u = array_from_json(body["disparity"]), array_from_json(body["uncertainty"])
    np.testing.assert_array_equal(d, want.disparity)
    np.testing.assert_array_equal(u, want.uncertainty)
    valid = array_from_json(body["valid"])
    assert body["valid"]["dtype"] == "bool"
    np.testing.assert_array_equal(valid, want.uncertainty <= threshold)
    assert 0 < valid.mean() < 1
    depth = array_from_json(body["depth"])
    positive = (d > 0) & valid
    np.testing.assert_allclose(depth[positive], np.float32(720.0 * 0.54) / d[positive], rtol=1e-6)
    assert np.all(depth[~positive] == 0)

    png = post(server, left, right, format="png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    decoded = np.asarray(Image.open(io.BytesIO(png.content)))
    assert decoded.dtype == np.uint16 and decoded.shape == (64, 128)
    expect = np.where(want.disparity > 0, np.rint(want.disparity * 256), 0).astype(np.uint16)
    np.testing.assert_array_equal(decoded, expect)

    preview = post(server, left, right, format="preview")
    assert preview.status_code == 200 and preview.headers["content-type"] == "image/png"
    image = Image.open(io.BytesIO(preview.content))
    assert image.size[0] == 3 * 128 and image.size[1] > 64 and image.mode == "RGB"  # maps over colour bars
    np.testing.assert_array_equal(np.asarray(image)[:64, :128], left)


def _post_many(server: ServiceProcess, pairs: list[tuple[np.ndarray, np.ndarray]]) -> list[httpx.Response]:
    with ThreadPoolExecutor(len(pairs)) as pool:
        return list(pool.map(lambda p: post(server, *p), pairs))


def test_concurrent_requests_batch_and_match_their_own_pair(server: ServiceProcess, predictor: Any) -> None:
    before = server.metrics()
    pairs = [random_pair(64, 128, seed=10 + i) for i in range(4)]
    responses = _post_many(server, pairs)
    assert all(r.status_code == 200 for r in responses), [r.text for r in responses]
    assert {r.headers["x-cfnet-batch-size"] for r in responses} == {"4"}
    assert len({r.headers["x-cfnet-batch-id"] for r in responses}) == 1
    after = server.metrics()
    assert metric(after, "cfnet_batch_size_count") - metric(before, "cfnet_batch_size_count") == 1
    assert metric(after, "cfnet_batch_size_sum") - metric(before, "cfnet_batch_size_sum") == 4
    references = [predictor.predict(*p).disparity for p in pairs]
    for i, r in enumerate(responses):
        got = load_npz(r.content)["disparity"]
        diff = np.abs(got - references[i])
        assert diff.mean() <= 0.05 and (diff > 1).mean() <= 0.01, (diff.mean(), (diff > 1).mean())
        others = [np.abs(got - references[j]).mean() for j in range(4) if j != i]
        assert diff.mean() < min(others)


def test_two_sizes_in_flight_never_share_a_batch(server: ServiceProcess) -> None:
    pairs = [random_pair(64, 128, seed=20), random_pair(96, 128, seed=21)] * 2
    responses = _post_many(server, pairs)
    assert all(r.status_code == 200 for r in responses), [r.text for r in responses]
    by_size: dict[str, set[str]] = {}
    for r in responses:
        assert r.headers["x-cfnet-batch-size"] == "2"
        by_size.setdefault(r.headers["x-cfnet-image-size"], set()).add(r.headers["x-cfnet-batch-id"])
    assert set(by_size) == {"128x64", "128x96"}
    assert all(len(ids) == 1 for ids in by_size.values())
    assert by_size["128x64"].isdisjoint(by_size["128x96"])


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def _bomb(side: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", ihdr)
        + _chunk(b"IDAT", zlib.compress(b"\0" * 4096))
        + _chunk(b"IEND", b"")
    )


def _peak_rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    raise AssertionError("no VmHWM")


def test_bad_inputs_get_their_status_and_the_service_keeps_serving(server: ServiceProcess) -> None:
    left, right = random_pair(64, 128, seed=30)
    good = encode(left)
    gif = io.BytesIO()
    Image.fromarray(left).save(gif, format="GIF")
    big = np.zeros((480, 480, 3), np.uint8)  # 230400 px > 200000, a small file
    noise = np.random.default_rng(0).integers(0, 256, size=MAX_UPLOAD + 1000, dtype=np.uint8).tobytes()

    def files(a: bytes, b: bytes) -> dict[str, tuple[str, bytes, str]]:
        return {"left": ("l.png", a, "image/png"), "right": ("r.png", b, "image/png")}

    cases: list[tuple[str, dict[str, Any], int, str, str]] = [
        ("not an image", {"files": files(b"hello, not an image", good)}, 400, "bad_image", "left: not an image"),
        ("truncated", {"files": files(good, good[: len(good) // 2])}, 400, "bad_image", "right: cannot decode"),
        ("mismatched", {"files": files(good, encode(right[:, :96]))}, 400, "image_size_mismatch", "96x64"),
        ("too small", {"files": files(encode(left[:40]), encode(right[:40]))}, 400, "image_too_small", "128x40"),
        ("too many pixels", {"files": files(encode(big), encode(big))}, 413, "payload_too_large", "230400"),
        ("decompression bomb", {"files": files(_bomb(10000), _bomb(10000))}, 413, "payload_too_large", "10000x10000"),
        ("bigger bomb", {"files": files(good, _bomb(30000))}, 413, "payload_too_large", "right: "),
        ("too many bytes", {"files": files(noise, good)}, 413, "payload_too_large", str(MAX_UPLOAD)),
        ("gif", {"files": files(gif.getvalue(), good)}, 415, "unsupported_media_type", "GIF"),
        ("missing right", {"files": {"left": ("l.png", good, "image/png")}}, 422, "invalid_parameter", "right"),
        ("no body", {}, 422, "invalid_parameter", "left"),
        (
            "wrong type",
            {"files": files(good, good), "data": {"focal_px": "abc", "baseline_m": "1"}},
            422,
            "invalid_parameter",
            "focal_px",
        ),
        ("bad format", {"files": files(good, good), "data": {"format": "tiff"}}, 422, "invalid_parameter", "format"),
        (
            "negative focal",
            {"files": files(good, good), "data": {"focal_px": "-5", "baseline_m": "0.5"}},
            422,
            "invalid_parameter",
            "focal_px must be > 0",
        ),
        (
            "nan uncertainty",
            {"files": files(good, good), "data": {"max_uncertainty": "nan"}},
            422,
            "invalid_parameter",
            "max_uncertainty must be finite",
        ),
        (
            "negative timeout",
            {"files": files(good, good), "data": {"timeout_s": "-1"}},
            422,
            "invalid_parameter",
            "timeout_s",
        ),
        (
            "focal alone",
            {"files": files(good, good), "data": {"focal_px": "700"}},
            422,
            "invalid_parameter",
            "go together",
        ),
        ("left as text", {"data": {"left": "x", "right": "y"}}, 422, "invalid_parameter", "left"),
    ]
    before = server.metrics()
    rss_before = _peak_rss_kib(server.pid)
    counts: dict[int, int] = {}
    for name, kwargs, status, code, detail in cases:
        r = server.client.post("/disparity", **kwargs)
        assert r.status_code == status, (name, r.status_code, r.text)
        assert r.headers["content-type"] == "application/json", name
        body = r.json()
        assert set(body) == {"error", "detail"} and body["error"] == code, (name, body)
        assert detail in body["detail"], (name, body)
        assert r.headers["x-request-id"], name
        counts[status] = counts.get(status, 0) + 1
    # an upload without Content-Length (chunked) is cut off at the limit as well
    boundary = "cfnetboundary"
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="left"; filename="l.png"\r\n'
        "Content-Type: image/png\r\n\r\n"
    ).encode()

    def chunks() -> Iterator[bytes]:
        yield head
        for i in range(0, len(noise), 256 * 1024):
            yield noise[i : i + 256 * 1024]

    r = server.client.post(
        "/disparity", content=chunks(), headers={"Content-Type": f"multipart/form-data; boundary={boundary}"}
    )
    assert r.status_code == 413 and r.json()["error"] == "payload_too_large", r.text
    counts[413] += 1
    assert _peak_rss_kib(server.pid) - rss_before < 100_000  # the bombs never allocated their pixels

    ok = post(server, left, right)
    assert ok.status_code == 200
    after = server.metrics()
    for status, n in counts.items():
        delta = metric(after, "cfnet_requests_total", transport="http", method=POST, status=str(status)) - metric(
            before, "cfnet_requests_total", transport="http", method=POST, status=str(status)
        )
        assert delta == n, (status, delta, n)
    assert (
        metric(after, "cfnet_requests_total", transport="http", method=POST, status="200")
        - metric(before, "cfnet_requests_total", transport="http", method=POST, status="200")
        == 1
    )


def test_health_model_metrics_and_openapi(server: ServiceProcess, backend: str) -> None:
    assert server.client.get("/healthz").json() == {"status": "ok"}
    assert server.client.get("/readyz").json() == {"status": "ready"}
    info = server.client.get("/v1/model").json()
    assert info["backend"] == backend and (info["model_file"] is None) == (backend == "torch")
    assert info["architecture"] == "CFNet" and info["max_disparity"] == 64 and info["activation"] == "mish"
    assert info["weights_id"] == "random-seed0" and info["random_weights"] is True and "RANDOM" in info["warning"]
    assert info["devices"] == ["cpu"] and info["workers"][0]["state"] == "ready"
    assert info["batching"]["max_batch_size"] == 4
    text = server.client.get("/metrics").text
    for name in (
        "cfnet_request_duration_seconds_bucket",
        "cfnet_queue_wait_seconds_bucket",
        "cfnet_batch_size_bucket",
        "cfnet_batch_inference_seconds_bucket",
        "cfnet_batch_ipc_seconds_bucket",
        "cfnet_queue_depth",
        "cfnet_requests_in_flight",
        "cfnet_workers_ready 1.0",
        "cfnet_requests_total",
        "cfnet_overload_rejections_total",
        "cfnet_deadline_expired_total",
        'cfnet_model_info{device="cpu",max_disparity="64",random_weights="true",weights_id="random-seed0"} 1.0',
        'le="0.005"',
        'le="30.0"',
    ):
        assert name in text, name
    spec = server.client.get("/openapi.json").json()
    op = spec["paths"]["/disparity"]["post"]
    assert set(op["responses"]) == {"200", "400", "413", "415", "422", "429", "500", "503", "504"}
    assert set(op["responses"]["200"]["content"]) == {"application/json", "application/x-npz", "image/png"}
    for status in ("400", "413", "415", "422", "429", "500", "503", "504"):
        schema = op["responses"][status]["content"]["application/json"]["schema"]
        assert schema == {"$ref": "#/components/schemas/ErrorBody"}, status
    assert "Retry-After" in op["responses"]["429"]["headers"]
    form = spec["components"]["schemas"][
        op["requestBody"]["content"]["multipart/form-data"]["schema"]["$ref"].split("/")[-1]
    ]
    assert {"left", "right"} <= set(form["required"])
    assert {"format", "focal_px", "baseline_m", "max_uncertainty", "timeout_s"} <= set(form["properties"])
    assert server.client.get("/docs").status_code == 200
    missing = server.client.get("/nope")
    assert missing.status_code == 404 and missing.json()["error"] == "not_found"


def _maps(pid: int) -> str:
    return Path(f"/proc/{pid}/maps").read_text()


def test_the_front_end_never_imports_torch(server: ServiceProcess, backend: str) -> None:
    (worker_pid,) = server.worker_pids()
    # the check can see torch where it is; an exported-model worker never loads it
    assert ("libtorch" in _maps(worker_pid)) == (backend == "torch")
    assert "libtorch" not in _maps(server.pid)
    # every front-end module, the app built over a real (unstarted) engine: still no torch
    code = (
        "import sys, json\n"
        "from service.main import main\n"
        "from service.server import serve\n"
        "from service.engine import Engine\n"
        "from service.http import create_app\n"
        "from service.metrics import Metrics\n"
        "from service.settings import Settings\n"
        "import service.workers.handle, service.workers.process, service.uploads, service.workers.shm\n"
        "s = Settings(allow_random_weights=True)\n"
        "m = Metrics()\n"
        "create_app(Engine(s, m), m, s)\n"
        "bad = sorted(k for k in sys.modules\n"
        "             if k.split('.')[0] == 'torch' or k in ('model.predictor', 'model.cfnet'))\n"
        "print(json.dumps(bad))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300, check=True
    )
    assert json.loads(out.stdout) == []
