"""The lock files against pyproject.toml: what `make lint` checks and what `make lock` stamps.

Four lock files come from pyproject.toml (requirements/lock.sh writes them with uv):

    requirements/dev.lock        [dev] (every extra) + requirements/dev.in   development and CI
    requirements/dev-gpu.lock    [dev] + requirements/dev-gpu.in (CUDA torch)  a GPU development host
    docker/requirements/cpu.lock [service] + docker/requirements/cpu.in      the CPU image
    docker/requirements/gpu.lock [service] + docker/requirements/gpu.in      the GPU image

Each carries, in its header, the sha256 of the requirements it was compiled from (the variant's
closure of pyproject requirements, expanded through self-referencing extras, plus its .in file).
``check`` fails when

* that digest differs from today's pyproject.toml and .in file (a requirement was added, removed
  or changed without `make lock`);
* a requirement of the closure is missing from the lock, or the locked version does not satisfy it;
* an entry is not pinned with ``==`` or has no sha256 hash (pip's --require-hashes would refuse it).

``stamp`` writes the digest line (lock.sh calls it after uv), and ``constraints`` prints a lock's
pins without hashes, for the few places that install through a build step (a wheel of this tree)
and can only be constrained, not hash-checked. Standard library plus ``packaging``.

    python requirements/check_lock.py check
    python requirements/check_lock.py stamp requirements/dev.lock
    python requirements/check_lock.py constraints requirements/dev.lock > constraints.txt
"""

from __future__ import annotations

import argparse
import hashlib
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import tomllib
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parent.parent
DIGEST_PREFIX = "# requirements-sha256: "
#: The platform the locks are compiled for (lock.sh: --python-version 3.11, x86_64 manylinux).
MARKER_ENV = {
    "python_version": "3.11",
    "python_full_version": "3.11.7",
    "sys_platform": "linux",
    "platform_system": "Linux",
    "platform_machine": "x86_64",
    "os_name": "posix",
    "implementation_name": "cpython",
    "platform_python_implementation": "CPython",
}


@dataclass(frozen=True)
class Variant:
    """One lock file and what it is compiled from."""

    lock: str
    extras: tuple[str, ...]
    infile: str
    #: [build-system] requires belong to the lock (the dev install builds without isolation)
    build_requires: bool


VARIANTS = (
    Variant("requirements/dev.lock", ("dev",), "requirements/dev.in", True),
    Variant("requirements/dev-gpu.lock", ("dev",), "requirements/dev-gpu.in", True),
    Variant("docker/requirements/cpu.lock", ("service",), "docker/requirements/cpu.in", False),
    Variant("docker/requirements/gpu.lock", ("service",), "docker/requirements/gpu.in", False),
)


class LockError(Exception):
    """A lock file that does not match its inputs."""


def _in_requirements(path: Path) -> list[Requirement]:
    reqs = []
    for raw in path.read_text().splitlines():
        line = raw.split("#", 1)[0].strip()
        if line:
            reqs.append(Requirement(line))
    return reqs


def requirements_of(variant: Variant, root: Path = ROOT) -> list[Requirement]:
    """The variant's requirements: project dependencies and the extras' closure, build requires, .in."""
    project = tomllib.loads((root / "pyproject.toml").read_text())
    name = canonicalize_name(project["project"]["name"])
    optional: dict[str, list[str]] = project["project"].get("optional-dependencies", {})
    out = [Requirement(r) for r in project["project"].get("dependencies", [])]
    seen: set[str] = set()
    todo = list(variant.extras)
    while todo:
        extra = todo.pop()
        if extra in seen:
            continue
        if extra not in optional:
            raise LockError(f"pyproject.toml has no extra [{extra}]")
        seen.add(extra)
        for spec in optional[extra]:
            req = Requirement(spec)
            if canonicalize_name(req.name) == name:  # "cfnet-service[client,service]": more extras
                todo.extend(sorted(req.extras))
            else:
                out.append(req)
    if variant.build_requires:
        out.extend(Requirement(r) for r in project.get("build-system", {}).get("requires", []))
    out.extend(_in_requirements(root / variant.infile))
    return [r for r in out if r.marker is None or r.marker.evaluate(MARKER_ENV)]


def digest_of(variant: Variant, root: Path = ROOT) -> str:
    lines = sorted({str(r) for r in requirements_of(variant, root)})
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()


