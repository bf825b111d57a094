"""Inference API: uint8 image pairs in, float32 disparity and uncertainty maps out.

A service or a script uses :class:`Predictor` without knowing the network's internals. It
normalises, pads to a multiple of 32 (top and right), runs CFNet under ``torch.inference_mode()``
on the configured device and crops back. Precision: fp32 (conformance), bf16 (CUDA autocast; on
a CPU the mixed-precision fast path of :mod:`model.fast`, only where the CPU has AMX or
AVX-512-BF16 unless forced), fp16 (CUDA autocast), or auto (bf16 where native, else fp32).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from model.cfnet import CFNet, CFNetOutput
from model.checkpoint import load_checkpoint, load_into
from model.config import Activation, CFNetConfig
from model.fast import optimize_for_inference
from model.precision import cpu_bf16_native, cpu_isa_summary
from model.preprocess import MIN_SIDE, crop_top_right, pad_top_right, padded_size, to_normalized_tensor

logger = logging.getLogger(__name__)

Precision = Literal["fp32", "bf16", "fp16", "auto"]

__all__ = ["MIN_SIDE", "InputError", "Prediction", "Predictor", "PredictorConfig", "resolve_precision"]


class InputError(ValueError):
    """Images the predictor cannot take (dtype, shape, size)."""


@dataclass(frozen=True)
class PredictorConfig:
    """How to build and run the network; see docs/CONTRACTS.md.

    ``max_disparity`` and ``activation`` may be None: then they come from the checkpoint's
    ``cfnet`` metadata (written by ``python -m model.train export``) when it records them, else
    256 and "mish" (the authors' settings and released models).
    """

    max_disparity: int | None = 256
    activation: Activation | None = "mish"
    device: str = "cpu"
    precision: Precision = "fp32"
    checkpoint: str | None = None
    allow_random_weights: bool = False
    seed: int = 0
    num_threads: int | None = None
    optimize: bool = True
    force_precision: bool = False

    def __post_init__(self) -> None:
        CFNetConfig(self.max_disparity or 256, self.activation or "mish")  # validates both
        if self.precision not in ("fp32", "bf16", "fp16", "auto"):
            raise ValueError(f"precision must be fp32, bf16, fp16 or auto, got {self.precision!r}")
        if self.precision == "fp16" and not self.device.startswith("cuda"):
            raise ValueError(f"precision fp16 needs a CUDA device (on a CPU use bf16), got {self.device!r}")
        if self.checkpoint is None and not self.allow_random_weights:
            raise ValueError("no checkpoint given: pass one, or allow_random_weights=True for tests and benchmarks")
        if self.num_threads is not None and self.num_threads < 1:
            raise ValueError(f"num_threads must be >= 1, got {self.num_threads}")


@dataclass
class Prediction:
    """float32 maps at the input's size: (H, W) for one pair, (B, H, W) for a batch. Units: px."""

    disparity: np.ndarray
    uncertainty: np.ndarray
    disparity_s3: np.ndarray
    uncertainty_s3: np.ndarray
    disparity_s4: np.ndarray
    uncertainty_s4: np.ndarray

    def __getitem__(self, i: int) -> Prediction:
        """The i-th pair of a batch prediction."""
        return Prediction(
            self.disparity[i], self.uncertainty[i], self.disparity_s3[i], self.uncertainty_s3[i],
            self.disparity_s4[i], self.uncertainty_s4[i],
        )


def _as_batch(x: np.ndarray, name: str) -> np.ndarray:
    """Validate uint8 H×W, H×W×3, B×H×W or B×H×W×3 and return B×H×W×C (C = 1 or 3)."""
    if not isinstance(x, np.ndarray):
        raise InputError(f"{name} must be a numpy array, got {type(x).__name__}")
    if x.dtype != np.uint8:
        raise InputError(f"{name} must be uint8, got {x.dtype}")
    if x.ndim == 3 and x.shape[-1] == 4:
        raise InputError(f"{name} has 4 channels (RGBA?), shape {x.shape}: send H×W×3 RGB or H×W gray")
    if x.ndim == 2:
        x = x[None, :, :, None]
    elif x.ndim == 3:
        x = x[None] if x.shape[-1] == 3 else x[..., None]
    elif x.ndim != 4 or x.shape[-1] not in (1, 3):
        raise InputError(f"{name} must be H×W, H×W×3, B×H×W or B×H×W×3, got shape {x.shape}")
    if x.ndim != 4:
        raise InputError(f"{name} must be H×W, H×W×3, B×H×W or B×H×W×3, got shape {x.shape}")
    h, w = x.shape[1], x.shape[2]
    if h < MIN_SIDE or w < MIN_SIDE:
        raise InputError(f"{name} is {h}×{w}; each side must be at least {MIN_SIDE} px")
    return x


class Predictor:
    """CFNet ready to answer: built once, weights loaded, eval mode, on its device.

    Thread-safety: call from one thread at a time (``inference_mode`` is thread-local and
    entered on each call).
    """

    def __init__(self, config: PredictorConfig, model: CFNet | None = None) -> None:
        self.config = config
        if config.num_threads is not None:
            torch.set_num_threads(config.num_threads)
        self.device = str(torch.device(config.device))
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError(f"device {config.device!r} asked for but CUDA is not available")
        ck = load_checkpoint(config.checkpoint, map_location="cpu") if config.checkpoint is not None else None
        meta = ck.extra.get("cfnet", {}) if ck is not None else {}
        meta = meta if isinstance(meta, dict) else {}
        max_disparity = config.max_disparity or int(meta.get("trained_max_disparity", 256))
        activation: Activation = config.activation or meta.get("activation", "mish")
        net_cfg = CFNetConfig(max_disparity, activation)
        if model is None:
            torch.manual_seed(config.seed)
            model = CFNet(net_cfg)
        elif model.config != net_cfg:
            raise ValueError(f"model config {model.config} differs from predictor config {net_cfg}")
        self.max_disparity = max_disparity
        self.activation = activation
        self.checkpoint_meta: dict[str, object] = dict(meta)
        if ck is not None:
            load_into(model, ck.state_dict)
            self.weights_id = ck.weights_id
            self.random_weights = False
            logger.info("loaded weights %s from %s", self.weights_id, config.checkpoint)
        else:
            self.weights_id = f"random-seed{config.seed}"
            self.random_weights = True
            logger.warning("CFNet runs on RANDOM weights (seed %d): outputs are meaningless", config.seed)
        # ``network`` keeps the reference layout (checkpoints); ``model`` is what runs.
        self.network = model.to(self.device).eval()
        for p in self.network.parameters():
            p.requires_grad_(False)
        #: the precision that runs, and why it differs from the one asked for (None when it does not)
        self.precision, self.precision_note = resolve_precision(
            config.precision, self.device, force=config.force_precision
        )
        if self.precision_note:
            logger.warning("%s", self.precision_note)
        cpu_bf16 = self.device == "cpu" and self.precision == "bf16"
        if cpu_bf16:
            # bf16 keeps fp32's exponent range, denormals included; flushing them (FTZ/DAZ) only
            # changes values below 1.2e-38 and keeps oneDNN's kernels off their slow path
            torch.set_flush_denormal(True)
        if config.optimize:
            dtype = torch.bfloat16 if cpu_bf16 else torch.float32
            self.model: CFNet = optimize_for_inference(self.network, dtype)
        else:
            self.model = self.network
        logger.info("CFNet runs on %s in %s%s", self.device, self.precision, " (fast path)" if config.optimize else "")

    @staticmethod
    def padded_shape(h: int, w: int) -> tuple[int, int]:
        """The network's input size for an h×w image (each side up to a multiple of 32)."""
        return padded_size(h), padded_size(w)

    def _autocast(self) -> contextlib.AbstractContextManager[None]:
        if self.precision == "fp32" or (self.device == "cpu" and self.config.optimize):
            return contextlib.nullcontext()  # the CPU fast path casts per layer itself
        dtype = torch.bfloat16 if self.precision == "bf16" else torch.float16
        return torch.autocast(device_type=torch.device(self.device).type, dtype=dtype)

    def _forward(self, left: torch.Tensor, right: torch.Tensor) -> list[torch.Tensor]:
        """Padded normalised B×3×H×W tensors → the six float32 maps on the CPU, uncropped."""
        with torch.inference_mode():
            with self._autocast():
                out = self.model.infer(left.to(self.device), right.to(self.device))
            return [t.float().cpu() for t in _fields(out)]

    def run_tensors(self, left: torch.Tensor, right: torch.Tensor) -> CFNetOutput:
        """Normalised B×3×H×W tensors of any size → CFNetOutput cropped back to H×W (float32, CPU)."""
        lp, pad = pad_top_right(left)
        rp, _ = pad_top_right(right)
        return CFNetOutput(*(crop_top_right(t, pad) for t in self._forward(lp, rp)))

    def predict(self, left: np.ndarray, right: np.ndarray) -> Prediction:
        """One pair (H×W×3 / H×W uint8) or a batch (B×H×W×3 / B×H×W) → :class:`Prediction`.

        Raises InputError for wrong dtype, shape, unequal sizes or a side under 64 px.
        """
        single = left.ndim == 2 or (left.ndim == 3 and left.shape[-1] == 3) if isinstance(left, np.ndarray) else False
        lb, rb = _as_batch(left, "left"), _as_batch(right, "right")
        if lb.shape[:3] != rb.shape[:3]:
            raise InputError(f"left {lb.shape[1:3]} and right {rb.shape[1:3]} differ in size or batch")
        out = self.run_tensors(to_normalized_tensor(lb), to_normalized_tensor(rb))
        arrays = [t.numpy().astype(np.float32, copy=False) for t in _fields(out)]
        if single:
            arrays = [a[0] for a in arrays]
        return Prediction(*arrays)

    def predict_batch(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> list[Prediction]:
        """Pairs of one padded shape run as one batch → one :class:`Prediction` per pair ((H, W) maps).

        Pairs may differ in size as long as :meth:`padded_shape` agrees: each is padded on its own
        (top and right, exactly as when it runs alone) and cropped back with its own padding.
        Raises InputError when the padded shapes differ or a pair is invalid.
        """
        if len(lefts) != len(rights) or not lefts:
            raise InputError(f"need as many left as right images (>0), got {len(lefts)} and {len(rights)}")
        lb = [_as_batch(x, "left") for x in lefts]
        rb = [_as_batch(x, "right") for x in rights]
        for i, (a, b) in enumerate(zip(lb, rb, strict=True)):
            if a.shape[:3] != b.shape[:3]:
                raise InputError(f"pair {i}: left {a.shape[1:3]} and right {b.shape[1:3]} differ in size")
        padded = {self.padded_shape(int(x.shape[1]), int(x.shape[2])) for x in lb}
        if len(padded) != 1:
            raise InputError(f"a batch needs one padded shape, got {sorted(padded)}")
        # Gray and RGB may mix: normalise each to 3 channels, pad each alone, then stack.
        pads, lt, rt = [], [], []
        for a, b in zip(lb, rb, strict=True):
            la, pad = pad_top_right(to_normalized_tensor(a))
            ra, _ = pad_top_right(to_normalized_tensor(b))
            pads.extend([pad] * la.shape[0])
            lt.append(la)
            rt.append(ra)
        maps = self._forward(torch.cat(lt), torch.cat(rt))
        return [
            Prediction(*[crop_top_right(m[i], pad).numpy().astype(np.float32, copy=False) for m in maps])
            for i, pad in enumerate(pads)
        ]


def resolve_precision(asked: str, device: str, force: bool = False) -> tuple[str, str | None]:
    """The precision a predictor runs in on ``device``, and a note when it is not the one asked for.

    * fp32 and fp16 run as asked (fp16 is refused on a CPU by :class:`PredictorConfig`);
    * bf16 on a CPU runs only where the CPU has AMX or AVX-512-BF16: elsewhere oneDNN emulates it
      with conversions around fp32 arithmetic, slower than fp32, so fp32 runs instead, unless
      ``force``; bf16 on a GPU runs where CUDA supports it;
    * auto is bf16 where the device runs it natively (AMX / AVX-512-BF16 CPUs, bf16 GPUs), else fp32.
      On an AMX CPU bf16 is 2-3× faster than fp32 and kept the motorcycle EPE within 0.01 px
      (README, "bf16 on CPUs"); fp32 stays the default because conformance is defined in fp32.
    """
    if asked in ("fp32", "fp16"):
        return asked, None
    on_gpu = torch.device(device).type == "cuda"
    native = bool(torch.cuda.is_bf16_supported()) if on_gpu else cpu_bf16_native()
    if asked == "auto":
        return ("bf16", None) if native else ("fp32", f"precision auto: no native bf16 on {device}, running fp32")
    if native or force:
        note = None if native else f"bf16 forced on {device} without native support ({cpu_isa_summary()}): emulated"
        return "bf16", note
    return "fp32", (
        f"precision bf16 asked for, but this CPU has no AMX or AVX-512-BF16 ({cpu_isa_summary()}): emulated bf16 "
        "is slower than fp32, so fp32 runs (force_precision to insist)"
    )


def _fields(o: CFNetOutput) -> Iterator[torch.Tensor]:
    yield from (o.disparity, o.uncertainty, o.disparity_s3, o.uncertainty_s3, o.disparity_s4, o.uncertainty_s4)
