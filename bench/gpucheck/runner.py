"""The GPU check's runner: the settings of each section per device, the sections one after another
in child processes with time limits within a budget, and the results files rewritten after each.

``gpu_check.json`` holds every number and ``gpu_check.md`` the tables (both written by
:mod:`gpucheck.report`); they are rewritten after every section, so a run that is cut off keeps what
it measured.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from gpucheck import ENTRY, REPO
from gpucheck.process import run_group
from gpucheck.report import write_results
from gpucheck.sections import SECTIONS

__all__ = ["config", "run"]


def config(device: str, quick: bool = False) -> dict[str, Any]:
    """Sizes, variants, run counts and time limits (s) of every section for ``device``."""
    if device.startswith("cuda"):
        cfg: dict[str, Any] = {
            "device": device,
            "threads": min(8, os.cpu_count() or 1),
            "max_disparity": 256,
            "activation": "mish",
            "sizes": ["256x512", "384x1248"],
            "variants": ["fp32", "fp32-tf32", "bf16", "bf16-autocast", "fp16"],
            "modes": ["eager", "graph"],
            "runs": 40,
            "tp_size": "384x1248",
            "tp_batches": [1, 2, 4, 8],
            "tp_precisions": ["bf16", "fp32"],
            "tp_runs": 10,
            "compile_size": "384x1248",
            "compile_precision": "bf16",
            "compile_modes": ["default", "reduce-overhead"],
            "compile_runs": 30,
            "service": [
                "--height",
                "384",
                "--width",
                "1248",
                "--max-disparity",
                "256",
                "--precision",
                "bf16",
                "--cuda-graphs",
                "--batches-per-worker",
                "2",
                "--batch",
                "4",
                "--requests",
                "30",
                "--forward-runs",
                "20",
                "--max-wait-ms",
                "5",
            ],
            "accuracy_scale": 1.0,
            "limits": {
                "env": 60,
                "tests": 150,
                "forward": 150,
                "accuracy": 60,
                "throughput": 120,
                "service": 180,
                "compile": 150,
                "tensorrt": 150,
            },
            "budget_s": 420,
        }
    else:  # the dry run: the same code on tiny sizes
        cfg = {
            "device": device,
            "threads": 2,
            "max_disparity": 64,
            "activation": "mish",
            "sizes": ["64x128", "96x192"],
            "variants": ["fp32", "fp32-tf32", "bf16", "bf16-autocast", "fp16"],
            "modes": ["eager", "graph"],
            "runs": 3,
            "tp_size": "96x192",
            "tp_batches": [1, 2],
            "tp_precisions": ["fp32"],
            "tp_runs": 2,
            "compile_size": "64x128",
            "compile_precision": "fp32",
            "compile_modes": ["default"],
            "compile_runs": 3,
            "service": [
                "--height",
                "64",
                "--width",
                "128",
                "--max-disparity",
                "64",
                "--precision",
                "fp32",
                "--batch",
                "2",
                "--requests",
                "3",
                "--forward-runs",
                "2",
                "--ipc-height",
                "96",
                "--ipc-width",
                "192",
                "--no-grpc",
            ],
            "accuracy_scale": 0.5,
            "limits": {
                "env": 60,
                "tests": 300,
                "forward": 300,
                "accuracy": 200,
                "throughput": 300,
                "service": 400,
                "compile": 420,
                "tensorrt": 150,
            },
            "budget_s": 1800,
        }
    if quick:  # a smoke run of the script itself
        cfg.update(runs=min(cfg["runs"], 5), tp_runs=min(cfg["tp_runs"], 3), compile_runs=5)
    return cfg


def run(args: argparse.Namespace) -> int:
    """``gpu_check.py run``: the sections ``args.sections`` (default all) of ``args.device`` into ``args.out``.

    Each section runs as ``gpu_check.py section NAME`` in a process group of its own, limited to its
    own time limit and to what is left of the budget; a section that fails or times out is recorded
    and the next one runs. Returns 0 (the results say what failed).
    """
    cfg = config(args.device, quick=args.quick)
    if args.budget_s is not None:
        cfg["budget_s"] = args.budget_s
    out_dir: Path = args.out
    out_dir.mkdir(parents=True, exist_ok=True)
    results_path = out_dir / "gpu_check.json"
    t_start = time.perf_counter()
    deadline = time.monotonic() + cfg["budget_s"]
    results: dict[str, Any] = {
        "issue": 12,
        "started_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "device": args.device,
        "config": cfg,
        "setup": _read_setup(args.setup_notes),
        "sections": {},
    }
    only = [s for s in (args.sections or ",".join(SECTIONS)).split(",") if s]
    for name in SECTIONS:
        if name not in only:
            continue
        left = deadline - time.monotonic()
        limit = min(cfg["limits"][name], left)
        entry: dict[str, Any] = {"limit_s": round(limit, 1)}
        if limit < 20:
            entry.update(status="skipped", reason=f"time budget spent ({left:.0f} s left of {cfg['budget_s']} s)")
            results["sections"][name] = entry
            write_results(results, out_dir)
            continue
        print(f"\n==== {name} (limit {limit:.0f} s)", flush=True)
        with tempfile.TemporaryDirectory() as tmp:
            part_path = Path(tmp) / f"{name}.json"
            cmd = [sys.executable, str(ENTRY), "section", name, "--cfg", json.dumps(cfg), "--part", str(part_path)]
            t0 = time.perf_counter()
            env = {**os.environ, "GPU_CHECK_SECTION_LIMIT_S": str(limit), "PYTHONUNBUFFERED": "1"}
            rc, _, _ = run_group(cmd, limit, cwd=REPO, env=env)
            if rc is None:
                entry.update(status="timeout", reason=f"cut off after {limit:.0f} s; what it saved is kept")
            else:
                entry["status"] = "ok" if rc == 0 else "failed"
                if rc != 0:
                    entry["reason"] = f"exit code {rc} (see gpu_check.log)"
            entry["seconds"] = round(time.perf_counter() - t0, 1)
            if part_path.is_file():
                with contextlib.suppress(ValueError):
                    entry.update(json.loads(part_path.read_text()))
        results["sections"][name] = entry
        results["total_s"] = round(time.perf_counter() - t_start, 1)
        write_results(results, out_dir)
    results["total_s"] = round(time.perf_counter() - t_start, 1)
    write_results(results, out_dir)
    print(f"\nwrote {results_path} and {out_dir / 'gpu_check.md'} in {results['total_s']} s", flush=True)
    return 0


def _read_setup(path: str | None) -> dict[str, Any]:
    """The last 60 lines of gpu_check.sh's set-up notes, kept in the results."""
    if not path or not Path(path).is_file():
        return {}
    text = Path(path).read_text(errors="replace")
    return {"notes": text.strip().splitlines()[-60:]}
