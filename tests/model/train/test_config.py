"""Training configuration: the step schedule, recipes with overrides, every shipped recipe, validation."""

from __future__ import annotations

from pathlib import Path

import pytest

from model.train import StepSchedule, load_config
from tests.model.train.fakes import tiny_config


def test_step_schedule_reference_semantics() -> None:
    s = StepSchedule.parse(1e-3, "12,16,18,20:2")
    assert s.lr(0) == 1e-3 and s.lr(11.9) == 1e-3
    assert s.lr(12) == pytest.approx(5e-4) and s.lr(16) == pytest.approx(2.5e-4) and s.lr(19) == pytest.approx(1.25e-4)
    assert StepSchedule.parse(1e-3, "300:10").lr(300) == pytest.approx(1e-4)
    assert StepSchedule.parse(1e-3, "").lr(1e9) == 1e-3
    with pytest.raises(ValueError):
        StepSchedule.parse(1e-3, "12,16")


def test_load_config_with_overrides(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("name: x\nmax_steps: 5\ntrain: {type: synthetic, length: 3}\n")
    cfg = load_config(p, ["batch_size=4", "train.height=64", "augment.crop=[32,64]"])
    assert cfg.batch_size == 4 and cfg.train["height"] == 64 and cfg.train["length"] == 3
    aug = cfg.augment_config()
    assert aug is not None and aug.crop == (32, 64)
    with pytest.raises(ValueError, match="unknown config keys"):
        load_config(p, ["bogus=1"])
    with pytest.raises(ValueError, match="exactly one"):
        load_config(p, ["epochs=3"])


def _dataset_types(spec: dict[str, object]) -> list[str]:
    if spec["type"] == "concat":
        parts = spec["parts"]
        assert isinstance(parts, list)
        return [t for part in parts for t in _dataset_types(part)]
    return [str(spec["type"])]


def test_repo_recipes_parse() -> None:
    """Every recipe in configs/ is one a run can start from: its own run folder (named after the
    file, so two recipes never share runs/<name>), a search range the network takes, a schedule that
    parses, an augmentation that builds, known dataset types, and synthetic data that renders."""
    import yaml

    from model.data.datasets import _BUILDERS, build_dataset

    paths = sorted(Path("configs").glob("*.yaml"))
    assert len(paths) >= 6, paths
    for path in paths:
        cfg = load_config(path)
        assert cfg.name == yaml.safe_load(path.read_text())["name"] == path.stem, path
        assert cfg.max_disparity % 32 == 0 and cfg.max_disparity >= 32, path
        schedule = StepSchedule.parse(cfg.lr, cfg.lr_schedule)
        assert 0 < schedule.lr(1e9) <= schedule.lr(0) == cfg.lr, path
        cfg.augment_config()
        for spec in (cfg.train, cfg.val, cfg.monitor):
            if spec is None:
                continue
            assert set(_dataset_types(spec)) <= {"synthetic", *_BUILDERS}, (path, spec)
            if spec["type"] == "synthetic":
                gt = build_dataset({**spec, "length": 1})[0].disparity
                assert gt is not None and gt.shape == (spec.get("height", 128), spec.get("width", 256)), path
                assert float(gt.min()) > 0 and float(gt.max()) < cfg.max_disparity, path


def test_subpixel_config_is_validated(tmp_path: Path) -> None:
    assert tiny_config(tmp_path).subpixel_weight == 0.0 and tiny_config(tmp_path).subpixel_stages == ["s2"]
    with pytest.raises(ValueError, match="subpixel_weight"):
        tiny_config(tmp_path, subpixel_weight=-0.1)
    with pytest.raises(ValueError, match="subpixel_stages"):
        tiny_config(tmp_path, subpixel_stages=["s4"])
    with pytest.raises(ValueError, match="subpixel_stages"):
        tiny_config(tmp_path, subpixel_stages=[])
