"""What the CPU can do natively in reduced precision (shared by training and inference).

bf16 on a CPU is only worth it where the hardware multiplies bf16 itself: AMX tiles (Intel Sapphire
Rapids and later) or AVX-512-BF16 dot products (Cooper Lake, AMD Zen 4 and later). Elsewhere oneDNN
and ATen emulate it with fp32 arithmetic plus conversions, which is slower than plain fp32.
"""

from __future__ import annotations

import os

import torch

__all__ = ["cpu_bf16_native", "cpu_isa_summary"]

# oneDNN's ONEDNN_MAX_CPU_ISA values below which it has no bf16 instructions to use
_ONEDNN_ISAS_WITHOUT_BF16 = {"SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI"}


def cpu_bf16_native() -> bool:
    """True when this CPU has AMX-BF16 tiles or AVX-512-BF16 instructions and oneDNN may use them.

    The hardware as PyTorch detects it, unless ``ONEDNN_MAX_CPU_ISA`` (oneDNN's own cap, read when
    the library starts) holds oneDNN below AVX512_CORE_BF16: then its bf16 convolutions are emulated.
    """
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA", os.environ.get("DNNL_MAX_CPU_ISA", "")).strip().upper()
    if cap in _ONEDNN_ISAS_WITHOUT_BF16:
        return False
    cpu = torch.cpu
    amx = bool(getattr(cpu, "_is_amx_tile_supported", lambda: False)())
    avx512_bf16 = bool(getattr(cpu, "_is_avx512_bf16_supported", lambda: False)())
    return amx or avx512_bf16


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
