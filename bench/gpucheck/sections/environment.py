"""The ``env`` section: torch, CUDA, cuDNN, the GPU, its driver, NVML, the CPU and the packages."""

from __future__ import annotations

import contextlib
import json
import os
import platform
import subprocess
from pathlib import Path
from typing import Any

from gpucheck.sections.common import Part, error_text

__all__ = ["section_env"]


def section_env(cfg: dict[str, Any], part: Part) -> None:
    import torch

    info: dict[str, Any] = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch": torch.__version__,
        "cuda_runtime": torch.version.cuda,
        "cudnn": torch.backends.cudnn.version() if torch.backends.cudnn.is_available() else None,
        "cuda_available": torch.cuda.is_available(),
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "threads": cfg["threads"],
    }
    if torch.cuda.is_available():
        props = torch.cuda.get_device_properties(0)
        info.update(
            gpu=props.name,
            gpu_memory_gib=props.total_memory / 2**30,
            capability=list(torch.cuda.get_device_capability(0)),
            multiprocessors=props.multi_processor_count,
            bf16_supported=bool(torch.cuda.is_bf16_supported()),
        )
    with contextlib.suppress(Exception):
        out = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total,clocks.max.sm",
                              "--format=csv,noheader"], capture_output=True, text=True, timeout=30)  # fmt: skip
        info["nvidia_smi"] = out.stdout.strip() or out.stderr.strip()[:200]
    try:
        import pynvml

        pynvml.nvmlInit()
        info["nvml"] = f"ok, {pynvml.nvmlDeviceGetCount()} device(s), driver {pynvml.nvmlSystemGetDriverVersion()}"
    except Exception as exc:
        info["nvml"] = error_text(exc)
    for module in ("numpy", "fastapi", "uvicorn", "grpc", "google.protobuf", "pydantic", "pydantic_settings", "pytest"):
        try:
            mod = __import__(module, fromlist=["__version__"])
            where = str(Path(getattr(mod, "__file__", "") or "?").parent)
            info.setdefault("packages", {})[module] = f"{getattr(mod, '__version__', '?')} ({where})"
        except Exception as exc:
            info.setdefault("packages", {})[module] = f"missing ({type(exc).__name__})"
    part.data["info"] = info
    part.save()
    print(json.dumps(info, indent=1), flush=True)


def _cpu_model() -> str:
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()
