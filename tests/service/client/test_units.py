"""Client pieces without a server: TLS settings and their errors, certificate dates, how TLS
library messages map to causes, the service config (balancing, retries), targets, how answers
are read (the requests' bytes are the wire's: tests/service/wire/test_messages.py), and that the
client package imports nothing of the server."""

from __future__ import annotations

import json
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

import grpc
import numpy as np
import pytest

from service.client import HttpStereoClient, StereoClient, TlsConfig, TlsConfigError
from service.client.grpc_client import channel_options, service_config, target_host
from service.client.messages import result_from_message, serialize
from service.client.tls import cause_of, certificate_validity
from service.wire.stubs import pb
from tests.fakes import require_system
from tests.service.client.support import OPENSSL, FleetCerts, make_fleet_certs
from tests.service.helpers import REPO

needs_openssl = pytest.mark.system(OPENSSL is not None, reason="needs openssl")


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> FleetCerts:
    require_system(OPENSSL is not None, "needs openssl")
    return make_fleet_certs(tmp_path_factory.mktemp("pki"))


@pytest.fixture(autouse=True)
def _no_client_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("CFNET_CLIENT_CA", "CFNET_CLIENT_CERT", "CFNET_CLIENT_KEY", "CFNET_CLIENT_SERVER_NAME"):
        monkeypatch.delenv(name, raising=False)


# ----------------------------------------------------------------------------- TLS settings


@needs_openssl
def test_settings_load_and_arguments_win_over_the_environment(certs: FleetCerts) -> None:
    env = {"CFNET_CLIENT_CA": str(certs.other_ca), "CFNET_CLIENT_SERVER_NAME": "from-env"}
    config = TlsConfig.resolve(ca_file=certs.ca, environ=env)
    assert config is not None and config.ca_file == certs.ca and config.server_name == "from-env"
    assert config.ca_pem == certs.ca.read_bytes() and config.cert_pem is None
    full = TlsConfig.resolve(
        environ={"CFNET_CLIENT_CA": str(certs.ca), "CFNET_CLIENT_CERT": str(certs.robot.cert),
                 "CFNET_CLIENT_KEY": str(certs.robot.key)},
    )  # fmt: skip
    assert full is not None and full.cert_pem == certs.robot.cert.read_bytes()
    assert full.origin("cert_file") == f"CFNET_CLIENT_CERT={certs.robot.cert}"
    # plaintext ignores the environment (a robot may also talk to a local plaintext server)
    assert TlsConfig.resolve(plaintext=True, environ=env) is None


@needs_openssl
def test_bad_settings_are_refused_when_the_client_is_made(certs: FleetCerts, tmp_path: Path) -> None:
    junk = tmp_path / "junk.pem"
    junk.write_text("not a certificate\n")
    cases = [
        ({"ca_file": tmp_path / "missing.crt"}, "cannot read"),
        ({"ca_file": junk}, "holds no PEM certificate"),
        ({"ca_file": certs.ca, "cert_file": certs.robot.cert}, "key_file is not"),
        ({"ca_file": certs.ca, "key_file": certs.robot.key}, "cert_file is not"),
        ({"ca_file": certs.ca, "cert_file": certs.robot.cert, "key_file": certs.intruder.key}, "does not match"),
        ({"ca_file": certs.ca, "cert_file": junk, "key_file": certs.robot.key}, "holds no PEM certificate"),
    ]
    for kwargs, words in cases:
        for make in (lambda kw: StereoClient("127.0.0.1:1", **kw), lambda kw: HttpStereoClient("https://x", **kw)):
            with pytest.raises(TlsConfigError) as info:
                make(kwargs)
            assert words in info.value.message and info.value.reason == "tls_config", (kwargs, info.value)
            assert isinstance(info.value, ValueError)
    # TLS settings with plaintext are a contradiction, not silently dropped
    with pytest.raises(TlsConfigError, match="plaintext"):
        StereoClient("127.0.0.1:1", plaintext=True, ca_file=certs.ca)
    with pytest.raises(TlsConfigError, match="plaintext"):
        HttpStereoClient("http://127.0.0.1:1", cert_file=certs.robot.cert, key_file=certs.robot.key)
    with pytest.raises(ValueError, match="http://HOST"):
        HttpStereoClient("ftp://127.0.0.1:1")


def test_an_environment_setting_is_named_in_its_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CFNET_CLIENT_CA", "/nonexistent/fleet-ca.crt")
    with pytest.raises(TlsConfigError, match=r"CFNET_CLIENT_CA=/nonexistent/fleet-ca\.crt: cannot read"):
        StereoClient("127.0.0.1:1")
    with StereoClient("127.0.0.1:1", plaintext=True) as client:  # ignored for plaintext
        assert client.tls is None


def _openssl_date(cert: Path, which: str) -> datetime:
    out = subprocess.run(
        [str(OPENSSL), "x509", "-in", str(cert), "-noout", f"-{which}"], capture_output=True, text=True, check=True
    ).stdout
    text = out.split("=", 1)[1].strip()
    return datetime.strptime(text, "%b %d %H:%M:%S %Y %Z").replace(tzinfo=timezone.utc)


