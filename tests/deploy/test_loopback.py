"""The deployment's own nginx and Prometheus configurations, for real, on 127.0.0.1.

Two service instances (CPU, max disparity 32, random weights, one thread each), nginx in front
of them rendered from deploy/nginx/nginx.conf.template (only ports, addresses and paths change),
and Prometheus with deploy/prometheus/prometheus.yml pointed at both. HTTP and gRPC (unary,
client streaming, bidirectional) go through nginx over TLS; every answer is compared with a
direct request to an instance; then mutual TLS, Prometheus' view of the request counter, and
one instance stopping. Every process is stopped by its PID in the fixtures' teardown.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import ssl
import subprocess
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.deploy.support import load_render, nginx_missing_capabilities, start_on_free_ports
from tests.service.helpers import REPO, ServiceProcess, load_npz, metric, pair_files, random_pair

NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if os.access("/usr/sbin/nginx", os.X_OK) else None)
PROMETHEUS = shutil.which("prometheus")
PROMTOOL = shutil.which("promtool")
OPENSSL = shutil.which("openssl")

pytestmark = [
    pytest.mark.slow,
    pytest.mark.system(
        bool(NGINX and PROMETHEUS and PROMTOOL and OPENSSL),
        reason="needs Debian's nginx and prometheus (promtool) and openssl: deploy/ci_checks.sh installs them",
    ),
]

HEIGHT, WIDTH = 64, 128
DISPARITY = "POST /disparity"
render = load_render()


# ----------------------------------------------------------------------------- processes


class Daemon:
    """A foreground server process (nginx, Prometheus) with its output in a file."""

    def __init__(self, argv: list[str], log: Path) -> None:
        self.log_path = log
        self._log = open(log, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int) -> None:
        os.kill(self.proc.pid, sig)

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._log.close()


def wait_for(check: Any, timeout: float, what: str, log: Any = None) -> Any:
    end = time.monotonic() + timeout
    last: Any = None
    while time.monotonic() < end:
        try:
            last = check()
            if last:
                return last
        except (httpx.TransportError, OSError) as exc:
            last = exc
        time.sleep(0.2)
    detail = log() if callable(log) else ""
    raise AssertionError(f"{what} not within {timeout} s (last: {last!r})\n{detail}")


# ----------------------------------------------------------------------------- the stack


@dataclass
class Stack:
    root: Path
    certs: Path
    services: list[ServiceProcess]
    nginx: Daemon
    nginx_dir: Path
    tls_port: int
    status_port: int
    #: What the test sent, by (transport, method, status): compared with Prometheus at the end.
    sent: dict[tuple[str, str, str], int] = field(default_factory=dict)

    @property
    def edge(self) -> str:
        return f"127.0.0.1:{self.tls_port}"

    def count(self, transport: str, method: str, status: str, n: int = 1) -> None:
        key = (transport, method, status)
        self.sent[key] = self.sent.get(key, 0) + n

    def render_nginx(self, mtls: bool) -> None:
        render.render_nginx(
            self.nginx_dir,
            http_upstreams=[s.url.removeprefix("http://") for s in self.services],
            grpc_upstreams=[s.grpc_target for s in self.services],
            listen=f"127.0.0.1:{self.tls_port}",
            status_listen=f"127.0.0.1:{self.status_port}",
            mtls=mtls,
            certs=self.certs,
        )

    def nginx_log(self) -> str:
        error_log = self.nginx_dir / "error.log"
        return self.nginx.log() + (error_log.read_text(errors="replace") if error_log.exists() else "")

    def ssl_context(self, robot: str | None = "robot-001") -> ssl.SSLContext:
        ctx = ssl.create_default_context(cafile=str(self.certs / "ca.crt"))
        if robot is not None:
            ctx.load_cert_chain(str(self.certs / f"{robot}.crt"), str(self.certs / f"{robot}.key"))
        return ctx

    def https(self, robot: str | None = "robot-001") -> httpx.Client:
        return httpx.Client(
            base_url=f"https://{self.edge}", verify=self.ssl_context(robot), timeout=120.0, trust_env=False
        )

    def grpc_channel(self, robot: str | None = "robot-001") -> Any:
        import grpc

        key = chain = None
        if robot is not None:
            key = (self.certs / f"{robot}.key").read_bytes()
            chain = (self.certs / f"{robot}.crt").read_bytes()
        creds = grpc.ssl_channel_credentials((self.certs / "ca.crt").read_bytes(), key, chain)
        return grpc.secure_channel(self.edge, creds, options=[("grpc.enable_http_proxy", 0)])


def _make_certs(out: Path) -> None:
    script = REPO / "deploy" / "certs" / "make-dev-certs.sh"
    subprocess.run(["bash", str(script), "-o", str(out), "-r", "robot-001"], check=True, capture_output=True)
    # A client certificate from another CA: must be refused under mutual TLS.
    other = out / "other-ca"
    subprocess.run(["bash", str(script), "-o", str(other), "-r", "intruder"], check=True, capture_output=True)
    for suffix in ("crt", "key"):
        shutil.copyfile(other / f"intruder.{suffix}", out / f"intruder.{suffix}")


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    assert NGINX is not None  # the module is skipped without it
    missing = nginx_missing_capabilities(NGINX)
    assert not missing, f"{NGINX} lacks what the edge needs: {missing}"
    root = tmp_path_factory.mktemp("loopback")
    certs = root / "certs"
    _make_certs(certs)
    services: list[ServiceProcess] = []
    nginx: Daemon | None = None
    # nginx's workers run as an unprivileged user when the test runs as root: give them a
    # readable prefix (pytest's temp folders are private to their owner).
    nginx_dir = Path(tempfile.mkdtemp(prefix="cfnet-nginx-"))
    os.chmod(nginx_dir, 0o755)
    try:
        for i in range(2):
            services.append(
                ServiceProcess(
                    root / f"service{i}.log",
                    max_disparity="32",
                    worker_threads="1",
                    omp_wait_policy="PASSIVE",
                    warmup_height=str(HEIGHT),
                    warmup_width=str(WIDTH),
                    max_batch_size="4",
                    decode_threads="1",
                )
            )
        for service in services:
            service.wait_ready(timeout=180)
        stack = Stack(root, certs, services, None, nginx_dir, 0, 0)  # type: ignore[arg-type]

        def start_nginx(ports: Sequence[int]) -> Daemon:
            stack.tls_port, stack.status_port = ports
            stack.render_nginx(mtls=False)
            conf = nginx_dir / "nginx.conf"
            (nginx_dir / "error.log").unlink(missing_ok=True)  # a failed attempt's errors are not this one's
            assert NGINX is not None  # the module is skipped without it
            return Daemon([NGINX, "-p", str(nginx_dir), "-c", str(conf), "-g", "daemon off;"], root / "nginx.out")

        def nginx_up(ports: Sequence[int]) -> bool:
            r = httpx.get(f"http://127.0.0.1:{ports[1]}/healthz", timeout=5.0, trust_env=False)
            return r.status_code == 200 and r.headers.get("server", "").startswith("nginx")

        nginx, _ = start_on_free_ports(start_nginx, 2, nginx_up, "nginx")
        stack.nginx = nginx
        yield stack
    finally:
        if nginx is not None:
            nginx.stop()
        for service in services:
            service.stop()
        shutil.rmtree(nginx_dir, ignore_errors=True)


@pytest.fixture(scope="module")
def pair() -> tuple[np.ndarray, np.ndarray]:
    return random_pair(HEIGHT, WIDTH, seed=3)


@pytest.fixture(scope="module")
def reference(stack: Stack, pair: tuple[np.ndarray, np.ndarray]) -> dict[str, np.ndarray]:
    """The maps of the pair from a direct request to the first instance (no nginx)."""
    left, right = pair
    response = stack.services[0].client.post("/disparity", files=pair_files(left, right))
    assert response.status_code == 200, response.text
    assert response.headers["X-CFNet-Batch-Size"] == "1"
    stack.count("http", DISPARITY, "200")
    return load_npz(response.content)


def _disparity_count(service: ServiceProcess, transport: str, method: str, status: str) -> float:
    return metric(service.metrics(), "cfnet_requests_total", transport=transport, method=method, status=status)


def _post_through(stack: Stack, client: httpx.Client, pair: tuple[np.ndarray, np.ndarray]) -> httpx.Response:
    response = client.post("/disparity", files=pair_files(*pair))
    if response.status_code == 200:
        stack.count("http", DISPARITY, "200")
    return response


def _assert_same_maps(got: dict[str, np.ndarray], want: dict[str, np.ndarray], batch_size: int) -> None:
    for name in ("disparity", "uncertainty"):
        assert got[name].dtype == np.float32 and got[name].shape == (HEIGHT, WIDTH)
        if batch_size == 1:  # ran alone: bit for bit the instance's answer
            np.testing.assert_array_equal(got[name], want[name])
        else:  # batched with other frames: equal up to the model's float rounding
            np.testing.assert_allclose(got[name], want[name], rtol=1e-4, atol=1e-3)


# ----------------------------------------------------------------------------- tests


def test_promtool_accepts_the_repository_config_and_rules(tmp_path: Path) -> None:
    prom = REPO / "deploy" / "prometheus"
    for argv in (
        [PROMTOOL, "check", "config", str(prom / "prometheus.yml")],
        [PROMTOOL, "check", "rules", *map(str, sorted((prom / "rules").glob("*.yml")))],
        [PROMTOOL, "test", "rules", *map(str, sorted((prom / "tests").glob("*.yml")))],
    ):
        done = subprocess.run(argv, capture_output=True, text=True, cwd=prom)
        assert done.returncode == 0, f"{' '.join(argv)}:\n{done.stdout}{done.stderr}"
    # and the rendered one the test runs Prometheus with
    rendered = render.render_prometheus(tmp_path, ["127.0.0.1:1", "127.0.0.1:2"])
    done = subprocess.run([PROMTOOL, "check", "config", str(rendered)], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    # a broken rule is caught (the check is not vacuous)
    bad = tmp_path / "bad.rules.yml"
    bad.write_text(
        "groups:\n  - name: x\n    rules:\n      - alert: X\n        expr: sum(rate(cfnet_requests_total[5m])\n"
    )
    assert subprocess.run([PROMTOOL, "check", "rules", str(bad)], capture_output=True).returncode != 0


def test_http_through_nginx_reaches_both_instances_with_correct_answers(
    stack: Stack, pair: tuple[np.ndarray, np.ndarray], reference: dict[str, np.ndarray]
) -> None:
    before = [_disparity_count(s, "http", DISPARITY, "200") for s in stack.services]
    with stack.https() as client:
        for i in range(6):
            response = _post_through(stack, client, pair)
            assert response.status_code == 200, f"request {i}: {response.status_code} {response.text}"
            assert response.headers["X-CFNet-Random-Weights"] == "true"
            assert response.headers["X-Request-ID"]
            _assert_same_maps(load_npz(response.content), reference, int(response.headers["X-CFNet-Batch-Size"]))
        # nginx keeps a robot's X-Request-ID end to end
        kept = client.get("/v1/model", headers={"X-Request-ID": "robot-7.frame-42"})
        assert kept.status_code == 200 and kept.headers["X-Request-ID"] == "robot-7.frame-42"
        assert kept.json()["max_disparity"] == 32
        # per-instance metrics stay internal
        assert client.get("/metrics").status_code == 404
        # nginx refuses a body over the service's upload limit before any instance sees it
        big = client.post("/disparity", content=b"\0" * (64 * 1024 * 1024 + 1), headers={"Content-Type": "x/y"})
        assert big.status_code == 413 and big.json()["error"] == "payload_too_large"
    after = [_disparity_count(s, "http", DISPARITY, "200") for s in stack.services]
    served = [a - b for a, b in zip(after, before, strict=True)]
    assert sum(served) == 6 and min(served) >= 1, f"requests per instance: {served}"


def _frame(pb: Any, pair: tuple[np.ndarray, np.ndarray], frame_id: str) -> Any:
    from tests.service.helpers import encode

    left, right = pair
    return pb.StereoFrame(
        frame_id=frame_id,
        left=pb.Image(encoded=encode(left)),
        right=pb.Image(encoded=encode(right)),
        timeout_s=60.0,
    )


def _maps(result: Any) -> dict[str, np.ndarray]:
    return {
        name: np.frombuffer(getattr(result, name).data, dtype="<f4").reshape(
            getattr(result, name).height, getattr(result, name).width
        )
        for name in ("disparity", "uncertainty")
    }


def test_grpc_through_nginx_unary_and_streaming(
    stack: Stack, pair: tuple[np.ndarray, np.ndarray], reference: dict[str, np.ndarray]
) -> None:
    from service.wire.pb.cfnet.v1 import stereo_depth_pb2_grpc as pb_grpc
    from service.wire.stubs import pb

    before = [_disparity_count(s, "grpc", "Predict", "OK") for s in stack.services]
    with stack.grpc_channel() as channel:
        stub = pb_grpc.StereoDepthServiceStub(channel)
        for i in range(6):
            reply = stub.Predict(pb.PredictRequest(frame=_frame(pb, pair, f"u{i}")), timeout=120)
            stack.count("grpc", "Predict", "OK")
            result = reply.result
            assert result.frame_id == f"u{i}" and result.status == pb.FRAME_STATUS_OK, result
            _assert_same_maps(_maps(result), reference, result.metadata.batch_size)

        frames = [pb.PredictSequenceRequest(frame=_frame(pb, pair, f"s{i}")) for i in range(3)]
        sequence = stub.PredictSequence(iter(frames), timeout=120)
        stack.count("grpc", "PredictSequence", "OK")
        assert [r.frame_id for r in sequence.results] == ["s0", "s1", "s2"]
        for result in sequence.results:
            assert result.status == pb.FRAME_STATUS_OK, result
            _assert_same_maps(_maps(result), reference, result.metadata.batch_size)

        requests = [
            pb.StreamPredictRequest(frame=_frame(pb, pair, f"b{i}"), skip_policy=pb.SKIP_POLICY_NEVER) for i in range(3)
        ]
        answers = list(stub.StreamPredict(iter(requests), timeout=120))
        stack.count("grpc", "StreamPredict", "OK")
        assert [a.result.frame_id for a in answers] == ["b0", "b1", "b2"]
        for answer in answers:
            assert answer.result.status == pb.FRAME_STATUS_OK, answer.result
            _assert_same_maps(_maps(answer.result), reference, answer.result.metadata.batch_size)

        # health checking goes through the same entry point
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
        assert health.status == health_pb2.HealthCheckResponse.SERVING
    after = [_disparity_count(s, "grpc", "Predict", "OK") for s in stack.services]
    served = [a - b for a, b in zip(after, before, strict=True)]
    assert sum(served) == 6 and min(served) >= 1, f"Predict calls per instance: {served}"


def _reload_nginx(stack: Stack, mtls: bool) -> None:
    stack.render_nginx(mtls=mtls)
    stack.nginx.signal(signal.SIGHUP)

    def refused_without_cert() -> bool:
        with stack.https(robot=None) as client:
            return client.get("/readyz").status_code == 403

    if mtls:
        wait_for(refused_without_cert, 60, "nginx reload with mutual TLS", stack.nginx_log)


def test_mutual_tls_admits_the_robot_and_refuses_the_rest(
    stack: Stack, pair: tuple[np.ndarray, np.ndarray], reference: dict[str, np.ndarray]
) -> None:
    _reload_nginx(stack, mtls=True)
    with stack.https("robot-001") as client:
        response = _post_through(stack, client, pair)
        assert response.status_code == 200, response.text
        _assert_same_maps(load_npz(response.content), reference, int(response.headers["X-CFNet-Batch-Size"]))
    with stack.https(robot=None) as client:
        refused = client.post("/disparity", files=pair_files(*pair))
        assert refused.status_code == 403, refused.text
        assert refused.json()["error"] == "client_certificate_required"
    # a certificate from another CA does not get in either (refused in the handshake or with 403)
    with stack.https("intruder") as client:
        try:
            status = client.get("/readyz").status_code
        except httpx.TransportError:
            status = None
        assert status != 200

    import grpc

    from service.wire.pb.cfnet.v1 import stereo_depth_pb2_grpc as pb_grpc
    from service.wire.stubs import pb

    with stack.grpc_channel("robot-001") as channel:
        reply = pb_grpc.StereoDepthServiceStub(channel).Predict(
            pb.PredictRequest(frame=_frame(pb, pair, "m")), timeout=120
        )
        stack.count("grpc", "Predict", "OK")
        assert reply.result.status == pb.FRAME_STATUS_OK
        _assert_same_maps(_maps(reply.result), reference, reply.result.metadata.batch_size)
    for robot in (None, "intruder"):
        with stack.grpc_channel(robot) as channel:
            with pytest.raises(grpc.RpcError) as caught:
                pb_grpc.StereoDepthServiceStub(channel).Predict(
                    pb.PredictRequest(frame=_frame(pb, pair, "x")), timeout=30
                )
            assert caught.value.code() in (grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.UNAVAILABLE), caught.value
            if robot is None:  # the TLS handshake succeeded, nginx answers in gRPC terms
                assert caught.value.code() == grpc.StatusCode.UNAUTHENTICATED, caught.value


def _raw_tls(stack: Stack, request: bytes, robot: str | None = "robot-001") -> tuple[int, dict[str, str], bytes]:
    """Send bytes over TLS to the edge as they are (requests httpx would refuse to make)."""
    import socket

    raw = socket.create_connection(("127.0.0.1", stack.tls_port), timeout=30)
    with raw, stack.ssl_context(robot).wrap_socket(raw, server_hostname="localhost") as tls:
        tls.sendall(request)
        data = b""
        while chunk := tls.recv(65536):
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = dict(line.split(": ", 1) for line in lines[1:] if ": " in line)
    return int(lines[0].split()[1]), {k.lower(): v for k, v in headers.items()}, body


def test_errors_nginx_makes_itself_are_json_or_grpc_shaped(stack: Stack) -> None:
    _reload_nginx(stack, mtls=True)

    def json_error(status: int, headers: dict[str, str], body: bytes) -> str:
        assert headers["content-type"].startswith("application/json"), (status, headers, body)
        parsed = json.loads(body)
        assert set(parsed) == {"error", "detail"} and parsed["detail"], parsed
        return str(parsed["error"])

    # 400: a request line nginx cannot parse
    status, headers, body = _raw_tls(stack, b"GET /v1/model HTTP/1.1 junk\r\nHost: x\r\n\r\n")
    assert (status, json_error(status, headers, body)) == (400, "bad_request")
    # 494: a header larger than nginx's buffers (answered 400)
    status, headers, body = _raw_tls(
        stack, b"GET /v1/model HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 40000 + b"\r\nConnection: close\r\n\r\n"
    )
    assert (status, json_error(status, headers, body)) == (400, "header_too_large")
    # 405: TRACE anywhere, POST outside /disparity
    status, headers, body = _raw_tls(stack, b"TRACE /v1/model HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
    assert (status, json_error(status, headers, body)) == (405, "method_not_allowed")
    with stack.https("robot-001") as client:
        post = client.post("/v1/model")
        assert post.status_code == 405 and post.json()["error"] == "method_not_allowed"
        assert post.headers["allow"] == "GET, HEAD"
        missing = client.get("/metrics")
        assert missing.status_code == 404 and missing.json()["error"] == "not_found"
    # 413 from the header alone, before any body byte is read
    status, headers, body = _raw_tls(
        stack,
        b"POST /disparity HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
        + f"Content-Length: {65 * 1024 * 1024}\r\nConnection: close\r\n\r\n".encode(),
    )
    assert (status, json_error(status, headers, body)) == (413, "payload_too_large")
    # 495 / 496: a certificate of another CA, none at all (both 403 in JSON)
    status, headers, body = _raw_tls(stack, b"GET /readyz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n", None)
    assert (status, json_error(status, headers, body)) == (403, "client_certificate_required")
    try:
        status, headers, body = _raw_tls(
            stack, b"GET /readyz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n", "intruder"
        )
    except (ssl.SSLError, OSError):  # refused in the handshake: no HTTP answer at all
        status = 0
    if status:
        assert (status, json_error(status, headers, body)) == (403, "client_certificate_invalid")

    import grpc

    # a gRPC call to a service the edge does not route: nginx's 405, answered UNIMPLEMENTED
    with stack.grpc_channel("robot-001") as channel:
        call = channel.unary_unary("/cfnet.v2.Nothing/Here")
        with pytest.raises(grpc.RpcError) as caught:
            call(b"", timeout=30)
        assert caught.value.code() == grpc.StatusCode.UNIMPLEMENTED, caught.value


def _prom_query(base: str, query: str) -> dict[tuple[tuple[str, str], ...], float]:
    response = httpx.get(f"{base}/api/v1/query", params={"query": query}, timeout=10, trust_env=False)
    response.raise_for_status()
    body = response.json()
    assert body["status"] == "success", body
    return {tuple(sorted(r["metric"].items())): float(r["value"][1]) for r in body["data"]["result"]}


def test_prometheus_scrapes_both_instances_and_counts_what_was_sent(stack: Stack, tmp_path: Path) -> None:
    targets = [s.url.removeprefix("http://") for s in stack.services]

    def start_prometheus(ports: Sequence[int]) -> Daemon:
        assert PROMETHEUS is not None and PROMTOOL is not None  # the module is skipped without them
        config = render.render_prometheus(tmp_path / "prometheus", targets, self_address=f"127.0.0.1:{ports[0]}")
        done = subprocess.run([PROMTOOL, "check", "config", str(config)], capture_output=True, text=True)
        assert done.returncode == 0, done.stdout + done.stderr
        argv = [
            PROMETHEUS,
            f"--config.file={config}",
            f"--storage.tsdb.path={tmp_path / 'data'}",
            f"--web.listen-address=127.0.0.1:{ports[0]}",
        ]
        return Daemon(argv, tmp_path / "prometheus.log")

    def prometheus_up(ports: Sequence[int]) -> bool:
        r = httpx.get(f"http://127.0.0.1:{ports[0]}/-/ready", timeout=5, trust_env=False)
        return r.status_code == 200 and "Prometheus" in r.text

    prometheus, (port,) = start_on_free_ports(start_prometheus, 1, prometheus_up, "Prometheus", timeout=120)
    base = f"http://127.0.0.1:{port}"
    try:
        ups = wait_for(
            lambda: (r := _prom_query(base, 'up{job="cfnet"} == 1')) and len(r) == 2 and r,
            120,
            "both instances up in Prometheus",
            prometheus.log,
        )
        assert {dict(k)["instance"] for k in ups} == set(targets)
        # The request counter, summed over both instances, is exactly what this module sent.
        for (transport, method, status), sent in sorted(stack.sent.items()):
            query = (
                f'sum(cfnet_requests_total{{job="cfnet",transport="{transport}",method="{method}",status="{status}"}})'
            )
            wait_for(
                lambda q=query, n=sent: _prom_query(base, q) == {(): float(n)},
                120,
                f"{query} == {sent} (got {_prom_query(base, query)})",
                prometheus.log,
            )
        assert stack.sent[("http", DISPARITY, "200")] >= 7
        # the rules loaded and evaluate
        rules = httpx.get(f"{base}/api/v1/rules", timeout=10, trust_env=False).json()["data"]["groups"]
        assert {g["name"] for g in rules} >= {"cfnet.recording", "cfnet.alerts"}
        assert all(r["health"] != "err" for g in rules for r in g["rules"]), rules
    finally:
        prometheus.stop()


def test_requests_keep_succeeding_when_an_instance_stops(
    stack: Stack, pair: tuple[np.ndarray, np.ndarray], reference: dict[str, np.ndarray]
) -> None:
    _reload_nginx(stack, mtls=False)
    survivor, stopped = stack.services
    assert stopped.stop() == 0  # SIGTERM: drains and exits 0
    before = _disparity_count(survivor, "http", DISPARITY, "200")
    with stack.https() as client:
        for i in range(4):
            response = _post_through(stack, client, pair)
            assert response.status_code == 200, f"request {i} after the stop: {response.text}\n{stack.nginx_log()}"
            _assert_same_maps(load_npz(response.content), reference, int(response.headers["X-CFNet-Batch-Size"]))
    assert _disparity_count(survivor, "http", DISPARITY, "200") - before == 4
    from service.wire.pb.cfnet.v1 import stereo_depth_pb2_grpc as pb_grpc
    from service.wire.stubs import pb

    with stack.grpc_channel() as channel:
        stub = pb_grpc.StereoDepthServiceStub(channel)
        for i in range(3):
            reply = stub.Predict(pb.PredictRequest(frame=_frame(pb, pair, f"f{i}")), timeout=120)
            assert reply.result.status == pb.FRAME_STATUS_OK
            _assert_same_maps(_maps(reply.result), reference, reply.result.metadata.batch_size)
    assert stack.nginx.alive(), stack.nginx_log()
    with contextlib.suppress(FileNotFoundError):
        assert "[emerg]" not in (stack.nginx_dir / "error.log").read_text()
