"""Inference API: uint8 image pairs in, float32 disparity and uncertainty maps out.

A service or a script uses :class:`Predictor` without knowing the network's internals. It
normalises, pads to a multiple of 32 (top and right), runs CFNet under ``torch.inference_mode()``
on the configured device and crops back. Precision: fp32 (conformance), bf16 (the mixed-precision
fast path of :mod:`model.fast`: on a CPU only where it has AMX or AVX-512-BF16 unless forced, on a
GPU where CUDA supports bf16; autocast when ``optimize=False``), fp16 (CUDA autocast), or auto
(bf16 where native, else fp32).

On a CUDA device, batches (:meth:`Predictor.predict_batch`, :meth:`Predictor.submit`) run through
:class:`model.cuda_runner.BatchRunner`: pinned staging buffers per padded shape and batch size,
non-blocking copies on streams of their own, CUDA graphs when ``cuda_graphs`` asks. fp32 there
means IEEE fp32: the predictor turns TF32 off for convolutions and matmuls (process-wide), which
the authors' fp32 numbers and the conformance tiers assume. bf16 on a GPU runs the same mixed
precision as on a CPU (bf16 convolutions, fp32 cost volumes, output heads, soft-argmin and
variance) rather than autocast over the whole network, which moved the motorcycle pair's
disparity by 0.2 px on a CPU (issue 12).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
import torch

from model.backends import as_batch
from model.cfnet import CFNet
from model.checkpoint import load_checkpoint, load_into
from model.config import Activation, CFNetConfig
from model.cuda_runner import BatchRunner
from model.fast import optimize_for_inference
from model.maps import StereoMaps
from model.precision import resolve_precision
from model.preprocess import MIN_SIDE, crop_top_right, pad_top_right, padded_size, to_normalized_tensor

logger = logging.getLogger(__name__)

Precision = Literal["fp32", "bf16", "fp16", "auto"]

__all__ = [
    "MIN_SIDE",
    "InputError",
    "PendingPredictions",
    "Predictor",
    "PredictorConfig",
    "resolve_precision",
]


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
    #: capture a CUDA graph per padded shape and batch size and replay it (CUDA only; see
    #: model/cuda_runner.py). Off by default: each new key costs a capture (about three forwards).
    cuda_graphs: bool = False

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


def _as_batch(x: np.ndarray, name: str) -> np.ndarray:
    """Validate uint8 H×W, H×W×3, B×H×W or B×H×W×3 and return B×H×W×C (C = 1 or 3)."""
    return as_batch(x, name, MIN_SIDE, InputError)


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
        if config.optimize:
            # bf16: the fast path's mixed precision, on a CPU (oneDNN) and on a GPU (cuDNN) alike
            dtype = torch.bfloat16 if self.precision == "bf16" else torch.float32
            self.model: CFNet = optimize_for_inference(self.network, dtype)
        else:
            self.model = self.network
        #: on CUDA, what runs batches: staging buffers, streams, CUDA graphs (model/cuda_runner.py)
        self.runner: BatchRunner | None = None
        if torch.device(self.device).type == "cuda":
            _ieee_fp32_on_cuda()
            self.runner = BatchRunner(self.model, self.device, self._autocast_dtype(), graphs=config.cuda_graphs)
        elif config.cuda_graphs:
            logger.warning("cuda_graphs has no effect on %s: CUDA graphs exist on CUDA devices only", self.device)
        logger.info(
            "CFNet runs on %s in %s%s%s", self.device, self.precision, " (fast path)" if config.optimize else "",
            " with CUDA graphs" if self.runner is not None and self.runner.graphs else "",
        )

    @staticmethod
    def padded_shape(h: int, w: int) -> tuple[int, int]:
        """The network's input size for an h×w image (each side up to a multiple of 32)."""
        return padded_size(h), padded_size(w)

    def _autocast_dtype(self) -> torch.dtype | None:
        """The dtype of a ``torch.autocast`` around the forward, or None where none is wanted."""
        if self.precision == "fp32":
            return None
        if self.config.optimize and (self.device == "cpu" or self.precision == "bf16"):
            return None  # the fast path casts per layer itself (bf16 everywhere; anything on a CPU)
        return torch.bfloat16 if self.precision == "bf16" else torch.float16

    def _autocast(self) -> contextlib.AbstractContextManager[None]:
        dtype = self._autocast_dtype()
        if dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=torch.device(self.device).type, dtype=dtype)

    def _forward(self, left: torch.Tensor, right: torch.Tensor) -> list[torch.Tensor]:
        """Padded normalised B×3×H×W tensors → the six float32 maps on the CPU, uncropped."""
        with torch.inference_mode():
            with self._autocast():
                out = self.model.infer(left.to(self.device), right.to(self.device))
            return [t.float().cpu() for t in _fields(out)]

    def run_tensors(self, left: torch.Tensor, right: torch.Tensor) -> StereoMaps[torch.Tensor]:
        """Normalised B×3×H×W tensors of any size → the six maps cropped back to H×W (float32, CPU)."""
        lp, pad = pad_top_right(left)
        rp, _ = pad_top_right(right)
        return StereoMaps(*(crop_top_right(t, pad) for t in self._forward(lp, rp)))

    def predict(self, left: np.ndarray, right: np.ndarray) -> StereoMaps[np.ndarray]:
        """One pair (H×W×3 / H×W uint8) or a batch (B×H×W×3 / B×H×W) → :class:`StereoMaps[np.ndarray]`.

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
        return StereoMaps(*arrays)

    def predict_batch(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> list[StereoMaps[np.ndarray]]:
        """Pairs of one padded shape run as one batch → one :class:`StereoMaps[np.ndarray]` per pair ((H, W) maps).

        Pairs may differ in size as long as :meth:`padded_shape` agrees: each is padded on its own
        (top and right, exactly as when it runs alone) and cropped back with its own padding.
        Raises InputError when the padded shapes differ or a pair is invalid. On CUDA the batch
        runs through :attr:`runner` (same bits as the plain path, see model/cuda_runner.py).
        """
        pairs = self._batch_arrays(lefts, rights)
        if self.runner is not None:
            return self.runner.submit(pairs, StereoMaps).result()
        return self._predict_pairs(pairs)

    def submit(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> PendingPredictions:
        """:meth:`predict_batch` in two steps: start the batch now, take its results later.

        On CUDA this copies the images into pinned memory and enqueues upload, forward and download
        on the runner's streams, and returns before the forward ran: a caller that submits its next
        batch before it takes this one's results overlaps that batch's upload with this forward
        (service/worker.py does). On a CPU the batch runs here and the result is ready at once.
        Raises InputError like :meth:`predict_batch`, at submission.
        """
        pairs = self._batch_arrays(lefts, rights)
        if self.runner is not None:
            pending: PendingPredictions = self.runner.submit(pairs, StereoMaps)
            return pending
        t0 = time.perf_counter()
        return _DonePredictions(self._predict_pairs(pairs), time.perf_counter() - t0)

    def memory_stats(self) -> dict[str, int] | None:
        """On CUDA: bytes the caching allocator holds for tensors now, their peak since the process
        started (``torch.cuda.max_memory_allocated``) and the bytes it reserved; None on a CPU."""
        if torch.device(self.device).type != "cuda":
            return None
        d = torch.device(self.device)
        return {
            "allocated_bytes": int(torch.cuda.memory_allocated(d)),
            "peak_allocated_bytes": int(torch.cuda.max_memory_allocated(d)),
            "reserved_bytes": int(torch.cuda.memory_reserved(d)),
        }

    def device_info(self) -> dict[str, str | int]:
        """The GPU this predictor runs on: name, NVML-style ``uuid`` ("GPU-…"), ``pci_bus_id``
        ("dddd:bb:dd.0") where torch reports them, and ``total_memory_bytes``; {} on a CPU.

        The service's front-end finds the same GPU in NVML by these (CUDA and NVML number devices
        differently when ``CUDA_VISIBLE_DEVICES`` or ``CUDA_DEVICE_ORDER`` reorder them).
        """
        if torch.device(self.device).type != "cuda":
            return {}
        props = torch.cuda.get_device_properties(torch.device(self.device))
        info: dict[str, str | int] = {"name": str(props.name), "total_memory_bytes": int(props.total_memory)}
        uuid = getattr(props, "uuid", None)
        if uuid is not None:
            text = str(uuid)
            info["uuid"] = text if text.startswith(("GPU-", "MIG-")) else f"GPU-{text}"
        pci = [getattr(props, a, None) for a in ("pci_domain_id", "pci_bus_id", "pci_device_id")]
        domain, bus, dev = (v if isinstance(v, int) else -1 for v in pci)
        if min(domain, bus, dev) >= 0:
            info["pci_bus_id"] = f"{domain:04x}:{bus:02x}:{dev:02x}.0"
        return info

    def _batch_arrays(
        self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """Validate a batch: (left, right) B×H×W×C uint8 arrays of one padded shape, or InputError."""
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
        return list(zip(lb, rb, strict=True))

    def _predict_pairs(self, pairs: Sequence[tuple[np.ndarray, np.ndarray]]) -> list[StereoMaps[np.ndarray]]:
        """The plain path of a validated batch: normalise and pad on the CPU, one forward, crop."""
        # Gray and RGB may mix: normalise each to 3 channels, pad each alone, then stack.
        pads, lt, rt = [], [], []
        for a, b in pairs:
            la, pad = pad_top_right(to_normalized_tensor(a))
            ra, _ = pad_top_right(to_normalized_tensor(b))
            pads.extend([pad] * la.shape[0])
            lt.append(la)
            rt.append(ra)
        maps = self._forward(torch.cat(lt), torch.cat(rt))
        return [
            StereoMaps(*[crop_top_right(m[i], pad).numpy().astype(np.float32, copy=False) for m in maps])
            for i, pad in enumerate(pads)
        ]


class PendingPredictions(Protocol):
    """A batch started by :meth:`Predictor.submit`."""

    #: host seconds the submission took; the forward's own seconds once :meth:`result` returned
    prep_s: float
    forward_s: float | None

    def ready(self) -> bool:
        """True when :meth:`result` would not wait."""
        ...

    def result(self) -> list[StereoMaps[np.ndarray]]:
        """Wait for the batch (once): one :class:`StereoMaps[np.ndarray]` per pair, (H, W) maps."""
        ...


class _DonePredictions:
    """A CPU batch: run at submission, its results ready."""

    def __init__(self, predictions: list[StereoMaps[np.ndarray]], seconds: float) -> None:
        self._predictions: list[StereoMaps[np.ndarray]] | None = predictions
        self.prep_s = 0.0
        self.forward_s: float | None = seconds

    def ready(self) -> bool:
        return True

    def result(self) -> list[StereoMaps[np.ndarray]]:
        if self._predictions is None:
            raise RuntimeError("the result of this batch was already taken")
        out, self._predictions = self._predictions, None
        return out


def _ieee_fp32_on_cuda() -> None:
    """fp32 convolutions and matmuls in IEEE fp32 on CUDA, not TF32 (10-bit mantissa products).

    PyTorch lets cuDNN use TF32 for fp32 convolutions by default; the cascade's integer planes turn
    that rounding into plane flips, so "fp32" would no longer mean the conformance numbers. The
    setting is process-wide (a worker process holds one predictor). The long-standing flags, not
    torch 2.9's ``fp32_precision``: once that is set, reading ``torch.backends.cudnn.allow_tf32``
    (``torch.backends.cudnn.flags()`` does) raises, while these keep both APIs readable.
    """
    torch.backends.cudnn.allow_tf32 = False
    torch.backends.cuda.matmul.allow_tf32 = False


def _fields(o: StereoMaps[torch.Tensor]) -> Iterator[torch.Tensor]:
    yield from (o.disparity, o.uncertainty, o.disparity_s3, o.uncertainty_s3, o.disparity_s4, o.uncertainty_s4)
