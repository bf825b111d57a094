"""The evaluation CLI on the motorcycle pair, SGBM sanity on synthetic scenes, visual helpers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from model.data import SyntheticConfig, SyntheticDataset
from model.evaluate import SGBMMatcher, error_colors, evaluate, fill_invalid_background, main


def test_fill_invalid_background_by_hand() -> None:
    d = np.array([[5.0, 0.0, 0.0, 2.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0]], np.float32)
    valid = d > 0
    out = fill_invalid_background(d, valid)
    np.testing.assert_array_equal(out, [[5, 2, 2, 2, 2], [0, 0, 0, 0, 0]])


def test_error_colors_thresholds() -> None:
    gt = np.array([[10.0, 10.0, 0.0]])
    img = error_colors(np.array([[10.0, 70.0, 5.0]]), gt)  # min(60 / 3, 20 * 60 / 10) = 20: top bin
    assert tuple(img[0, 0]) == (49, 54, 149) and tuple(img[0, 1]) == (165, 0, 38) and tuple(img[0, 2]) == (0, 0, 0)


def test_sgbm_matches_synthetic_scenes() -> None:
    ds = SyntheticDataset(SyntheticConfig(height=128, width=256, max_disparity=48), length=3, seed=1000)
    (res,) = evaluate(ds, {"sgbm": SGBMMatcher(max_disparity=48)})
    assert len(res.per_image) == 3
    assert res.pooled["bad3"] < 50.0, res.pooled  # classical matching works on the generated pairs
    assert res.sparsification is None  # SGBM has no uncertainty


def test_summary_reports_pixel_locking(tmp_path: Path) -> None:
    from model.evaluate import _write_outputs

    ds = SyntheticDataset(SyntheticConfig(height=64, width=128, max_disparity=48), length=2, seed=1000)

    def integer(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, None]:
        return np.full(left.shape[:2], 12.0, np.float32), None

    def half_way(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, None]:
        return np.full(left.shape[:2], 12.5, np.float32), None

    locked, between = evaluate(ds, {"integer": integer, "half": half_way})
    assert locked.pixel_locking["locking"] == 1.0 and locked.pixel_locking["near_even"] == 1.0
    assert locked.pixel_locking["pixels"] == locked.pooled["pixels"] == 2 * 64 * 128
    assert between.pixel_locking["locking"] == 0.0 and between.pixel_locking["histogram"][5] == 1.0
    _write_outputs([locked, between], tmp_path, {})
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [m["pixel_locking"]["locking"] for m in summary["methods"]] == [1.0, 0.0]


@pytest.mark.slow
def test_cli_on_motorcycle_prints_table(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ev"
    rc = main(
        [
            "--data",
            "motorcycle",
            "--data-arg",
            "scale=0.2",
            "--method",
            "sgbm",
            "--method",
            "random",
            "--max-disparity",
            "32",
            "--threads",
            "1",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "dataset motorcycle" in text and "sgbm(b5)" in text and "cfnet-random(seed0)" in text
    assert "EPE px" in text and "sparsification" in text
    summary = json.loads((out / "summary.json").read_text())
    sgbm = next(m for m in summary["methods"] if m["method"].startswith("sgbm"))
    assert sgbm["pooled"]["epe"] < 3.0  # SGBM is a sound baseline on the real pair
    rows = (out / "per_image.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("method,pair")
    assert len((out / "sparsification.csv").read_text().splitlines()) == 1 + 9
    assert (out / "error_maps" / "sgbm_b5" / "motorcycle.png").is_file()
