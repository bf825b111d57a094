"""Shared helpers of the service tests: a real service subprocess, images, metrics parsing."""

from __future__ import annotations

import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import httpx
import numpy as np
from PIL import Image
from prometheus_client.parser import text_string_to_metric_families

REPO = Path(__file__).resolve().parents[2]

#: Settings of the test servers: small, fast on 2 cores, deterministic.
BASE_ENV = {
    "CFNET_ALLOW_RANDOM_WEIGHTS": "true",
    "CFNET_SEED": "0",
    "CFNET_MAX_DISPARITY": "64",
    "CFNET_WORKER_THREADS": "1",
    "CFNET_OMP_WAIT_POLICY": "PASSIVE",
    "CFNET_WARMUP_HEIGHT": "64",
    "CFNET_WARMUP_WIDTH": "128",
    "CFNET_DECODE_THREADS": "2",
    "CFNET_LOG_LEVEL": "info",
    # the drain tests send SIGTERM and expect refusals at once; the delay has its own test
    "CFNET_SHUTDOWN_DELAY_S": "0",
}


def free_port() -> int:
    """A port that was free a moment ago, for a daemon that cannot bind port 0 and say which it
    got (nginx, Prometheus). It may be taken again before the daemon binds it: start such daemons
    with :func:`tests.deploy.support.start_on_free_ports`, which retries. Our own servers never
    need it: they bind port 0 themselves and report their ports (:class:`ServiceProcess`)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServiceProcess:
    """``python -m service`` on 127.0.0.1, its log in a file.

    The server binds HTTP and gRPC to port 0 itself (unless ``http_port``/``grpc_port`` are given)
    and writes the ports it got to its port file (``CFNET_PORT_FILE``) once both listen;
    :meth:`wait_listening` reads them back. No port is picked here and bound there later, so
    servers started side by side can never meet on one port. ``port``, ``grpc_port``, ``url``,
    ``grpc_target`` and ``client`` wait for the port file on first use.
    """

    def __init__(self, log_path: Path, *, argv: Sequence[str] = ("-m", "service"), **settings: str) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("CFNET_")}
        env.update(BASE_ENV)
        env.update(CFNET_HTTP_PORT="0", CFNET_GRPC_PORT="0")
        env.update({f"CFNET_{k.upper()}": str(v) for k, v in settings.items()})
        self.port_file = log_path.with_name(log_path.stem + ".ports.json")
        self.port_file.unlink(missing_ok=True)  # never read a previous run's ports
        env.update(CFNET_HOST="127.0.0.1", CFNET_PORT_FILE=str(self.port_file), OMP_WAIT_POLICY="PASSIVE")
        env["PYTHONPATH"] = str(REPO)
        self.log_path = log_path
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, *argv], cwd=REPO, env=env, stdout=self._log, stderr=subprocess.STDOUT
        )
        self._ports: tuple[int, int] | None = None
        self._client: httpx.Client | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_listening(self, timeout: float = 180.0) -> tuple[int, int]:
        """``(http_port, grpc_port)`` from the server's port file, once both servers listen."""
        if self._ports is not None:
            return self._ports
        end = time.monotonic() + timeout
        while True:
            # The server writes the file atomically (rename), so it is absent or complete.
            try:
                ports = json.loads(self.port_file.read_text())
            except FileNotFoundError:
                ports = None
            if ports is not None:
                assert ports["pid"] == self.proc.pid, f"{self.port_file} is another process's: {ports}"
                self._ports = (int(ports["http_port"]), int(ports["grpc_port"]))
                return self._ports
            if self.proc.poll() is not None:
                raise RuntimeError(f"service exited with {self.proc.returncode} before listening:\n{self.log()}")
            if time.monotonic() >= end:
                raise TimeoutError(f"service not listening after {timeout} s:\n{self.log()}")
            time.sleep(0.05)

    @property
    def port(self) -> int:
        return self.wait_listening()[0]

    @property
    def grpc_port(self) -> int:
        return self.wait_listening()[1]

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    @property
    def client(self) -> httpx.Client:
        if self._client is None:
            self._client = httpx.Client(base_url=self.url, timeout=120.0)
        return self._client

    def wait_ready(self, timeout: float = 180.0) -> None:
        """Wait until ``/readyz`` says ready (a worker loaded and warmed up)."""
        end = time.monotonic() + timeout
        self.wait_listening(timeout)
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"service exited with {self.proc.returncode}:\n{self.log()}")
            try:
                if self.client.get("/readyz", timeout=10.0).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise TimeoutError(f"service not ready after {timeout} s:\n{self.log()}")

    def wait_metric(self, name: str, at_least: float, timeout: float = 120.0, **labels: str) -> float:
        """Wait until the sample ``name{labels}`` reaches ``at_least``; returns its value.

        Tests wait on what the server reports (a batch dispatched, requests in flight) rather
        than sleeping and hoping: on a busy machine a sleep is never long enough.
        """
        end = time.monotonic() + timeout
        while True:
            value = metric(self.metrics(), name, **labels)
            if value >= at_least:
                return value
            if self.proc.poll() is not None or time.monotonic() >= end:
                raise AssertionError(f"{name}{labels} = {value} < {at_least} after {timeout} s:\n{self.log()}")
            time.sleep(0.02)

    def worker_pids(self) -> list[int]:
        info = self.client.get("/v1/model").json()
        return [w["pid"] for w in info["workers"] if w["pid"] is not None]

    def metrics(self) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
        return parse_metrics(self.client.get("/metrics").text)

    def stop(self) -> int:
        if self._client is not None:
            self._client.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


def parse_metrics(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    """``{(sample name, sorted labels): value}`` of a Prometheus text exposition."""
    out: dict[tuple[str, tuple[tuple[str, str], ...]], float] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            out[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
    return out


def metric(samples: Mapping[tuple[str, tuple[tuple[str, str], ...]], float], name: str, **labels: str) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


def random_pair(height: int, width: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A textured left image and a right image shifted by a few pixels (uint8 RGB)."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, size=(height // 4 + 1, width // 4 + 1, 3), dtype=np.uint8)
    left = np.kron(coarse, np.ones((4, 4, 1), dtype=np.uint8))[:height, :width]
    left = np.clip(left.astype(np.int16) + rng.integers(-20, 21, size=left.shape), 0, 255).astype(np.uint8)
    shift = 3 + seed % 5
    right = np.concatenate([left[:, shift:], left[:, -shift:]], axis=1)
    return np.ascontiguousarray(left), np.ascontiguousarray(right)


def encode(image: np.ndarray, fmt: str = "PNG", **kwargs: object) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format=fmt, **kwargs)
    return buffer.getvalue()


def pair_files(left: np.ndarray, right: np.ndarray, fmt: str = "PNG") -> dict[str, tuple[str, bytes, str]]:
    ext = {"PNG": "png", "JPEG": "jpg", "PPM": "ppm"}[fmt]
    mime = {"PNG": "image/png", "JPEG": "image/jpeg", "PPM": "image/x-portable-anymap"}[fmt]
    return {
        "left": (f"left.{ext}", encode(left, fmt), mime),
        "right": (f"right.{ext}", encode(right, fmt), mime),
    }


def load_npz(content: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(content)) as data:
        return {k: data[k] for k in data.files}
