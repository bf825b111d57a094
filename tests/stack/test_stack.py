"""The CPU stack of docker-compose*.yml, run for real: two replicas behind the repository's nginx
(TLS and mutual TLS with the dev certificates), Prometheus, and robots using the project's client.

Opt-in (it needs a Docker engine and built images, and takes minutes): ``make stack-test`` or
``CFNET_STACK_TEST=1 pytest tests/stack``; .ci/run builds the images and runs it. With
CFNET_STACK_TEST=1 a missing engine or image is a failure, not a skip.

One compose project for the module; the tests run in file order and the last one disturbs the
stack (stop, rolling upgrade, kill, a crash, rate limits, everything down) under load from four
clients and prints the counts.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import signal
import ssl
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.stack.stack import (
    HEIGHT,
    WIDTH,
    Load,
    Report,
    Stack,
    between,
    compose_argv,
    engine_answers,
    image_exists,
    stereo_pair,
    summary,
)

IMAGE = os.environ.get("CFNET_STACK_IMAGE", "cfnet-service:cpu")


def shipped_weights_id() -> str:
    """The weights id the stack serves: the first 12 hex digits of the shipped file's sha256 (as
    model.checkpoint.file_sha256 computes it; compose mounts this checkout's weights/)."""
    path = Path(__file__).resolve().parents[2] / "weights" / "cfnet_synthetic.fp16.pt"
    return hashlib.sha256(path.read_bytes()).hexdigest()[:12]


EDGE_IMAGE = os.environ.get("EDGE_NGINX_IMAGE", "cfnet-edge:bookworm")
PROMETHEUS_IMAGE = os.environ.get("PROMETHEUS_IMAGE", "cfnet-prometheus:bookworm")
REQUESTED = os.environ.get("CFNET_STACK_TEST") == "1"

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not REQUESTED, reason="the compose stack test is opt-in: make stack-test (CFNET_STACK_TEST=1)"),
]


@pytest.fixture(scope="module")
def stack() -> Iterator[Stack]:
    missing = [name for name in (IMAGE, EDGE_IMAGE, PROMETHEUS_IMAGE) if engine_answers() and not image_exists(name)]
    assert engine_answers(), "no Docker engine answers (docker/engine.sh start)"
    assert compose_argv(), "no compose (pip install compose-go, or the docker compose plugin)"
    assert not missing, f"images missing: {missing} (make image; deploy/airgap/edge-images.sh)"
    with tempfile.TemporaryDirectory(prefix="cfnet-stack-") as tmp:
        s = Stack(project=f"cfnetstack{os.getpid()}", workdir=Path(tmp), image=IMAGE)
        try:
            s.up()
            s.wait_serving(2)
            yield s
        finally:
            if os.environ.get("CFNET_STACK_KEEP") != "1":
                s.down()


def _tls(stack: Stack, robot: str = "robot-001") -> dict[str, object]:
    certs = stack.certs
    return {"ca_file": certs / "ca.crt", "cert_file": certs / f"{robot}.crt", "key_file": certs / f"{robot}.key"}


def _https(stack: Stack, robot: str | None) -> httpx.Client:
    """A plain httpx client for the edge's own answers, with `robot`'s certificate (None: none)."""
    context = ssl.create_default_context(cafile=str(stack.certs / "ca.crt"))
    if robot is not None:
        context.load_cert_chain(str(stack.certs / f"{robot}.crt"), str(stack.certs / f"{robot}.key"))
    return httpx.Client(base_url=f"https://127.0.0.1:{stack.edge_port}", verify=context, timeout=30)


def _arrays(npz: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(npz)) as data:
        return {k: data[k] for k in data.files}


# ----------------------------------------------------------------------------- the containers


def test_replicas_are_healthy_non_root_on_a_read_only_root(stack: Stack) -> None:
    for name in stack.replicas():
        assert stack.health(name) == "healthy"
        assert stack.inspect(name, "{{.HostConfig.ReadonlyRootfs}}") == "true"
        assert stack.inspect(name, "{{.Config.User}}") == "10001:10001"
        uids = stack.docker_cmd("top", name, "-eo", "uid,pid,args").splitlines()[1:]
        assert uids and all(line.split()[0] == "10001" for line in uids), uids
        # the root filesystem refuses writes; /tmp is the tmpfs
        probe = "import pathlib\ntry:\n pathlib.Path('/app/x').write_text('x'); print('wrote')\n"
        probe += "except OSError as e: print(e.errno)"
        assert stack.exec_python(name, probe).decode().strip() == "30"  # EROFS
        assert stack.inspect(name, "{{.HostConfig.RestartPolicy.Name}}") == "unless-stopped"


