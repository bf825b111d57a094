"""The GPU check of issue 12: every GPU measurement in one run, into one results file.

    bash bench/gpu_check.sh --device cuda            # sets up the environment, then runs this
    python bench/gpu_check.py run --device cuda --out DIR [--budget-s 420]
    python bench/gpu_check.py run --device cpu --out DIR     # the dry run: tiny sizes, few runs
    python bench/gpu_check.py render DIR/gpu_check.json      # the Markdown report again

``run`` executes the sections below one after another, each in a child process of its own (a
CUDA error that poisons a process costs one section, not the run) with a time limit, and
rewrites ``DIR/gpu_check.json`` and ``DIR/gpu_check.md`` after every section: a run that is cut
off keeps what it measured. Each section also saves its rows as it goes. The child processes'
output goes to ``DIR/gpu_check.log`` (through the shell script) or to this process's stdout.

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
* ``tensorrt``: the hook of issue 14: when ``bench/gpu_trt.sh`` exists, it runs with
  ``GPU_TRT_JSON`` naming a file for its JSON results, which land under ``tensorrt``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

SECTIONS = ("env", "tests", "forward", "accuracy", "throughput", "service", "compile", "tensorrt")
#: Files holding ``gpu``-marked tests (pytest -m gpu runs only those tests).
GPU_TEST_FILES = (
    "tests/model/test_predictor.py",
    "tests/model/test_cuda_runner.py",
    "tests/model/test_export.py",
    "tests/service/test_gpu_metrics.py",
    "tests/service/workers/test_gpu_worker.py",
)
MAPS = ("disparity", "uncertainty", "disparity_s3", "uncertainty_s3", "disparity_s4", "uncertainty_s4")


# ----------------------------------------------------------------------------- configuration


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
            "service": ["--height", "384", "--width", "1248", "--max-disparity", "256", "--precision", "bf16",
                        "--cuda-graphs", "--batches-per-worker", "2", "--batch", "4", "--requests", "30",
                        "--forward-runs", "20", "--max-wait-ms", "5"],
            "accuracy_scale": 1.0,
            "limits": {"env": 60, "tests": 150, "forward": 150, "accuracy": 60, "throughput": 120, "service": 180,
                       "compile": 150, "tensorrt": 150},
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
            "service": ["--height", "64", "--width", "128", "--max-disparity", "64", "--precision", "fp32",
                        "--batch", "2", "--requests", "3", "--forward-runs", "2", "--ipc-height", "96",
                        "--ipc-width", "192", "--no-grpc"],
            "accuracy_scale": 0.5,
            "limits": {"env": 60, "tests": 300, "forward": 300, "accuracy": 200, "throughput": 300, "service": 400,
                       "compile": 420, "tensorrt": 150},
            "budget_s": 1800,
        }
    if quick:  # a smoke run of the script itself
        cfg.update(runs=min(cfg["runs"], 5), tp_runs=min(cfg["tp_runs"], 3), compile_runs=5)
    return cfg


def _hw(size: str) -> tuple[int, int]:
    h, w = size.split("x")
    return int(h), int(w)


# ----------------------------------------------------------------------------- helpers for sections


def textured_pair(h: int, w: int, seed: int) -> tuple[Any, Any]:
    """A textured left image and a right image shifted by a few pixels (uint8 H×W×3)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, size=(h // 4 + 1, w // 4 + 1, 3), dtype=np.uint8)
    left = np.kron(coarse, np.ones((4, 4, 1), dtype=np.uint8))[:h, :w]
    left = np.clip(left.astype(np.int16) + rng.integers(-20, 21, size=left.shape), 0, 255).astype(np.uint8)
    shift = 3 + seed % 5
    right = np.concatenate([left[:, shift:], left[:, -shift:]], axis=1)
    return np.ascontiguousarray(left), np.ascontiguousarray(right)


def _stats_ms(values: list[float]) -> dict[str, float]:
    import numpy as np

    a = np.asarray(values, dtype=np.float64) * 1000.0
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "min_ms": float(a.min()),
            "n": len(values)}  # fmt: skip


