"""The test suite's own rule: shared helpers live in ``fakes.py`` (or a package's helper module)
and conftest fixtures, so no module imports a conftest or a test module (pytest collects those
itself; imported, they run twice and tie unrelated tests together)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
_TEST_MODULE = re.compile(r"(^|\.)(conftest|test_\w+)$")


def _imported(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
        elif isinstance(node, ast.Import):
            names.extend(alias.name for alias in node.names)
    return names


def test_no_module_imports_a_conftest_or_a_test_module() -> None:
    offenders = [
        f"{path.relative_to(REPO)} imports {name}"
        for folder in ("tests", "bench", "tools")
        for path in sorted((REPO / folder).rglob("*.py"))
        for name in _imported(path)
        if name.split(".")[0] == "tests" and _TEST_MODULE.search(name)
    ]
    assert offenders == [], offenders
