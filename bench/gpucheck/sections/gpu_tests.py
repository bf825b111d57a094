"""The ``tests`` section: ``pytest -m gpu`` over the test files that hold GPU tests, case by case."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from gpucheck import REPO
from gpucheck.sections.common import Part

__all__ = ["GPU_TEST_FILES", "section_tests"]

#: Files holding ``gpu``-marked tests (pytest -m gpu runs only those tests).
GPU_TEST_FILES = (
    "tests/model/test_predictor.py",
    "tests/model/test_cuda_runner.py",
    "tests/model/test_export.py",
    "tests/service/test_gpu_metrics.py",
    "tests/service/workers/test_gpu_worker.py",
)


def section_tests(cfg: dict[str, Any], part: Part) -> None:
    import xml.etree.ElementTree as ET

    wanted = os.environ.get("GPU_CHECK_TEST_FILES", " ".join(GPU_TEST_FILES)).split()
    files = [f for f in wanted if (REPO / f).is_file()]
    with tempfile.TemporaryDirectory() as tmp:
        junit = Path(tmp) / "junit.xml"
        cmd = [sys.executable, "-m", "pytest", "-q", "-m", "gpu", "-rA", "-p", "no:cacheprovider",
               "--continue-on-collection-errors", f"--junitxml={junit}", *files]  # fmt: skip
        env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
        if cfg["device"].startswith("cuda"):
            env.setdefault("CFNET_TEST_DEVICE", cfg["device"])
        t0 = time.perf_counter()
        done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
        part.data.update(command=" ".join(cmd[1:]), returncode=done.returncode, pytest_s=time.perf_counter() - t0)
        print(done.stdout[-20000:], done.stderr[-5000:], sep="\n", flush=True)
        cases: list[dict[str, str]] = []
        if junit.is_file():
            for case in ET.parse(junit).getroot().iter("testcase"):
                name = f"{case.get('classname', '')}::{case.get('name', '')}"
                outcome, detail = "passed", ""
                for child in case:
                    if child.tag in ("failure", "error", "skipped"):
                        outcome = {"failure": "failed", "error": "error", "skipped": "skipped"}[child.tag]
                        detail = (child.get("message") or child.text or "")[:500]
                cases.append({"test": name, "outcome": outcome, "detail": detail})
        counts: dict[str, int] = {}
        for c in cases:
            counts[c["outcome"]] = counts.get(c["outcome"], 0) + 1
        part.data.update(counts=counts, cases=cases, summary=(done.stdout.strip().splitlines() or [""])[-1])
        part.save()