class Part:
    """A section's results, saved to its part file after every change (a cut-off run keeps them)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data: dict[str, Any] = {"rows": []}

    def save(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=1, default=str))
        os.replace(tmp, self.path)

    def row(self, row: dict[str, Any]) -> None:
        self.data["rows"].append(row)
        self.save()
        print(json.dumps(row, default=str), flush=True)


def run_group(cmd: list[str], timeout: float | None = None, **kw: Any) -> tuple[int | None, str, str]:
    """Run ``cmd`` in a process group of its own and wait; past ``timeout`` kill the whole group.

    A section's children (pytest, the service and its worker, inductor's compile workers) die with
    it, so nothing of a cut-off section holds the GPU while the next one runs. Returns (exit code,
    or None when it was killed; stdout; stderr), the outputs "" unless piped in ``kw``.
    """
    proc = subprocess.Popen(cmd, start_new_session=True, **kw)
    code: int | None
    try:
        out, err = proc.communicate(timeout=timeout)
        code = proc.returncode
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        code = None
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)  # stragglers of a finished one
    return code, out or "", err or ""


def _error(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}".splitlines()[0][:400]


def _predictor(cfg: dict[str, Any], precision: str, **kw: Any) -> Any:
    """A predictor of the section's settings; ``checkpoint`` in ``cfg`` loads those weights instead."""
    from model.predictor import Predictor, PredictorConfig

    fields: dict[str, Any] = {
        "max_disparity": cfg["max_disparity"], "activation": cfg["activation"], "device": cfg["device"],
        "precision": precision, "allow_random_weights": True, "seed": 0, "num_threads": cfg["threads"],
    }  # fmt: skip
    if cfg.get("checkpoint"):  # its metadata gives max disparity and activation
        fields.update(checkpoint=str(cfg["checkpoint"]), max_disparity=None, activation=None)
    fields.update(kw)
    return Predictor(PredictorConfig(**fields))


def _set_tf32(on: bool) -> None:
    """TF32 for fp32 convolutions and matmuls (the flags model.predictor turns off)."""
    import torch

    torch.backends.cudnn.allow_tf32 = on
    torch.backends.cuda.matmul.allow_tf32 = on


def _variant(cfg: dict[str, Any], name: str) -> tuple[Any, Any]:
    """(predictor, autocast dtype of its runner) for a forward variant."""
    import torch

    if name == "fp32-tf32":
        p = _predictor(cfg, "fp32")
        if cfg["device"].startswith("cuda"):
            _set_tf32(True)  # after the predictor turned it off
        return p, None
    if name == "bf16-autocast":  # the issue's CPU baseline of a "whole network" autocast, on the fp32 fast path
        return _predictor(cfg, "fp32"), torch.bfloat16
    p = _predictor(cfg, name)
    return p, p._autocast_dtype()


def _memory_reset(cuda: bool) -> None:
    if cuda:
        import torch

        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()


def _peak_gib(cuda: bool) -> float | None:
    if not cuda:
        return None
    import torch

    return float(torch.cuda.max_memory_allocated()) / 2**30


def _free(cuda: bool) -> None:
    import gc

    gc.collect()
    if cuda:
        import torch

        torch.cuda.synchronize()
        torch.cuda.empty_cache()


# ----------------------------------------------------------------------------- sections


