"""What the CPU can do in reduced precision (shared by training and inference).

Three tiers of bf16 on a CPU, as oneDNN (PyTorch's CPU convolutions) sees them:

* **native**: the hardware multiplies bf16 itself: AMX tiles (Intel Sapphire Rapids and later) or
  AVX-512-BF16 dot products (Cooper Lake, AMD Zen 4 and later). The only tier worth running.
* **emulated**: oneDNN has bf16 kernels but computes them with fp32 arithmetic plus conversions
  (AVX-512 with BW, VL and DQ; or AVX2 with AVX-NE-CONVERT): slower than plain fp32.
* **none**: an AVX2-only CPU (e.g. AMD EPYC before Zen 4): oneDNN has no bf16 convolution at all
  and refuses one ("mkldnn_convolution: bf16 path needs the cpu support avx_ne_convert or
  avx512bw, avx512vl and avx512dq").

``ONEDNN_MAX_CPU_ISA`` (oneDNN's own cap, read when the library starts) lowers the tier: on an AMX
machine ``ONEDNN_MAX_CPU_ISA=AVX2`` gives the third.

:func:`resolve_precision` turns a requested precision into the one a predictor runs on a device,
from these tiers (and CUDA's bf16 support); ``model.predictor`` re-exports it.
"""

from __future__ import annotations

import os

import torch

__all__ = ["cpu_bf16_kernels", "cpu_bf16_native", "cpu_isa_summary", "resolve_precision"]

# oneDNN's ONEDNN_MAX_CPU_ISA values below which it has no bf16 instructions to use
_ONEDNN_ISAS_WITHOUT_BF16 = {"SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI"}
# ... and below which it has no bf16 convolution kernels at all, not even emulated ones
_ONEDNN_ISAS_WITHOUT_BF16_KERNELS = {"SSE41", "AVX", "AVX2", "AVX2_VNNI"}


def _onednn_cap() -> str:
    return os.environ.get("ONEDNN_MAX_CPU_ISA", os.environ.get("DNNL_MAX_CPU_ISA", "")).strip().upper()


def _cpu_flags() -> set[str]:
    """The kernel's CPU flags (Linux); empty elsewhere, where only PyTorch's own detection counts."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def cpu_bf16_native() -> bool:
    """True when this CPU has AMX-BF16 tiles or AVX-512-BF16 instructions and oneDNN may use them.

    The hardware as PyTorch detects it, unless ``ONEDNN_MAX_CPU_ISA`` (oneDNN's own cap, read when
    the library starts) holds oneDNN below AVX512_CORE_BF16: then its bf16 convolutions are emulated.
    """
    if _onednn_cap() in _ONEDNN_ISAS_WITHOUT_BF16:
        return False
    cpu = torch.cpu
    amx = bool(getattr(cpu, "_is_amx_tile_supported", lambda: False)())
    avx512_bf16 = bool(getattr(cpu, "_is_avx512_bf16_supported", lambda: False)())
    return amx or avx512_bf16


def cpu_bf16_kernels() -> bool:
    """True when oneDNN can run a bf16 convolution on this CPU at all, natively or emulated.

    False on AVX2-only CPUs (and under ``ONEDNN_MAX_CPU_ISA=AVX2``), where a bf16 convolution
    raises: PyTorch's AVX-512 test is oneDNN's (BW, VL and DQ), AVX-NE-CONVERT comes from the
    kernel's flags.
    """
    cap = _onednn_cap()
    if cap in _ONEDNN_ISAS_WITHOUT_BF16_KERNELS:
        return False
    ne_convert = "avx_ne_convert" in _cpu_flags()
    if cap == "AVX2_VNNI_2":
        return ne_convert
    avx512 = bool(getattr(torch.cpu, "_is_avx512_supported", lambda: False)())
    return avx512 or ne_convert or cpu_bf16_native()


def cpu_isa_summary() -> str:
    """A short human-readable list of the CPU's vector features relevant to inference speed."""
    cpu = torch.cpu
    flags = {
        "amx": getattr(cpu, "_is_amx_tile_supported", lambda: False)(),
        "avx512_bf16": getattr(cpu, "_is_avx512_bf16_supported", lambda: False)(),
        "avx512": getattr(cpu, "_is_avx512_supported", lambda: False)(),
        "avx2": getattr(cpu, "_is_avx2_supported", lambda: False)(),
    }
    found = ",".join(name for name, on in flags.items() if on) or "baseline"
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA", "").strip()
    return f"{found}; ONEDNN_MAX_CPU_ISA={cap}" if cap else found


def resolve_precision(asked: str, device: str, force: bool = False) -> tuple[str, str | None]:
    """The precision a predictor runs in on ``device``, and a note when it is not the one asked for.

    * fp32 and fp16 run as asked (fp16 is refused on a CPU by :class:`PredictorConfig`);
    * bf16 on a CPU runs only where the CPU has AMX or AVX-512-BF16: elsewhere oneDNN emulates it
      with conversions around fp32 arithmetic, slower than fp32, so fp32 runs instead, unless
      ``force``; forced on a CPU where oneDNN has no bf16 convolution at all (AVX2 only, or
      ``ONEDNN_MAX_CPU_ISA=AVX2``) it raises ``ValueError`` here, at start-up, instead of failing
      every forward; bf16 on a GPU runs where CUDA supports it;
    * auto is bf16 where the device runs it natively (AMX / AVX-512-BF16 CPUs, bf16 GPUs), else fp32.
      On an AMX CPU the bf16 fast path is 1.8-2.3× faster than the fp32 one at the motorcycle EPE
      of fp32 within a few hundredths of a pixel (README, "Speed on the CPU, and bf16 on CPUs with
      AMX"); fp32 stays the default because conformance is defined in fp32.
    """
    if asked in ("fp32", "fp16"):
        return asked, None
    on_gpu = torch.device(device).type == "cuda"
    native = bool(torch.cuda.is_bf16_supported()) if on_gpu else cpu_bf16_native()
    if asked == "auto":
        return ("bf16", None) if native else ("fp32", f"precision auto: no native bf16 on {device}, running fp32")
    if force and not native and not on_gpu and not cpu_bf16_kernels():
        raise ValueError(
            f"precision bf16 is forced, but oneDNN has no bf16 convolution on this CPU ({cpu_isa_summary()}): it "
            "needs AVX-512 (BW, VL, DQ), AVX-NE-CONVERT or AMX. Run fp32 (or auto) here, or unset force_precision"
        )
    if native or force:
        note = None if native else f"bf16 forced on {device} without native support ({cpu_isa_summary()}): emulated"
        return "bf16", note
    return "fp32", (
        f"precision bf16 asked for, but this CPU has no AMX or AVX-512-BF16 ({cpu_isa_summary()}): emulated bf16 "
        "is slower than fp32, so fp32 runs (force_precision to insist)"
    )
