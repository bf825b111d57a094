"""The ``forward``, ``accuracy`` and ``throughput`` sections: the network's forward through the CUDA
batch runner, per precision and mode (eager, graphs), batch 1 and batched, on a textured pair and on
the real motorcycle pair with the shipped weights."""

from __future__ import annotations

import contextlib
import time
import traceback
from collections.abc import Callable
from typing import Any

from gpucheck import REPO
from gpucheck.sections.common import (
    MAPS,
    Part,
    error_text,
    free_memory,
    hw,
    make_predictor,
    make_variant,
    peak_gib,
    reset_peak_memory,
    set_tf32,
    stats_ms,
    textured_pair,
)

__all__ = ["section_accuracy", "section_forward", "section_throughput"]


def _measure(runner: Any, pairs: list[tuple[Any, Any]], runs: int, make: Callable[..., Any]) -> tuple[dict, dict, list]:
    """Time ``runs`` batches one at a time: device forward (events) and host-to-host wall time."""
    walls, forwards, out = [], [], []
    for _ in range(runs):
        t0 = time.perf_counter()
        pending = runner.submit(pairs, make)
        out = pending.result()
        walls.append(time.perf_counter() - t0)
        forwards.append(pending.forward_s)
    return stats_ms(forwards), stats_ms(walls), out


def _agreement(got: list[Any], ref: list[Any]) -> dict[str, Any]:
    import numpy as np

    d = np.abs(got[0].disparity - ref[0].disparity)
    return {"mean_abs_px": float(d.mean()), "over_1px": float((d > 1).mean()), "max_abs_px": float(d.max())}


def section_forward(cfg: dict[str, Any], part: Part) -> None:
    import numpy as np

    from model.cuda_runner import BatchRunner
    from model.maps import StereoMaps

    cuda = cfg["device"].startswith("cuda")
    pairs = {s: [tuple(x[None] for x in textured_pair(*hw(s), seed=1))] for s in cfg["sizes"]}  # 1×H×W×3 each
    reference: dict[str, list[Any]] = {}  # fp32 eager outputs per size
    for name in cfg["variants"]:
        if not cuda and name in ("fp16", "fp32-tf32"):
            part.row({"variant": name, "status": "skipped", "reason": f"{name} exists on CUDA only"})
            continue
        try:
            predictor, autocast = make_variant(cfg, name)
        except Exception as exc:
            part.row({"variant": name, "status": "failed", "reason": error_text(exc)})
            continue
        for size in cfg["sizes"]:
            eager_out = None
            for mode in cfg["modes"]:
                row: dict[str, Any] = {"variant": name, "precision": predictor.precision, "size": size, "mode": mode,
                                       "batch": 1}  # fmt: skip
                if mode == "graph" and not cuda:
                    part.row({**row, "status": "skipped", "reason": "CUDA graphs exist on CUDA only"})
                    continue
                runner = None
                try:
                    runner = BatchRunner(predictor.model, predictor.device, autocast, graphs=mode == "graph")
                    t0 = time.perf_counter()
                    runner.submit(pairs[size], StereoMaps).result()  # warm-up (and the capture)
                    row["first_batch_s"] = time.perf_counter() - t0
                    row["capture_s"] = runner.stats.capture_s if mode == "graph" else None
                    row["capture_failures"] = {str(k): v for k, v in runner.stats.capture_failures.items()}
                    reset_peak_memory(cuda)
                    forward, wall, out = _measure(runner, pairs[size], cfg["runs"], StereoMaps)
                    row.update(forward=forward, predict_batch=wall, peak_gib=peak_gib(cuda), status="ok")
                    if mode == "eager":
                        eager_out = out
                        if name == "fp32":
                            reference[size] = out
                    elif eager_out is not None:
                        row["graph_bits_equal_eager"] = all(
                            np.array_equal(getattr(g, m), getattr(e, m))
                            for g, e in zip(out, eager_out, strict=True)
                            for m in MAPS
                        )
                    if size in reference and name != "fp32":
                        row["vs_fp32"] = _agreement(out, reference[size])
                except Exception as exc:
                    row.update(status="failed", reason=error_text(exc))
                    traceback.print_exc()
                finally:
                    if runner is not None:
                        with contextlib.suppress(Exception):
                            runner.release()
                    del runner
                    free_memory(cuda)
                part.row(row)
        if name == "fp32-tf32" and cuda:
            set_tf32(False)
        del predictor
        free_memory(cuda)


