"""Inference API: uint8 image pairs in, float32 disparity and uncertainty maps out.

A service or a script uses :class:`Predictor` without knowing the network's internals. The
pipeline around the network (input check, normalisation, padding to a multiple of 32 at the top
and right, cropping back) is :class:`model.pipeline.PairPipeline`'s, shared with the exported
backends; this module runs CFNet on the padded batch under ``torch.inference_mode()`` on the
configured device. Precision: fp32 (conformance), bf16 (the mixed-precision
fast path of :mod:`model.fast`: on a CPU only where it has AMX or AVX-512-BF16 unless forced, on a
GPU where CUDA supports bf16; autocast when ``optimize=False``), fp16 (CUDA autocast), or auto
(bf16 where native, else fp32).

On a CUDA device, batches (:meth:`Predictor.predict_batch`, :meth:`Predictor.submit`) run through
:class:`model.cuda_runner.BatchRunner`: pinned staging buffers per padded shape and batch size,
non-blocking copies on streams of their own, CUDA graphs when ``cuda_graphs`` asks. fp32 there
means IEEE fp32: the predictor turns TF32 off for convolutions and matmuls (process-wide), which
the authors' fp32 numbers and the conformance tiers assume. bf16 on a GPU runs the same mixed
precision as on a CPU (bf16 convolutions, fp32 cost volumes, output heads, soft-argmin and
variance) rather than autocast over the whole network: autocast also casts the cost volumes and
the soft-argmin, which moves the motorcycle pair's disparity by 0.2 px on a CPU.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from cfnet_geometry import MIN_SIDE, PAD_MULTIPLE
from model.cfnet import CFNet
from model.checkpoint import load_checkpoint, load_into
from model.config import Activation, CFNetConfig
from model.cuda_runner import BatchRunner
from model.fast import optimize_for_inference
from model.maps import StereoMaps
from model.pipeline import DeviceInfo, InputError, InputSpec, MemoryStats, PairPipeline, PendingPredictions
from model.precision import resolve_precision
from model.preprocess import IMAGENET_MEAN, IMAGENET_STD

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


#: What CFNet takes: sides padded to multiples of 32, at least 64 px, ImageNet normalisation.
CFNET_INPUT = InputSpec(PAD_MULTIPLE, MIN_SIDE, IMAGENET_MEAN, IMAGENET_STD)


class Predictor(PairPipeline):
    """CFNet ready to answer: built once, weights loaded, eval mode, on its device.

    ``predict``, ``predict_batch`` and ``submit`` are :class:`~model.pipeline.PairPipeline`'s.
    Thread-safety: call from one thread at a time (``inference_mode`` is thread-local and
    entered on each call).
    """

    input_spec = CFNET_INPUT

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
        self.activation: Activation = activation
        self.checkpoint_meta: dict[str, object] = dict(meta)
        lineage = meta.get("lineage")
        self.lineage = lineage if isinstance(lineage, dict) else None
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
            "CFNet runs on %s in %s%s%s",
            self.device,
            self.precision,
            " (fast path)" if config.optimize else "",
            " with CUDA graphs" if self.runner is not None and self.runner.graphs else "",
        )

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

    def run_network(self, left: np.ndarray, right: np.ndarray) -> StereoMaps[np.ndarray]:
        """Padded normalised B×3×H×W float32 arrays → the six B×H×W float32 maps, uncropped."""
        with torch.inference_mode():
            with self._autocast():
                out = self.model.infer(torch.from_numpy(left).to(self.device), torch.from_numpy(right).to(self.device))
            return StereoMaps(*(m.float().cpu().numpy() for m in out.fields()))

    def _submit_pairs(self, pairs: Sequence[tuple[np.ndarray, np.ndarray]]) -> PendingPredictions:
        """On CUDA, start the batch on :attr:`runner`'s streams and return before its forward ran
        (same bits as the plain path, see model/cuda_runner.py): a caller that submits its next
        batch before it takes this one's results overlaps that batch's upload with this forward
        (the service's worker, service/workers/process.py, does). On a CPU it runs here."""
        if self.runner is None:
            return super()._submit_pairs(pairs)
        pending: PendingPredictions = self.runner.submit(pairs, StereoMaps)
        return pending

    def memory_stats(self) -> MemoryStats | None:
        """On CUDA: bytes the caching allocator holds for tensors now, their peak since the process
        started (``torch.cuda.max_memory_allocated``) and the bytes it reserved; None on a CPU."""
        if torch.device(self.device).type != "cuda":
            return None
        d = torch.device(self.device)
        return MemoryStats(
            allocated_bytes=int(torch.cuda.memory_allocated(d)),
            peak_allocated_bytes=int(torch.cuda.max_memory_allocated(d)),
            reserved_bytes=int(torch.cuda.memory_reserved(d)),
        )

    def device_info(self) -> DeviceInfo | None:
        """The GPU this predictor runs on (name, uuid, PCI bus id where torch reports them, memory);
        None on a CPU.

        The service's front-end finds the same GPU in NVML by these (CUDA and NVML number devices
        differently when ``CUDA_VISIBLE_DEVICES`` or ``CUDA_DEVICE_ORDER`` reorder them).
        """
        if torch.device(self.device).type != "cuda":
            return None
        props = torch.cuda.get_device_properties(torch.device(self.device))
        # uuid and the PCI fields are missing from the properties of older torch builds
        uuid = getattr(props, "uuid", None)
        text = None if uuid is None else str(uuid)
        pci = [getattr(props, a, None) for a in ("pci_domain_id", "pci_bus_id", "pci_device_id")]
        domain, bus, dev = (v if isinstance(v, int) else -1 for v in pci)
        return DeviceInfo(
            name=str(props.name),
            total_memory_bytes=int(props.total_memory),
            uuid=None if text is None else text if text.startswith(("GPU-", "MIG-")) else f"GPU-{text}",
            pci_bus_id=f"{domain:04x}:{bus:02x}:{dev:02x}.0" if min(domain, bus, dev) >= 0 else None,
        )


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
