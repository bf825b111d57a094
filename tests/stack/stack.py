"""The compose stack under test (tests/stack/test_stack.py): start, inspect, disturb, stop.

Everything goes through the real tools: Debian's Docker engine (``/usr/bin/docker``), compose
(compose-go's ``docker-compose``, else the ``docker compose`` plugin), the repository's compose
files, nginx configuration, certificates script and ``deploy/rollout.sh``. The only published
ports are the edge's and Prometheus', on 127.0.0.1, chosen by Docker (host port 0).
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
COMPOSE_FILES = ("docker-compose.yml", "docker-compose.cpu.yml", "docker-compose.scale.yml")
HEIGHT, WIDTH = 64, 128


def docker_binary() -> str | None:
    """Debian's client (it matches Debian's engine); else whatever ``docker`` is on PATH."""
    return "/usr/bin/docker" if os.access("/usr/bin/docker", os.X_OK) else shutil.which("docker")


def compose_argv() -> list[str] | None:
    """compose-go's binary (the dev extra installs it), else the engine's compose plugin."""
    try:
        import compose  # type: ignore[import-not-found]

        binary = Path(compose.__file__).parent / "docker-compose"
        if binary.exists():
            return [str(binary)]
    except ImportError:
        pass
    docker = docker_binary()
    if docker and subprocess.run([docker, "compose", "version"], capture_output=True).returncode == 0:
        return [docker, "compose"]
    return None


def engine_answers() -> bool:
    docker = docker_binary()
    if docker is None:
        return False
    done = subprocess.run([docker, "version", "--format", "{{.Server.Version}}"], capture_output=True, timeout=20)
    return done.returncode == 0


def image_exists(name: str) -> bool:
    docker = docker_binary()
    return bool(docker) and subprocess.run([docker, "image", "inspect", name], capture_output=True).returncode == 0  # type: ignore[list-item]


def stereo_pair(seed: int, height: int = HEIGHT, width: int = WIDTH) -> tuple[bytes, bytes]:
    """A textured PNG pair whose right view is the left shifted by 4-12 px (a real disparity)."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=(height // 4, (width + 16) // 4, 3), dtype=np.uint8)
    texture = np.kron(base, np.ones((4, 4, 1), dtype=np.uint8))[:height]
    shift = int(rng.integers(4, 13))
    left, right = texture[:, shift : shift + width], texture[:, :width]
    out = []
    for image in (left, right):
        buffer = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(image)).save(buffer, format="PNG")
        out.append(buffer.getvalue())
    return out[0], out[1]