def section_env(cfg: dict[str, Any], part: Part) -> None:
    import torch

    info: dict[str, Any] = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch": torch.__version__,
        "cuda_runtime": torch.version.cuda,
        "cudnn": torch.backends.cudnn.version() if torch.backends.cudnn.is_available() else None,
        "cuda_available": torch.cuda.is_available(),
        "cpu": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "threads": cfg["threads"],
    }
    if torch.cuda.is_available():
        props = torch.cuda.get_device_properties(0)
        info.update(
            gpu=props.name,
            gpu_memory_gib=props.total_memory / 2**30,
            capability=list(torch.cuda.get_device_capability(0)),
            multiprocessors=props.multi_processor_count,
            bf16_supported=bool(torch.cuda.is_bf16_supported()),
        )
    with contextlib.suppress(Exception):
        out = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total,clocks.max.sm",
                              "--format=csv,noheader"], capture_output=True, text=True, timeout=30)  # fmt: skip
        info["nvidia_smi"] = out.stdout.strip() or out.stderr.strip()[:200]
    try:
        import pynvml

        pynvml.nvmlInit()
        info["nvml"] = f"ok, {pynvml.nvmlDeviceGetCount()} device(s), driver {pynvml.nvmlSystemGetDriverVersion()}"
    except Exception as exc:
        info["nvml"] = _error(exc)
    for module in ("numpy", "fastapi", "uvicorn", "grpc", "google.protobuf", "pydantic", "pydantic_settings", "pytest"):
        try:
            mod = __import__(module, fromlist=["__version__"])
            where = str(Path(getattr(mod, "__file__", "") or "?").parent)
            info.setdefault("packages", {})[module] = f"{getattr(mod, '__version__', '?')} ({where})"
        except Exception as exc:
            info.setdefault("packages", {})[module] = f"missing ({type(exc).__name__})"
    part.data["info"] = info
    part.save()
    print(json.dumps(info, indent=1), flush=True)


def _cpu_model() -> str:
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def section_tests(cfg: dict[str, Any], part: Part) -> None:
    import xml.etree.ElementTree as ET

    wanted = os.environ.get("GPU_CHECK_TEST_FILES", " ".join(GPU_TEST_FILES)).split()
    files = [f for f in wanted if (REPO / f).is_file()]
    with tempfile.TemporaryDirectory() as tmp:
        junit = Path(tmp) / "junit.xml"
        cmd = [sys.executable, "-m", "pytest", "-q", "-m", "gpu", "-rA", "-p", "no:cacheprovider",
               "--continue-on-collection-errors", f"--junitxml={junit}", *files]  # fmt: skip
        env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
        if cfg["device"].startswith("cuda"):
            env.setdefault("CFNET_TEST_DEVICE", cfg["device"])
        t0 = time.perf_counter()
        done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
        part.data.update(command=" ".join(cmd[1:]), returncode=done.returncode, pytest_s=time.perf_counter() - t0)
        print(done.stdout[-20000:], done.stderr[-5000:], sep="\n", flush=True)
        cases: list[dict[str, str]] = []
        if junit.is_file():
            for case in ET.parse(junit).getroot().iter("testcase"):
                name = f"{case.get('classname', '')}::{case.get('name', '')}"
                outcome, detail = "passed", ""
                for child in case:
                    if child.tag in ("failure", "error", "skipped"):
                        outcome = {"failure": "failed", "error": "error", "skipped": "skipped"}[child.tag]
                        detail = (child.get("message") or child.text or "")[:500]
                cases.append({"test": name, "outcome": outcome, "detail": detail})
        counts: dict[str, int] = {}
        for c in cases:
            counts[c["outcome"]] = counts.get(c["outcome"], 0) + 1
        part.data.update(counts=counts, cases=cases, summary=(done.stdout.strip().splitlines() or [""])[-1])
        part.save()


def _measure(runner: Any, pairs: list[tuple[Any, Any]], runs: int, make: Callable[..., Any]) -> tuple[dict, dict, list]:
    """Time ``runs`` batches one at a time: device forward (events) and host-to-host wall time."""
    walls, forwards, out = [], [], []
    for _ in range(runs):
        t0 = time.perf_counter()
        pending = runner.submit(pairs, make)
        out = pending.result()
        walls.append(time.perf_counter() - t0)
        forwards.append(pending.forward_s)
    return _stats_ms(forwards), _stats_ms(walls), out


def _agreement(got: list[Any], ref: list[Any]) -> dict[str, Any]:
    import numpy as np

    d = np.abs(got[0].disparity - ref[0].disparity)
    return {"mean_abs_px": float(d.mean()), "over_1px": float((d > 1).mean()), "max_abs_px": float(d.max())}


