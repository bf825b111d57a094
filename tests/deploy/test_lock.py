"""The lock files are the only source of package versions (requirements/check_lock.py, `make lint`).

The repository's locks match pyproject.toml; a copy of the tree whose pyproject.toml or .in file
changed without `make lock`, or whose lock lost an entry, a hash or a pin, fails the check.
The development venv itself is what requirements/dev.lock says.
"""

from __future__ import annotations

import importlib.metadata
import re
import shutil
from pathlib import Path

import pytest

from tests.deploy.support import REPO, load_check_lock

check_lock = load_check_lock()


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """The files the check reads, copied: pyproject.toml, the .in files and the locks."""
    for variant in check_lock.VARIANTS:
        for rel in (variant.lock, variant.infile):
            (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / rel, tmp_path / rel)
    shutil.copy2(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    return tmp_path


def _problems(root: Path) -> list[str]:
    return [m for v in check_lock.VARIANTS for m in check_lock.check_variant(v, root)]


def test_the_repository_locks_match_pyproject() -> None:
    assert _problems(REPO) == []
    pins, problems, digest = check_lock.parse_lock(REPO / "requirements" / "dev.lock")
    assert problems == [] and digest is not None
    # the dev lock covers every extra and the CPU torch; the images' locks share its versions
    assert str(pins["torch"]) == "2.13.0+cpu" and {"mypy", "ruff", "pytest", "onnxruntime", "grpcio-tools"} <= set(pins)
    for image in ("cpu", "gpu"):
        image_pins, _, _ = check_lock.parse_lock(REPO / "docker" / "requirements" / f"{image}.lock")
        shared = (set(image_pins) & set(pins)) - {"torch"}
        assert shared and all(image_pins[n] == pins[n] for n in shared), image


def test_a_changed_requirement_without_relocking_fails(tree: Path) -> None:
    assert _problems(tree) == []
    pyproject = tree / "pyproject.toml"
    text = pyproject.read_text()
    # a new dependency of the dev extra: no lock has it, and the dev locks' digests are stale
    pyproject.write_text(text.replace('    "types-PyYAML",\n', '    "types-PyYAML",\n    "left-pad-nowhere>=1",\n'))
    problems = _problems(tree)
    assert any("left-pad-nowhere>=1 is required but not locked" in p for p in problems), problems
    assert sum("run `make lock`" in p for p in problems) == 2, problems  # dev.lock and dev-gpu.lock
    # a tightened requirement the locked version no longer satisfies
    pins, _, _ = check_lock.parse_lock(tree / "requirements" / "dev.lock")
    pyproject.write_text(text.replace('"mypy>=1.10"', f'"mypy>{pins["mypy"]}"'))
    assert any(f"mypy=={pins['mypy']} does not satisfy" in p for p in _problems(tree))
    # the images' locks depend on [service] only: a dev-only change leaves their digests alone
    pyproject.write_text(text.replace('"ruff>=0.4"', '"ruff>=0.5"'))
    assert {p.split(" ", 1)[0] for p in _problems(tree)} == {"requirements/dev.lock", "requirements/dev-gpu.lock"}


def test_a_lock_entry_without_a_pin_or_a_hash_fails(tree: Path) -> None:
    lock = tree / "requirements" / "dev.lock"
    text = lock.read_text()
    # pip's --require-hashes refuses an entry without a hash; the check says so first
    no_hash = re.sub(r"^(mypy==\S+) \\\n(    --hash=sha256:\S+(?: \\)?\n)+", r"\1\n", text, flags=re.M)
    assert no_hash != text
    lock.write_text(no_hash)
    assert any("mypy has no sha256 hash" in p for p in _problems(tree))
    lock.write_text(text.replace("\nruff==", "\nruff>="))
    assert any("not pinned with ==" in p for p in _problems(tree))
    # an edited .in file (another torch) makes the digest stale
    lock.write_text(text)
    infile = tree / "requirements" / "dev.in"
    infile.write_text(infile.read_text().replace("torch==2.13.0+cpu", "torch==2.14.1"))
    assert any("requirements/dev.lock was compiled from other requirements" in p for p in _problems(tree))


def test_stamp_records_the_digest_the_check_wants(tree: Path) -> None:
    infile = tree / "docker" / "requirements" / "gpu.in"
    infile.write_text(infile.read_text() + "# a comment changes no requirement\n")
    assert _problems(tree) == []
    infile.write_text(infile.read_text() + "nvidia-ml-py>=13\n")
    assert _problems(tree)
    check_lock.stamp(tree / "docker" / "requirements" / "gpu.lock", tree)
    # stamped, the digest matches; the locked nvidia-ml-py must still satisfy >=13 for the check to pass
    pins, _, _ = check_lock.parse_lock(tree / "docker" / "requirements" / "gpu.lock")
    ok = pins["nvidia-ml-py"].major >= 13
    assert (_problems(tree) == []) == ok


def test_the_development_venv_is_the_lock() -> None:
    """What runs these tests was installed from requirements/dev.lock (make install)."""
    pins, _, _ = check_lock.parse_lock(REPO / "requirements" / "dev.lock")
    wrong = {}
    for name, version in pins.items():
        try:
            installed = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            wrong[name] = "missing"
            continue
        if installed != str(version):
            wrong[name] = installed
    assert not wrong, f"the venv differs from requirements/dev.lock (make install from a fresh venv): {wrong}"
