"""CFNet beyond PyTorch: ONNX export, ONNX Runtime / OpenVINO backends, TensorRT and Triton layouts.

``python -m model.export onnx|triton|tensorrt --help``; docs/export.md. Importing this package
imports no optional dependency: ``onnx`` (and the runtimes) load only where they are used.
"""

from model.export.onnx_export import (
    DEFAULT_OPSET,
    FINAL_OUTPUTS,
    INPUT_NAMES,
    STAGE_OUTPUTS,
    InferenceGraph,
    OnnxExportConfig,
    export_onnx,
    io_names,
    read_metadata,
)

__all__ = [
    "DEFAULT_OPSET",
    "FINAL_OUTPUTS",
    "INPUT_NAMES",
    "STAGE_OUTPUTS",
    "InferenceGraph",
    "OnnxExportConfig",
    "export_onnx",
    "io_names",
    "read_metadata",
]
