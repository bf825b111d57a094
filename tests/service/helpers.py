"""Shared helpers of the service tests: a real service subprocess, images, metrics parsing."""

from __future__ import annotations

import io
import os
import re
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
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServiceProcess:
    """``python -m service`` on 127.0.0.1 with a free port, its log in a file."""

    def __init__(self, log_path: Path, *, argv: Sequence[str] = ("-m", "service"), **settings: str) -> None:
        self.port = free_port()
        self.grpc_port = free_port()
        env = {k: v for k, v in os.environ.items() if not k.startswith("CFNET_")}
        env.update(BASE_ENV)
        env.update({f"CFNET_{k.upper()}": str(v) for k, v in settings.items()})
        env.update(CFNET_HOST="127.0.0.1", CFNET_HTTP_PORT=str(self.port), OMP_WAIT_POLICY="PASSIVE")
        env.setdefault("CFNET_GRPC_PORT", str(self.grpc_port))
        #: With grpc_port 0 the server picks a free port, which wait_ready() reads from its log.
        self._grpc_port_from_log = env["CFNET_GRPC_PORT"] == "0"
        env["PYTHONPATH"] = str(REPO)
        self.log_path = log_path
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, *argv], cwd=REPO, env=env, stdout=self._log, stderr=subprocess.STDOUT
        )
        self.url = f"http://127.0.0.1:{self.port}"
        self.grpc_target = f"127.0.0.1:{self.grpc_port}"
        self.client = httpx.Client(base_url=self.url, timeout=120.0)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_ready(self, timeout: float = 120.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"service exited with {self.proc.returncode}:\n{self.log()}")
            try:
                if self.client.get("/readyz", timeout=2.0).status_code == 200:
                    if self._grpc_port_from_log:
                        found = re.search(r"gRPC listening on [^\s:]+:(\d+)", self.log())
                        assert found, f"no gRPC port in the log:\n{self.log()}"
                        self.grpc_port = int(found.group(1))
                        self.grpc_target = f"127.0.0.1:{self.grpc_port}"
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise TimeoutError(f"service not ready after {timeout} s:\n{self.log()}")

    def worker_pids(self) -> list[int]:
        info = self.client.get("/v1/model").json()
        return [w["pid"] for w in info["workers"] if w["pid"] is not None]

    def metrics(self) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
        return parse_metrics(self.client.get("/metrics").text)

    def stop(self) -> int:
        self.client.close()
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