def section_forward(cfg: dict[str, Any], part: Part) -> None:
    import numpy as np

    from model.cuda_runner import BatchRunner
    from model.predictor import Prediction

    cuda = cfg["device"].startswith("cuda")
    pairs = {s: [tuple(x[None] for x in textured_pair(*_hw(s), seed=1))] for s in cfg["sizes"]}  # 1×H×W×3 each
    reference: dict[str, list[Any]] = {}  # fp32 eager outputs per size
    for name in cfg["variants"]:
        if not cuda and name in ("fp16", "fp32-tf32"):
            part.row({"variant": name, "status": "skipped", "reason": f"{name} exists on CUDA only"})
            continue
        try:
            predictor, autocast = _variant(cfg, name)
        except Exception as exc:
            part.row({"variant": name, "status": "failed", "reason": _error(exc)})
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
                    runner.submit(pairs[size], Prediction).result()  # warm-up (and the capture)
                    row["first_batch_s"] = time.perf_counter() - t0
                    row["capture_s"] = runner.stats.capture_s if mode == "graph" else None
                    row["capture_failures"] = {str(k): v for k, v in runner.stats.capture_failures.items()}
                    _memory_reset(cuda)
                    forward, wall, out = _measure(runner, pairs[size], cfg["runs"], Prediction)
                    row.update(forward=forward, predict_batch=wall, peak_gib=_peak_gib(cuda), status="ok")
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
                    row.update(status="failed", reason=_error(exc))
                    traceback.print_exc()
                finally:
                    if runner is not None:
                        with contextlib.suppress(Exception):
                            runner.release()
                    del runner
                    _free(cuda)
                part.row(row)
        if name == "fp32-tf32" and cuda:
            _set_tf32(False)
        del predictor
        _free(cuda)


def section_accuracy(cfg: dict[str, Any], part: Part) -> None:
    """Each precision against fp32 with the shipped weights on the real motorcycle pair (Middlebury)."""
    import numpy as np

    from model.cuda_runner import BatchRunner
    from model.data.datasets import MotorcycleDataset
    from model.metrics import error_counts
    from model.predictor import Prediction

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
            predictor, autocast = _variant({**cfg, "checkpoint": checkpoint}, name)
            runner = BatchRunner(predictor.model, predictor.device, autocast)
            disparity = runner.submit(pair, Prediction).result()[0].disparity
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
                _set_tf32(False)
            del predictor, runner
        except Exception as exc:
            row.update(status="failed", reason=_error(exc))
            traceback.print_exc()
        _free(cuda)
        part.row(row)


