"""The training command line: ``python -m model.train [train|export]``, the flags the docs and the
long runs use (a run is restarted with the same command line it was started with)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from model.checkpoint import load_checkpoint
from model.train.cli import main, parse_args
from tests.model.train.fakes import TINY


def test_train_is_the_default_subcommand() -> None:
    line = ["--config", "configs/photo_cpu_r3.yaml", "--resume", "auto", "max_steps=5", "train.height=64"]
    for argv in (line, ["train", *line]):
        a = parse_args(argv)
        assert (a.command, a.config, a.resume) == ("train", "configs/photo_cpu_r3.yaml", "auto")
        assert a.overrides == ["max_steps=5", "train.height=64"]
    a = parse_args([])
    assert a.command == "train" and a.config is None and a.resume is None and a.overrides == []


def test_export_flags() -> None:
    a = parse_args(["export", "--ckpt", "runs/x/checkpoint_000010.ckpt", "--out", "w.pt"])
    assert (a.command, a.ckpt, a.out, a.dtype) == ("export", "runs/x/checkpoint_000010.ckpt", "w.pt", "fp16")
    assert parse_args(["export", "--ckpt", "c", "--out", "o", "--dtype", "bf16"]).dtype == "bf16"
    with pytest.raises(SystemExit):
        parse_args(["export", "--out", "o"])  # --ckpt is required
    with pytest.raises(SystemExit):
        parse_args(["export", "--ckpt", "c", "--out", "o", "--dtype", "int8"])


@pytest.mark.slow
def test_train_then_export_through_main(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    recipe = tmp_path / "tiny.yaml"
    spec = {
        "name": "tiny", "train": dict(TINY), "augment": None, "max_disparity": 64, "activation": "relu",
        "max_steps": 5, "num_workers": 0, "num_threads": 1, "checkpoint_minutes": 1e9, "val_every": 1000,
    }  # fmt: skip
    recipe.write_text(yaml.safe_dump(spec))
    run = tmp_path / "run"
    assert main(["--config", str(recipe), "--resume", "auto", "max_steps=1", f"out_dir={run}"]) == 0
    ck = run / "checkpoint_000001.ckpt"
    assert ck.is_file() and load_checkpoint(ck).extra["trainer"]["step"] == 1
    out = tmp_path / "w.fp16.pt"
    assert main(["export", "--ckpt", str(ck), "--out", str(out)]) == 0
    loaded = load_checkpoint(out)
    assert f"{out}: weights id {loaded.weights_id}" in capsys.readouterr().out
    assert loaded.extra["cfnet"]["activation"] == "relu" and loaded.extra["cfnet"]["step"] == 1


def test_python_dash_m_runs_the_package() -> None:
    done = subprocess.run([sys.executable, "-m", "model.train", "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "export" in done.stdout and "train" in done.stdout
