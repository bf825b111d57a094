"""Shared fixtures for the model tests: the reference's shared files and a small device choice."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch

SHARED = Path(os.environ.get("CFNET_SHARED", Path(__file__).resolve().parents[3] / "shared")) / "cfnet"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not (SHARED / "state_dict_manifest.json").is_file():
        pytest.fail(f"the reference files are missing at {SHARED} (set CFNET_SHARED)")
    return SHARED


@pytest.fixture(scope="session")
def manifest(shared_dir: Path) -> list[dict]:
    return json.loads((shared_dir / "state_dict_manifest.json").read_text())["keys"]


@pytest.fixture(autouse=True)
def _threads() -> None:
    # Two intra-op threads, as the fixture and the benchmarks use; see ARCHITECTURE.md §16.11. Set
    # before every test: other tests build predictors with num_threads=1, which is process-global.
    torch.set_num_threads(int(os.environ.get("CFNET_TEST_THREADS", "2")))


@pytest.fixture(scope="session")
def device() -> torch.device:
    return torch.device(os.environ.get("CFNET_TEST_DEVICE", "cpu"))