_ENTRY = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)(\[[^\]]*\])?==(\S+)")


def parse_lock(path: Path) -> tuple[dict[str, Version], list[str], str | None]:
    """(pins by canonical name, problems with entries, recorded digest or None)."""
    pins: dict[str, Version] = {}
    problems: list[str] = []
    recorded = None
    current: str | None = None
    hashed: dict[str, bool] = {}
    for line in path.read_text().splitlines():
        if line.startswith(DIGEST_PREFIX):
            recorded = line[len(DIGEST_PREFIX) :].split()[0]
            continue
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if not line[0].isspace():
            m = _ENTRY.match(stripped)
            if m is None:
                problems.append(f"{path.name}: not pinned with ==: {stripped!r}")
                current = None
                continue
            current = canonicalize_name(m.group(1))
            pins[current] = Version(m.group(3))
            hashed[current] = "--hash=sha256:" in stripped
        elif current is not None and "--hash=sha256:" in stripped:
            hashed[current] = True
    problems += [f"{path.name}: {name} has no sha256 hash" for name, ok in hashed.items() if not ok]
    return pins, problems, recorded


def check_variant(variant: Variant, root: Path = ROOT) -> list[str]:
    path = root / variant.lock
    if not path.is_file():
        return [f"{variant.lock} is missing: run `make lock`"]
    pins, problems, recorded = parse_lock(path)
    want = digest_of(variant, root)
    if recorded is None:
        problems.append(f"{variant.lock} records no requirements digest: run `make lock`")
    elif recorded != want:
        problems.append(
            f"{variant.lock} was compiled from other requirements than pyproject.toml {list(variant.extras)} + "
            f"{variant.infile} now hold (digest {recorded[:12]} != {want[:12]}): run `make lock`"
        )
    for req in requirements_of(variant, root):
        name = canonicalize_name(req.name)
        if name not in pins:
            problems.append(f"{variant.lock}: {req} is required but not locked")
        elif not req.specifier.contains(pins[name], prereleases=True):
            problems.append(f"{variant.lock}: {name}=={pins[name]} does not satisfy {req}")
    return problems


def stamp(lock: Path, root: Path = ROOT) -> None:
    rel = lock.resolve().relative_to(root).as_posix()
    variant = next((v for v in VARIANTS if v.lock == rel), None)
    if variant is None:
        raise LockError(f"{rel} is not one of the project's lock files")
    lines = [line for line in lock.read_text().splitlines() if not line.startswith(DIGEST_PREFIX)]
    # after the leading comment block, before the first entry
    at = next((i for i, line in enumerate(lines) if not line.startswith("#")), len(lines))
    what = f"pyproject.toml {list(variant.extras)} + {variant.infile}"
    lines.insert(at, f"{DIGEST_PREFIX}{digest_of(variant, root)} (the requirements of {what})")
    lock.write_text("\n".join(lines) + "\n")


def constraints(lock: Path, exclude: tuple[str, ...] = ()) -> str:
    pins, _, _ = parse_lock(lock)
    skip = {canonicalize_name(n) for n in exclude}
    return "".join(f"{name}=={version}\n" for name, version in sorted(pins.items()) if name not in skip)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("check", help="every lock against pyproject.toml (exit 1 on any disagreement)")
    s = sub.add_parser("stamp", help="write the requirements digest into a lock file")
    s.add_argument("lock", type=Path)
    c = sub.add_parser("constraints", help="a lock's pins as a constraints file (no hashes)")
    c.add_argument("lock", type=Path)
    c.add_argument("--exclude", action="append", default=[], help="leave this package out (repeatable)")
    a = p.parse_args(argv)
    try:
        if a.cmd == "stamp":
            stamp(a.lock)
            return 0
        if a.cmd == "constraints":
            sys.stdout.write(constraints(a.lock, tuple(a.exclude)))
            return 0
        problems = [msg for v in VARIANTS for msg in check_variant(v)]
    except LockError as e:
        sys.stderr.write(f"lock check: {e}\n")
        return 1
    for msg in problems:
        sys.stderr.write(f"lock check: {msg}\n")
    if not problems:
        sys.stdout.write(f"lock check: {len(VARIANTS)} lock files match pyproject.toml\n")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
