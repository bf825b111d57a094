"""Shared by every test package: the ``system`` marker, and the session's ONNX exports.

``@pytest.mark.system(available, reason)`` marks a test that needs a tool of the machine's (the
rule is :func:`tests.fakes.require_system`'s); ``onnx_exports`` gives :class:`tests.fakes.OnnxExports`.
Test modules import helpers from ``tests/.../fakes.py`` (or the packages' helper modules), never
from a conftest or another test module.
"""

from __future__ import annotations

import pytest

from tests.fakes import OnnxExports, require_system


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "system(available, reason): needs a tool of the machine's; skipped without it, failed in CI"
    )


def pytest_runtest_setup(item: pytest.Item) -> None:
    for mark in item.iter_markers(name="system"):
        available = mark.kwargs.get("available", mark.args[0] if mark.args else False)
        reason = mark.kwargs.get("reason", mark.args[1] if len(mark.args) > 1 else "a system tool is missing")
        require_system(bool(available), str(reason))


@pytest.fixture(scope="session")
def onnx_exports(tmp_path_factory: pytest.TempPathFactory) -> OnnxExports:
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    return OnnxExports(tmp_path_factory.mktemp("onnx"))
