"""The sections that run other scripts: ``service`` (bench/bench_service.py on the device) and
``tensorrt`` (bench/gpu_trt.sh, the TensorRT script, when it exists)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from gpucheck import REPO
from gpucheck.sections.common import Part, error_text

__all__ = ["section_service", "section_tensorrt"]


def section_service(cfg: dict[str, Any], part: Part) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "service.json"
        cmd = [sys.executable, str(REPO / "bench" / "bench_service.py"), "--device", cfg["device"],
               "--threads", str(cfg["threads"]), "--log-dir", tmp, "--json", str(out), *cfg["service"]]  # fmt: skip
        part.data["command"] = " ".join(cmd[1:])
        part.save()
        done = subprocess.run(cmd, cwd=REPO, env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}, text=True,
                              capture_output=True)  # fmt: skip
        print(done.stdout[-20000:], done.stderr[-8000:], sep="\n", flush=True)
        log = Path(tmp) / "bench_service.log"
        if done.returncode != 0 and log.is_file():
            print("---- service log (tail) ----\n" + log.read_text(errors="replace")[-6000:], flush=True)
        part.data["returncode"] = done.returncode
        if out.is_file():
            part.data.update(json.loads(out.read_text()))
        else:
            part.data["error"] = (done.stderr.strip().splitlines() or ["no output"])[-1][:400]
        part.save()
        if done.returncode != 0:
            raise RuntimeError(f"bench_service.py exited with {done.returncode}")


def section_tensorrt(cfg: dict[str, Any], part: Part) -> None:
    """The TensorRT hook: ``bash bench/gpu_trt.sh OUT_DIR`` when the script exists.

    It gets this Python as ``PY`` and ``PYTHON`` (with the set-up's PYTHONPATH), a scratch
    ``OUT_DIR``, and ``GPU_TRT_JSON``: a file whose JSON, if the script writes one, is kept under
    ``results``; its output's tail is kept either way.
    """
    script = REPO / "bench" / "gpu_trt.sh"
    if not script.is_file():
        part.data.update(status="skipped", reason="bench/gpu_trt.sh is not there (no TensorRT script)")
        part.save()
        return
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "trt.json"
        env = {**os.environ, "GPU_TRT_JSON": str(out), "GPU_CHECK_DEVICE": cfg["device"], "PY": sys.executable,
               "PYTHON": sys.executable}  # fmt: skip
        done = subprocess.run(["bash", str(script), str(Path(tmp) / "trt")], cwd=REPO, env=env, text=True,
                              capture_output=True)  # fmt: skip
        print(done.stdout[-15000:], done.stderr[-8000:], sep="\n", flush=True)
        part.data.update(returncode=done.returncode, output_tail=done.stdout[-3000:], stderr_tail=done.stderr[-1500:])
        if out.is_file():
            try:
                part.data["results"] = json.loads(out.read_text())
            except ValueError as exc:
                part.data["results_error"] = error_text(exc)
        part.save()
        if done.returncode != 0:
            raise RuntimeError(f"bench/gpu_trt.sh exited with {done.returncode}")
