"""The evaluation CLI on the motorcycle pair: the table, and the files of ``--out``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from model.evaluate import main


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
