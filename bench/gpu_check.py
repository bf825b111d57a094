"""The GPU check: every GPU measurement of docs/gpu.md in one run, into one results file.

    bash bench/gpu_check.sh --device cuda            # sets up the environment, then runs this
    python bench/gpu_check.py run --device cuda --out DIR [--budget-s 420]
    python bench/gpu_check.py run --device cpu --out DIR     # the dry run: tiny sizes, few runs
    python bench/gpu_check.py render DIR/gpu_check.json      # the Markdown report again

``run`` executes the sections below one after another, each in a child process of its own (a
CUDA error that poisons a process costs one section, not the run) with a time limit, and
rewrites ``DIR/gpu_check.json`` and ``DIR/gpu_check.md`` after every section: a run that is cut
off keeps what it measured. Each section also saves its rows as it goes. The child processes'
output goes to ``DIR/gpu_check.log`` (through the shell script) or to this process's stdout.

This file is the command line; the code is in ``bench/gpucheck/``: ``runner.py`` (settings per
device, orchestration, budget), ``sections/`` (one function per section) and ``report.py`` (the JSON
and Markdown files).

Sections (defaults for ``--device cuda``; ``--device cpu`` dry-runs the same code on tiny sizes):

* ``env``: torch, CUDA, cuDNN, the GPU, its driver, NVML, the CPU;
* ``tests``: ``pytest -m gpu`` over the test files that hold GPU tests;
* ``forward``: 256×512 and 384×1248, batch 1, max disparity 256, random weights, in fp32 (IEEE),
  fp32 with TF32, bf16 (the fast path's mixed precision), bf16 by autocast over the fp32 fast path,
  fp16 (autocast), each eager and as a CUDA graph: the device time of the forward (median, p99,
  from CUDA events on the runner's compute stream), ``predict_batch``'s host-to-host time (uint8
  in, cropped float32 maps out), peak memory, capture time, whether the graph gives the eager bits,
  and each precision's distance from fp32 (mean |Δ| of the final disparity, share over 1 px);
* ``throughput``: 384×1248 at batch 1, 2, 4, 8 in bf16 and fp32, eager and graphs: pairs/s one
  batch at a time, with two batches in flight (the worker's overlap), from device time alone, and
  peak memory;
* ``service``: bench/bench_service.py on the GPU (bf16, CUDA graphs, two batches per worker) at
  384×1248: latency at concurrency 1 beside the predictor, throughput at 16 beside batched, and
  the IPC cost per pair at 384×1248;
* ``compile``: ``torch.compile`` (inductor, default and reduce-overhead modes, each in its own
  process) on the bf16 fast path at 384×1248: compile time, median and p99 beside eager in the
  same process; kept only where it wins;
* ``tensorrt``: the TensorRT section's hook: when ``bench/gpu_trt.sh`` exists, it runs with
  ``GPU_TRT_JSON`` naming a file for its JSON results, which land under ``tensorrt``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from gpucheck.report import render  # noqa: E402
from gpucheck.runner import run  # noqa: E402
from gpucheck.sections import SECTION_FUNCS, SECTIONS, Part, compile_one  # noqa: E402


@contextlib.contextmanager
def _section_part(path: Path) -> Iterator[Part]:
    part = Part(path)
    part.save()
    yield part


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="every section, one results file")
    r.add_argument("--device", default="cuda")
    r.add_argument("--out", type=Path, default=Path(os.environ.get("OUT", "/tmp/gpu_check")))
    r.add_argument("--budget-s", type=float, help="time for all sections (default: 420 on CUDA, 1800 on a CPU)")
    r.add_argument("--sections", help=f"comma-separated subset of {','.join(SECTIONS)}")
    r.add_argument("--quick", action="store_true", help="fewer timed runs (a smoke test of the script)")
    r.add_argument("--setup-notes", help="a file of set-up notes (gpu_check.sh's) to keep in the results")
    sec = sub.add_parser("section", help=argparse.SUPPRESS)
    sec.add_argument("name", choices=SECTIONS)
    sec.add_argument("--cfg", required=True)
    sec.add_argument("--part", type=Path, required=True)
    one = sub.add_parser("compile-one", help=argparse.SUPPRESS)
    one.add_argument("--mode", required=True)
    one.add_argument("--cfg", required=True)
    one.add_argument("--part", type=Path, required=True)
    ren = sub.add_parser("render", help="print the Markdown report of a gpu_check.json")
    ren.add_argument("results", type=Path)
    args = ap.parse_args()
    if args.command == "run":
        return run(args)
    if args.command == "render":
        print(render(json.loads(args.results.read_text())))
        return 0
    cfg = json.loads(args.cfg)
    os.environ.setdefault("OMP_NUM_THREADS", str(cfg["threads"]))
    import torch

    torch.set_num_threads(cfg["threads"])
    if args.command == "compile-one":
        compile_one(cfg, args.mode, args.part)
        return 0
    with _section_part(args.part) as part:
        SECTION_FUNCS[args.name](cfg, part)
    return 0


if __name__ == "__main__":
    sys.exit(main())