def section_accuracy(cfg: dict[str, Any], part: Part) -> None:
    """Each precision against fp32 with the shipped weights on the real motorcycle pair (Middlebury)."""
    import numpy as np

    from model.cuda_runner import BatchRunner
    from model.data.datasets import MotorcycleDataset
    from model.maps import StereoMaps
    from model.metrics import error_counts

    cuda = cfg["device"].startswith("cuda")
    checkpoint = REPO / "weights" / "cfnet_synthetic.fp16.pt"
    sample = MotorcycleDataset(scale=cfg["accuracy_scale"])[0]
    assert sample.disparity is not None
    valid = sample.disparity > 0
    part.data.update(pair=f"motorcycle {sample.left.shape[0]}x{sample.left.shape[1]}", weights=checkpoint.name)
    pair = [(sample.left[None], sample.right[None])]
    ref = None
    for name in cfg["variants"]:
        if not cuda and name in ("fp16", "fp32-tf32"):
            continue
        row: dict[str, Any] = {"variant": name}
        try:
            predictor, autocast = make_variant({**cfg, "checkpoint": checkpoint}, name)
            runner = BatchRunner(predictor.model, predictor.device, autocast)
            disparity = runner.submit(pair, StereoMaps).result()[0].disparity
            m = error_counts(disparity, sample.disparity, valid).metrics()
            row.update(status="ok", precision=predictor.precision, max_disparity=predictor.max_disparity,
                       epe=m["epe"], bad3=m["bad3"])  # fmt: skip
            if name == "fp32":
                ref = disparity
            elif ref is not None:
                d = np.abs(disparity - ref)
                row.update(mean_abs_vs_fp32=float(d.mean()), over_1px_vs_fp32=float((d > 1).mean()))
            runner.release()
            if name == "fp32-tf32":
                set_tf32(False)
            del predictor, runner
        except Exception as exc:
            row.update(status="failed", reason=error_text(exc))
            traceback.print_exc()
        free_memory(cuda)
        part.row(row)


def section_throughput(cfg: dict[str, Any], part: Part) -> None:
    from model.cuda_runner import BatchRunner
    from model.maps import StereoMaps

    cuda = cfg["device"].startswith("cuda")
    h, w = hw(cfg["tp_size"])
    pool = [tuple(x[None] for x in textured_pair(h, w, seed=i)) for i in range(max(cfg["tp_batches"]))]
    for precision in cfg["tp_precisions"]:
        predictor = make_predictor(cfg, precision)
        for mode in cfg["modes"]:
            if mode == "graph" and not cuda:
                part.row({"precision": precision, "mode": mode, "status": "skipped", "reason": "CUDA only"})
                continue
            for b in cfg["tp_batches"]:
                row: dict[str, Any] = {"precision": precision, "mode": mode, "size": cfg["tp_size"], "batch": b}
                runner = None
                try:
                    autocast = predictor._autocast_dtype()
                    runner = BatchRunner(predictor.model, predictor.device, autocast, graphs=mode == "graph")
                    pairs = pool[:b]
                    runner.submit(pairs, StereoMaps).result()  # warm-up / capture
                    reset_peak_memory(cuda)
                    forward, wall, _ = _measure(runner, pairs, cfg["tp_runs"], StereoMaps)
                    # two in flight: submit batch k+1 before taking batch k's results (the worker's overlap)
                    n = cfg["tp_runs"]
                    t0 = time.perf_counter()
                    pending = [runner.submit(pairs, StereoMaps)]
                    for _ in range(n - 1):
                        pending.append(runner.submit(pairs, StereoMaps))
                        pending.pop(0).result()
                    pending.pop(0).result()
                    overlapped = time.perf_counter() - t0
                    row.update(
                        status="ok", forward=forward, predict_batch=wall, peak_gib=peak_gib(cuda),
                        pairs_per_s_one_at_a_time=b / (wall["median_ms"] / 1000),
                        pairs_per_s_two_in_flight=b * n / overlapped,
                        pairs_per_s_device=b / (forward["median_ms"] / 1000),
                    )  # fmt: skip
                except Exception as exc:
                    row.update(status="failed", reason=error_text(exc))
                    traceback.print_exc()
                finally:
                    if runner is not None:
                        with contextlib.suppress(Exception):
                            runner.release()
                    del runner
                    free_memory(cuda)
                part.row(row)
        del predictor
        free_memory(cuda)