def test_prometheus_scrapes_both_replicas_with_the_rules_loaded(stack: Stack) -> None:
    addresses = {f"{stack.address(n)}:8080" for n in stack.replicas()}

    def scraped() -> bool:
        targets = stack.prometheus("/api/v1/targets")["data"]["activeTargets"]
        up = {t["labels"]["instance"] for t in targets if t["labels"]["job"] == "cfnet" and t["health"] == "up"}
        return up == addresses

    stack.wait("Prometheus scraping both replicas", scraped, timeout=120, every=2)
    groups = stack.prometheus("/api/v1/rules")["data"]["groups"]
    rules = {r["name"] for g in groups for r in g["rules"]}
    assert {"CFNetFleetDown", "CFNetInstanceDown", "CFNetLatencyHigh"} <= rules, rules
    # the service's own metrics arrived
    result = stack.prometheus("/api/v1/query?query=cfnet_workers_ready")["data"]["result"]
    assert {r["metric"]["instance"] for r in result} == addresses


# ----------------------------------------------------------------------------- through the edge


def test_http_every_format_through_the_edge_equals_a_direct_call(stack: Stack) -> None:
    from service.client import Frame, HttpStereoClient

    left, right = stereo_pair(7)
    formats = ["npz", "json", "png", "preview"]
    direct = stack.direct(stack.replicas()[0], left, right, formats)
    with HttpStereoClient(f"https://127.0.0.1:{stack.edge_port}", **_tls(stack)) as client:  # type: ignore[arg-type]
        result = client.predict(Frame(left, right, frame_id="edge"))
        assert result.disparity is not None and result.disparity.shape == (HEIGHT, WIDTH)
        expected = _arrays(direct["http_npz"])
        np.testing.assert_array_equal(result.disparity, expected["disparity"])
        np.testing.assert_array_equal(result.uncertainty, expected["uncertainty"])  # type: ignore[arg-type]
        assert result.metadata.weights_id == shipped_weights_id()
        files = {"left": ("left.png", left, "image/png"), "right": ("right.png", right, "image/png")}
        for fmt in formats:
            response = client.client.post("/disparity", files=files, data={"format": fmt})
            assert response.status_code == 200, response.text
            if fmt == "json":
                body, want = response.json(), json.loads(direct["http_json"])
                for key in ("disparity", "uncertainty"):
                    assert body[key] == want[key], key
            elif fmt == "npz":
                got = _arrays(response.content)
                assert got.keys() == expected.keys()
                for key, value in expected.items():
                    np.testing.assert_array_equal(got[key], value)
            else:
                assert response.content[:8] == b"\x89PNG\r\n\x1a\n"
                assert response.content == direct[f"http_{fmt}"], fmt


def test_grpc_predict_sequence_and_stream_through_the_edge_equal_direct_calls(stack: Stack) -> None:
    from service.client import Frame, StereoClient

    left, right = stereo_pair(8)
    direct = stack.direct(stack.replicas()[1], left, right, [])
    frames = [Frame(left, right, frame_id=str(i)) for i in range(3)]
    with StereoClient(f"127.0.0.1:{stack.edge_port}", max_attempts=1, **_tls(stack)) as client:  # type: ignore[arg-type]
        answers = {
            "grpc_predict": [client.predict(frames[0], timeout=60)],
            "grpc_sequence": client.predict_sequence(frames, timeout=60),
            "grpc_stream": list(client.stream_predict(frames, timeout=60)),
        }
        assert client.model_info()["weights_id"] == shipped_weights_id()
    for method, results in answers.items():
        want = direct[method]
        assert len(results) == len(want) == (1 if method == "grpc_predict" else 3), method
        for got, expected in zip(results, want, strict=True):
            assert got.status == expected.status == "ok", (method, got)
            assert got.frame_id == expected.frame_id
            np.testing.assert_array_equal(got.disparity, expected.disparity)  # type: ignore[arg-type]
            np.testing.assert_array_equal(got.uncertainty, expected.uncertainty)  # type: ignore[arg-type]


def test_the_edge_refuses_robots_without_a_fleet_certificate_in_json(stack: Stack) -> None:
    from service.client import StereoTlsError

    with _https(stack, None) as anonymous_client:
        anonymous = anonymous_client.get("/v1/model")
    assert anonymous.status_code == 403 and anonymous.json()["error"] == "client_certificate_required"
    with _https(stack, "robot-001") as robot:
        for method, path, status, error in [
            ("POST", "/v1/model", 405, "method_not_allowed"),
            ("GET", "/metrics", 404, "not_found"),
        ]:
            response = robot.request(method, path)
            assert response.status_code == status and response.json()["error"] == error, response.text
            assert response.headers["content-type"].startswith("application/json")
    from service.client import StereoClient

    with StereoClient(f"127.0.0.1:{stack.edge_port}", ca_file=stack.certs / "ca.crt", max_attempts=1) as client:
        with pytest.raises(StereoTlsError) as refused:
            client.model_info()
        assert refused.value.reason == "client_certificate_required"