@needs_openssl
def test_certificate_dates_match_openssl(certs: FleetCerts) -> None:
    for cert in (certs.ca, certs.robot.cert, certs.expired_robot.cert, certs.future_robot.cert, certs.server.cert):
        start, end = certificate_validity(cert.read_bytes())
        assert (start, end) == (_openssl_date(cert, "startdate"), _openssl_date(cert, "enddate")), cert
    assert certificate_validity(certs.expired_robot.cert.read_bytes())[1] == datetime(2020, 2, 1, tzinfo=timezone.utc)
    with pytest.raises(ValueError):
        certificate_validity(b"no certificate here")


def test_tls_library_messages_map_to_causes() -> None:
    # what grpcio (BoringSSL) and Python's ssl (OpenSSL) said on this machine, cut to the part that matters
    cases = {
        "Tls handshake failed (TSI_PROTOCOL_FAILURE): SSL_ERROR_SSL: error:1000007d:SSL routines:"
        "OPENSSL_internal:CERTIFICATE_VERIFY_FAILED: unable to get local issuer certificate": "unknown_ca",
        "CERTIFICATE_VERIFY_FAILED: certificate has expired": "server_certificate_expired",
        "Custom verification check failed with error: UNAUTHENTICATED: Hostname Verification Check failed.":
            "hostname_mismatch",
        "Tls handshake failed (TSI_PROTOCOL_FAILURE): SSL_ERROR_SSL: error:100000f7:SSL routines:"
        "OPENSSL_internal:WRONG_VERSION_NUMBER": "not_tls",
        "[SSL: WRONG_VERSION_NUMBER] wrong version number (_ssl.c:1006)": "not_tls",
        "[SSL: TLSV1_ALERT_UNKNOWN_CA] tlsv1 alert unknown ca": "client_certificate_rejected",
        "[SSL: TLSV13_ALERT_CERTIFICATE_REQUIRED] tlsv13 alert certificate required": "client_certificate_required",
        "SSLV3_ALERT_CERTIFICATE_EXPIRED": "client_certificate_expired",
        "Ssl handshake failed: SSL_ERROR_SYSCALL": "tls_handshake_failed",
    }  # fmt: skip
    for text, cause in cases.items():
        assert cause_of(text) == cause, text
    for text in ("failed to connect to all addresses; last error: UNAVAILABLE: ipv4:127.0.0.1:1: Connection refused",
                 "the server is draining"):  # fmt: skip
        assert cause_of(text) is None


# ----------------------------------------------------------------------------- channels


def test_service_config_balances_and_retries_unary_calls_only() -> None:
    config = service_config()
    assert config["loadBalancingConfig"] == [{"round_robin": {}}]
    (method,) = config["methodConfig"]
    assert sorted(n["method"] for n in method["name"]) == ["GetModelInfo", "Predict"]
    policy = method["retryPolicy"]
    assert policy["maxAttempts"] == 3 and policy["retryableStatusCodes"] == ["UNAVAILABLE", "CANCELLED"]
    assert policy["initialBackoff"] == "0.5s" and policy["backoffMultiplier"] == 2
    assert service_config(max_attempts=9)["methodConfig"][0]["retryPolicy"]["maxAttempts"] == 5  # gRPC's cap
    assert "methodConfig" not in service_config(max_attempts=1, load_balancing="pick_first")
    with pytest.raises(ValueError, match="load_balancing"):
        service_config(load_balancing="least_request")
    with pytest.raises(ValueError, match="max_attempts"):
        service_config(max_attempts=0)
    options = dict(channel_options(max_message_bytes=8 << 20))
    assert json.loads(options["grpc.service_config"]) == config
    assert options["grpc.per_rpc_retry_buffer_size"] == 8 << 20 and options["grpc.enable_retries"] == 1


def test_target_host() -> None:
    assert target_host("edge.example:443") == "edge.example"
    headless = "cfnet-headless.robots.svc.cluster.local"
    assert target_host(f"dns:///{headless}:50051") == headless
    assert target_host("dns://8.8.8.8/cfnet.example:50051") == "cfnet.example"
    assert target_host("ipv4:10.0.0.1:50051,10.0.0.2:50051") == "10.0.0.1"
    assert target_host("ipv6:[::1]:50051") == "::1"
    assert target_host("localhost") == "localhost"