@dataclass
class Stack:
    """One compose project of the CPU stack: two replicas, the edge, Prometheus."""

    project: str
    workdir: Path
    image: str
    env: dict[str, str] = field(default_factory=dict)
    edge_port: int = 0
    prometheus_port: int = 0
    #: Image tags the test made (the rollout's new tag): removed with the stack.
    tags: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        docker, compose = docker_binary(), compose_argv()
        assert docker and compose, "needs a Docker client and compose"
        self.docker = docker
        self.compose_cmd = compose
        self.certs = self.workdir / "certs"
        override = self.workdir / "stack.override.yml"
        # Small warm-up, one thread per worker (two replicas share 2 cores), a 2 s health interval
        # so that a restart shows sooner; everything else is the repository's configuration.
        override.write_text(
            "services:\n"
            "  cfnet:\n"
            "    environment:\n"
            "      CFNET_CHECKPOINT: /weights/cfnet_synthetic.fp16.pt\n"
            f'      CFNET_WARMUP_HEIGHT: "{HEIGHT}"\n'
            f'      CFNET_WARMUP_WIDTH: "{WIDTH}"\n'
            '      CFNET_WORKER_THREADS: "1"\n'
            '      CFNET_DECODE_THREADS: "1"\n'
            "    healthcheck:\n"
            "      interval: 2s\n"
        )
        files = [str(REPO / f) for f in COMPOSE_FILES] + [str(override)]
        self.env = {
            **os.environ,
            "COMPOSE_PROJECT_NAME": self.project,
            "COMPOSE_FILE": os.pathsep.join(files),
            "CFNET_IMAGE": self.image,
            "CFNET_REPLICAS": "2",
            "CFNET_WEIGHTS_DIR": str(REPO / "weights"),
            "EDGE_PORT": "127.0.0.1:0",
            "EDGE_CERTS_DIR": str(self.certs),
            "EDGE_MTLS": "on",
            "PROMETHEUS_PORT": "0",
            "EDGE_NGINX_IMAGE": os.environ.get("EDGE_NGINX_IMAGE", "cfnet-edge:bookworm"),
            "PROMETHEUS_IMAGE": os.environ.get("PROMETHEUS_IMAGE", "cfnet-prometheus:bookworm"),
            "COMPOSE": " ".join(self.compose_cmd),
            "DOCKER": self.docker,
            **self.env,
        }

    # ------------------------------------------------------------------ commands

    def run(self, argv: Sequence[str], *, timeout: float = 300, check: bool = True, input: bytes | None = None) -> Any:
        done = subprocess.run(list(argv), env=self.env, capture_output=True, timeout=timeout, input=input, cwd=REPO)
        if check and done.returncode != 0:
            raise AssertionError(
                f"{' '.join(argv)} failed ({done.returncode}):\n{done.stdout.decode()}\n{done.stderr.decode()}"
            )
        return done

    def compose(self, *args: str, timeout: float = 300) -> str:
        return str(self.run([*self.compose_cmd, *args], timeout=timeout).stdout.decode())

    def docker_cmd(self, *args: str, timeout: float = 300, check: bool = True) -> str:
        return str(self.run([self.docker, *args], timeout=timeout, check=check).stdout.decode())

    def inspect(self, container: str, template: str) -> str:
        return self.docker_cmd("inspect", "-f", template, container).strip()

    # ------------------------------------------------------------------ life cycle

    def up(self) -> None:
        self.run(["bash", str(REPO / "deploy" / "certs" / "make-dev-certs.sh"), "-o", str(self.certs),
                  "-r", "robot-001", "-r", "robot-002"])  # fmt: skip
        self.down()
        self.compose("up", "-d", "--no-build", "cfnet", "nginx", "prometheus")
        self.edge_port = self._published("nginx", 8443)
        self.prometheus_port = self._published("prometheus", 9090)

    def _published(self, service: str, port: int) -> int:
        out = self.compose("port", service, str(port)).strip()
        return int(out.rsplit(":", 1)[1])

    def down(self) -> None:
        self.run([*self.compose_cmd, "down", "-v", "--remove-orphans", "-t", "20"], check=False, timeout=300)
        if self.tags:
            self.run([self.docker, "rmi", *self.tags], check=False)
            self.tags.clear()

    def logs(self, service: str, tail: int = 40) -> str:
        done = self.run([*self.compose_cmd, "logs", "--no-color", "--tail", str(tail), service], check=False)
        return str(done.stdout.decode(errors="replace") + done.stderr.decode(errors="replace"))

    def replicas(self, all_states: bool = False) -> list[str]:
        """Container names of the cfnet service (running ones unless all_states)."""
        args = ["ps", "--format", "{{.Name}}"] + (["-a"] if all_states else []) + ["cfnet"]
        return sorted(line for line in self.compose(*args).split() if line)

    def edge(self) -> str:
        return self.compose("ps", "--format", "{{.Name}}", "nginx").split()[0]

    def address(self, container: str) -> str:
        return self.inspect(container, "{{range .NetworkSettings.Networks}}{{.IPAddress}}{{end}}")

    def health(self, container: str) -> str:
        return self.inspect(container, "{{.State.Health.Status}}")

    def routed(self) -> set[str]:
        """Addresses the edge routes HTTP to right now (its expanded nginx.conf)."""
        conf = self.docker_cmd("exec", self.edge(), "cat", "/etc/nginx/nginx.conf")
        return {line.split()[1].split(":")[0] for line in conf.splitlines()
                if line.strip().startswith("server ") and ":8080 " in line}  # fmt: skip

    def wait(self, what: str, predicate: Callable[[], bool], timeout: float = 240, every: float = 0.5) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return
            time.sleep(every)
        raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}\n{self.logs('nginx')}")

    def wait_serving(self, count: int = 2, timeout: float = 300) -> list[str]:
        """Until `count` replicas are healthy and the edge routes to each of them."""

        def ok() -> bool:
            names = self.replicas()
            if len(names) != count or any(self.health(n) != "healthy" for n in names):
                return False
            return {self.address(n) for n in names} <= self.routed()

        self.wait(f"{count} healthy replicas behind the edge", ok, timeout=timeout)
        return self.replicas()

    # ------------------------------------------------------------------ inside a replica

    def exec_python(self, container: str, code: str, stdin: bytes = b"", timeout: float = 120) -> bytes:
        done = self.run([self.docker, "exec", "-i", container, "python", "-c", code], input=stdin, timeout=timeout)
        return bytes(done.stdout)

    def requests_served(self, container: str) -> float:
        """Sum of cfnet_requests_total of one replica (its own /metrics, inside the container)."""
        text = self.exec_python(
            container, "import urllib.request as u; print(u.urlopen('http://127.0.0.1:8080/metrics').read().decode())"
        ).decode()
        return sum(
            float(line.rsplit(" ", 1)[1]) for line in text.splitlines() if line.startswith("cfnet_requests_total{")
        )

    def direct(self, container: str, left: bytes, right: bytes, formats: Sequence[str]) -> dict[str, Any]:
        """The same calls straight to one replica's own ports (no edge, no TLS), run inside it.

        HTTP: the raw answer of POST /disparity per format. gRPC: Predict, PredictSequence (3
        frames) and StreamPredict (3 frames) as lists of :class:`service.client.StereoResult`,
        decoded here from the replica's raw response messages by the client's own code (the
        image carries the server's dependencies only: the calls inside use bare grpc and urllib).
        """
        from service.client import Frame
        from service.client.messages import result_from_message
        from service.wire.messages import frame_message
        from service.wire.stubs import pb

        frames = [Frame(left, right, frame_id=str(i)) for i in range(3)]
        requests = {
            "Predict": [pb.PredictRequest(frame=frame_message(frames[0]))],
            "PredictSequence": [pb.PredictSequenceRequest(frame=frame_message(f)) for f in frames],
            "StreamPredict": [pb.StreamPredictRequest(frame=frame_message(f)) for f in frames],
        }
        payload = {
            "left": base64.b64encode(left).decode(),
            "right": base64.b64encode(right).decode(),
            "formats": list(formats),
            "grpc": {m: [base64.b64encode(r.SerializeToString()).decode() for r in rs] for m, rs in requests.items()},
        }
        raw = json.loads(self.exec_python(container, DIRECT_CALLS, json.dumps(payload).encode()))
        out: dict[str, Any] = {f"http_{f}": base64.b64decode(raw["http"][f]) for f in formats}
        predict = pb.PredictResponse.FromString(base64.b64decode(raw["grpc"]["Predict"][0]))
        out["grpc_predict"] = [result_from_message(predict.result)]
        sequence = pb.PredictSequenceResponse.FromString(base64.b64decode(raw["grpc"]["PredictSequence"][0]))
        out["grpc_sequence"] = [result_from_message(r) for r in sequence.results]
        stream = [pb.StreamPredictResponse.FromString(base64.b64decode(b)) for b in raw["grpc"]["StreamPredict"]]
        out["grpc_stream"] = [result_from_message(r.result) for r in stream]
        return out

    def prometheus(self, path: str) -> Any:
        import httpx

        return httpx.get(f"http://127.0.0.1:{self.prometheus_port}{path}", timeout=10).json()