# ----------------------------------------------------------------------------- under load


def edge_story(stack: Stack) -> str:
    """The edge's routing decisions and upstream errors, and each replica's lifecycle lines, for a
    failure message (the access log lines are left out)."""
    keep = ("cfnet-edge", "listening", "draining", "leaving", "ready on", "received SIG")
    edge = [line for line in stack.logs("nginx", 100000).splitlines() if "cfnet-edge" in line or "emerg" in line]
    replicas = [line for line in stack.logs("cfnet", 100000).splitlines() if any(k in line for k in keep)]
    errors = [line for line in stack.logs("nginx", 100000).splitlines() if "upstream" in line and "[error]" in line]
    errors = errors[:5] + errors[-10:] if len(errors) > 15 else errors
    edge_id = stack.compose("ps", "-q", "nginx").strip()
    show = "grep -n 'server ' /etc/nginx/nginx.conf; ps -ef"
    state = stack.docker_cmd("exec", edge_id, "sh", "-c", show, check=False)
    clock = f"wall clock {time.strftime('%H:%M:%S', time.gmtime())} UTC = monotonic {time.monotonic():.1f}"
    return "\n".join([clock, "edge watcher:", *edge[-40:], "replicas:", *replicas[-40:], "edge errors:", *errors,
                      "edge state now:", state])  # fmt: skip


def wait_process_gone(pid: int, timeout: float = 30) -> float:
    """When the host process ``pid`` has exited (its /proc entry is gone), by time.monotonic()."""
    deadline = time.monotonic() + timeout
    while Path(f"/proc/{pid}").exists():
        if time.monotonic() > deadline:
            raise AssertionError(f"process {pid} still exists {timeout} s after it was killed")
        time.sleep(0.002)
    return time.monotonic()


