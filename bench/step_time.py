"""Seconds per training step of recipe variants, measured interleaved so that a shared machine's
load falls on all of them alike (issue 23: the feature-invariance term's cost, 256×512 crops).

    python bench/step_time.py --config configs/r4_control.yaml --steps 6 \\
        --variant control= --variant itsa=invariance_weight=0.1 \\
        --variant crop256x512=train.height=256,train.width=512

Each variant is ``NAME=key=value,key=value`` (empty: the recipe as it is). All variants are built
first (the recipe's weights, data and threads), then step 0 of each is run as a warm-up and steps
1..N in rounds (variant A, B, C, A, B, C, ...): the median of each variant's N step times
(forward, backward, Adam; the batch is drawn before the clock starts) is printed with the
machine's load average and CPU. Nothing is written but the run folders under a temporary directory.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from model.train import Trainer  # noqa: E402
from model.train.config import load_config  # noqa: E402


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="configs/r4_control.yaml")
    p.add_argument("--variant", action="append", required=True, help="NAME=key=value,key=value (repeatable)")
    p.add_argument("--steps", type=int, default=5)
    a = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="step_time_"))
    trainers: dict[str, tuple[Trainer, object]] = {}
    for spec in a.variant:
        name, _, rest = spec.partition("=")
        overrides = [kv for kv in rest.split(",") if kv]
        cfg = load_config(a.config, [*overrides, "num_workers=0", f"out_dir={tmp / name}", "val=null", "monitor=null"])
        tr = Trainer(cfg)
        trainers[name] = (tr, tr._loader())
    times: dict[str, list[float]] = {n: [] for n in trainers}
    for round_ in range(a.steps + 1):
        for name, (tr, batches) in trainers.items():
            batch = next(batches)  # type: ignore[call-overload]
            t0 = time.perf_counter()
            tr.train_step(batch)
            if round_ > 0:
                times[name].append(time.perf_counter() - t0)
    load = os.getloadavg()
    print(f"{_cpu()}, {os.cpu_count()} cores, load average {load[0]:.1f} / {load[1]:.1f}; {a.steps} steps each")
    base = None
    for name, ts in times.items():
        med = float(np.median(ts))
        base = base or med
        print(f"{name:>16}: {med:6.2f} s/step (min {min(ts):.2f}, max {max(ts):.2f}), {med / base:.2f}x the first")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
