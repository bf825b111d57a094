"""bf16 on the CPU against fp32 and against the reference op order, in one run.

README: "Speed on the CPU, and bf16 on CPUs with AMX".

    python bench/bench_cpu_precision.py                       # speed table + accuracy table
    python bench/bench_cpu_precision.py --sizes 128x256 --runs 1 --skip-accuracy   # quick look

Speed: for each size, four variants run back to back (each in a fresh process, through
bench/bench_model.py): the reference op order in fp32, the same under ``torch.autocast("cpu",
bfloat16)``, the fast path in fp32, and the fast path in bf16 (model/fast.py), with the weights
given (default: the public fixture's, max disparity 256, Mish, as the issue's goal is stated), 2
threads. ``--compile`` adds the bf16 fast path under torch.compile (inductor) and its compile time.

Accuracy: the shipped weights (or ``--checkpoint``) on the Middlebury motorcycle pair and the
fixture weights on the fixture's first input, fp32 fast path against bf16 fast path and against
autocast over the reference network: EPE and bad-3 against the ground truth (motorcycle), and the
mean |Δ| from fp32 with the share of pixels moved by more than 1 px.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("CFNET_SHARED", REPO.parent / "shared")) / "cfnet"

VARIANTS = {
    "reference fp32": ["--reference", "--precision", "fp32"],
    "reference + autocast bf16": ["--reference", "--precision", "bf16"],
    "fast fp32": ["--precision", "fp32"],
    "fast bf16": ["--precision", "bf16"],
}


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def speed(args: argparse.Namespace) -> dict[str, dict[str, float]]:
    variants = dict(VARIANTS)
    if args.compile:
        variants["fast bf16 + torch.compile"] = ["--precision", "bf16", "--compile"]
    table: dict[str, dict[str, float]] = {}
    for size in args.sizes.split(","):
        table[size] = {}
        for name, flags in variants.items():
            cmd = [
                sys.executable,
                str(REPO / "bench" / "bench_model.py"),
                "--sizes",
                size,
                "--runs",
                str(args.runs),
                "--threads",
                str(args.threads),
                "--weights",
                args.weights,
                "--max-disparity",
                str(args.max_disparity),
                "--activation",
                args.activation,
                "--json",
                *flags,
            ]
            out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=REPO)
            row = json.loads(out.stdout.strip().splitlines()[-1])[0]
            table[size][name] = row["median_s"]
            if row.get("compile_s") is not None:
                table[size][name + " (compile s)"] = row["compile_s"]
            print(f"{size} {name}: {row['median_s']:.3f} s ({row['precision']})", file=sys.stderr, flush=True)
    return table


def accuracy(args: argparse.Namespace) -> list[dict[str, object]]:
    import numpy as np
    import torch

    from model.cfnet import CFNet
    from model.checkpoint import load_checkpoint, load_into
    from model.config import CFNetConfig
    from model.data.datasets import MotorcycleDataset
    from model.fast import optimize_for_inference
    from model.metrics import error_counts
    from model.preprocess import crop_top_right, pad_top_right, to_normalized_tensor

    torch.set_num_threads(args.threads)
    rows: list[dict[str, object]] = []

    def variants(net: CFNet, lp: torch.Tensor, rp: torch.Tensor) -> dict[str, np.ndarray]:
        with torch.inference_mode():
            out = {"fast fp32": optimize_for_inference(net).infer(lp, rp).disparity}
            out["fast bf16"] = optimize_for_inference(net, torch.bfloat16).infer(lp, rp).disparity
            with torch.autocast("cpu", dtype=torch.bfloat16):
                out["reference + autocast bf16"] = net.infer(lp, rp).disparity.float()
        return {k: v.numpy() for k, v in out.items()}

    ck = load_checkpoint(args.checkpoint)
    meta = ck.extra.get("cfnet", {})
    net = CFNet(CFNetConfig(int(meta.get("trained_max_disparity", 256)), meta.get("activation", "mish"))).eval()
    load_into(net, ck.state_dict)
    s = MotorcycleDataset()[0]
    lp, pad = pad_top_right(to_normalized_tensor(s.left[None]))
    rp, _ = pad_top_right(to_normalized_tensor(s.right[None]))
    maps = {k: crop_top_right(torch.from_numpy(v), pad)[0].numpy() for k, v in variants(net, lp, rp).items()}
    assert s.disparity is not None
    valid = s.disparity > 0
    for name, d in maps.items():
        m = error_counts(d, s.disparity, valid).metrics()
        delta = np.abs(d - maps["fast fp32"])
        rows.append(
            {
                "data": f"motorcycle, weights {ck.weights_id}",
                "variant": name,
                "epe": m["epe"],
                "bad3": m["bad3"],
                "mean_abs_delta": float(delta.mean()),
                "frac_over_1px": float((delta > 1).mean()),
            }
        )

    sys.path.insert(0, str(SHARED))
    from check_fixture import fill_model

    fx = np.load(SHARED / "public_fixture.npz")
    key = sorted(k for k in fx.files if k.endswith("__left"))[0]
    fnet = CFNet()
    fill_model(fnet)
    fnet.eval()
    fmaps = variants(fnet, torch.from_numpy(fx[key]), torch.from_numpy(fx[key.replace("__left", "__right")]))
    for name, d in fmaps.items():
        delta = np.abs(d - fmaps["fast fp32"])
        rows.append(
            {
                "data": f"fixture {key.split('__')[0]}, fixture weights",
                "variant": name,
                "epe": None,
                "bad3": None,
                "mean_abs_delta": float(delta.mean()),
                "frac_over_1px": float((delta > 1).mean()),
            }
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="128x256,256x512,384x1248")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--weights", default="fixture", help="random, fixture or a checkpoint (speed runs)")
    ap.add_argument("--max-disparity", type=int, default=256)
    ap.add_argument("--activation", default="mish", choices=["mish", "relu"])
    ap.add_argument("--checkpoint", default=str(REPO / "weights" / "cfnet_synthetic.fp16.pt"), help="accuracy runs")
    ap.add_argument("--compile", action="store_true", help="also time the bf16 fast path under torch.compile")
    ap.add_argument("--skip-accuracy", action="store_true")
    ap.add_argument("--skip-speed", action="store_true")
    args = ap.parse_args()
    t0 = time.time()
    print(
        f"CPU: {cpu_name()}, {args.threads} threads; weights {args.weights}, max disparity {args.max_disparity}, "
        f"{args.activation}; {time.strftime('%Y-%m-%d')}"
    )
    if not args.skip_speed:
        table = speed(args)
        names = list(next(iter(table.values())))
        timed = [n for n in names if not n.endswith("(compile s)")]
        print("\n| input | " + " | ".join(timed) + " | bf16 fast / reference |")
        print("|---|" + "---|" * (len(timed) + 1))
        for size, row in table.items():
            cells = [f"{row[n]:.2f} s" for n in timed]
            print(f"| {size} | " + " | ".join(cells) + f" | {row['fast bf16'] / row['reference fp32']:.2f} |")
        for size, row in table.items():
            for n in names:
                if n.endswith("(compile s)"):
                    print(f"{size}: {n} = {row[n]:.1f}")
    if not args.skip_accuracy:
        print("\n| data | variant | EPE px | bad 3 % | mean abs Δ from fast fp32 px | pixels > 1 px off |")
        print("|---|---|---|---|---|---|")
        for r in accuracy(args):
            epe = "" if r["epe"] is None else f"{r['epe']:.3f}"
            bad = "" if r["bad3"] is None else f"{r['bad3']:.2f}"
            print(
                f"| {r['data']} | {r['variant']} | {epe} | {bad} | {r['mean_abs_delta']:.3f} | "
                f"{100 * float(r['frac_over_1px']):.2f} % |"
            )  # type: ignore[arg-type]
    print(f"\n({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()
