"""The held-out suite (model/evaluate/suite.py): gross errors, overshoot and per-range EPE on known
predictions, and the suite file that ships."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model.data.types import StereoSample
from model.evaluate.suite import load_suite, main, score_set, suite_summary

REPO = Path(__file__).resolve().parents[3]


class _Pairs:
    name = "known"

    def __init__(self, gts: list[np.ndarray]) -> None:
        self.gts = gts

    def __len__(self) -> int:
        return len(self.gts)

    def __getitem__(self, i: int) -> StereoSample:
        img = np.zeros((*self.gts[i].shape, 3), np.uint8)
        return StereoSample(left=img, right=img, disparity=self.gts[i], name=str(i))


def test_scores_of_a_known_prediction() -> None:
    gt = np.full((10, 10), 10.0, np.float32)
    gt[:, 5:] = 50.0  # half the pixels at 10 px, half at 50 px
    gt[0, 0] = 0.0  # invalid: never counted

    def method(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, None]:
        pred = gt.copy()
        pred[5:, :5] += 30.0  # 25 pixels of the 10-px region 30 px too far: gross, and above GT's max
        pred[0, 0] = 99.0  # on the invalid pixel: neither an error nor an overshoot
        pred[9, 9] = 51.0  # 1 px off
        return pred, None

    s = score_set(_Pairs([gt]), method)
    valid = 99
    assert s.metrics["epe"] == pytest.approx((25 * 30 + 1) / valid)
    assert s.gross == pytest.approx(100 * 25 / valid)
    assert s.overshoot == 0.0  # 40 px < 50 + 3: inside the scene's range
    assert s.max_prediction == 99.0 and s.max_ground_truth == 50.0
    # ranges 0-15, 15-30, 30-45, 45-60, >60
    assert s.range_share == pytest.approx([100 * 49 / valid, 0, 0, 100 * 50 / valid, 0])
    assert s.range_epe[0] == pytest.approx(25 * 30 / 49) and s.range_epe[3] == pytest.approx(1 / 50)
    assert np.isnan(s.range_epe[1])

    def far(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, None]:
        return gt + 10.0, None

    assert score_set(_Pairs([gt]), far).overshoot == pytest.approx(100 * 50 / valid)  # 60 > 50 + 3
    summary = suite_summary({"a": s, "b": score_set(_Pairs([gt]), far)})
    assert summary["epe"] == pytest.approx((s.metrics["epe"] + 10.0) / 2)


def test_a_set_without_ground_truth_is_refused() -> None:
    class _NoGT(_Pairs):
        def __getitem__(self, i: int) -> StereoSample:
            img = np.zeros((8, 8, 3), np.uint8)
            return StereoSample(img, img, None, "x")

    with pytest.raises(ValueError, match="ground truth"):
        score_set(_NoGT([np.zeros((8, 8))]), lambda a, b: (a[..., 0].astype(np.float32), None))


def test_the_shipped_suite() -> None:
    """configs/suites/heldout.yaml: the three held-out sets, none of them a training stream's seed, the
    camera set textured by the held-out source only."""
    import yaml

    suite = load_suite(REPO / "configs" / "suites" / "heldout.yaml")
    assert set(suite.sets) == {"camera", "fullrange", "thin"} and suite.max_disparity == 96
    assert suite.sets["camera"]["photo_sources"] == ["opencv"]
    train_seeds = set()
    for recipe in (REPO / "configs").glob("*.yaml"):
        doc = yaml.safe_load(recipe.read_text())
        if isinstance(doc, dict) and isinstance(doc.get("train"), dict):
            train_seeds.add(doc["train"].get("seed"))
    assert not train_seeds & {spec["seed"] for spec in suite.sets.values()}


def test_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    suite = tmp_path / "suite.yaml"
    suite.write_text(
        "max_disparity: 32\nsets:\n"
        "  tiny: {type: synthetic, seed: 9, length: 1, height: 64, width: 64, max_disparity: 24}\n"
    )
    assert main(["--suite", str(suite), "--method", "sgbm", "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "| tiny | sgbm |" in out and (tmp_path / "out" / "suite.json").is_file()
    with pytest.raises(SystemExit):
        main(["--suite", str(suite), "--method", "sgbm", "--sets", "nope"])
