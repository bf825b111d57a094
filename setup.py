"""The package's one build step (metadata and dependencies are in pyproject.toml): the gRPC stubs.

The stubs of ``proto/`` are generated, never committed. A wheel (``pip install .``,
``pip install '.[client]'``, ``python -m build``) gets them from this build step, with the
grpcio-tools of ``[build-system] requires``, so the installed package imports
``service.pb.cfnet.v1`` without grpcio-tools and without ``proto/``. An editable install
(``make install``) generates them in the source tree instead, as ``python -m service.proto_gen``
does (which also regenerates them there whenever ``proto/`` changes).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


def _proto_gen() -> ModuleType:
    """service/proto_gen.py by its path (standard library only; the package need not be importable)."""
    name = "_cfnet_build_proto_gen"
    spec = importlib.util.spec_from_file_location(name, ROOT / "service" / "proto_gen.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


class BuildPyWithStubs(build_py):
    """build_py, then the stubs into the build tree (or, editable, into the source tree)."""

    def run(self) -> None:
        super().run()
        proto_gen = _proto_gen()
        if self.editable_mode:
            proto_gen.ensure_stubs()
            return
        out = Path(self.build_lib)
        files = proto_gen.generate(out_root=out, proto_root=ROOT / "proto")
        (out / "service" / "pb" / ".proto.sha256").write_text(proto_gen.stamp_value())
        self.announce(f"generated {len(files)} gRPC stub file(s) into {out}", level=2)


setup(cmdclass={"build_py": BuildPyWithStubs})
