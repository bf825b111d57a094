"""Render times of the synthetic stereo generator, both pixel modes (model/data/synthetic/).

    python bench/bench_synthetic.py                      # 128x256 and 256x512, point and area S = 2, 4, 8
    python bench/bench_synthetic.py --sizes 128x256 --scenes 20 --supersample 4

Scenes follow the training recipe (configs/photo_cpu.yaml: photo textures, curved surfaces,
per-view light, blur, JPEG; disparities below 90 px), seed 0, the same scenes in every mode. One
process, one thread (a DataLoader worker renders scenes one at a time); each mode gets one
warm-up scene (the photo bank loads once per process), then the mean and the slowest of
``--scenes`` scenes, wall clock, and the mean CPU time of this process (less sensitive to other
work on a busy machine, such as a training run beside it, which slows the wall clock down). The
CPU and the load average are printed with the table: the numbers compare only on one machine.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.data.synthetic import SyntheticConfig, generate_scene  # noqa: E402

# configs/photo_cpu.yaml's train distribution (the size comes from --sizes)
RECIPE = dict(
    max_disparity=90,
    min_objects=2,
    max_objects=10,
    photo_prob=0.8,
    curved_prob=0.35,
    view_light=0.15,
    blur_prob=0.4,
    blur_asym=0.3,
    jpeg_prob=0.3,
)


def cpu_name() -> str:
    """The CPU's model name from /proc/cpuinfo (platform.processor() elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def time_mode(cfg: SyntheticConfig, scenes: int) -> tuple[float, float, float]:
    """(mean wall, slowest wall, mean CPU) seconds per scene over ``scenes`` scenes, after a warm-up."""
    generate_scene(cfg, np.random.default_rng([0, 10**6]))
    wall, cpu = [], []
    for i in range(scenes):
        t0, c0 = time.perf_counter(), time.process_time()
        generate_scene(cfg, np.random.default_rng([0, i]))
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.mean(wall)), float(np.max(wall)), float(np.mean(cpu))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", nargs="+", default=["128x256", "256x512"], help="HxW")
    p.add_argument("--supersample", nargs="+", type=int, default=[2, 4, 8], help="area mode's S values")
    p.add_argument("--scenes", type=int, default=10)
    a = p.parse_args(argv)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"CPU: {cpu_name()} ({os.cpu_count()} logical cores, load average {load:.1f} at the start); "
        f"numpy {np.__version__}; 1 process, 1 thread; {a.scenes} scenes per row"
    )
    print(f"{'size':>9} {'render':<10} {'ms/scene':>9} {'slowest':>8} {'CPU ms':>8} {'x point':>8}")
    for size in a.sizes:
        h, w = (int(v) for v in size.lower().split("x"))
        modes = [("point", 1)] + [("area", s) for s in a.supersample]
        base = None
        for render, s in modes:
            cfg = SyntheticConfig(height=h, width=w, render=render, supersample=s, **RECIPE)  # type: ignore[arg-type]
            mean, worst, cpu = time_mode(cfg, a.scenes)
            base = base or cpu
            label = "point" if render == "point" else f"area S={s}"
            row = f"{size:>9} {label:<10} {1000 * mean:9.0f} {1000 * worst:8.0f} {1000 * cpu:8.0f} {cpu / base:8.2f}"
            print(row, flush=True)
    if hasattr(os, "getloadavg"):
        print(f"load average at the end: {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
