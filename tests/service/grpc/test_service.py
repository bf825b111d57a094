"""gRPC on the real service (CFNet on random weights): the maps are the predictor's, and HTTP's."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.client import Frame, StereoClient
from tests.service.helpers import ServiceProcess, load_npz, metric, pair_files, random_pair


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, backend_settings: dict[str, str]) -> Iterator[ServiceProcess]:
    proc = ServiceProcess(
        tmp_path_factory.mktemp("grpc") / "service.log",
        max_batch_size="4",
        max_wait_ms="1500",
        queue_size="16",
        **backend_settings,  # every test here runs once per backend (tests/service/conftest.py)
    )
    try:
        proc.wait_ready()
        yield proc
    finally:
        assert proc.stop() == 0, proc.log()


@pytest.fixture(scope="module")
def predictor(backend_predictor: Any) -> Any:
    return backend_predictor


def test_predict_is_bit_equal_to_the_predictor_and_to_http(server: ServiceProcess, predictor: Any) -> None:
    left, right = random_pair(64, 128, seed=1)
    files = pair_files(left, right)
    with StereoClient(server.grpc_target, plaintext=True) as client:
        result = client.predict(
            Frame(files["left"][1], files["right"][1], frame_id="p1", focal_px=720.0, baseline_m=0.54),
            request_id="grpc-test-1",
        )
        raw = client.predict(Frame(left, right, frame_id="raw"))
    reference = predictor.predict(left, right)
    assert result.ok and result.frame_id == "p1" and result.metadata.batch_size == 1
    assert result.disparity is not None and result.uncertainty is not None and result.depth is not None
    assert result.disparity.tobytes() == np.ascontiguousarray(reference.disparity, "<f4").tobytes()
    assert result.uncertainty.tobytes() == np.ascontiguousarray(reference.uncertainty, "<f4").tobytes()
    assert raw.disparity is not None and raw.disparity.tobytes() == result.disparity.tobytes()
    meta = result.metadata
    assert meta.request_id == "grpc-test-1" and meta.weights_id == predictor.weights_id == "random-seed0"
    assert meta.random_weights is True and "RANDOM" in meta.warning
    assert (meta.height, meta.width) == (64, 128) and meta.timings.inference_s > 0
    positive = result.disparity > 0
    np.testing.assert_allclose(result.depth[positive], np.float32(720.0 * 0.54) / result.disparity[positive], rtol=1e-6)
    http = server.client.post("/disparity", files=files, data={"focal_px": "720", "baseline_m": "0.54"})
    assert http.status_code == 200, http.text
    arrays = load_npz(http.content)
    for name in ("disparity", "uncertainty", "depth"):
        assert arrays[name].tobytes() == getattr(result, name).tobytes(), name


def test_sequence_batches_and_matches_the_predictor(server: ServiceProcess, predictor: Any) -> None:
    pairs = [random_pair(64, 128, seed=10 + i) for i in range(4)]
    frames = [Frame(lft, rgt, frame_id=str(i), max_uncertainty=2.0) for i, (lft, rgt) in enumerate(pairs)]
    before = server.metrics()
    with StereoClient(server.grpc_target, plaintext=True) as client:
        results = client.predict_sequence(frames)
    assert [r.frame_id for r in results] == ["0", "1", "2", "3"] and all(r.ok for r in results)
    assert max(r.metadata.batch_size for r in results) > 1
    for i, r in enumerate(results):
        assert r.disparity is not None and r.valid is not None and r.uncertainty is not None
        assert np.array_equal(r.valid, r.uncertainty <= 2.0)
        diff = np.abs(r.disparity - predictor.predict(*pairs[i]).disparity)
        assert diff.mean() <= 0.05 and (diff > 1).mean() <= 0.01, (diff.mean(), (diff > 1).mean())
    after = server.metrics()
    labels = {"transport": "grpc", "method": "PredictSequence", "status": "OK"}
    assert metric(after, "cfnet_requests_total", **labels) - metric(before, "cfnet_requests_total", **labels) == 1
    assert (
        metric(after, "cfnet_stream_frames_total", **labels) - metric(before, "cfnet_stream_frames_total", **labels)
        == 4
    )
    assert metric(after, "cfnet_request_duration_seconds_count", **labels) >= 1


def test_front_end_never_imports_torch(server: ServiceProcess) -> None:
    pid = server.pid
    maps = Path(f"/proc/{pid}/maps").read_text()
    assert "libtorch" not in maps, "the front-end process loaded torch"