def test_the_client_package_imports_nothing_of_the_server() -> None:
    """The robot's install has no torch, FastAPI or model: importing every client module must
    not need them, and of our own modules it loads only the robot's room and the wire (what the
    import contract in pyproject.toml states; the venv test checks the same from a real robot
    install)."""
    code = (
        "import sys, service.client, service.client.cli, service.client.bag, service.client.files, "
        "service.client.tls\n"
        # (grpc_tools, grpc_health, grpc_reflection: grpc's __init__ imports them itself where installed)
        "heavy = {'torch', 'fastapi', 'starlette', 'uvicorn', 'pydantic', 'pydantic_settings', 'prometheus_client', "
        "'model', 'cfnet_geometry'}\n"
        "room = ('service.client', 'service.wire')\n"
        "ours = [m for m in sys.modules if m.split('.')[0] == 'service' and m != 'service']\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in heavy)"
        " + sorted(m for m in ours if not m.startswith(room)))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", done.stdout


# ----------------------------------------------------------------------------- requests and answers


def test_the_stubs_serializer_passes_request_bytes_through() -> None:
    """The client hands the stubs the wire's request_bytes (tests/service/wire/test_messages.py
    checks those bytes); a message is serialised as protobuf does."""
    plain = pb.PredictRequest(frame=pb.StereoFrame(frame_id="x"))
    assert serialize(plain) == plain.SerializeToString()
    assert serialize(b"already serialised") == b"already serialised"


def test_answers_are_views_of_their_maps() -> None:
    disparity = np.arange(12, dtype="<f4").reshape(3, 4)
    message = pb.FrameResult(frame_id="7", status=pb.FRAME_STATUS_OK)
    message.disparity.height, message.disparity.width, message.disparity.data = 3, 4, disparity.tobytes()
    message.uncertainty.height, message.uncertainty.width, message.uncertainty.data = 3, 4, (disparity / 2).tobytes()
    result = result_from_message(message)
    assert np.array_equal(result.disparity, disparity) and np.array_equal(result.uncertainty, disparity / 2)
    assert result.disparity is not None and not result.disparity.flags.writeable and result.depth is None
    message.uncertainty.width = 5
    with pytest.raises(ValueError, match="map of 3x5 needs 60 bytes, got 48"):
        result_from_message(message)


def test_both_transports_give_the_robot_the_same_metadata() -> None:
    """The server's metadata of one answer, as gRPC's message and as HTTP's headers, reads back
    into one typed ResultMetadata on the robot's side."""
    import httpx

    from service.client.http_client import _metadata as http_metadata
    from service.client.messages import metadata_from_message
    from service.engine import ResultMetadata as ServerMetadata
    from service.engine.results import Timings as ServerTimings
    from service.grpc.builders import metadata_message
    from service.http.encoding import metadata_headers

    meta = ServerMetadata(
        request_id="robot-7.42", height=480, width=640, weights_id="ee5e8f628fc3", random_weights=True,
        device="cuda:0", batch_size=3, batch_id=17, warning="RANDOM WEIGHTS",
        timings=ServerTimings(queue_wait_s=0.0125, inference_s=0.5, ipc_s=0.00125, total_s=0.625),
    )  # fmt: skip
    over_grpc = metadata_from_message(metadata_message(meta))
    over_http = http_metadata(httpx.Headers({**metadata_headers(meta), "X-Request-ID": meta.request_id}))
    assert over_grpc == over_http
    assert (over_grpc.batch_size, over_grpc.weights_id, over_grpc.timings.total_s) == (3, "ee5e8f628fc3", 0.625)
    assert over_grpc.warning == "RANDOM WEIGHTS" and over_grpc.random_weights and over_grpc.device == "cuda:0"


# ----------------------------------------------------------------------------- grpc.aio's lost stream status


class _Rpc(grpc.RpcError):
    def __init__(self, code: grpc.StatusCode, details: str, trailers: tuple[tuple[str, str], ...] = ()) -> None:
        self._code, self._details, self._trailers = code, details, trailers

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return self._details

    def trailing_metadata(self) -> tuple[tuple[str, str], ...]:
        return self._trailers


@pytest.mark.parametrize(
    ("probe", "answered", "expect"),
    [
        # the stream's status was lost; the probe's own error says why (here: the service draining)
        (
            _Rpc(grpc.StatusCode.UNAVAILABLE, "draining", (("cfnet-error", "draining"),)),
            False,
            ("UNAVAILABLE", "draining"),
        ),
        # the probe succeeds: the server is up and refused the stream: retryable
        (None, False, ("UNAVAILABLE", "stream_refused")),
        # after an answer the INTERNAL is the stream's own and is kept
        (None, True, ("INTERNAL", "")),
    ],
)
def test_async_stream_recovers_the_status_grpc_aio_loses(
    probe: _Rpc | None, answered: bool, expect: tuple[str, str]
) -> None:
    import asyncio

    from service.client import AsyncStereoClient

    async def run() -> tuple[str, str]:
        client = AsyncStereoClient("127.0.0.1:1", plaintext=True)

        async def model_info(*_: object, **__: object) -> object:
            if probe is not None:
                raise probe
            return object()

        client._model = model_info
        lost = _Rpc(grpc.StatusCode.INTERNAL, "Internal error from Core")
        error = await client._stream_error(lost, answered)
        await client.close()
        return error.code, error.reason

    assert asyncio.run(run()) == expect
