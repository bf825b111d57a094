"""``python -m model.export onnx|triton|tensorrt``: CFNet as ONNX, a Triton repository, a TensorRT engine.

    python -m model.export onnx --out cfnet.onnx                         # shipped weights, dynamic B, H, W
    python -m model.export onnx --checkpoint ckpt --out cfnet.onnx --with-stages --check 256x512
    python -m model.export triton --onnx cfnet.onnx --repo model_repository --max-batch-size 4
    python -m model.export tensorrt --onnx cfnet.onnx --out cfnet_fp16.plan --precision fp16 --shapes 384x1248

docs/export.md describes the graph, the rewrites the exporter needed and each target.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path

logger = logging.getLogger("model.export")

SHIPPED = Path(__file__).resolve().parents[2] / "weights" / "cfnet_synthetic.fp16.pt"


def _out(text: str) -> None:
    sys.stdout.write(text + "\n")


def _size(text: str) -> tuple[int, int]:
    h, sep, w = text.partition("x")
    if not sep or not h.isdigit() or not w.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r} is not HxW")
    return int(h), int(w)


def _onnx(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from model.export.onnx_export import OnnxExportConfig, export_onnx
    from model.predictor import Predictor, PredictorConfig

    checkpoint = None if args.allow_random_weights and args.checkpoint is None else (args.checkpoint or SHIPPED)
    predictor = Predictor(
        PredictorConfig(
            max_disparity=args.max_disparity,
            activation=args.activation,
            checkpoint=None if checkpoint is None else str(checkpoint),
            allow_random_weights=args.allow_random_weights,
            seed=args.seed,
            num_threads=args.threads,
            optimize=False,
        )
    )
    config = OnnxExportConfig(
        opset=args.opset,
        with_stages=args.with_stages,
        fixed_size=args.fixed_size,
        max_side=args.max_side,
        max_batch=args.max_batch,
    )
    meta = export_onnx(
        predictor.network, args.out, config, weights_id=predictor.weights_id, random_weights=predictor.random_weights
    )
    _out(json.dumps(meta, indent=1))
    if args.check is not None:
        import onnxruntime as ort

        from model.preprocess import to_normalized_tensor

        h, w = args.check
        rng = np.random.default_rng(0)
        base = rng.integers(0, 256, (h, w + 8, 3), dtype=np.uint8)
        left = to_normalized_tensor(base[:, 8:].copy())
        right = to_normalized_tensor(base[:, :w].copy())
        so = ort.SessionOptions()
        so.intra_op_num_threads = args.threads or 1
        session = ort.InferenceSession(str(args.out), so, providers=["CPUExecutionProvider"])
        t0 = time.perf_counter()
        got = session.run(["disparity"], {"left": left.numpy(), "right": right.numpy()})[0]
        t1 = time.perf_counter()
        with torch.inference_mode():
            ref = predictor.network.infer(left, right).disparity.numpy()
        d = np.abs(got - ref)
        _out(
            f"check {h}x{w}: ONNX Runtime {t1 - t0:.2f} s; |ONNX − PyTorch| mean {d.mean():.4g} px, "
            f"max {d.max():.4g} px, {100 * (d > 0.05).mean():.2f} % of pixels above 0.05 px"
        )
    return 0


def _triton(args: argparse.Namespace) -> int:
    from model.export.triton import TritonConfig, write_model_repository

    config = TritonConfig(
        name=args.name,
        platform="tensorrt_plan" if args.plan else "onnxruntime_onnx",
        max_batch_size=args.max_batch_size,
        max_queue_delay_us=args.max_queue_delay_us,
        preferred_batch_sizes=tuple(args.preferred_batch_size or ()),
        instance_kind="KIND_CPU" if args.cpu else "KIND_GPU",
        instance_count=args.instances,
    )
    model_dir = write_model_repository(args.onnx, args.repo, config, plan_path=args.plan)
    _out((model_dir / "config.pbtxt").read_text().rstrip("\n"))
    _out(f"wrote {model_dir}")
    return 0


def _tensorrt(args: argparse.Namespace) -> int:
    from model.export.tensorrt import build_engine, parse_shapes, profiles_for, trtexec_command

    shapes = parse_shapes(args.shapes)
    profiles = profiles_for(shapes, args.max_batch, args.opt_batch, _size(args.dynamic) if args.dynamic else None)
    if args.print_trtexec:
        for i, p in enumerate(profiles):
            plan = args.out if len(profiles) == 1 else f"{Path(args.out).with_suffix('')}.p{i}.plan"
            _out(" ".join(trtexec_command(str(args.onnx), plan, args.precision, p)))
        return 0
    try:
        import tensorrt  # noqa: F401
    except ImportError:
        logger.error(
            "the tensorrt package is not installed (pip install tensorrt on a CUDA host); "
            "--print-trtexec prints the trtexec commands instead"
        )
        return 2
    summary = build_engine(args.onnx, args.out, args.precision, profiles, args.workspace_gib)
    _out(json.dumps(summary, indent=1))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    p = argparse.ArgumentParser(prog="python -m model.export", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)

    o = sub.add_parser("onnx", help="export the inference contract to ONNX (torch.onnx.export, dynamo)")
    o.add_argument("--out", type=Path, required=True, help="the .onnx file to write (weights inside, ~92 MB)")
    o.add_argument("--checkpoint", type=Path, default=None, help=f"weights (default: {SHIPPED.name})")
    o.add_argument("--allow-random-weights", action="store_true", help="export random weights (tests, benchmarks)")
    o.add_argument("--seed", type=int, default=0, help="seed of the random weights")
    o.add_argument("--max-disparity", type=int, default=None, help="default: the checkpoint's metadata, else 256")
    o.add_argument("--activation", choices=("mish", "relu"), default=None, help="default: the checkpoint's, else mish")
    o.add_argument("--opset", type=int, default=18, help="ONNX opset (default 18)")
    o.add_argument("--with-stages", action="store_true", help="also output the 1/4 and 1/8 stages' maps")
    o.add_argument("--fixed-size", type=_size, default=None, metavar="HxW", help="one input size instead of dynamic")
    o.add_argument("--max-side", type=int, default=2048, help="largest dynamic H or W (multiple of 32)")
    o.add_argument("--max-batch", type=int, default=64, help="largest dynamic batch")
    o.add_argument("--threads", type=int, default=None, help="torch / ONNX Runtime threads")
    o.add_argument(
        "--check",
        type=_size,
        default=None,
        metavar="HxW",
        help="afterwards run ONNX Runtime on a random pair of this size and compare with PyTorch",
    )
    o.set_defaults(run=_onnx)

    t = sub.add_parser("triton", help="a Triton model repository from an export")
    t.add_argument("--onnx", type=Path, required=True)
    t.add_argument("--repo", type=Path, required=True, help="the model repository directory")
    t.add_argument("--name", default="cfnet")
    t.add_argument("--plan", type=Path, default=None, help="a TensorRT engine of this export: platform tensorrt_plan")
    t.add_argument("--max-batch-size", type=int, default=4)
    t.add_argument("--max-queue-delay-us", type=int, default=10_000)
    t.add_argument("--preferred-batch-size", type=int, action="append")
    t.add_argument("--instances", type=int, default=1)
    t.add_argument("--cpu", action="store_true", help="KIND_CPU instances (default KIND_GPU)")
    t.set_defaults(run=_triton)

    r = sub.add_parser("tensorrt", help="a TensorRT engine with profiles for the service's padded shapes")
    r.add_argument("--onnx", type=Path, required=True)
    r.add_argument("--out", type=Path, required=True, help="the engine (.plan) to write")
    r.add_argument("--precision", choices=("fp32", "fp16", "bf16"), default="fp16")
    r.add_argument("--shapes", default="384x1248", help="image sizes, comma-separated HxW (padded to /32)")
    r.add_argument("--max-batch", type=int, default=4)
    r.add_argument("--opt-batch", type=int, default=1)
    r.add_argument("--dynamic", default=None, metavar="HxW", help="add a profile for any size, tuned at HxW")
    r.add_argument("--workspace-gib", type=float, default=4.0)
    r.add_argument("--print-trtexec", action="store_true", help="print the trtexec commands, build nothing")
    r.set_defaults(run=_tensorrt)

    args = p.parse_args(argv)
    code: int = args.run(args)
    return code


if __name__ == "__main__":
    sys.exit(main())
