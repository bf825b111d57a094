"""The backend setting: validation, and the worker building an exported-model predictor (no torch in it)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from service.settings import Settings
from service.workers.process import WorkerSpec, build_predictor
from tests.fakes import OnnxExports
from tests.service.helpers import REPO


def _spec(**overrides: object) -> WorkerSpec:
    base: dict[str, object] = dict(
        index=0,
        device="cpu",
        checkpoint=None,
        allow_random_weights=True,
        seed=0,
        max_disparity=None,
        activation=None,
        precision="fp32",
        num_threads=1,
        omp_wait_policy="PASSIVE",
        warmup_shape=(64, 128),
        log_level="info",
        log_format="text",
    )
    base.update(overrides)
    return WorkerSpec(**base)  # type: ignore[arg-type]


def test_exported_backends_need_a_model_file_and_their_precisions(tmp_path: Path) -> None:
    model = tmp_path / "m.onnx"
    model.write_bytes(b"x")
    with pytest.raises(ValidationError, match="needs --model-file"):
        Settings(backend="onnxruntime", allow_random_weights=True)
    with pytest.raises(ValidationError, match="needs --model-file"):
        Settings(backend="openvino", model_file=tmp_path / "missing.onnx")
    with pytest.raises(ValidationError, match="not offered by the onnxruntime backend"):
        Settings(backend="onnxruntime", model_file=model, precision="bf16")
    s = Settings(backend="openvino", model_file=model, precision="bf16")  # bf16 on a CPU: OpenVINO's own
    assert s.backend == "openvino" and s.model_file == model and s.devices == ["cpu"]
    assert Settings().backend == "torch" and Settings().model_file is None


def test_backend_and_model_file_come_from_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = tmp_path / "m.onnx"
    model.write_bytes(b"x")
    monkeypatch.setenv("CFNET_BACKEND", "onnxruntime")
    monkeypatch.setenv("CFNET_MODEL_FILE", str(model))
    s = Settings()
    assert (s.backend, s.model_file) == ("onnxruntime", model)


def test_worker_builds_the_exported_model_without_torch(onnx_exports: OnnxExports) -> None:
    """In a fresh interpreter: the worker's build path for onnxruntime imports no torch module."""
    path = str(onnx_exports.path("random64"))
    code = (
        "import sys, json\n"
        "from service.workers.process import WorkerSpec, build_predictor\n"
        f"spec = WorkerSpec(0, 'cpu', None, True, 0, 64, None, 'fp32', 1, 'PASSIVE', (64, 128), 'info', 'text',"
        f" backend='onnxruntime', model_file={path!r})\n"
        "p = build_predictor(spec)\n"
        "import numpy as np\n"
        "out = p.predict_batch([np.zeros((64, 128, 3), np.uint8)], [np.zeros((64, 128, 3), np.uint8)])\n"
        "print(json.dumps({'weights_id': p.weights_id, 'shape': list(out[0].disparity.shape),\n"
        "                  'torch': sorted(k for k in sys.modules if k.split('.')[0] == 'torch')}))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report == {"weights_id": "random-seed0", "shape": [64, 128], "torch": []}


def test_worker_refuses_a_max_disparity_the_file_was_not_exported_for(onnx_exports: OnnxExports) -> None:
    spec = _spec(backend="onnxruntime", model_file=str(onnx_exports.path("random64")), max_disparity=128)
    with pytest.raises(ValueError, match="exported for 64"):
        build_predictor(spec)
