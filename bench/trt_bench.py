"""TensorRT engines beside PyTorch on one GPU: forward time per padded shape and motorcycle accuracy.

    python bench/trt_bench.py --onnx cfnet.onnx --plan fp16=cfnet_fp16.plan --plan bf16=cfnet_bf16.plan \
        --checkpoint weights/cfnet_synthetic.fp16.pt --sizes 256x512,384x1248

Each engine was built by ``python -m model.export tensorrt --shapes SIZES`` (one optimisation
profile per size, in that order). Times are of the network alone on normalised inputs already on
the GPU (CUDA events, median of --runs after --warmup), batch 1; PyTorch runs the same weights
(fp32, and bf16 autocast). Accuracy: the motorcycle pair (padded to 512×768, which needs a profile
for it: 512x768 is appended to the sizes the engines were built with by gpu_trt.sh) against
PyTorch fp32, and against the ground truth. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


class Engine:
    """A deserialised engine with one execution context; ``run`` picks the profile of a shape."""

    def __init__(self, plan: str, sizes: list[tuple[int, int]]) -> None:
        import tensorrt as trt

        self.trt = trt
        self.runtime = trt.Runtime(trt.Logger(trt.Logger.WARNING))
        with open(plan, "rb") as f:
            self.engine = self.runtime.deserialize_cuda_engine(f.read())
        self.context = self.engine.create_execution_context()
        self.sizes = sizes
        names = [self.engine.get_tensor_name(i) for i in range(self.engine.num_io_tensors)]
        self.outputs = [n for n in names if self.engine.get_tensor_mode(n) == trt.TensorIOMode.OUTPUT]
        self.stream = torch.cuda.Stream()
        self.profile = -1

    def run(self, left: torch.Tensor, right: torch.Tensor) -> dict[str, torch.Tensor]:
        size = (int(left.shape[2]), int(left.shape[3]))
        profile = self.sizes.index(size)
        if profile != self.profile:
            self.context.set_optimization_profile_async(profile, self.stream.cuda_stream)
            self.profile = profile
        for name, t in (("left", left), ("right", right)):
            self.context.set_input_shape(name, tuple(t.shape))
            self.context.set_tensor_address(name, t.data_ptr())
        outs = {}
        for name in self.outputs:
            outs[name] = torch.empty(tuple(self.context.get_tensor_shape(name)), dtype=torch.float32, device="cuda")
            self.context.set_tensor_address(name, outs[name].data_ptr())
        torch.cuda.current_stream().synchronize()
        self.context.execute_async_v3(self.stream.cuda_stream)
        self.stream.synchronize()
        return outs


def _time(fn, warmup: int, runs: int) -> float:  # type: ignore[no-untyped-def]
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        torch.cuda.synchronize()
        times.append(start.elapsed_time(end) / 1000.0)
    return statistics.median(times)


def main() -> int:
    from model.export.tensorrt import parse_shapes
    from model.metrics import error_counts
    from model.predictor import Predictor, PredictorConfig
    from model.preprocess import pad_top_right, to_normalized_tensor

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--plan", action="append", required=True, help="NAME=engine.plan (built for --sizes)")
    ap.add_argument("--checkpoint", default=str(REPO / "weights" / "cfnet_synthetic.fp16.pt"))
    ap.add_argument("--sizes", default="256x512,384x1248,512x768", help="the engines' profile sizes, in order")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--runs", type=int, default=10)
    args = ap.parse_args()
    sizes = parse_shapes(args.sizes)
    torch_p = {
        prec: Predictor(
            PredictorConfig(
                checkpoint=args.checkpoint, max_disparity=None, activation=None, device="cuda", precision=prec
            )
        )  # type: ignore[arg-type]
        for prec in ("fp32", "bf16")
    }
    engines = {name: Engine(plan, sizes) for name, plan in (p.split("=", 1) for p in args.plan)}
    from skimage.data import stereo_motorcycle

    ml, mr, gt = stereo_motorcycle()
    gt = np.where(np.isfinite(gt) & (gt > 0), gt, 0).astype(np.float32)
    lt, pad = pad_top_right(to_normalized_tensor(ml))
    rt, _ = pad_top_right(to_normalized_tensor(mr))
    lt, rt = lt.cuda(), rt.cuda()
    h0, w0 = ml.shape[:2]

    def crop(d: torch.Tensor) -> np.ndarray:
        return d[0, pad.top :, : d.shape[-1] - pad.right].float().cpu().numpy()

    rows = []
    ref = None
    for prec, p in torch_p.items():

        def fwd(left: torch.Tensor, right: torch.Tensor, p: Predictor = p, prec: str = prec) -> torch.Tensor:
            with torch.inference_mode(), torch.autocast("cuda", torch.bfloat16, enabled=prec == "bf16"):
                return p.model.infer(left, right).disparity

        times = []
        for h, w in sizes[:2]:
            x = torch.randn(1, 3, h, w, device="cuda")
            times.append(_time(lambda x=x: fwd(x, x.roll(4, 3)), args.warmup, args.runs))
        disp = crop(fwd(lt, rt))
        ref = disp if prec == "fp32" else ref
        rows.append((f"torch {prec}", times, disp))
    for name, e in engines.items():
        times = []
        for h, w in sizes[:2]:
            x = torch.randn(1, 3, h, w, device="cuda")
            times.append(_time(lambda x=x, e=e: e.run(x, x.roll(4, 3).contiguous()), args.warmup, args.runs))
        rows.append((f"TensorRT {name}", times, crop(e.run(lt.contiguous(), rt.contiguous())["disparity"])))
    print(f"GPU: {torch.cuda.get_device_name()}; torch {torch.__version__}; batch 1; motorcycle {h0}x{w0}\n")
    heads = " | ".join(f"{h}x{w}" for h, w in sizes[:2])
    print(f"| engine | {heads} | motorcycle EPE vs torch fp32 | EPE vs GT |")
    print("|---|" + "---|" * len(sizes[:2]) + "---|---|")
    for name, times, disp in rows:
        vs_ref = np.abs(disp - ref).mean() if ref is not None else float("nan")
        print(
            f"| {name} | "
            + " | ".join(f"{1000 * t:.1f} ms" for t in times)
            + f" | {vs_ref:.4f} px | {error_counts(disp, gt).metrics()['epe']:.3f} px |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
