"""Time the predictor's forward pass; print a Markdown table (median, runs, peak memory).

    python bench/bench_model.py                      # CPU, 2 threads, the three sizes of the README
    python bench/bench_model.py --device cuda        # on a GPU (adds peak CUDA memory)
    python bench/bench_model.py --sizes 128x256 --runs 5 --threads 2
    python bench/bench_model.py --precision bf16 --weights fixture     # the bf16 fast path, fixture weights

Each size runs in a fresh process (so peak RSS belongs to that size): one warm-up pass, then
``--runs`` timed passes of ``Predictor.predict`` on a random uint8 texture and itself shifted by
6 px, with random weights (maxdisp 256 unless --max-disparity), the public fixture's weights, or a
checkpoint. Peak RSS is ru_maxrss of that process (Python and model included).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time


def left_batch(args: argparse.Namespace, h: int, w: int) -> tuple:
    """The timed pair: a random texture and itself shifted by 6 px (a real match, so trained
    weights see a peaked cost distribution, as on real images), ``args.batch`` times."""
    import numpy as np

    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (args.batch, h, w + 6, 3), dtype=np.uint8)
    return np.ascontiguousarray(left[:, :, 6:]), np.ascontiguousarray(left[:, :, :-6])


def _one(size: str, args: argparse.Namespace) -> dict:
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import torch

    from model.predictor import Predictor, PredictorConfig

    torch.set_num_threads(args.threads)
    h, w = (int(v) for v in size.split("x"))
    model = None
    if args.weights == "fixture":
        # the public fixture's weights (deterministic, near-random): what check_fixture.py compares
        from pathlib import Path

        from model.cfnet import CFNet
        from model.config import CFNetConfig

        shared = Path(os.environ.get("CFNET_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "cfnet"
        sys.path.insert(0, str(shared))
        from check_fixture import fill_model

        model = CFNet(CFNetConfig(args.max_disparity, args.activation))
        fill_model(model)
    checkpoint = args.weights if args.weights not in ("random", "fixture") else None
    p = Predictor(
        PredictorConfig(
            max_disparity=None if checkpoint else args.max_disparity,
            device=args.device,
            precision=args.precision,
            allow_random_weights=checkpoint is None,
            checkpoint=checkpoint,
            activation=None if checkpoint else args.activation,
            num_threads=args.threads,
            optimize=not args.reference,
        ),
        model=model,
    )
    compile_s = None
    if args.compile:
        # torch.compile (inductor, CPU) of the network's inference forward; the first call compiles
        forward = torch.compile(p.model.infer, dynamic=False)
        p.model.infer = forward  # type: ignore[method-assign]
        t0 = time.perf_counter()
        p.predict(left_batch(args, h, w)[0], left_batch(args, h, w)[1])
        compile_s = time.perf_counter() - t0
    left, right = left_batch(args, h, w)
    cuda = args.device.startswith("cuda")

    def run() -> float:
        if cuda:
            torch.cuda.synchronize()
        t = time.perf_counter()
        p.predict(left, right)
        if cuda:
            torch.cuda.synchronize()
        return time.perf_counter() - t

    run()
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    times = [run() for _ in range(args.runs)]
    out = {
        "precision": getattr(p, "precision", args.precision),
        "compile_s": compile_s,
        "size": size,
        "median_s": statistics.median(times),
        "runs": times,
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
    }
    if cuda:
        out["peak_cuda_gib"] = torch.cuda.max_memory_allocated() / 2**30
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="128x256,256x512,384x1248")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "fp16", "auto"])
    ap.add_argument("--activation", default="mish", choices=["mish", "relu"])
    ap.add_argument("--max-disparity", type=int, default=256)
    ap.add_argument(
        "--reference",
        action="store_true",
        help="run the reference op sequence (optimize=False: what the authors' code computes) instead of the fast path",
    )
    ap.add_argument(
        "--weights",
        default="random",
        help="random (default), fixture (the public fixture's weights), or a checkpoint path (its max disparity "
        "and activation are used)",
    )
    ap.add_argument("--compile", action="store_true", help="torch.compile the network's inference forward first")
    ap.add_argument("--json", action="store_true", help="print the rows as one JSON line instead of a table")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(_one(args.child, args)))
        return
    rows = []
    for size in args.sizes.split(","):
        cmd = (
            [
                sys.executable,
                __file__,
                "--child",
                size,
                "--runs",
                str(args.runs),
                "--threads",
                str(args.threads),
                "--batch",
                str(args.batch),
                "--device",
                args.device,
                "--precision",
                args.precision,
                "--activation",
                args.activation,
                "--max-disparity",
                str(args.max_disparity),
                "--weights",
                args.weights,
            ]
            + (["--reference"] if args.reference else [])
            + (["--compile"] if args.compile else [])
        )
        env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
        res = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env)
        rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
    if args.json:
        print(json.dumps(rows))
        return
    path = "reference op order" if args.reference else "optimised"
    print(f"{path}, {args.device}, {args.threads} threads, max disparity {args.max_disparity}, {args.activation}")
    extra = " | peak CUDA mem" if args.device.startswith("cuda") else ""
    print(f"| input | batch | median forward | runs (s) | peak RSS{extra} |")
    print("|---|---|---|---|---|" + ("---|" if extra else ""))
    for r in rows:
        runs = " / ".join(f"{t:.2f}" for t in r["runs"])
        cuda = f" | {r['peak_cuda_gib']:.2f} GiB" if "peak_cuda_gib" in r else ""
        print(f"| {r['size']} | {args.batch} | {r['median_s']:.3f} s | {runs} | {r['peak_rss_gib']:.2f} GiB{cuda} |")


if __name__ == "__main__":
    main()