#: Run inside a replica: POST /disparity in each format (urllib, multipart by hand) and the gRPC
#: methods with the serialized requests it is given (bare grpc, bytes in and out).
DIRECT_CALLS = r"""
import base64, json, sys, urllib.request
import grpc
req = json.load(sys.stdin)
left, right = base64.b64decode(req["left"]), base64.b64decode(req["right"])
out = {"http": {}, "grpc": {}}
boundary = "cfnet-direct-call"
for fmt in req["formats"]:
    parts = []
    for name, data, kind in (("left", left, "image/png"), ("right", right, "image/png"), ("format", fmt.encode(), "")):
        head = f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"'
        head += f'; filename="{name}.png"\r\nContent-Type: {kind}\r\n\r\n' if kind else "\r\n\r\n"
        parts.append(head.encode() + data + b"\r\n")
    body = b"".join(parts) + f"--{boundary}--\r\n".encode()
    request = urllib.request.Request("http://127.0.0.1:8080/disparity", data=body, method="POST",
                                     headers={"Content-Type": f"multipart/form-data; boundary={boundary}"})
    with urllib.request.urlopen(request, timeout=60) as answer:
        out["http"][fmt] = base64.b64encode(answer.read()).decode()
with grpc.insecure_channel("127.0.0.1:50051", options=[("grpc.max_receive_message_length", 64 << 20)]) as channel:
    path = "/cfnet.v1.StereoDepthService/"
    msgs = {m: [base64.b64decode(r) for r in rs] for m, rs in req["grpc"].items()}
    answers = {
        "Predict": [channel.unary_unary(path + "Predict")(msgs["Predict"][0], timeout=60)],
        "PredictSequence": [channel.stream_unary(path + "PredictSequence")(iter(msgs["PredictSequence"]), timeout=60)],
        "StreamPredict": list(channel.stream_stream(path + "StreamPredict")(iter(msgs["StreamPredict"]), timeout=60)),
    }
    out["grpc"] = {m: [base64.b64encode(a).decode() for a in rs] for m, rs in answers.items()}
json.dump(out, sys.stdout)
"""


