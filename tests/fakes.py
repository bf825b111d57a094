"""Helpers every test package shares: the ``system`` check, and ONNX exports made once per session.

``require_system(available, reason)`` (and the ``system`` marker of tests/conftest.py) marks a
test that needs something of the machine's rather than of the lock (Debian's nginx, prometheus
or wallpaper packages, openssl, kubectl): it skips, with the reason, where that is missing,
except under ``CFNET_TEST_REQUIRE_SYSTEM=1``, which ``.ci/run`` sets after installing them: there
a missing tool fails the test, so CI never passes by skipping what it was meant to run.

:class:`OnnxExports` (the ``onnx_exports`` fixture of tests/conftest.py): an export takes about a
minute on 2 cores, so each kind is exported at most once per session, on first use, into a
session temp dir:
  * ``random64``: random weights (seed 0), max disparity 64, Mish, final outputs only, through the
    CLI (``python -m model.export onnx``): the settings of the service tests' servers;
  * ``fixture``: the public fixture's weights (max disparity 256, Mish) with the 1/4 and 1/8 stages;
  * ``shipped``: weights/cfnet_synthetic.fp16.pt (its metadata: 96, ReLU), final outputs only.
All dynamic (batch, H, W).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: .ci/run's promise that the machine's tools are installed (see the module docstring)
REQUIRE_SYSTEM = os.environ.get("CFNET_TEST_REQUIRE_SYSTEM", "") == "1"


def require_system(available: bool, reason: str) -> None:
    """Skip the running test for ``reason`` when ``available`` is false; fail instead in CI."""
    if available:
        return
    if REQUIRE_SYSTEM:
        pytest.fail(f"CFNET_TEST_REQUIRE_SYSTEM=1 (CI), yet: {reason}", pytrace=False)
    pytest.skip(reason)


SHARED = Path(os.environ.get("CFNET_SHARED", REPO.parent / "shared")) / "cfnet"
SHIPPED = REPO / "weights" / "cfnet_synthetic.fp16.pt"


class OnnxExports:
    """Lazily made exports; ``path(kind)`` exports on first use."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self._paths: dict[str, Path] = {}

    def path(self, kind: str) -> Path:
        if kind not in self._paths:
            self._paths[kind] = getattr(self, f"_make_{kind}")(self.root / f"{kind}.onnx")
        return self._paths[kind]

    def _make_random64(self, out: Path) -> Path:
        from model.export.__main__ import main

        code = main(
            [
                "onnx",
                "--allow-random-weights",
                "--seed",
                "0",
                "--max-disparity",
                "64",
                "--activation",
                "mish",
                "--max-batch",
                "8",
                "--out",
                str(out),
            ]
        )
        assert code == 0 and out.is_file()
        return out

    def _make_fixture(self, out: Path) -> Path:
        from model.cfnet import CFNet
        from model.export import OnnxExportConfig, export_onnx

        sys.path.insert(0, str(SHARED))
        from check_fixture import fill_model

        net = CFNet()
        digest = fill_model(net)
        export_onnx(
            net.eval(),
            out,
            OnnxExportConfig(with_stages=True, max_side=1024, max_batch=8),
            weights_id=f"fixture-{digest[:12]}",
        )
        return out

    def _make_shipped(self, out: Path) -> Path:
        from model.export.__main__ import main

        assert (
            main(["onnx", "--checkpoint", str(SHIPPED), "--max-side", "1024", "--max-batch", "8", "--out", str(out)])
            == 0
        )
        return out