def test_stop_upgrade_kill_crash_rate_limit_and_all_down_under_load(stack: Stack) -> None:
    report = Report()
    first, second = stack.replicas()

    with Load(stack, ["http", "http", "grpc", "grpc"]) as load:
        load.wait_for(12)

        # ---- docker stop of one replica (SIGTERM, drain): 0 failed
        t0 = time.monotonic()
        stack.docker_cmd("stop", "-t", "140", first, timeout=200)
        load.wait_for(12)
        t1 = time.monotonic()
        stopped = between(load.snapshot(), t0 - 1, t1)
        report.add(summary("docker stop of one of two replicas", stopped))
        assert all(o.ok for o in stopped), f"{[o for o in stopped if not o.ok][:5]}\n{edge_story(stack)}"
        stack.docker_cmd("start", first)
        stack.wait_serving(2)

        # ---- rolling upgrade of both replicas to a new image tag: 0 failed
        new_tag = f"{IMAGE}-rollout-{os.getpid()}"
        stack.tags.append(new_tag)
        stack.run([stack.docker, "build", "-q", "-t", new_tag, "-"],
                  input=f"FROM {IMAGE}\nLABEL org.cfnet.rollout={os.getpid()}\n".encode())  # fmt: skip
        new_id = stack.docker_cmd("image", "inspect", "-f", "{{.Id}}", new_tag).strip()
        t0 = time.monotonic()
        stack.run(["bash", "deploy/rollout.sh", new_tag], timeout=900)
        load.wait_for(8)
        t1 = time.monotonic()
        upgraded = between(load.snapshot(), t0, t1)
        report.add(summary(f"rolling upgrade of both replicas to {new_tag}", upgraded))
        assert all(o.ok for o in upgraded), f"{[o for o in upgraded if not o.ok][:5]}\n{edge_story(stack)}"
        replicas = stack.wait_serving(2)
        assert {stack.inspect(n, "{{.Image}}") for n in replicas} == {new_id}
        assert not set(replicas) & {first, second}
        stack.env["CFNET_IMAGE"] = new_tag  # what the operator writes into .env afterwards

        # ---- docker kill of one replica: at most the requests in flight fail, 503/UNAVAILABLE
        victim, survivor = replicas
        load.wait_for(8)
        victim_pid = int(stack.inspect(victim, "{{.State.Pid}}"))
        t_kill = time.monotonic()
        stack.docker_cmd("kill", victim)
        t_dead = wait_process_gone(victim_pid)
        stack.wait("the edge dropping the killed replica", lambda: stack.address(survivor) == " ".join(
            sorted(stack.routed())), timeout=30)  # fmt: skip
        load.wait_for(12)
        t1 = time.monotonic()
        outcomes = load.snapshot()
        # In flight: sent before the process was gone (between the signal and its exit its
        # listening sockets still complete handshakes, and what they take dies with it).
        in_flight = [o for o in outcomes if o.start < t_dead and o.end > t_kill]
        after = between(outcomes, t_dead, t1)
        failed = [o for o in outcomes if not o.ok and o.end >= t_kill]
        report.add(
            summary("docker kill of one replica", [o for o in outcomes if o.end >= t_kill and o.start < t1])
            + f" ({len(in_flight)} in flight at the kill;"
            f" the process was gone {1000 * (t_dead - t_kill):.0f} ms after it)"
        )
        assert all(o.start < t_dead for o in failed), f"failed after the kill: {failed}\n{edge_story(stack)}"
        assert len(failed) <= len(in_flight)
        assert all(o.code in ("HTTP 503", "UNAVAILABLE") for o in failed), failed
        assert all(o.ok for o in after)

        # ---- the main process of a replica dies (killed from the host): restarted, traffic again
        stack.docker_cmd("start", victim)
        stack.wait_serving(2)
        crashed = victim
        restarts = int(stack.inspect(crashed, "{{.RestartCount}}"))
        served = stack.requests_served(crashed)
        crashed_pid = int(stack.inspect(crashed, "{{.State.Pid}}"))
        t_crash = time.monotonic()
        os.kill(crashed_pid, signal.SIGKILL)
        t_gone = wait_process_gone(crashed_pid)
        stack.wait("the restart policy restarting the replica",
                   lambda: int(stack.inspect(crashed, "{{.RestartCount}}")) > restarts, timeout=60)  # fmt: skip
        stack.wait_serving(2)
        load.wait_for(16)
        assert stack.requests_served(crashed) > 0, "the restarted replica takes no traffic"
        outcomes = load.snapshot()
        crash_failed = [o for o in outcomes if not o.ok and o.end >= t_crash]
        report.add(
            summary("host kill -9 of a replica's main process", [o for o in outcomes if o.end >= t_crash])
            + f"; restarted by its policy (RestartCount {restarts} -> {stack.inspect(crashed, '{{.RestartCount}}')}),"
            f" served {served:.0f} requests before, takes traffic again"
            f" (the process was gone {1000 * (t_gone - t_crash):.0f} ms after the signal)"
        )
        assert all(o.start < t_gone and o.code in ("HTTP 503", "UNAVAILABLE") for o in crash_failed), (
            f"{crash_failed}\n{edge_story(stack)}"
        )

    # ---- one robot over its rate limit gets the edge's JSON 429, another keeps getting 200s
    from concurrent.futures import ThreadPoolExecutor

    def robot(name: str) -> httpx.Client:
        return _https(stack, name)

    with robot("robot-001") as noisy, robot("robot-002") as calm, ThreadPoolExecutor(8) as pool:
        flood = [pool.submit(noisy.get, "/healthz") for _ in range(240)]
        calm_codes = []
        for _ in range(10):
            calm_codes.append(calm.get("/healthz").status_code)
            time.sleep(0.05)
        answers = [f.result() for f in flood]
    limited = [r for r in answers if r.status_code == 429]
    report.add(
        f"rate limit: robot-001 {len(answers)} requests, {len(limited)} got 429, "
        f"{sum(r.status_code == 200 for r in answers)} got 200; robot-002 meanwhile {calm_codes.count(200)}/10 got 200"
    )
    assert limited and all(r.json() == {"error": "rate_limited", "detail": r.json()["detail"]} for r in limited)
    assert all(r.headers["retry-after"] == "1" for r in limited)
    assert calm_codes == [200] * 10

    # ---- every replica down: JSON 503 over HTTP, UNAVAILABLE over gRPC
    from service.client import Frame, StereoClient, StereoClientError

    names = stack.replicas()
    stack.docker_cmd("stop", "-t", "30", *names, timeout=120)
    stack.wait("the edge without replicas", lambda: not stack.routed(), timeout=30)
    left, right = stereo_pair(3)
    with robot("robot-002") as client:
        files = {"left": ("l.png", left, "image/png"), "right": ("r.png", right, "image/png")}
        down = client.post("/disparity", files=files)
    assert down.status_code == 503 and down.json()["error"] == "unavailable", down.text
    edge = f"127.0.0.1:{stack.edge_port}"
    with (
        StereoClient(edge, max_attempts=1, **_tls(stack, "robot-002")) as grpc_client,
        pytest.raises(  # type: ignore[arg-type]
            StereoClientError
        ) as unavailable,
    ):
        grpc_client.predict(Frame(left, right), timeout=30)
    assert unavailable.value.code == "UNAVAILABLE", unavailable.value
    report.add(f"all replicas down: HTTP {down.status_code} {down.json()['error']}, gRPC {unavailable.value.code}")
    print("\n".join(["", "stack test counts:", *report]), flush=True)
