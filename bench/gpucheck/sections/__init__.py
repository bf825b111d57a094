"""The GPU check's sections, one function each, in the order the runner runs them.

A section is ``fn(cfg, part)``: ``cfg`` the runner's settings (:func:`gpucheck.runner.config`),
``part`` the :class:`~gpucheck.sections.common.Part` it saves its rows and data to as it goes. Each
runs in a child process of its own; the modules import torch and the model only inside the
functions, so the runner and the report never load them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from gpucheck.sections.common import Part
from gpucheck.sections.compile import compile_one, section_compile
from gpucheck.sections.environment import section_env
from gpucheck.sections.external import section_service, section_tensorrt
from gpucheck.sections.forward import section_accuracy, section_forward, section_throughput
from gpucheck.sections.gpu_tests import section_tests

__all__ = ["SECTIONS", "SECTION_FUNCS", "Part", "compile_one"]

SECTIONS = ("env", "tests", "forward", "accuracy", "throughput", "service", "compile", "tensorrt")


SECTION_FUNCS: dict[str, Callable[[dict[str, Any], Part], None]] = {
    "env": section_env, "tests": section_tests, "forward": section_forward, "accuracy": section_accuracy,
    "throughput": section_throughput,
    "service": section_service, "compile": section_compile, "tensorrt": section_tensorrt,
}  # fmt: skip
