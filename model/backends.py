"""Run an exported CFNet (``python -m model.export onnx``) with ONNX Runtime or OpenVINO, without torch.

:class:`ExportedPredictor` answers like :class:`model.predictor.Predictor`: both are
:class:`model.pipeline.PairPipeline` (``predict``, ``predict_batch``, ``submit``, the input check,
padding and cropping), and only the network runner differs: here an ONNX Runtime session or an
OpenVINO compiled model, in chunks of the file's largest batch. It reads everything it needs to
know about the network (weights id, max disparity, normalisation, output names, size limits) from
the model file's metadata. This module imports neither torch nor the runtimes at import time: the
worker of the ``onnxruntime`` and ``openvino`` backends never loads torch.

Engines (optional extras): ``pip install 'cfnet-service[onnx]'`` (onnxruntime, onnx) and
``'cfnet-service[openvino]'`` (openvino, onnx for the metadata).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from model.maps import StereoMaps
from model.pipeline import InputError, InputSpec, PairPipeline

logger = logging.getLogger(__name__)

BackendName = Literal["torch", "onnxruntime", "openvino"]
RuntimeName = Literal["onnxruntime", "openvino"]
RuntimePrecision = Literal["fp32", "bf16"]
BACKENDS: tuple[str, ...] = ("torch", "onnxruntime", "openvino")
_MAP_NAMES = ("disparity", "uncertainty", "disparity_s3", "uncertainty_s3", "disparity_s4", "uncertainty_s4")


class ModelFileError(ValueError):
    """A model file that is missing, unreadable, or not an export of model.export."""


class BackendInputError(InputError):
    """Images the backend cannot take (dtype, shape, size, or beyond what the model file was exported for)."""


@dataclass(frozen=True)
class RuntimeConfig:
    """How to run an exported model.

    Attributes:
        backend: "onnxruntime" or "openvino".
        model_file: the ``.onnx`` file (OpenVINO also reads its own ``.xml`` IR).
        num_threads: intra-op threads (the worker passes its share of the cores).
        precision: "fp32", or "bf16" (OpenVINO on CPUs with AVX-512-BF16/AMX: its
            INFERENCE_PRECISION_HINT). fp32 is asked for explicitly: OpenVINO would otherwise pick
            bf16 by itself on such CPUs.
        device: "cpu"; ONNX Runtime also takes "cuda"/"cuda:N" (CUDAExecutionProvider) and
            OpenVINO "gpu" where those are installed.
    """

    backend: RuntimeName
    model_file: str
    num_threads: int = 1
    precision: RuntimePrecision = "fp32"
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.backend not in ("onnxruntime", "openvino"):
            raise ValueError(f"backend must be onnxruntime or openvino, got {self.backend!r}")
        if self.precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be fp32 or bf16, got {self.precision!r}")
        if self.precision == "bf16" and self.backend != "openvino":
            raise ValueError("bf16 is offered by the openvino backend only")
        if self.num_threads < 1:
            raise ValueError(f"num_threads must be >= 1, got {self.num_threads}")


@dataclass(frozen=True)
class ModelInfo:
    """What the model file's ``cfnet.*`` metadata says (model/export/onnx_export.py writes it)."""

    weights_id: str
    random_weights: bool
    max_disparity: int
    activation: str
    outputs: tuple[str, ...]
    multiple: int
    min_side: int
    max_side: int
    max_batch: int
    fixed_size: tuple[int, int] | None
    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    @classmethod
    def from_metadata(cls, meta: dict[str, str], source: str) -> ModelInfo:
        try:
            norm = json.loads(meta["cfnet.normalization"])
            fixed = meta.get("cfnet.fixed_size", "")
            fh, _, fw = fixed.partition("x")
            info = cls(
                weights_id=meta["cfnet.weights_id"],
                random_weights=meta["cfnet.random_weights"] == "true",
                max_disparity=int(meta["cfnet.max_disparity"]),
                activation=meta["cfnet.activation"],
                outputs=tuple(meta["cfnet.outputs"].split(",")),
                multiple=int(meta["cfnet.input_multiple"]),
                min_side=int(meta["cfnet.min_side"]),
                max_side=int(meta["cfnet.max_side"]),
                max_batch=int(meta["cfnet.max_batch"]),
                fixed_size=(int(fh), int(fw)) if fixed else None,
                mean=_rgb(norm["mean"]),
                std=_rgb(norm["std"]),
            )
        except (KeyError, ValueError, TypeError) as exc:
            raise ModelFileError(
                f"{source} lacks CFNet metadata ({type(exc).__name__}: {exc}); "
                "export it with python -m model.export onnx"
            ) from exc
        if info.outputs[:2] != ("disparity", "uncertainty"):
            raise ModelFileError(f"{source}: outputs {info.outputs} do not start with disparity, uncertainty")
        return info


