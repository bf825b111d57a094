"""The clients (sync and asyncio, gRPC and HTTP) and the CLI through the repository's nginx edge
with mutual TLS, on 127.0.0.1: the robot certificate gets in; no certificate, a foreign CA (on
either side), a wrong host name, out-of-date certificates and a plaintext server each fail with
a StereoTlsError that names the cause. The service behind nginx is the real front-end over the
numpy fake predictor (its disparity is the left image's red channel)."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.client import (
    AsyncHttpStereoClient,
    AsyncStereoClient,
    Frame,
    HttpStereoClient,
    StereoClient,
    StereoTlsError,
)
from tests.service.client.support import (
    EDGE_NAME,
    NGINX,
    OPENSSL,
    FleetCerts,
    KeyPair,
    NginxEdge,
    TlsListener,
    make_fleet_certs,
)
from tests.service.fakes import fake_server, pair
from tests.service.helpers import REPO, ServiceProcess, encode

pytestmark = [
    pytest.mark.slow,
    pytest.mark.system(
        bool(NGINX and OPENSSL), reason="needs Debian's nginx and openssl (deploy/ci_checks.sh installs nginx)"
    ),
]


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> FleetCerts:
    return make_fleet_certs(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    proc = fake_server(tmp_path_factory.mktemp("tls-service"), fake_delay_s="0.02")
    try:
        proc.wait_ready()
        yield proc
    finally:
        assert proc.stop() == 0, proc.log()


@pytest.fixture(scope="module")
def edge(certs: FleetCerts, service: ServiceProcess) -> Iterator[NginxEdge]:
    edge = NginxEdge(certs.ca.parent, service.url.removeprefix("http://"), service.grpc_target, mtls=True)
    try:
        yield edge
    finally:
        edge.close()


@pytest.fixture(autouse=True)
def _no_client_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("CFNET_CLIENT_CA", "CFNET_CLIENT_CERT", "CFNET_CLIENT_KEY", "CFNET_CLIENT_SERVER_NAME"):
        monkeypatch.delenv(name, raising=False)


def tls(certs: FleetCerts, robot: KeyPair | None = None, ca: Path | None = None, **extra: Any) -> dict[str, Any]:
    robot = certs.robot if robot is None else robot
    return {"ca_file": ca or certs.ca, "cert_file": robot.cert, "key_file": robot.key, **extra}


def no_cert(certs: FleetCerts) -> dict[str, Any]:
    return {"ca_file": certs.ca}


def frame(marker: int) -> tuple[Frame, np.ndarray]:
    left, right = pair(marker)
    return Frame(encode(left), encode(right), frame_id=f"f{marker}"), left[..., 0].astype(np.float32)


def grpc_failure(target: str, **kwargs: Any) -> StereoTlsError:
    with StereoClient(target, **kwargs) as client, pytest.raises(StereoTlsError) as info:
        client.predict(frame(1)[0], timeout=30)
    return info.value


def http_failure(url: str, **kwargs: Any) -> StereoTlsError:
    with HttpStereoClient(url, **kwargs) as client, pytest.raises(StereoTlsError) as info:
        client.predict(frame(1)[0])
    return info.value


# ----------------------------------------------------------------------------- accepted


def test_the_robot_certificate_gets_in_sync_and_asyncio(edge: NginxEdge, certs: FleetCerts) -> None:
    request, want = frame(11)
    with StereoClient(edge.target, **tls(certs)) as grpc_client, HttpStereoClient(edge.url, **tls(certs)) as http:
        for result in (grpc_client.predict(request, timeout=60), http.predict(request)):
            assert result.ok and np.array_equal(result.disparity, want)
        assert grpc_client.model_info()["weights_id"] == http.model_info()["weights_id"] == "fake-weights"
        streamed = list(grpc_client.stream_predict([frame(12)[0], frame(13)[0]], timeout=60))
        assert [r.frame_id for r in streamed] == ["f12", "f13"] and all(r.ok for r in streamed)

    async def run() -> list[Any]:
        a, h = AsyncStereoClient(edge.target, **tls(certs)), AsyncHttpStereoClient(edge.url, **tls(certs))
        async with a, h:
            return [await a.predict(request, timeout=60), await h.predict(request), await a.model_info()]

    grpc_result, http_result, info = asyncio.run(run())
    assert np.array_equal(grpc_result.disparity, want) and np.array_equal(http_result.disparity, want)
    assert info["weights_id"] == "fake-weights"


def test_settings_come_from_the_environment(
    edge: NginxEdge, certs: FleetCerts, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("CFNET_CLIENT_CA", str(certs.ca))
    monkeypatch.setenv("CFNET_CLIENT_CERT", str(certs.robot.cert))
    monkeypatch.setenv("CFNET_CLIENT_KEY", str(certs.robot.key))
    request, want = frame(21)
    with StereoClient(edge.target) as grpc_client, HttpStereoClient(edge.url) as http:
        assert np.array_equal(grpc_client.predict(request, timeout=60).disparity, want)
        assert np.array_equal(http.predict(request).disparity, want)
    # a wrong name in the environment fails; an argument wins over the environment
    monkeypatch.setenv("CFNET_CLIENT_SERVER_NAME", "wrong.example")
    assert grpc_failure(edge.target).reason == "hostname_mismatch"
    with StereoClient(edge.target, server_name=EDGE_NAME) as grpc_client:
        assert np.array_equal(grpc_client.predict(request, timeout=60).disparity, want)


def test_server_name_override_and_hostname_mismatch(edge: NginxEdge, certs: FleetCerts) -> None:
    request, want = frame(31)
    # the edge's certificate names edge.fleet.internal (and localhost, 127.0.0.1): connect by IP, check the name
    with StereoClient(edge.target, **tls(certs, server_name=EDGE_NAME)) as grpc_client:
        assert np.array_equal(grpc_client.predict(request, timeout=60).disparity, want)
    with HttpStereoClient(edge.url, **tls(certs, server_name=EDGE_NAME)) as http:
        assert np.array_equal(http.predict(request).disparity, want)
    for error in (
        grpc_failure(edge.target, **tls(certs, server_name="wrong.example")),
        http_failure(edge.url, **tls(certs, server_name="wrong.example")),
    ):
        assert error.reason == "hostname_mismatch", error
        assert "'wrong.example'" in error.message and "server_name" in error.message
    assert grpc_failure(edge.target, **tls(certs, server_name="wrong.example")).code == "UNAVAILABLE"


# ----------------------------------------------------------------------------- refused


def test_refused_without_a_client_certificate(edge: NginxEdge, certs: FleetCerts) -> None:
    grpc_error, http_error = grpc_failure(edge.target, **no_cert(certs)), http_failure(edge.url, **no_cert(certs))
    assert (grpc_error.code, grpc_error.reason) == ("UNAUTHENTICATED", "client_certificate_required"), grpc_error
    assert (http_error.code, http_error.reason) == ("HTTP 403", "client_certificate_required"), http_error
    for error in (grpc_error, http_error):
        assert "none is configured" in error.message and "CFNET_CLIENT_CERT" in error.message


def test_refused_with_a_certificate_of_a_foreign_ca(edge: NginxEdge, certs: FleetCerts) -> None:
    for error in (
        grpc_failure(edge.target, **tls(certs, robot=certs.intruder)),
        http_failure(edge.url, **tls(certs, robot=certs.intruder)),
    ):
        assert error.reason == "client_certificate_rejected", error
        assert str(certs.intruder.cert) in error.message and "not signed by the CA the edge trusts" in error.message


def test_a_foreign_ca_does_not_trust_the_edge(edge: NginxEdge, certs: FleetCerts) -> None:
    grpc_error = grpc_failure(edge.target, **tls(certs, ca=certs.other_ca))
    http_error = http_failure(edge.url, **tls(certs, ca=certs.other_ca))
    assert (grpc_error.code, grpc_error.reason) == ("UNAVAILABLE", "unknown_ca"), grpc_error
    assert (http_error.code, http_error.reason) == ("TLS", "unknown_ca"), http_error
    for error in (grpc_error, http_error):
        assert str(certs.other_ca) in error.message and "not signed by a CA this client trusts" in error.message


def test_refused_with_an_expired_or_not_yet_valid_certificate(edge: NginxEdge, certs: FleetCerts) -> None:
    for robot, reason, words in (
        (certs.expired_robot, "client_certificate_expired", "expired on 2020-02-01 00:00 UTC"),
        (certs.future_robot, "client_certificate_not_yet_valid", "valid only from 2090-01-01 00:00 UTC"),
    ):
        settings = tls(certs, robot=robot)
        for error in (grpc_failure(edge.target, **settings), http_failure(edge.url, **settings)):
            assert error.reason == reason and words in error.message, error


def test_an_expired_server_certificate_is_named(certs: FleetCerts) -> None:
    listener = TlsListener(certs.expired_server)
    try:
        target = f"127.0.0.1:{listener.port}"
        for error in (
            grpc_failure(target, ca_file=certs.ca, max_attempts=1),
            http_failure(f"https://{target}", ca_file=certs.ca),
        ):
            assert error.reason == "server_certificate_expired", error
    finally:
        listener.close()


def test_tls_to_a_plaintext_server_says_so(service: ServiceProcess, certs: FleetCerts) -> None:
    grpc_error = grpc_failure(service.grpc_target, ca_file=certs.ca, max_attempts=1)
    http_error = http_failure(service.url.replace("http://", "https://"), ca_file=certs.ca)
    for error in (grpc_error, http_error):
        assert error.reason == "not_tls" and "--insecure" in error.message, error


# ----------------------------------------------------------------------------- the command line


def _cli(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "service.client", *args], cwd=REPO, capture_output=True, text=True, timeout=180, env=env
    )


def test_cli_reaches_the_edge_with_environment_settings_and_names_a_refusal(
    edge: NginxEdge, certs: FleetCerts, tmp_path: Path
) -> None:
    left, right = pair(41)
    (tmp_path / "a_left.png").write_bytes(encode(left))
    (tmp_path / "a_right.png").write_bytes(encode(right))
    env = {k: v for k, v in os.environ.items() if not k.startswith("CFNET_")}
    env.update(
        CFNET_CLIENT_CA=str(certs.ca), CFNET_CLIENT_CERT=str(certs.robot.cert), CFNET_CLIENT_KEY=str(certs.robot.key)
    )
    for transport in ("grpc-stream", "grpc-unary", "http"):
        out = tmp_path / transport
        done = _cli(
            str(tmp_path), "--transport", transport, "--grpc-target", edge.target, "--http-url", edge.url,
            "--out", str(out), "--formats", "npz", env=env,
        )  # fmt: skip
        assert done.returncode == 0, done.stdout + done.stderr
        with np.load(out / "a.npz") as npz:
            assert np.array_equal(npz["disparity"], left[..., 0].astype(np.float32))
    env.pop("CFNET_CLIENT_CERT")
    env.pop("CFNET_CLIENT_KEY")
    for transport in ("grpc-stream", "grpc-unary", "http"):
        done = _cli(
            str(tmp_path), "--transport", transport, "--grpc-target", edge.target, "--http-url", edge.url, env=env
        )
        assert done.returncode == 2, done.stdout + done.stderr
        assert "client_certificate_required" in done.stderr and "none is configured" in done.stderr, done.stderr
