"""What the CPU can do natively in reduced precision (shared by training and inference).

bf16 on a CPU is only worth it where the hardware multiplies bf16 itself: AMX tiles (Intel Sapphire
Rapids and later) or AVX-512-BF16 dot products (Cooper Lake, AMD Zen 4 and later). Elsewhere oneDNN
and ATen emulate it with fp32 arithmetic plus conversions, which is slower than plain fp32.
"""

from __future__ import annotations

import torch

__all__ = ["cpu_bf16_native", "cpu_isa_summary"]


def cpu_bf16_native() -> bool:
    """True when this CPU has AMX-BF16 tiles or AVX-512-BF16 instructions (as PyTorch detects them)."""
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
    return ",".join(name for name, on in flags.items() if on) or "baseline"
