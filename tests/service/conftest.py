"""The service tests' backends: a module that asks for ``backend_settings`` and ``backend_predictor``
runs once per backend (torch, and onnxruntime on an export of the same random weights)."""

from __future__ import annotations

from typing import Any

import pytest

from tests.fakes import OnnxExports

BACKENDS = ("torch", "onnxruntime")


@pytest.fixture(scope="module", params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    if request.param != "torch":
        pytest.importorskip(request.param)
    return str(request.param)


@pytest.fixture(scope="module")
def backend_settings(backend: str, request: pytest.FixtureRequest) -> dict[str, str]:
    """Extra ServiceProcess settings: none for torch; the backend and the exported model file otherwise.

    The export holds what helpers.BASE_ENV asks the torch backend for: random weights of seed 0,
    max disparity 64, Mish.
    """
    if backend == "torch":
        return {}
    exports: OnnxExports = request.getfixturevalue("onnx_exports")
    return {"backend": backend, "model_file": str(exports.path("random64"))}


@pytest.fixture(scope="module")
def backend_predictor(backend: str, backend_settings: dict[str, str]) -> Any:
    """The predictor the service's worker runs, built in this process with the same config and threads."""
    if backend == "torch":
        from model.predictor import Predictor, PredictorConfig

        return Predictor(PredictorConfig(max_disparity=64, allow_random_weights=True, seed=0, num_threads=1))
    from model.backends import ExportedPredictor, RuntimeConfig

    return ExportedPredictor(RuntimeConfig(backend, backend_settings["model_file"], num_threads=1))  # type: ignore[arg-type]
