"""Run an exported CFNet (``python -m model.export onnx``) with ONNX Runtime or OpenVINO, without torch.

:class:`ExportedPredictor` answers like :class:`model.predictor.Predictor` (``predict``,
``predict_batch``, ``weights_id``, ``random_weights``, ``device``, ``max_disparity``,
``activation``): uint8 image pairs in, float32 maps of the input's size out. It normalises, pads to
the model's multiple (top and right) and crops back with numpy, the same arithmetic as
model/preprocess.py (tests/model/test_export.py checks the bits), and reads everything it needs to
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

from cfnet_geometry import Padding, crop, padded_size
from model.maps import StereoMaps

logger = logging.getLogger(__name__)

BackendName = Literal["torch", "onnxruntime", "openvino"]
RuntimeName = Literal["onnxruntime", "openvino"]
RuntimePrecision = Literal["fp32", "bf16"]
BACKENDS: tuple[str, ...] = ("torch", "onnxruntime", "openvino")
_MAP_NAMES = ("disparity", "uncertainty", "disparity_s3", "uncertainty_s3", "disparity_s4", "uncertainty_s4")


class ModelFileError(ValueError):
    """A model file that is missing, unreadable, or not an export of model.export."""


class BackendInputError(ValueError):
    """Images the backend cannot take (dtype, shape, size); a ValueError like model.predictor.InputError."""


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
                mean=tuple(float(v) for v in norm["mean"]),  # type: ignore[arg-type]
                std=tuple(float(v) for v in norm["std"]),  # type: ignore[arg-type]
            )
        except (KeyError, ValueError, TypeError) as exc:
            raise ModelFileError(
                f"{source} lacks CFNet metadata ({type(exc).__name__}: {exc}); "
                "export it with python -m model.export onnx"
            ) from exc
        if info.outputs[:2] != ("disparity", "uncertainty"):
            raise ModelFileError(f"{source}: outputs {info.outputs} do not start with disparity, uncertainty")
        return info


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


# ------------------------------------------------------------------------ numpy pre/post-processing


def as_batch(x: object, name: str, min_side: int, error: type[ValueError] = BackendInputError) -> np.ndarray:
    """Validate uint8 H×W, H×W×3, B×H×W or B×H×W×3 and return B×H×W×C (C = 1 or 3).

    The one input check of both predictors (model.predictor passes its own ``InputError``);
    raises ``error`` (default :class:`BackendInputError`).
    """
    if not isinstance(x, np.ndarray):
        raise error(f"{name} must be a numpy array, got {type(x).__name__}")
    if x.dtype != np.uint8:
        raise error(f"{name} must be uint8, got {x.dtype}")
    if x.ndim == 3 and x.shape[-1] == 4:
        raise error(f"{name} has 4 channels (RGBA?), shape {x.shape}: send H×W×3 RGB or H×W gray")
    if x.ndim == 2:
        x = x[None, :, :, None]
    elif x.ndim == 3:
        x = x[None] if x.shape[-1] == 3 else x[..., None]
    elif x.ndim != 4 or x.shape[-1] not in (1, 3):
        raise error(f"{name} must be H×W, H×W×3, B×H×W or B×H×W×3, got shape {x.shape}")
    h, w = x.shape[1], x.shape[2]
    if h < min_side or w < min_side:
        raise error(f"{name} is {h}×{w}; each side must be at least {min_side} px")
    return x


def normalize(images: np.ndarray, mean: Sequence[float], std: Sequence[float]) -> np.ndarray:
    """B×H×W×C uint8 (C = 1 or 3) → B×3×H×W float32, (x/255 − mean)/std in float32.

    The operations and their order are model.preprocess.to_normalized_tensor's, so the bits agree.
    """
    if images.shape[-1] == 1:
        images = np.broadcast_to(images, (*images.shape[:-1], 3))
    x = images.transpose(0, 3, 1, 2).astype(np.float32) / np.float32(255.0)
    m = np.asarray(mean, dtype=np.float32).reshape(1, 3, 1, 1)
    s = np.asarray(std, dtype=np.float32).reshape(1, 3, 1, 1)
    return np.ascontiguousarray((x - m) / s)


def pad_top_right(x: np.ndarray, multiple: int) -> tuple[np.ndarray, Padding]:
    """Zero-pad B×C×H×W at the top and right to multiples of ``multiple`` → (padded, (top, right))
    (numpy's twin of :func:`model.preprocess.pad_top_right`; the geometry is :mod:`cfnet_geometry`'s)."""
    pad = Padding.of(int(x.shape[-2]), int(x.shape[-1]), multiple)
    if pad.top or pad.right:
        x = np.pad(x, ((0, 0), (0, 0), (pad.top, 0), (0, pad.right)))
    return x, pad


def crop_top_right(x: np.ndarray, pad: tuple[int, int]) -> np.ndarray:
    """Undo :func:`pad_top_right` on a …×H×W array (``pad``: its ``(top, right)``)."""
    return crop(x, Padding(*pad))


# ------------------------------------------------------------------------ the predictor


class ExportedPredictor:
    """An exported CFNet on ONNX Runtime or OpenVINO with the Predictor's interface (see module doc).

    Thread-safety: call from one thread at a time.
    """

    def __init__(self, config: RuntimeConfig) -> None:
        self.config = config
        self.backend: RuntimeName = config.backend
        path = os.fspath(config.model_file)
        onnx_path = path[: -len(".xml")] + ".onnx" if path.endswith(".xml") else path
        self.info = ModelInfo.from_metadata(read_model_metadata(onnx_path), onnx_path)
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
            config.backend, path, self.weights_id, self.max_disparity, self.activation, config.precision,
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

    # -- the Predictor interface

    def run_padded(self, left: np.ndarray, right: np.ndarray) -> dict[str, np.ndarray]:
        """Normalised, padded float32 B×3×H×W (≤ max_batch) → the model file's outputs by name, B×H×W."""
        return dict(self._run(np.ascontiguousarray(left, np.float32), np.ascontiguousarray(right, np.float32)))

    def padded_shape(self, h: int, w: int) -> tuple[int, int]:
        """The network's input size for an h×w image."""
        return padded_size(h, self.info.multiple), padded_size(w, self.info.multiple)

    def _forward(self, left: np.ndarray, right: np.ndarray) -> list[np.ndarray]:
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
        return [maps[n] if n in maps else np.full(shape, np.nan, np.float32) for n in _MAP_NAMES]

    def predict(self, left: np.ndarray, right: np.ndarray) -> StereoMaps[np.ndarray]:
        """One pair (H×W×3 / H×W uint8) or a batch (B×H×W×3 / B×H×W) → :class:`~model.maps.StereoMaps`
        ((H, W) or (B, H, W); the 1/4- and 1/8-stage maps NaN when the model file has none)."""
        single = isinstance(left, np.ndarray) and (left.ndim == 2 or (left.ndim == 3 and left.shape[-1] == 3))
        lb, rb = as_batch(left, "left", self.info.min_side), as_batch(right, "right", self.info.min_side)
        if lb.shape[:3] != rb.shape[:3]:
            raise BackendInputError(f"left {lb.shape[1:3]} and right {rb.shape[1:3]} differ in size or batch")
        lt, pad = pad_top_right(normalize(lb, self.info.mean, self.info.std), self.info.multiple)
        rt, _ = pad_top_right(normalize(rb, self.info.mean, self.info.std), self.info.multiple)
        arrays = [np.ascontiguousarray(crop_top_right(m, pad)) for m in self._forward(lt, rt)]
        if single:
            arrays = [a[0] for a in arrays]
        return StereoMaps(*arrays)

    def predict_batch(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> list[StereoMaps[np.ndarray]]:
        """Pairs of one padded shape as one batch, each padded alone and cropped back (like Predictor's)."""
        if len(lefts) != len(rights) or not lefts:
            raise BackendInputError(f"need as many left as right images (>0), got {len(lefts)} and {len(rights)}")
        lb = [as_batch(x, "left", self.info.min_side) for x in lefts]
        rb = [as_batch(x, "right", self.info.min_side) for x in rights]
        for i, (a, b) in enumerate(zip(lb, rb, strict=True)):
            if a.shape[:3] != b.shape[:3]:
                raise BackendInputError(f"pair {i}: left {a.shape[1:3]} and right {b.shape[1:3]} differ in size")
        padded = {self.padded_shape(int(x.shape[1]), int(x.shape[2])) for x in lb}
        if len(padded) != 1:
            raise BackendInputError(f"a batch needs one padded shape, got {sorted(padded)}")
        pads: list[Padding] = []
        lt, rt = [], []
        for a, b in zip(lb, rb, strict=True):
            la, pad = pad_top_right(normalize(a, self.info.mean, self.info.std), self.info.multiple)
            ra, _ = pad_top_right(normalize(b, self.info.mean, self.info.std), self.info.multiple)
            pads.extend([pad] * la.shape[0])
            lt.append(la)
            rt.append(ra)
        maps = self._forward(np.concatenate(lt), np.concatenate(rt))
        return [
            StereoMaps(*[np.ascontiguousarray(crop_top_right(m[i], pad)) for m in maps]) for i, pad in enumerate(pads)
        ]


def build_runtime_predictor(
    backend: str, model_file: str | None, num_threads: int, precision: str = "fp32", device: str = "cpu"
) -> ExportedPredictor:
    """The worker's entry point: validate the names and build an :class:`ExportedPredictor`."""
    if model_file is None:
        raise ModelFileError(f"the {backend} backend needs a model file (--model-file, CFNET_MODEL_FILE)")
    if backend not in ("onnxruntime", "openvino"):
        raise ValueError(f"backend must be onnxruntime or openvino, got {backend!r}")
    if precision == "auto":
        # fp32: OpenVINO's bf16 is offered on request only (docs/export.md has its accuracy).
        precision = "fp32"
    if precision not in ("fp32", "bf16"):
        raise ValueError(f"precision {precision!r}: the {backend} backend takes fp32 or bf16")
    return ExportedPredictor(
        RuntimeConfig(backend, model_file, num_threads, precision, device)  # type: ignore[arg-type]
    )
