"""A Triton Inference Server model repository for an exported CFNet, generated from the ONNX file.

Layout (``write_model_repository``)::

    REPO/NAME/config.pbtxt       platform onnxruntime_onnx (or tensorrt_plan), dynamic batching
    REPO/NAME/1/model.onnx       the export (or model.plan: a TensorRT engine built from it)

The config names the inputs and outputs of the export itself (``left``, ``right`` → ``disparity``,
``uncertainty`` and, when exported, the 1/4 and 1/8 stages), declares H and W variable (-1) and
carries the export's ``cfnet.*`` metadata as model parameters. Triton's dynamic batcher only puts
requests of one shape in a batch, which is the service's own padded-shape bucketing; clients
normalise and pad to multiples of 32 as the metadata says (docs/export.md).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

Platform = Literal["onnxruntime_onnx", "tensorrt_plan"]
InstanceKind = Literal["KIND_GPU", "KIND_CPU"]


@dataclass(frozen=True)
class TritonConfig:
    """What goes into config.pbtxt besides the export's own names.

    Attributes:
        name: model name (the directory under the repository).
        platform: onnxruntime_onnx for the ONNX file, tensorrt_plan for an engine built from it.
        max_batch_size: most requests Triton batches (≤ the export's max batch, a TensorRT
            profile's max batch).
        max_queue_delay_us: the dynamic batcher's longest wait for a batch to fill.
        preferred_batch_sizes: batch sizes the batcher aims for (empty: none).
        instance_kind, instance_count: where and how many model instances run.
    """

    name: str = "cfnet"
    platform: Platform = "onnxruntime_onnx"
    max_batch_size: int = 4
    max_queue_delay_us: int = 10_000
    preferred_batch_sizes: tuple[int, ...] = ()
    instance_kind: InstanceKind = "KIND_GPU"
    instance_count: int = 1

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name or self.name.startswith("."):
            raise ValueError(f"model name {self.name!r} must be a plain directory name")
        if self.platform not in ("onnxruntime_onnx", "tensorrt_plan"):
            raise ValueError(f"platform must be onnxruntime_onnx or tensorrt_plan, got {self.platform!r}")
        if self.max_batch_size < 1:
            raise ValueError(f"max_batch_size must be >= 1, got {self.max_batch_size}")
        if any(b < 1 or b > self.max_batch_size for b in self.preferred_batch_sizes):
            raise ValueError(f"preferred batch sizes {self.preferred_batch_sizes} must lie in 1..{self.max_batch_size}")
        if self.instance_count < 1 or self.max_queue_delay_us < 0:
            raise ValueError("instance_count must be >= 1 and max_queue_delay_us >= 0")


def _quote(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def config_pbtxt(config: TritonConfig, inputs: list[str], outputs: list[str], metadata: dict[str, str]) -> str:
    """The text of config.pbtxt (protobuf text format of Triton's ``inference.ModelConfig``).

    inputs: B×3×H×W float32 tensors; outputs: B×H×W float32 tensors. With max_batch_size > 0
    Triton adds the batch dimension itself, so dims leave it out.
    """
    lines = [
        f"name: {_quote(config.name)}",
        f"platform: {_quote(config.platform)}",
        f"max_batch_size: {config.max_batch_size}",
        "input [",
    ]
    lines += [
        "  { "
        + f"name: {_quote(n)} data_type: TYPE_FP32 format: FORMAT_NCHW dims: [ 3, -1, -1 ]"
        + " }"
        + ("," if i < len(inputs) - 1 else "")
        for i, n in enumerate(inputs)
    ]
    lines += ["]", "output ["]
    lines += [
        "  { "
        + f"name: {_quote(n)} data_type: TYPE_FP32 dims: [ -1, -1 ]"
        + " }"
        + ("," if i < len(outputs) - 1 else "")
        for i, n in enumerate(outputs)
    ]
    lines += ["]", "dynamic_batching {"]
    if config.preferred_batch_sizes:
        lines.append(f"  preferred_batch_size: [ {', '.join(str(b) for b in config.preferred_batch_sizes)} ]")
    lines += [f"  max_queue_delay_microseconds: {config.max_queue_delay_us}", "}"]
    lines += ["instance_group [", f"  {{ count: {config.instance_count} kind: {config.instance_kind} }}", "]"]
    for key, value in sorted(metadata.items()):
        lines.append(f"parameters {{ key: {_quote(key)} value: {{ string_value: {_quote(value)} }} }}")
    return "\n".join(lines) + "\n"


def write_model_repository(
    onnx_path: str | os.PathLike[str],
    repo: str | os.PathLike[str],
    config: TritonConfig,
    plan_path: str | os.PathLike[str] | None = None,
) -> Path:
    """Write REPO/NAME/config.pbtxt and REPO/NAME/1/model.onnx (or model.plan); return the model directory.

    The names and the metadata come from ``onnx_path``. For ``tensorrt_plan``, ``plan_path`` is the
    engine built from that file (model/export/tensorrt.py). Raises ValueError when the export's
    max batch is below ``config.max_batch_size`` or the engine is missing.
    """
    from model.export.onnx_export import io_names, read_metadata

    meta = read_metadata(onnx_path)
    if not meta:
        raise ValueError(f"{onnx_path} has no cfnet.* metadata: export it with python -m model.export onnx")
    if int(meta.get("cfnet.max_batch", "0")) < config.max_batch_size:
        raise ValueError(
            f"max_batch_size {config.max_batch_size} exceeds the export's max batch {meta['cfnet.max_batch']}"
        )
    inputs, outputs = io_names(onnx_path)
    model_dir = Path(repo) / config.name
    version = model_dir / "1"
    version.mkdir(parents=True, exist_ok=True)
    if config.platform == "onnxruntime_onnx":
        shutil.copyfile(onnx_path, version / "model.onnx")
    else:
        if plan_path is None or not Path(plan_path).is_file():
            raise ValueError(f"platform tensorrt_plan needs the engine file (--plan), got {plan_path}")
        shutil.copyfile(plan_path, version / "model.plan")
    (model_dir / "config.pbtxt").write_text(config_pbtxt(config, list(inputs), list(outputs), meta))
    return model_dir
