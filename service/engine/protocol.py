"""What the front-ends need of the engine: the protocol the real :class:`Engine` and a test's fake both meet."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from service.engine.admission import Admission
from service.engine.model_info import ModelInfo
from service.engine.results import EngineResult
from service.options import InferenceOptions


class InferenceEngine(Protocol):
    """What a front-end needs of the engine (the real :class:`Engine` or a test fake)."""

    @property
    def ready(self) -> bool: ...

    @property
    def draining(self) -> bool: ...

    @property
    def leaving(self) -> bool: ...

    def admit(self) -> Admission: ...

    async def infer(
        self,
        left: np.ndarray,
        right: np.ndarray,
        options: InferenceOptions,
        deadline: float,
        request_id: str = "",
        admission: Admission | None = None,
    ) -> EngineResult: ...

    def model_info(self) -> ModelInfo: ...


class ListenableEngine(InferenceEngine, Protocol):
    """An engine that also reports worker-state changes (gRPC health follows them)."""

    def add_listener(self, callback: Callable[[], None]) -> None: ...
