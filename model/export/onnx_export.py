"""CFNet's inference contract as an ONNX graph, exported with ``torch.onnx.export(dynamo=True)``.

The graph: inputs ``left`` and ``right``, float32 B×3×H×W, ImageNet-normalised and zero-padded at
the top and right to multiples of 32 (exactly what :class:`model.predictor.Predictor` feeds the
network); outputs ``disparity`` and ``uncertainty`` (float32 B×H×W, px) and, when asked, the 1/4-
and 1/8-stage maps ``disparity_s3``, ``uncertainty_s3``, ``disparity_s4``, ``uncertainty_s4``.
Batch, height and width are dynamic (H and W multiples of 32 from 64 to ``max_side``) unless a
fixed size is asked for. The model's ``metadata_props`` carry the weights id, max disparity,
activation, opset, the input convention and the output names (keys in :data:`META_KEYS`).

What the exporter could not take as the network is written, and what was changed for it (in
model/, behind ``CFNet.set_export_friendly``; the same function, tests/model/test_export.py):
  * the SPP's windows come from ``np.linspace`` on ``int(size)``, and ``F.avg_pool2d`` needs a
    constant window: the windows are computed in integer arithmetic on the symbolic sizes and the
    pooling is a reshape + mean (:func:`model.layers.spp_windows_symbolic`, ``avg_pool_by_reshape``);
  * ``int(x.shape[i])`` anywhere silently fixes that size in the graph: the sizes stay symbolic;
  * the dense volumes are built plane by plane with in-place slice writes and a loop that stops at
    the map width: one column gather per volume instead (``build_*_volume_gather``);
  * the warp's ``torch.gather`` with an index expanded over the channels becomes an ONNX
    GatherElements whose int64 index is as large as the volume (≈1 GB at 384×1248): one row
    gather with a B×N×H×W index instead (``warp_right_gather``);
  * not a limit of the exporter but of ONNX Runtime's kernels: Mish as Softplus + Tanh carries
    their approximation error, enough to flip integer planes against the authors' fixture; Mish is
    written with one Exp instead (:func:`model.layers.mish_one_exp`, the same function).
The BN layers stay in the graph (runtimes fold them); the siamese extractor runs once on
[left; right], as the fast path does.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from model.cfnet import CFNet
from model.preprocess import IMAGENET_MEAN, IMAGENET_STD, MIN_SIDE, MULTIPLE

logger = logging.getLogger(__name__)

#: The default opset: the oldest the dynamo exporter writes natively; TensorRT 10, OpenVINO 2024+
#: and ONNX Runtime 1.14+ read it.
DEFAULT_OPSET = 18
INPUT_NAMES = ("left", "right")
FINAL_OUTPUTS = ("disparity", "uncertainty")
STAGE_OUTPUTS = ("disparity_s3", "uncertainty_s3", "disparity_s4", "uncertainty_s4")
#: Keys written into the ONNX ``metadata_props`` (all values are strings).
META_KEYS = (
    "cfnet.weights_id",
    "cfnet.random_weights",
    "cfnet.max_disparity",
    "cfnet.activation",
    "cfnet.opset",
    "cfnet.inputs",
    "cfnet.outputs",
    "cfnet.input_multiple",
    "cfnet.min_side",
    "cfnet.max_side",
    "cfnet.max_batch",
    "cfnet.fixed_size",
    "cfnet.normalization",
    "cfnet.padding",
    "cfnet.exporter",
)


@dataclass(frozen=True)
class OnnxExportConfig:
    """What to export.

    Attributes:
        opset: ONNX opset of the default domain.
        with_stages: add the 1/4- and 1/8-stage outputs (diagnostics; the service needs only the final two).
        fixed_size: (H, W) for a graph of one size (multiples of 32); None: dynamic height and width.
        max_side: largest dynamic H or W in px (a multiple of 32); runtimes may use it for planning.
        max_batch: largest dynamic batch.
    """

    opset: int = DEFAULT_OPSET
    with_stages: bool = False
    fixed_size: tuple[int, int] | None = None
    max_side: int = 2048
    max_batch: int = 64

    def __post_init__(self) -> None:
        if self.fixed_size is not None:
            h, w = self.fixed_size
            if h % MULTIPLE or w % MULTIPLE or min(h, w) < MIN_SIDE:
                raise ValueError(f"fixed_size must be multiples of {MULTIPLE}, at least {MIN_SIDE}: got {h}×{w}")
        if self.max_side % MULTIPLE or self.max_side < 2 * MULTIPLE:
            raise ValueError(f"max_side must be a multiple of {MULTIPLE}, at least {2 * MULTIPLE}: got {self.max_side}")
        if self.max_batch < 2:
            raise ValueError(f"max_batch must be at least 2 (a dynamic batch), got {self.max_batch}")
        if self.opset < DEFAULT_OPSET:
            raise ValueError(f"the dynamo exporter writes opset {DEFAULT_OPSET} or newer, got {self.opset}")

    @property
    def output_names(self) -> tuple[str, ...]:
        return FINAL_OUTPUTS + (STAGE_OUTPUTS if self.with_stages else ())


class InferenceGraph(nn.Module):
    """The module that is exported: CFNet's eval contract as a tuple of tensors.

    forward(left, right): B×3×H×W each → (disparity, uncertainty[, s3 and s4 maps]), each B×H×W px.
    Holds an exporter-friendly copy of the network (eval mode, siamese features in one pass).
    """

    def __init__(self, net: CFNet, with_stages: bool) -> None:
        super().__init__()
        import copy

        self.net = copy.deepcopy(net).eval()
        self.net.set_export_friendly(True)
        self.net.batch_siamese = True
        for p in self.net.parameters():
            p.requires_grad_(False)
        self.with_stages = with_stages

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.net.infer(left, right)
        maps: tuple[torch.Tensor, ...] = (out.disparity, out.uncertainty)
        if self.with_stages:
            maps += (out.disparity_s3, out.uncertainty_s3, out.disparity_s4, out.uncertainty_s4)
        return maps


def _dynamic_shapes(config: OnnxExportConfig) -> tuple[dict[int, Any], dict[int, Any]]:
    batch = torch.export.Dim("batch", min=1, max=config.max_batch)
    if config.fixed_size is not None:
        spec: dict[int, Any] = {0: batch}
    else:
        top = config.max_side // MULTIPLE
        # Sizes as 32·k: the network's checks (multiple of 32, ≥ 64) are then decided symbolically.
        h32 = torch.export.Dim("h32", min=MIN_SIDE // MULTIPLE, max=top)
        w32 = torch.export.Dim("w32", min=MIN_SIDE // MULTIPLE, max=top)
        spec = {0: batch, 2: MULTIPLE * h32, 3: MULTIPLE * w32}
    return spec, dict(spec)


def metadata(
    config: OnnxExportConfig, weights_id: str, random_weights: bool, max_disparity: int, activation: str
) -> dict[str, str]:
    """The ``metadata_props`` of an export (every value a string; keys :data:`META_KEYS`)."""
    meta = {
        "cfnet.weights_id": weights_id,
        "cfnet.random_weights": "true" if random_weights else "false",
        "cfnet.max_disparity": str(max_disparity),
        "cfnet.activation": activation,
        "cfnet.opset": str(config.opset),
        "cfnet.inputs": ",".join(INPUT_NAMES),
        "cfnet.outputs": ",".join(config.output_names),
        "cfnet.input_multiple": str(MULTIPLE),
        "cfnet.min_side": str(MIN_SIDE),
        "cfnet.max_side": str(config.max_side),
        "cfnet.max_batch": str(config.max_batch),
        "cfnet.fixed_size": "" if config.fixed_size is None else f"{config.fixed_size[0]}x{config.fixed_size[1]}",
        "cfnet.normalization": json.dumps({"scale": "1/255", "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD)}),
        "cfnet.padding": "zeros (in normalised space) at the top and right to multiples of 32; crop the outputs back",
        "cfnet.exporter": f"torch.onnx.export(dynamo=True), torch {torch.__version__}",
    }
    assert tuple(meta) == META_KEYS
    return meta


def export_onnx(
    net: CFNet,
    path: str | os.PathLike[str],
    config: OnnxExportConfig,
    *,
    weights_id: str,
    random_weights: bool = False,
) -> dict[str, str]:
    """Export ``net`` (reference layout, weights loaded) to one self-contained ``.onnx`` file.

    Returns the metadata written. The weights (92 MB in float32) are stored inside the file. Raises
    RuntimeError when the exporter fails (its report names the operation).
    """
    import onnx  # optional dependency: the 'onnx' extra

    graph = InferenceGraph(net, config.with_stages).eval()
    h, w = config.fixed_size or (MIN_SIDE, 2 * MIN_SIDE)
    # Example batch 2 and H ≠ W: a size of 1, or two equal sizes, would be specialised by torch.export.
    example = (torch.zeros(2, 3, h, w), torch.zeros(2, 3, h, w))
    t0 = time.perf_counter()
    with torch.no_grad():
        program = torch.onnx.export(
            graph,
            example,
            dynamo=True,
            opset_version=config.opset,
            input_names=list(INPUT_NAMES),
            output_names=list(config.output_names),
            dynamic_shapes=_dynamic_shapes(config),
            # The exporter's own optimizer is not optional here: without it (torch 2.13) the
            # bias-free 3D convs get a bias of the wrong shape.
            optimize=True,
            external_data=False,
        )
    if program is None:  # pragma: no cover - dynamo=True always returns a program
        raise RuntimeError("torch.onnx.export returned no program")
    model = program.model_proto
    meta = metadata(config, weights_id, random_weights, net.config.max_disparity, net.config.activation)
    del model.metadata_props[:]
    for key, value in meta.items():
        model.metadata_props.add(key=key, value=value)
    model.doc_string = (
        "CFNet (Shen et al., CVPR 2021) stereo disparity: left, right B×3×H×W normalised → "
        f"{', '.join(config.output_names)} B×H×W px"
    )
    onnx.checker.check_model(model)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    onnx.save_model(model, os.fspath(path))
    logger.info(
        "exported CFNet (%s, max disparity %d, %s) to %s in %.0f s: opset %d, %d nodes",
        weights_id,
        net.config.max_disparity,
        net.config.activation,
        path,
        time.perf_counter() - t0,
        config.opset,
        len(model.graph.node),
    )
    return meta


def read_metadata(path: str | os.PathLike[str]) -> dict[str, str]:
    """The ``cfnet.*`` metadata of an exported file (reads the graph, not the weights' bytes)."""
    import onnx

    model = onnx.load_model(os.fspath(path), load_external_data=False)
    return {p.key: p.value for p in model.metadata_props if p.key.startswith("cfnet.")}


def io_names(path: str | os.PathLike[str]) -> tuple[Sequence[str], Sequence[str]]:
    """(input names, output names) of an ONNX file, in graph order."""
    import onnx

    model = onnx.load_model(os.fspath(path), load_external_data=False)
    return [i.name for i in model.graph.input], [o.name for o in model.graph.output]
