"""The ``compile`` section: ``torch.compile`` of the fast path, each mode in a process of its own
(``gpu_check.py compile-one``), beside eager in the same process."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from gpucheck import ENTRY, REPO
from gpucheck.process import run_group
from gpucheck.sections.common import Part, hw, make_predictor, stats_ms, textured_pair

__all__ = ["compile_one", "section_compile"]


def section_compile(cfg: dict[str, Any], part: Part) -> None:
    """Each mode in a process of its own (``compile-one``), bounded by the section's remaining time."""
    limit = float(os.environ.get("GPU_CHECK_SECTION_LIMIT_S", "300"))
    end = time.monotonic() + limit - 5
    modes = cfg["compile_modes"]
    for i, mode in enumerate(modes):
        left = end - time.monotonic()
        share = left / (len(modes) - i)
        if share < 20:
            part.row({"mode": mode, "status": "skipped", "reason": f"{left:.0f} s left in the section"})
            continue
        with tempfile.TemporaryDirectory() as tmp:
            one = Path(tmp) / "one.json"
            cmd = [sys.executable, str(ENTRY), "compile-one", "--mode", mode, "--cfg", json.dumps(cfg),
                   "--part", str(one)]  # fmt: skip
            code, out, err = run_group(cmd, share, cwd=REPO, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            print(out[-8000:], err[-8000:], sep="\n", flush=True)
            row = json.loads(one.read_text()) if one.is_file() else {}
            if code is None:
                row.update(status="timeout", reason=f"did not finish within {share:.0f} s (compile included)")
            elif code != 0 and row.get("status") != "ok":
                row.update(status="failed", reason=(err.strip().splitlines() or ["?"])[-1][:400])
            part.row({"mode": mode, **row})


def compile_one(cfg: dict[str, Any], mode: str, path: Path) -> None:
    import torch

    from model.cuda_runner import _fields
    from model.preprocess import to_normalized_tensor

    cuda = cfg["device"].startswith("cuda")
    row: dict[str, Any] = {"size": cfg["compile_size"], "precision": cfg["compile_precision"]}

    def save(**kw: Any) -> None:
        row.update(kw)
        path.write_text(json.dumps(row, default=str))

    predictor = make_predictor(cfg, cfg["compile_precision"])
    model, autocast = predictor.model, predictor._autocast_dtype()
    left, right = textured_pair(*hw(cfg["compile_size"]), seed=1)
    lt = to_normalized_tensor(left).to(predictor.device)
    rt = to_normalized_tensor(right).to(predictor.device)

    def forward(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        ctx = torch.autocast(a.device.type, dtype=autocast) if autocast is not None else contextlib.nullcontext()
        with ctx:
            return torch.stack([t.float() for t in _fields(model.infer(a, b))])

    step = getattr(torch.compiler, "cudagraph_mark_step_begin", None) if mode == "reduce-overhead" else None

    def timed(fn: Callable[..., torch.Tensor], runs: int) -> dict[str, float]:
        times = []
        for _ in range(runs):
            if step is not None and fn is not forward:
                step()  # each call a new step: the previous call's outputs may be overwritten
            if cuda:
                start, stop = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                start.record()
                fn(lt, rt)
                stop.record()
                stop.synchronize()
                times.append(start.elapsed_time(stop) / 1000)
            else:
                t0 = time.perf_counter()
                fn(lt, rt)
                times.append(time.perf_counter() - t0)
        return stats_ms(times)

    with torch.no_grad():
        ref = forward(lt, rt)
        forward(lt, rt)
        save(eager=timed(forward, cfg["compile_runs"]), status="compiling")
        compiled = torch.compile(forward, mode=None if mode == "default" else mode, dynamic=False)
        t0 = time.perf_counter()
        out = compiled(lt, rt).clone()  # a copy: reduce-overhead's graphs reuse their output memory
        if cuda:
            torch.cuda.synchronize()
        save(compile_s=time.perf_counter() - t0)
        for _ in range(2):
            if step is not None:
                step()
            compiled(lt, rt)
        stats = timed(compiled, cfg["compile_runs"])
        d = (out[0] - ref[0]).abs()
        save(compiled=stats, speedup=row["eager"]["median_ms"] / stats["median_ms"], status="ok",
             vs_eager={"mean_abs_px": float(d.mean()), "over_1px": float((d > 1).float().mean())})  # fmt: skip