def _rgb(values: Sequence[float]) -> tuple[float, float, float]:
    """Three per-channel numbers of the metadata's JSON (ValueError unless there are three)."""
    r, g, b = (float(v) for v in values)
    return r, g, b


def read_model_metadata(path: str) -> dict[str, str]:
    """``cfnet.*`` metadata_props of an ONNX file (or of the ONNX file beside an OpenVINO ``.xml``)."""
    try:
        import onnx
    except ImportError as exc:  # pragma: no cover - both extras install onnx
        raise ModelFileError("reading the model's metadata needs the onnx package (onnx or openvino extra)") from exc
    if not os.path.isfile(path):
        raise ModelFileError(f"model file {path!r} does not exist")
    try:
        model = onnx.load_model(path, load_external_data=False)
    except Exception as exc:
        raise ModelFileError(f"{path} is not a readable ONNX file: {type(exc).__name__}: {exc}") from exc
    return {p.key: p.value for p in model.metadata_props if p.key.startswith("cfnet.")}


# ------------------------------------------------------------------------ the predictor


class ExportedPredictor(PairPipeline):
    """An exported CFNet on ONNX Runtime or OpenVINO with the Predictor's interface (see module doc).

    Thread-safety: call from one thread at a time.
    """

    input_error = BackendInputError

    def __init__(self, config: RuntimeConfig) -> None:
        self.config = config
        self.backend: RuntimeName = config.backend
        path = os.fspath(config.model_file)
        onnx_path = path[: -len(".xml")] + ".onnx" if path.endswith(".xml") else path
        self.info = ModelInfo.from_metadata(read_model_metadata(onnx_path), onnx_path)
        self.input_spec = InputSpec(self.info.multiple, self.info.min_side, self.info.mean, self.info.std)
        self.weights_id = self.info.weights_id
        self.random_weights = self.info.random_weights
        self.max_disparity = self.info.max_disparity
        self.activation = self.info.activation
        self.device = config.device
        self.precision: RuntimePrecision = config.precision  # what runs (the worker reports it)
        self._names = self.info.outputs
        if config.backend == "onnxruntime":
            self._run = self._onnxruntime(path)
        else:
            self._run = self._openvino(path)
        logger.info(
            "%s backend: %s (weights %s, max disparity %d, %s, %s, %d threads)",
            config.backend,
            path,
            self.weights_id,
            self.max_disparity,
            self.activation,
            config.precision,
            config.num_threads,
        )

    # -- engines: each returns run(left, right) -> {output name: B×H×W float32}

    def _onnxruntime(self, path: str) -> Any:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = self.config.num_threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # Idle intra-op threads sleep instead of spinning (OMP_WAIT_POLICY=PASSIVE's equivalent): a
        # spinning pool on a small CPU slows every other process.
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        # Sizes vary from batch to batch: memory patterns only help fixed shapes.
        so.enable_mem_pattern = False
        providers: list[Any] = ["CPUExecutionProvider"]
        if self.config.device.startswith("cuda"):
            index = int(self.config.device.partition(":")[2] or 0)
            if "CUDAExecutionProvider" not in ort.get_available_providers():
                raise ModelFileError(f"device {self.config.device} needs onnxruntime-gpu (CUDAExecutionProvider)")
            providers = [("CUDAExecutionProvider", {"device_id": index}), "CPUExecutionProvider"]
        try:
            session = ort.InferenceSession(path, so, providers=providers)
        except Exception as exc:
            raise ModelFileError(f"ONNX Runtime cannot load {path}: {type(exc).__name__}: {exc}") from exc
        names = list(self._names)

        def run(left: np.ndarray, right: np.ndarray) -> dict[str, np.ndarray]:
            outs = session.run(names, {"left": left, "right": right})
            return dict(zip(names, outs, strict=True))

        return run

    def _openvino(self, path: str) -> Any:
        import openvino as ov

        core = ov.Core()
        device = "GPU" if self.config.device.startswith(("gpu", "cuda")) else "CPU"
        properties: dict[str, Any] = {
            "INFERENCE_NUM_THREADS": self.config.num_threads,
            "NUM_STREAMS": 1,
            "PERFORMANCE_HINT": "LATENCY",
            "INFERENCE_PRECISION_HINT": "bf16" if self.config.precision == "bf16" else "f32",
        }
        try:
            compiled = core.compile_model(core.read_model(path), device, properties)
        except Exception as exc:
            raise ModelFileError(f"OpenVINO cannot load {path}: {type(exc).__name__}: {exc}") from exc
        request = compiled.create_infer_request()
        ports = {name: compiled.output(name) for name in self._names}

        def run(left: np.ndarray, right: np.ndarray) -> dict[str, np.ndarray]:
            result = request.infer({"left": left, "right": right})
            # copies: the request's output buffers are reused by the next inference
            return {name: np.array(result[port], dtype=np.float32) for name, port in ports.items()}

        return run

    # -- the network runner of the pipeline

    def run_padded(self, left: np.ndarray, right: np.ndarray) -> dict[str, np.ndarray]:
        """Normalised, padded float32 B×3×H×W (≤ max_batch) → the model file's outputs by name, B×H×W."""
        return dict(self._run(np.ascontiguousarray(left, np.float32), np.ascontiguousarray(right, np.float32)))

    def run_network(self, left: np.ndarray, right: np.ndarray) -> StereoMaps[np.ndarray]:
        """Padded normalised B×3×H×W → the six B×H×W maps (NaN for absent stages), in chunks of max_batch."""
        h, w = left.shape[2], left.shape[3]
        fixed = self.info.fixed_size
        if fixed is not None and (h, w) != fixed:
            raise BackendInputError(
                f"this model file was exported for {fixed[0]}×{fixed[1]} only; the input pads to {h}×{w}"
            )
        if max(h, w) > self.info.max_side:
            raise BackendInputError(
                f"the input pads to {h}×{w}; this model file takes sides up to {self.info.max_side}"
            )
        chunks: dict[str, list[np.ndarray]] = {name: [] for name in self._names}
        step = self.info.max_batch
        for i in range(0, left.shape[0], step):
            outs = self._run(left[i : i + step], right[i : i + step])
            for name in self._names:
                chunks[name].append(np.asarray(outs[name], dtype=np.float32))
        maps = {name: np.concatenate(parts) for name, parts in chunks.items()}
        shape = maps["disparity"].shape
        return StereoMaps(*(maps[n] if n in maps else np.full(shape, np.nan, np.float32) for n in _MAP_NAMES))


def build_runtime_predictor(
    backend: RuntimeName,
    model_file: str | None,
    num_threads: int,
    precision: Literal["fp32", "bf16", "fp16", "auto"] = "fp32",
    device: str = "cpu",
) -> ExportedPredictor:
    """The worker's entry point: the service's precision setting for a runtime, and the predictor."""
    if model_file is None:
        raise ModelFileError(f"the {backend} backend needs a model file (--model-file, CFNET_MODEL_FILE)")
    if precision not in ("fp32", "bf16", "auto"):
        raise ValueError(f"precision {precision!r}: the {backend} backend takes fp32 or bf16")
    # auto is fp32: OpenVINO's bf16 is offered on request only (docs/export.md has its accuracy).
    runs: RuntimePrecision = "bf16" if precision == "bf16" else "fp32"
    return ExportedPredictor(RuntimeConfig(backend, model_file, num_threads, runs, device))