# ----------------------------------------------------------------------------- load


@dataclass(frozen=True)
class Outcome:
    """One request of the load: when it was sent and answered, and how it ended."""

    client: str
    start: float
    end: float
    ok: bool
    code: str = ""
    detail: str = ""


class Load:
    """Clients sending continuously through the edge (each its own connection), until stopped.

    HTTP clients use :class:`service.client.HttpStereoClient`, gRPC ones
    :class:`service.client.StereoClient` with ``max_attempts=1``, so that the client's own retry
    policy hides nothing: every failure the edge lets through is counted.
    """

    def __init__(self, stack: Stack, kinds: Sequence[str], robot: str = "robot-001") -> None:
        self.stack = stack
        self.kinds = list(kinds)
        self.robot = robot
        self.outcomes: list[Outcome] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.pairs = [stereo_pair(seed) for seed in range(4)]

    def tls(self) -> dict[str, Any]:
        certs = self.stack.certs
        return {
            "ca_file": certs / "ca.crt",
            "cert_file": certs / f"{self.robot}.crt",
            "key_file": certs / f"{self.robot}.key",
        }

    def _client(self, name: str, kind: str) -> None:
        from service.client import Frame, HttpStereoClient, StereoClient, StereoClientError

        port = self.stack.edge_port
        if kind == "http":
            client: Any = HttpStereoClient(f"https://127.0.0.1:{port}", timeout_s=60, **self.tls())
        else:
            client = StereoClient(f"127.0.0.1:{port}", max_attempts=1, **self.tls())
        i = 0
        with client:
            while not self._stop.is_set():
                left, right = self.pairs[i % len(self.pairs)]
                frame = Frame(left, right, frame_id=f"{name}-{i}")
                start = time.monotonic()
                try:
                    result = client.predict(frame) if kind == "http" else client.predict(frame, timeout=60)
                    ok = result.disparity is not None and result.disparity.shape == (HEIGHT, WIDTH)
                    outcome = Outcome(name, start, time.monotonic(), ok, "" if ok else "bad shape")
                except StereoClientError as exc:
                    outcome = Outcome(name, start, time.monotonic(), False, exc.code, str(exc)[:300])
                except Exception as exc:  # a failure the client did not classify is a failure too
                    outcome = Outcome(name, start, time.monotonic(), False, type(exc).__name__, str(exc)[:300])
                with self._lock:
                    self.outcomes.append(outcome)
                i += 1
                if not outcome.ok:
                    # as a robot would: a failed call is counted, then a short pause before the next
                    # (without it, a fast failure turns into a burst into the edge's rate limit)
                    self._stop.wait(0.25)

    def __enter__(self) -> Load:
        for n, kind in enumerate(self.kinds):
            thread = threading.Thread(target=self._client, args=(f"{kind}-{n}", kind), daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=90)

    def snapshot(self) -> list[Outcome]:
        with self._lock:
            return list(self.outcomes)

    def wait_for(self, count: int, timeout: float = 120) -> None:
        """Until `count` more requests were answered (the load really flows)."""
        target = len(self.snapshot()) + count
        deadline = time.monotonic() + timeout
        while len(self.snapshot()) < target:
            if time.monotonic() > deadline:
                raise AssertionError(f"the load stalled: {self.snapshot()[-5:]}")
            time.sleep(0.2)


def between(outcomes: Sequence[Outcome], start: float, end: float) -> list[Outcome]:
    """The requests sent in [start, end)."""
    return [o for o in outcomes if start <= o.start < end]


def summary(name: str, outcomes: Sequence[Outcome]) -> str:
    failed = [o for o in outcomes if not o.ok]
    codes: dict[str, int] = {}
    for o in failed:
        codes[o.code] = codes.get(o.code, 0) + 1
    return f"{name}: {len(outcomes)} requests, {len(failed)} failed {codes if codes else ''}".rstrip()


@dataclass
class Report:
    """The counts the stack test prints at the end (and the note in docs/deploy.md quotes)."""

    lines: list[str] = field(default_factory=list)

    def add(self, line: str) -> None:
        self.lines.append(line)
        print(f"stack: {line}", flush=True)

    def __iter__(self) -> Iterator[str]:
        return iter(self.lines)
