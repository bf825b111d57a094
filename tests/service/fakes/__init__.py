"""The service tests' shared fakes: one in-process engine, and a real server over a numpy predictor.

* :class:`FakeEngine` - what the HTTP and gRPC front-ends need of the engine, in process: it
  admits, answers at once (or waits for :attr:`FakeEngine.gate`), and raises what a test asks;
* :func:`fake_server` - ``python -m tests.service.fakes.server``: the real front-end and worker
  processes, whose predictor is :mod:`tests.service.fakes.predictor` (a "forward" takes
  ``fake_delay_s``; its maps identify the pair: see :func:`pair`, :func:`ran`);
* :mod:`tests.service.fakes.device_predictor` - a predictor that behaves like a CUDA one, and NVML.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from pathlib import Path

import numpy as np

from service.engine import Admission, EngineResult, ModelInfo
from service.engine.model_info import build_model_info
from service.errors import DrainingError, ServiceError
from service.options import InferenceOptions
from service.settings import Settings
from tests.service.helpers import ServiceProcess

# ----------------------------------------------------------------------------- in process

#: ``(left, right, call number) -> EngineResult`` of :class:`FakeEngine`.
Respond = Callable[[np.ndarray, np.ndarray, int], EngineResult]


def batch_result(left: np.ndarray, right: np.ndarray, call: int) -> EngineResult:
    """A result of a batch of 3 (id 7) on weights ``w123``: disparity the left image's red channel,
    uncertainty a tenth of it, with timings (the HTTP app's tests check them in headers and JSON)."""
    d = left[..., 0].astype(np.float32)
    return EngineResult(
        disparity=d, uncertainty=d / 10, depth=None, valid=None, batch_id=7, batch_size=3, queue_wait_s=0.01,
        inference_s=0.5, ipc_s=0.001, weights_id="w123", random_weights=False, device="cpu", worker_index=0,
    )  # fmt: skip


def pair_result(left: np.ndarray, right: np.ndarray, call: int) -> EngineResult:
    """A result alone in its batch (id = the call's number) on random weights ``fake``: disparity the
    left image's red channel, uncertainty the right image's green one (the gRPC tests match pairs)."""
    return EngineResult(
        disparity=left[..., 0].astype(np.float32), uncertainty=right[..., 1].astype(np.float32), depth=None,
        valid=None, batch_id=call, batch_size=1, queue_wait_s=0.0, inference_s=0.0, ipc_s=0.0, weights_id="fake",
        random_weights=True, device="cpu", worker_index=0,
    )  # fmt: skip


class FakeEngine:
    """The engine protocol of the front-ends (``service.engine.ListenableEngine``), in process.

    ``raise_next`` is raised by the next ``infer`` only, ``error`` by every one; with ``gate`` set,
    ``infer`` waits for it (a model still running). ``calls`` records ``(options, deadline,
    request_id)`` per ``infer``; ``admissions`` every admission taken.
    """

    def __init__(self, respond: Respond = batch_result, settings: Settings | None = None) -> None:
        self.ready = True
        self.draining = False
        self.leaving = False
        self.raise_next: ServiceError | None = None
        self.error: ServiceError | None = None
        self.gate: asyncio.Event | None = None
        self.listeners: list[Callable[[], None]] = []
        self.calls: list[tuple[InferenceOptions, float, str]] = []
        self.admissions: list[Admission] = []
        self.open_admissions = 0
        self._respond = respond
        self._settings = settings or Settings(allow_random_weights=True)

    def add_listener(self, callback: Callable[[], None]) -> None:
        self.listeners.append(callback)

    def set_ready(self, ready: bool) -> None:
        self.ready = ready
        for callback in self.listeners:
            callback()

    def admit(self) -> Admission:
        if self.draining:
            raise DrainingError("the fake engine is draining")
        self.open_admissions += 1
        admission = Admission(self._release)
        self.admissions.append(admission)
        return admission

    def _release(self) -> None:
        self.open_admissions -= 1

    async def infer(
        self,
        left: np.ndarray,
        right: np.ndarray,
        options: InferenceOptions,
        deadline: float,
        request_id: str = "",
        admission: Admission | None = None,
    ) -> EngineResult:
        assert admission is not None and admission.open, "the front-end infers without an open admission"
        self.calls.append((options, deadline, request_id))
        if self.gate is not None:
            await self.gate.wait()
        if self.raise_next is not None:
            error, self.raise_next = self.raise_next, None
            raise error
        if self.error is not None:
            raise self.error
        return self._respond(left, right, len(self.calls))

    def model_info(self) -> ModelInfo:
        """The document of the settings with no worker loaded yet."""
        return build_model_info(self._settings, [], ready=self.ready, draining=self.draining)


# ----------------------------------------------------------------------------- a real server, fake model

FAKE_SERVER = ("-m", "tests.service.fakes.server")
#: Seconds of one fake forward pass: long enough that what a test queues behind a running frame
#: is still queued when it looks, even on a busy machine.
DELAY_S = 1.0
MAX_MESSAGE = 2 * 1024 * 1024


def fake_server(log_dir: Path, **settings: str) -> ServiceProcess:
    """The real service over the numpy predictor (see the module docstring); ``settings`` as ``CFNET_*``."""
    base = {
        "fake_delay_s": str(DELAY_S),
        "fake_log": str(log_dir / "ran.txt"),
        "max_batch_size": "4",
        "max_wait_ms": "100",
        "queue_size": "8",
        "grpc_stream_window": "4",
        "grpc_max_message_bytes": str(MAX_MESSAGE),
        "warmup_height": "64",
        "warmup_width": "64",
    }
    base.update(settings)
    return ServiceProcess(log_dir / "service.log", argv=FAKE_SERVER, **base)


def pair(marker_id: int, h: int = 64, w: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """A random pair whose left image carries ``marker_id`` in its first two bytes."""
    rng = np.random.default_rng(marker_id)
    left = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    left[0, 0, 0], left[0, 0, 1] = marker_id % 256, marker_id // 256
    return left, rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def ran(server: ServiceProcess) -> set[int]:
    """Markers of every pair the fake predictor ran so far."""
    log = server.log_path.parent / "ran.txt"
    if not log.exists():
        return set()
    return {int(x) for line in log.read_text().split("\n") for x in line.split()}
