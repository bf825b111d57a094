"""The evaluation loop's pixel locking, as the summary reports it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from model.data import SyntheticConfig, SyntheticDataset
from model.evaluate import evaluate


def test_summary_reports_pixel_locking(tmp_path: Path) -> None:
    from model.evaluate.report import write_outputs

    ds = SyntheticDataset(SyntheticConfig(height=64, width=128, max_disparity=48), length=2, seed=1000)

    def integer(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, None]:
        return np.full(left.shape[:2], 12.0, np.float32), None

    def half_way(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, None]:
        return np.full(left.shape[:2], 12.5, np.float32), None

    locked, between = evaluate(ds, {"integer": integer, "half": half_way})
    assert locked.pixel_locking["locking"] == 1.0 and locked.pixel_locking["near_even"] == 1.0
    assert locked.pixel_locking["pixels"] == locked.pooled["pixels"] == 2 * 64 * 128
    assert between.pixel_locking["locking"] == 0.0 and between.pixel_locking["histogram"][5] == 1.0
    write_outputs([locked, between], tmp_path, {})
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [m["pixel_locking"]["locking"] for m in summary["methods"]] == [1.0, 0.0]
