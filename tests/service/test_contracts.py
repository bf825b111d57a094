"""The house's import contracts (pyproject.toml [tool.importlinter], run by make lint) hold, and
docs/ARCHITECTURE.md's picture is the one the code's imports draw."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from tests.service.helpers import REPO


def test_the_import_contracts_are_kept() -> None:
    pytest.importorskip("importlinter")
    lint_imports = shutil.which("lint-imports", path=str(REPO / ".venv" / "bin")) or shutil.which(
        "lint-imports", path=str(sys.prefix + "/bin")
    )
    assert lint_imports is not None, "import-linter is installed but its lint-imports command is not found"
    done = subprocess.run([lint_imports], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "0 broken" in done.stdout, done.stdout


def test_the_architecture_picture_is_current() -> None:
    pytest.importorskip("grimp")
    done = subprocess.run(
        [sys.executable, "tools/import_graph.py", "--check"], cwd=REPO, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
