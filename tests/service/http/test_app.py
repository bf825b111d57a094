"""The FastAPI app over a fake engine: error mapping, metadata, fresh registries."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.errors import ALL_ERRORS, OverloadedError
from service.http import create_app
from service.metrics import Metrics
from service.settings import Settings
from tests.service.fakes import FakeEngine, pair_result
from tests.service.helpers import load_npz, metric, pair_files, parse_metrics, random_pair


@pytest.fixture
def app_client() -> Iterator[tuple[TestClient, FakeEngine, Metrics]]:
    engine, metrics = FakeEngine(), Metrics()
    app = create_app(engine, metrics, Settings(allow_random_weights=True, default_timeout_s=7))
    with TestClient(app) as client:
        yield client, engine, metrics


def test_every_service_error_maps_to_its_status_and_body(app_client: tuple[TestClient, FakeEngine, Metrics]) -> None:
    client, engine, metrics = app_client
    files = pair_files(*random_pair(64, 128, seed=0))
    for cls in ALL_ERRORS:
        engine.raise_next = cls(f"{cls.__name__} happened", retry_after_s=2.2)
        r = client.post("/disparity", files=files)
        assert r.status_code == cls.http_status, cls
        assert r.json() == {"error": cls.code, "detail": f"{cls.__name__} happened"}
        if cls is OverloadedError:
            assert r.headers["retry-after"] == "3"
    r = client.post("/disparity", files=files, headers={"X-Request-ID": "abc-123"})
    assert r.status_code == 200 and r.headers["x-request-id"] == "abc-123"
    assert r.headers["x-cfnet-batch-size"] == "3" and r.headers["x-cfnet-weights-id"] == "w123"
    assert "x-cfnet-warning" not in r.headers
    np.testing.assert_array_equal(load_npz(r.content)["disparity"], random_pair(64, 128, seed=0)[0][..., 0])
    _options, deadline, request_id = engine.calls[-1]
    assert request_id == "abc-123" and 6 < deadline - time.monotonic() <= 7
    samples = parse_metrics(metrics.render().decode())
    assert metric(samples, "cfnet_requests_total", transport="http", method="POST /disparity", status="503") == 3
    bad_id = client.post("/disparity", files=files, headers={"X-Request-ID": "bad id\twith spaces"})
    assert bad_id.headers["x-request-id"] != "bad id\twith spaces" and len(bad_id.headers["x-request-id"]) == 32


def test_the_openapi_document_names_every_header_an_answer_has() -> None:
    """The headers the service sends (random weights: the warning too) are all documented."""
    engine = FakeEngine(respond=pair_result)  # random weights: X-CFNet-Warning is sent
    app = create_app(engine, Metrics(), Settings(allow_random_weights=True))
    with TestClient(app) as client:
        r = client.post("/disparity", files=pair_files(*random_pair(64, 128, seed=0)))
        documented = client.get("/openapi.json").json()["paths"]["/disparity"]["post"]["responses"]["200"]["headers"]
    sent = {k for k in r.headers if k.startswith("x-cfnet-") or k in ("x-request-id", "server-timing")}
    assert r.status_code == 200 and "x-cfnet-warning" in sent and "x-cfnet-device" in sent
    assert sent <= {name.lower() for name in documented}, sent - {name.lower() for name in documented}


def test_admitted_before_the_body_is_read_and_released_after_the_answer(
    app_client: tuple[TestClient, FakeEngine, Metrics],
) -> None:
    client, engine, metrics = app_client
    files = pair_files(*random_pair(64, 128, seed=0))
    assert client.post("/disparity", files=files).status_code == 200
    engine.raise_next = OverloadedError("full")
    assert client.post("/disparity", files=files).status_code == 429
    assert client.post("/disparity", files={"left": files["left"]}).status_code == 422  # never reached infer
    assert len(engine.admissions) == 3 and len(engine.calls) == 2
    assert engine.open_admissions == 0 and not any(a.open for a in engine.admissions)
    assert client.get("/v1/model").status_code == 200 and len(engine.admissions) == 3  # only inference is admitted
    # Draining: a new request is refused before its body is read, with the JSON error shape.
    engine.draining = True
    r = client.post("/disparity", files=files, headers={"X-Request-ID": "late-1"})
    assert r.status_code == 503 and r.json() == {"error": "draining", "detail": "the fake engine is draining"}
    assert r.headers["x-request-id"] == "late-1"
    assert len(engine.calls) == 2 and engine.open_admissions == 0
    samples = parse_metrics(metrics.render().decode())
    assert metric(samples, "cfnet_requests_total", transport="http", method="POST /disparity", status="503") == 1
    assert metric(samples, "cfnet_requests_in_flight") == 0


def test_readiness_follows_the_engine(app_client: tuple[TestClient, FakeEngine, Metrics]) -> None:
    client, engine, _ = app_client
    assert client.get("/readyz").status_code == 200
    engine.ready, engine.leaving = False, True
    r = client.get("/readyz")
    assert r.status_code == 503 and r.json()["detail"].startswith("shutting down: serving the last requests")
    engine.draining = True
    r = client.get("/readyz")
    assert r.status_code == 503 and r.json() == {"error": "not_ready", "detail": "draining"}
    assert client.get("/healthz").status_code == 200


def test_apps_have_their_own_registries() -> None:
    settings = Settings(allow_random_weights=True)
    apps = [create_app(FakeEngine(), Metrics(), settings) for _ in range(2)]
    with TestClient(apps[0]) as a, TestClient(apps[1]) as b:
        a.get("/healthz")
        text_a, text_b = a.get("/metrics").text, b.get("/metrics").text
    assert (
        metric(parse_metrics(text_a), "cfnet_requests_total", transport="http", method="GET /healthz", status="200")
        == 1
    )
    assert (
        metric(parse_metrics(text_b), "cfnet_requests_total", transport="http", method="GET /healthz", status="200")
        == 0
    )