def section_throughput(cfg: dict[str, Any], part: Part) -> None:
    from model.cuda_runner import BatchRunner
    from model.predictor import Prediction

    cuda = cfg["device"].startswith("cuda")
    h, w = _hw(cfg["tp_size"])
    pool = [tuple(x[None] for x in textured_pair(h, w, seed=i)) for i in range(max(cfg["tp_batches"]))]
    for precision in cfg["tp_precisions"]:
        predictor = _predictor(cfg, precision)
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
                    runner.submit(pairs, Prediction).result()  # warm-up / capture
                    _memory_reset(cuda)
                    forward, wall, _ = _measure(runner, pairs, cfg["tp_runs"], Prediction)
                    # two in flight: submit batch k+1 before taking batch k's results (the worker's overlap)
                    n = cfg["tp_runs"]
                    t0 = time.perf_counter()
                    pending = [runner.submit(pairs, Prediction)]
                    for _ in range(n - 1):
                        pending.append(runner.submit(pairs, Prediction))
                        pending.pop(0).result()
                    pending.pop(0).result()
                    overlapped = time.perf_counter() - t0
                    row.update(
                        status="ok", forward=forward, predict_batch=wall, peak_gib=_peak_gib(cuda),
                        pairs_per_s_one_at_a_time=b / (wall["median_ms"] / 1000),
                        pairs_per_s_two_in_flight=b * n / overlapped,
                        pairs_per_s_device=b / (forward["median_ms"] / 1000),
                    )  # fmt: skip
                except Exception as exc:
                    row.update(status="failed", reason=_error(exc))
                    traceback.print_exc()
                finally:
                    if runner is not None:
                        with contextlib.suppress(Exception):
                            runner.release()
                    del runner
                    _free(cuda)
                part.row(row)
        del predictor
        _free(cuda)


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
            cmd = [sys.executable, __file__, "compile-one", "--mode", mode, "--cfg", json.dumps(cfg),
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

    predictor = _predictor(cfg, cfg["compile_precision"])
    model, autocast = predictor.model, predictor._autocast_dtype()
    left, right = textured_pair(*_hw(cfg["compile_size"]), seed=1)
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
        return _stats_ms(times)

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


def section_tensorrt(cfg: dict[str, Any], part: Part) -> None:
    """Issue 14's hook: ``bash bench/gpu_trt.sh OUT_DIR`` when the script exists.

    It gets this Python as ``PY`` and ``PYTHON`` (with the set-up's PYTHONPATH), a scratch
    ``OUT_DIR``, and ``GPU_TRT_JSON``: a file whose JSON, if the script writes one, is kept under
    ``results``; its output's tail is kept either way.
    """
    script = REPO / "bench" / "gpu_trt.sh"
    if not script.is_file():
        part.data.update(status="skipped", reason="bench/gpu_trt.sh is not there (issue 14 adds it)")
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
                part.data["results_error"] = _error(exc)
        part.save()
        if done.returncode != 0:
            raise RuntimeError(f"bench/gpu_trt.sh exited with {done.returncode}")


SECTION_FUNCS: dict[str, Callable[[dict[str, Any], Part], None]] = {
    "env": section_env, "tests": section_tests, "forward": section_forward, "accuracy": section_accuracy,
    "throughput": section_throughput,
    "service": section_service, "compile": section_compile, "tensorrt": section_tensorrt,
}  # fmt: skip


# ----------------------------------------------------------------------------- the driver


def run(args: argparse.Namespace) -> int:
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
            _write(results, out_dir)
            continue
        print(f"\n==== {name} (limit {limit:.0f} s)", flush=True)
        with tempfile.TemporaryDirectory() as tmp:
            part_path = Path(tmp) / f"{name}.json"
            cmd = [sys.executable, __file__, "section", name, "--cfg", json.dumps(cfg), "--part", str(part_path)]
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
        _write(results, out_dir)
    results["total_s"] = round(time.perf_counter() - t_start, 1)
    _write(results, out_dir)
    print(f"\nwrote {results_path} and {out_dir / 'gpu_check.md'} in {results['total_s']} s", flush=True)
    return 0


def _read_setup(path: str | None) -> dict[str, Any]:
    if not path or not Path(path).is_file():
        return {}
    text = Path(path).read_text(errors="replace")
    return {"notes": text.strip().splitlines()[-60:]}


def _write(results: dict[str, Any], out_dir: Path) -> None:
    files = (("gpu_check.json", json.dumps(results, indent=1, default=str)), ("gpu_check.md", render(results)))
    for name, text in files:
        tmp = out_dir / f".{name}.tmp"
        tmp.write_text(text)
        os.replace(tmp, out_dir / name)


# ----------------------------------------------------------------------------- the report


def _ms(stats: dict[str, Any] | None, key: str = "median_ms") -> str:
    return "" if not stats else f"{stats[key]:.2f}"


def _num(value: float | None, fmt: str) -> str:
    return "" if value is None else format(value, fmt)


def render(results: dict[str, Any]) -> str:
    """The Markdown report of a results dict (what ``gpu_check.md`` holds)."""
    s = results.get("sections", {})
    env = s.get("env", {}).get("info", {})
    lines = [f"# GPU check (issue 12), {results.get('started_utc', '?')} UTC, device {results.get('device')}", ""]
    if env:
        gpu = env.get("gpu") or "no GPU"
        lines += [f"{gpu}; {env.get('nvidia_smi', '')}; CPU {env.get('cpu')} ({env.get('cpu_count')} cores); "
                  f"torch {env.get('torch')}, CUDA {env.get('cuda_runtime')}, cuDNN {env.get('cudnn')}; "
                  f"NVML: {env.get('nvml')}", ""]  # fmt: skip
    cfg = results.get("config", {})
    lines += [f"Random weights (seed 0), max disparity {cfg.get('max_disparity')}, {cfg.get('activation')}; "
              f"textured random pair; times in ms.", ""]  # fmt: skip
    lines += ["| section | status | seconds | note |", "|---|---|---|---|"]
    for name in SECTIONS:
        e = s.get(name)
        if e is not None:
            lines.append(f"| {name} | {e.get('status')} | {e.get('seconds', '')} | {e.get('reason', '')} |")
    lines.append(f"\ntotal {results.get('total_s', '?')} s\n")

    t = s.get("tests", {})
    if t.get("counts") is not None:
        lines += ["## GPU tests (`pytest -m gpu`)", "", f"{t.get('summary', '')} — {t.get('counts')}", ""]
        bad = [c for c in t.get("cases", []) if c["outcome"] in ("failed", "error")]
        lines += [f"- FAILED {c['test']}: {c['detail'][:300]}" for c in bad]
        skipped = sorted({c["detail"][:120] for c in t.get("cases", []) if c["outcome"] == "skipped"})
        lines += [f"- skipped: {r}" for r in skipped[:5]] + [""]

    f = s.get("forward", {}).get("rows", [])
    if f:
        lines += ["## Forward, batch 1", "",
                  "| size | variant | mode | forward median / p99 (device) | predict_batch median / p99 (host to host) "
                  "| peak GiB | capture s | graph = eager bits | vs fp32: mean abs px / share > 1 px |",
                  "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in f:
            if r.get("status") != "ok":
                lines.append(f"| {r.get('size', '')} | {r.get('variant')} | {r.get('mode', '')} | {r.get('status')}: "
                             f"{r.get('reason', '')} | | | | | |")  # fmt: skip
                continue
            vs = r.get("vs_fp32") or {}
            agreement = f"{_num(vs.get('mean_abs_px'), '.4f')} / {_num(100 * vs['over_1px'], '.2f')} %" if vs else ""
            lines.append(
                f"| {r['size']} | {r['variant']} | {r['mode']} | {_ms(r['forward'])} / {_ms(r['forward'], 'p99_ms')} | "
                f"{_ms(r['predict_batch'])} / {_ms(r['predict_batch'], 'p99_ms')} | {_num(r.get('peak_gib'), '.2f')} | "
                f"{_num(r.get('capture_s'), '.2f')} | {r.get('graph_bits_equal_eager', '')} | {agreement} |"
            )
        lines.append("")

    acc = s.get("accuracy", {})
    if acc.get("rows"):
        lines += [f"## Accuracy: {acc.get('weights')} on the {acc.get('pair')} pair", "",
                  "| variant | EPE px | bad 3 % | mean abs vs fp32 px | share > 1 px vs fp32 |",
                  "|---|---|---|---|---|"]
        for r in acc["rows"]:
            if r.get("status") != "ok":
                lines.append(f"| {r.get('variant')} | {r.get('status')}: {r.get('reason', '')} | | | |")
                continue
            share = r.get("over_1px_vs_fp32")
            share_text = "" if share is None else f"{100 * share:.2f} %"
            lines.append(f"| {r['variant']} | {r['epe']:.3f} | {r['bad3']:.2f} | "
                         f"{_num(r.get('mean_abs_vs_fp32'), '.4f')} | {share_text} |")  # fmt: skip
        lines.append("")

    tp = s.get("throughput", {}).get("rows", [])
    if tp:
        lines += ["## Throughput", "",
                  "| size | precision | mode | batch | pairs/s one at a time | pairs/s two in flight "
                  "| pairs/s device only | forward median ms | peak GiB |",
                  "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in tp:
            if r.get("status") != "ok":
                lines.append(f"| {r.get('size', '')} | {r.get('precision')} | {r.get('mode')} | {r.get('batch', '')} | "
                             f"{r.get('status')}: {r.get('reason', '')} | | | | |")  # fmt: skip
                continue
            peak = _num(r.get("peak_gib"), ".2f")
            lines.append(f"| {r['size']} | {r['precision']} | {r['mode']} | {r['batch']} | "
                         f"{r['pairs_per_s_one_at_a_time']:.1f} | {r['pairs_per_s_two_in_flight']:.1f} | "
                         f"{r['pairs_per_s_device']:.1f} | {_ms(r['forward'])} | {peak} |")  # fmt: skip
        lines.append("")

    sv = s.get("service", {})
    if sv.get("rows"):
        lines += ["## Service (bench/bench_service.py)", "", f"`{sv.get('command', '')}`", "",
                  "| measure | value | note |", "|---|---|---|"]  # fmt: skip
        lines += [f"| {a} | {b} | {c} |" for a, b, c in sv["rows"]] + [""]
    elif sv:
        lines += ["## Service", "", f"{sv.get('status')}: {sv.get('reason', '')} {sv.get('error', '')}", ""]

    cp = s.get("compile", {}).get("rows", [])
    if cp:
        lines += ["## torch.compile", "",
                  "| mode | size | precision | compile s | compiled median / p99 | eager median "
                  "(same process) | speed-up | status |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in cp:
            lines.append(f"| {r.get('mode')} | {r.get('size', '')} | {r.get('precision', '')} | "
                         f"{_num(r.get('compile_s'), '.1f')} | {_ms(r.get('compiled'))} / "
                         f"{_ms(r.get('compiled'), 'p99_ms')} | {_ms(r.get('eager'))} | "
                         f"{_num(r.get('speedup'), '.2f')}× | {r.get('status')} {r.get('reason', '')} |")  # fmt: skip
        lines.append("")

    trt = s.get("tensorrt", {})
    if trt:
        lines += ["## TensorRT (bench/gpu_trt.sh, issue 14)", "",
                  f"{trt.get('status')}: {trt.get('reason', '')}", ""]  # fmt: skip
        if trt.get("results"):
            lines += ["```json", json.dumps(trt["results"], indent=1)[:4000], "```", ""]
        elif trt.get("output_tail"):
            lines += ["```", trt["output_tail"][-2500:], "```", ""]

    lines += _goals(results)
    return "\n".join(lines) + "\n"


def _goals(results: dict[str, Any]) -> list[str]:
    """Issue 12's goals on an H100, read off the results (CUDA runs only)."""
    if not str(results.get("device", "")).startswith("cuda"):
        return ["## Goals", "", "(a CPU dry run: the goals are about an H100)", ""]
    s = results.get("sections", {})
    out = ["## Goals (issue 12, on an H100)", ""]
    fwd = [r for r in s.get("forward", {}).get("rows", []) if r.get("status") == "ok" and r.get("size") == "384x1248"
           and r.get("variant") == "bf16"]  # fmt: skip
    if fwd:
        best = min(fwd, key=lambda r: r["forward"]["median_ms"])
        ms = best["forward"]["median_ms"]
        verdict = "met" if ms <= 15 else "not met"
        out.append(f"- 384×1248 bf16 forward ≤ 15 ms: {ms:.2f} ms ({best['mode']}) — {verdict}")
    tp = [r for r in s.get("throughput", {}).get("rows", [])
          if r.get("status") == "ok" and r.get("precision") == "bf16"]  # fmt: skip
    if tp:
        best = max(tp, key=lambda r: r["pairs_per_s_two_in_flight"])
        fps = best["pairs_per_s_two_in_flight"]
        verdict = "met" if fps >= 100 else "not met"
        out.append(f"- ≥ 100 frames/s batched (bf16, 384×1248): {fps:.1f} pairs/s (batch {best['batch']}, "
                   f"{best['mode']}, two in flight) — {verdict}")  # fmt: skip
    svc = s.get("service", {})
    if svc.get("service") and svc.get("predictor"):
        p50, fwd_s = svc["service"]["c1_p50_s"], svc["predictor"]["forward_s"]
        over = 100 * (p50 / fwd_s - 1)
        verdict = "met" if over <= 5 else "not met"
        out.append(f"- service p50 at concurrency 1 within 5 % of the forward: HTTP p50 {1e3 * p50:.2f} ms vs "
                   f"predict_batch {1e3 * fwd_s:.2f} ms (+{over:.1f} %) — {verdict}")  # fmt: skip
    return [*out, ""]


# ----------------------------------------------------------------------------- command line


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
