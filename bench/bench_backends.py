"""CPU backends side by side: torch (fast path) vs ONNX Runtime vs OpenVINO fp32 (and bf16), one run.

    python bench/bench_backends.py                                   # shipped weights, the README's table
    python bench/bench_backends.py --random --max-disparity 256 --activation mish   # the authors' setting
    python bench/bench_backends.py --backends torch,onnxruntime --sizes 256x512 --runs 3

The ONNX file is exported first (``python -m model.export onnx``, dynamic sizes) with the same
weights. Each backend then runs in a fresh process with the same thread count: one warm-up and
``--runs`` timed ``predict`` calls per size (median reported; peak RSS of that process), then the
motorcycle pair (skimage, 500×741, padded to 512×768) for accuracy: the EPE of its disparity against
the torch fast path's and against the ground truth. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# name → (backend, precision)
VARIANTS = {
    "torch": ("torch", "fp32"),
    "torch-bf16": ("torch", "bf16"),
    "onnxruntime": ("onnxruntime", "fp32"),
    "openvino": ("openvino", "fp32"),
    "openvino-bf16": ("openvino", "bf16"),
}


def _predictor(variant: str, args: argparse.Namespace):  # type: ignore[no-untyped-def]
    backend, precision = VARIANTS[variant]
    if backend == "torch":
        from model.predictor import Predictor, PredictorConfig

        return Predictor(
            PredictorConfig(
                max_disparity=args.max_disparity,
                activation=args.activation,
                precision=precision,  # type: ignore[arg-type]
                checkpoint=None if args.random else args.checkpoint,
                allow_random_weights=args.random,
                num_threads=args.threads,
            )
        )
    from model.backends import ExportedPredictor, RuntimeConfig

    return ExportedPredictor(RuntimeConfig(backend, args.onnx, args.threads, precision))  # type: ignore[arg-type]


def _child(variant: str, args: argparse.Namespace) -> dict:
    import numpy as np

    if VARIANTS[variant][0] == "torch":
        import torch

        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    p = _predictor(variant, args)
    result: dict = {"variant": variant, "load_s": time.perf_counter() - t0, "times": {}}
    rng = np.random.default_rng(0)
    for size in args.sizes.split(","):
        h, w = (int(v) for v in size.split("x"))
        base = rng.integers(0, 256, (h, w + 16, 3), dtype=np.uint8)
        left, right = np.ascontiguousarray(base[:, 16:]), np.ascontiguousarray(base[:, :w])
        p.predict(left, right)  # warm-up (and, for OpenVINO, the first compilation at this shape)
        runs = []
        for _ in range(args.runs):
            t = time.perf_counter()
            p.predict(left, right)
            runs.append(time.perf_counter() - t)
        result["times"][size] = runs
    from skimage.data import stereo_motorcycle

    left, right, _ = stereo_motorcycle()
    result["motorcycle"] = p.predict(left, right).disparity.tolist()
    result["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--backends",
        default="torch,onnxruntime,openvino,openvino-bf16",
        help=f"comma-separated, of {', '.join(VARIANTS)}",
    )
    ap.add_argument("--sizes", default="256x512,384x1248")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--checkpoint", default=str(REPO / "weights" / "cfnet_synthetic.fp16.pt"))
    ap.add_argument("--random", action="store_true", help="random weights instead of --checkpoint")
    ap.add_argument("--max-disparity", type=int, default=None)
    ap.add_argument("--activation", choices=("mish", "relu"), default=None)
    ap.add_argument("--onnx", default=None, help="use this export instead of making one")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        sys.stdout.write(json.dumps(_child(args.child, args)) + "\n")
        return 0

    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "OMP_WAIT_POLICY": "PASSIVE"}
    tmp = tempfile.mkdtemp(prefix="cfnet-bench-")
    if args.onnx is None:
        args.onnx = os.path.join(tmp, "cfnet.onnx")
        cmd = [sys.executable, "-m", "model.export", "onnx", "--out", args.onnx, "--threads", str(args.threads)]
        cmd += ["--allow-random-weights"] if args.random else ["--checkpoint", args.checkpoint]
        if args.max_disparity:
            cmd += ["--max-disparity", str(args.max_disparity)]
        if args.activation:
            cmd += ["--activation", args.activation]
        t = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=REPO, env=env, stdout=subprocess.DEVNULL)
        print(f"exported {args.onnx} in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    results = []
    passthrough = [
        "--sizes",
        args.sizes,
        "--runs",
        str(args.runs),
        "--threads",
        str(args.threads),
        "--onnx",
        args.onnx,
        "--checkpoint",
        args.checkpoint,
    ]
    passthrough += ["--random"] if args.random else []
    passthrough += ["--max-disparity", str(args.max_disparity)] if args.max_disparity else []
    passthrough += ["--activation", args.activation] if args.activation else []
    for variant in args.backends.split(","):
        out = subprocess.run(
            [sys.executable, __file__, "--child", variant, *passthrough],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
        )
        if out.returncode != 0:
            print(f"{variant}: failed\n{out.stderr[-2000:]}", file=sys.stderr)
            continue
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(f"{variant}: done", file=sys.stderr)

    import numpy as np
    from skimage.data import stereo_motorcycle

    from model.metrics import error_counts

    gt = stereo_motorcycle()[2]
    gt = np.where(np.isfinite(gt) & (gt > 0), gt, 0).astype(np.float32)
    ref = next((np.array(r["motorcycle"], np.float32) for r in results if r["variant"] == "torch"), None)
    sizes = args.sizes.split(",")
    cpu = platform.processor() or platform.machine()
    flags = Path("/proc/cpuinfo").read_text()
    names = [line.split(":", 1)[1].strip() for line in flags.splitlines() if line.startswith("model name")]
    cpu = names[0] if names else cpu
    cpu += " (" + ", ".join(f for f in ("amx_bf16", "avx512_bf16", "avx512f", "avx2") if f" {f}" in flags) + ")"
    print(
        f"\nCPU: {cpu}, {args.threads} threads; weights: {'random' if args.random else Path(args.checkpoint).name}; "
        f"median of {args.runs} after a warm-up\n"
    )
    print("| backend | " + " | ".join(sizes) + " | peak RSS | motorcycle: EPE vs torch | EPE vs GT |")
    print("|---|" + "---|" * len(sizes) + "---|---|---|")
    for r in results:
        disp = np.array(r["motorcycle"], np.float32)
        vs_torch = "" if ref is None else f"{np.abs(disp - ref).mean():.4f} px"
        vs_gt = error_counts(disp, gt).metrics()["epe"]
        times = " | ".join(f"{statistics.median(r['times'][s]):.2f} s" for s in sizes)
        print(f"| {r['variant']} | {times} | {r['peak_rss_gib']:.2f} GiB | {vs_torch} | {vs_gt:.3f} px |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
