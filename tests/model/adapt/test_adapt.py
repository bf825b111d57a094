"""``python -m model.adapt`` on tiny folders of pairs: weights with their lineage, resume, refusal,
the recording checks (nothing written when they fail) and the settings' checks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from model.adapt import AdaptConfig, Adapter, FolderSource, Losses, RecordingError, load_adapt_config
from model.adapt.cli import EXIT_INPUT, EXIT_REFUSED, main
from model.adapt.sources import SyntheticSource, check_source, split_source
from model.checkpoint import WeightsLineage, load_checkpoint
from model.data.datasets import SyntheticDataset
from model.data.synthetic import SyntheticConfig

SHIPPED = Path(__file__).resolve().parents[3] / "weights" / "cfnet_synthetic.fp16.pt"
SCENES = {"height": 64, "width": 128, "max_disparity": 30}


def write_pairs(root: Path, n: int, seed: int = 5, **scene: object) -> Path:
    """``n`` generated scenes as a folder of pairs (left/, right/ PNGs named by index)."""
    ds = SyntheticDataset(SyntheticConfig(**{**SCENES, **scene}), length=n, seed=seed)  # type: ignore[arg-type]
    for side in ("left", "right"):
        (root / side).mkdir(parents=True, exist_ok=True)
    for i in range(n):
        s = ds[i]
        Image.fromarray(s.left).save(root / "left" / f"{i:04d}.png")
        Image.fromarray(s.right).save(root / "right" / f"{i:04d}.png")
    return root


def tiny(tmp_path: Path, pairs: Path, **kw: object) -> list[str]:
    """Overrides of a run that takes seconds: 64×128 crops, one thread, no data worker."""
    base = {
        "weights": str(SHIPPED),
        "steps": 2,
        "crop": "[64, 128]",
        "num_threads": 1,
        "num_workers": 0,
        "log_every": 1,
        "out_dir": str(tmp_path / "run"),
        "sgbm_max_disparity": 32,
        "safety.min_pairs": 4,
        "safety.max_pairs": 1,
        "safety.heldout_fraction": 0.25,
        **kw,
    }
    return ["name=tiny", f"source={{type: folder, root: '{pairs}'}}"] + [f"{k}={v}" for k, v in base.items()]


@pytest.mark.slow
def test_adapted_weights_carry_their_lineage_and_resume_goes_on(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    pairs = write_pairs(tmp_path / "pairs", 6)
    # every loss but the replay (the refusal test runs that one) on at once: each is computed,
    # logged, and the step stays finite
    overrides = tiny(
        tmp_path, pairs, **{"losses.proxy": 0.05, "losses.anchor": 1e-4, "losses.gate_px": 3.0,
                            "safety.tolerance_photometric": 1.0, "safety.tolerance_lr": 100,
                            "safety.tolerance_sgbm": 100},
    )  # fmt: skip
    cfg = load_adapt_config(None, overrides)
    out = tmp_path / "adapted.fp16.pt"
    adapter = Adapter(cfg)
    assert (len(adapter.split.train), len(adapter.split.heldout)) == (4, 2)
    result = adapter.run(out)
    assert result is not None and out.is_file()
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2]
    terms = records[-1]["adapt"]
    assert set(terms) == {"photometric", "smoothness", "proxy", "anchor"}
    assert all(np.isfinite(v) for v in terms.values()) and terms["photometric"] > 0 and terms["anchor"] > 0
    # the file: the reference format, fp16, and the lineage in its cfnet entry
    ck = load_checkpoint(out)
    assert ck.weights_id == result.weights_id
    meta = ck.extra["cfnet"]
    assert meta["activation"] == "relu" and meta["trained_max_disparity"] == 96 and meta["step"] == 2
    assert meta["source_weights_id"] == load_checkpoint(SHIPPED).weights_id
    lineage = WeightsLineage.from_meta(meta)
    assert lineage is not None and lineage == result.lineage
    assert lineage.parent_weights_id == load_checkpoint(SHIPPED).weights_id
    assert lineage.recordings_sha256 == FolderSource(pairs).fingerprint() and "6 pairs" in lineage.recordings
    assert (lineage.pairs, lineage.heldout_pairs, lineage.steps) == (4, 2, 2)
    assert lineage.losses["proxy"]["weight"] == 0.05 and lineage.losses["photometric"]["last"] > 0
    assert lineage.settings["losses"]["gate_px"] == 3.0 and lineage.settings["crop"] == [64, 128]
    assert set(lineage.heldout_before) == {"photometric", "lr_inconsistent", "sgbm_disagree", "sgbm_pixels", "pairs"}
    assert all(v.dtype in (torch.float16, torch.int64) for v in ck.state_dict.values())
    # the predictor serves them and reports the lineage (the worker's BatchPredictor.lineage)
    from model.predictor import Predictor, PredictorConfig

    pred = Predictor(PredictorConfig(max_disparity=None, activation=None, checkpoint=str(out), num_threads=1))
    assert pred.weights_id == result.weights_id and pred.checkpoint_meta["lineage"]["steps"] == 2
    assert pred.lineage is not None and pred.lineage["parent_weights_id"] == lineage.parent_weights_id
    shipped = PredictorConfig(max_disparity=None, activation=None, checkpoint=str(SHIPPED), num_threads=1)
    assert Predictor(shipped).lineage is None
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["written"] == str(out) and report["refused"] == [] and report["cpu_s_per_step"] > 0
    # resume: the same run with more steps goes on from step 2 with what it kept (the start's score,
    # the loss windows); the step after a resume is the trainer's, bit for bit (tests/model/train)
    more = Adapter(load_adapt_config(None, [*overrides, "steps=3"]), resume="auto")
    assert (more.step, more.total_steps) == (2, 3) and more.before == adapter.before
    assert more.loss_first == adapter.loss_first and list(more._recent) == list(adapter._recent)
    # ... but not with other settings or other recordings
    with pytest.raises(ValueError, match=r"other settings \(lr\)"):
        Adapter(load_adapt_config(None, [*overrides, "lr=1.0e-3"]), resume="auto")
    (pairs / "left" / "0000.png").write_bytes((pairs / "left" / "0001.png").read_bytes())
    with pytest.raises(ValueError, match="adapts other recordings"):
        Adapter(load_adapt_config(None, overrides), resume="auto")


@pytest.mark.slow
def test_worse_weights_are_refused_and_not_written(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    torch.set_num_threads(1)
    pairs = write_pairs(tmp_path / "pairs", 4)
    out = tmp_path / "ruined.fp16.pt"
    # a learning rate 200 times too large wrecks the weights in two steps: the held-out check says so
    # (with a replayed labeled scene each step, which does not save them at that rate)
    replay = "{type: synthetic, length: 4, seed: 9, height: 64, width: 128, max_disparity: 30}"
    settings = {"lr": 0.01, "losses.replay": 0.1, "losses.replay_data": replay}
    code = main(["--out", str(out), *tiny(tmp_path, pairs, **settings)])
    assert code == EXIT_REFUSED and not out.exists()
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert records[-1]["adapt"]["replay"] > 0 and np.isfinite(records[-1]["adapt"]["replay"])
    err = capsys.readouterr().err
    assert "score worse than the start" in err and "held-out photometric rose from" in err
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["written"] is None and report["refused"]
    before, after = report["lineage"]["heldout_before"], report["lineage"]["heldout_after"]
    assert after["photometric"] > before["photometric"]


def _expect_input_error(tmp_path: Path, pairs: Path, capsys: pytest.CaptureFixture[str], message: str) -> None:
    out = tmp_path / "never.fp16.pt"
    assert main(["--out", str(out), *tiny(tmp_path, pairs)]) == EXIT_INPUT
    err = capsys.readouterr().err
    assert message in err and "nothing was written" in err, err
    assert not out.exists() and not (tmp_path / "run").exists()


def test_recording_errors_write_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pairs = write_pairs(tmp_path / "pairs", 5)
    # a corrupt image (truncated PNG)
    broken = pairs / "left" / "0003.png"
    good = broken.read_bytes()
    broken.write_bytes(good[: len(good) // 3])
    _expect_input_error(tmp_path, pairs, capsys, "cannot read")
    broken.write_bytes(good)
    # the two views of a pair of different sizes
    right = pairs / "right" / "0002.png"
    Image.fromarray(np.zeros((64, 160, 3), np.uint8)).save(right)
    _expect_input_error(tmp_path, pairs, capsys, "pair 0002: left 128x64 and right 160x64 differ in size")
    # a pair of another size than the others
    for side in ("left", "right"):
        Image.fromarray(np.zeros((96, 160, 3), np.uint8)).save(pairs / side / "0002.png")
    _expect_input_error(tmp_path, pairs, capsys, "pair 0002 is 160x96, the recording's first pair 128x64")
    # an image without its other view
    (pairs / "right" / "0002.png").unlink()
    _expect_input_error(tmp_path, pairs, capsys, "1 image(s) without the other view: 0002")
    # too short: fewer pairs than safety.min_pairs
    (pairs / "left" / "0002.png").unlink()
    (pairs / "left" / "0001.png").unlink()
    (pairs / "right" / "0001.png").unlink()
    _expect_input_error(tmp_path, pairs, capsys, "3 pair(s), too short: adaptation needs at least 4")
    # not a folder of pairs at all
    _expect_input_error(tmp_path, tmp_path / "nowhere", capsys, "needs left/ and right/ sub-folders")
    # damaged starting weights
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["--out", str(tmp_path / "x.pt"), *tiny(tmp_path, pairs), f"weights={bad}"]) == EXIT_INPUT
    assert "cannot read checkpoint" in capsys.readouterr().err and not (tmp_path / "run").exists()


def test_sources_check_split_and_fingerprint(tmp_path: Path) -> None:
    pairs = write_pairs(tmp_path / "pairs", 5)
    src = FolderSource(pairs)
    assert len(src) == 5 and src[0].disparity is None and src[0].left.shape == (64, 128, 3)
    assert check_source(src, 4, (64, 128)) == (64, 128)
    with pytest.raises(RecordingError, match="smaller than the training crop 256x128"):
        check_source(src, 4, (128, 256))
    split = split_source(src, (64, 128), 0.2)
    assert list(split.train) == [0, 1, 2, 3] and list(split.heldout) == [4]  # the tail: time order
    with pytest.raises(RecordingError, match="leave none to adapt on"):
        split_source(src, (64, 128), 0.99)
    # test-time adaptation: every pair adapted on and scored, one pair is enough
    both = split_source(src, (64, 128), 0.2, test_time=True)
    assert list(both.train) == list(both.heldout) == [0, 1, 2, 3, 4]
    one = write_pairs(tmp_path / "one", 1)
    cfg = load_adapt_config(None, [*tiny(tmp_path, one), "safety.test_time=true"])
    adapter = Adapter(cfg)
    assert list(adapter.split.train) == list(adapter.split.heldout) == [0] and len(adapter.heldout_pairs()) == 1
    with pytest.raises(RecordingError, match="too short"):
        Adapter(load_adapt_config(None, tiny(tmp_path, one)))
    # the fingerprint follows the bytes, not the names' order of listing or the folder's name
    before = src.fingerprint()
    copy = write_pairs(tmp_path / "copy", 5)
    assert FolderSource(copy).fingerprint() == before
    Image.fromarray(np.full((64, 128, 3), 7, np.uint8)).save(copy / "right" / "0004.png")
    assert FolderSource(copy).fingerprint() != before
    # the generator as a source: labels dropped, size known without reading, fingerprint of the spec
    spec = {"length": 3, "seed": 2, **SCENES}
    syn = SyntheticSource(spec)
    assert syn[1].disparity is None and syn.image_size() == (64, 128)
    assert (
        syn.fingerprint()
        == SyntheticSource(dict(spec)).fingerprint()
        != SyntheticSource({**spec, "seed": 3}).fingerprint()
    )
    from model.adapt.sources import build_source

    with pytest.raises(RecordingError, match="unknown source type 'kitti'; known: folder, rosbag2, synthetic"):
        build_source({"type": "kitti"})


def test_settings_are_checked(tmp_path: Path) -> None:
    base = {"name": "x", "weights": str(SHIPPED), "source": {"type": "folder", "root": str(tmp_path)}}
    assert AdaptConfig(**base).run_dir == Path("runs/adapt/x")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="multiples of 32"):
        AdaptConfig(**base, crop=(100, 256))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="no loss teaches anything"):
        Losses(photometric=0.0, proxy=0.0)
    with pytest.raises(ValueError, match="needs losses"):
        Losses(replay=0.5)
    with pytest.raises(ValueError, match="held out"):  # replayed scenes are training: no held-out photographs
        Losses(replay=0.5, replay_data={"type": "synthetic", "length": 2, "photo_sources": ["opencv"]})
    with pytest.raises(ValueError, match="unknown losses keys"):
        load_adapt_config(None, ["name=x", f"weights={SHIPPED}", "source={type: folder, root: .}", "losses.photo=1"])
    with pytest.raises(ValueError, match="must be a number"):
        load_adapt_config(None, ["name=x", f"weights={SHIPPED}", "source={type: folder, root: .}", "lr=fast"])
    # YAML 1.1 reads 1e-4 as text: taken as the number it means
    cfg = load_adapt_config(
        None, ["name=x", f"weights={SHIPPED}", "source={type: folder, root: .}", "losses.anchor=1e-4"]
    )
    assert cfg.losses.anchor == 1e-4
    # the measured recipe reads, and its settings are what the docs say
    recipe = load_adapt_config(Path(__file__).resolve().parents[3] / "configs" / "adapt" / "newcamera.yaml")
    assert recipe.source["photo_sources"] == ["opencv"] and recipe.crop == (128, 256)
    # ... and the command's defaults are the settings chosen there (docs/adapt.md §4)
    default = AdaptConfig(**base)  # type: ignore[arg-type]
    assert recipe.losses == default.losses
    assert (recipe.steps, recipe.lr, recipe.crop, recipe.batch_size) == (default.steps, default.lr, default.crop, 1)


def test_a_stopped_run_checkpoints_and_writes_no_weights(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    pairs = write_pairs(tmp_path / "pairs", 4)
    adapter = Adapter(load_adapt_config(None, tiny(tmp_path, pairs)))
    adapter._stop_signal = 15  # as SIGTERM sets it: the loop finishes no step and checkpoints
    out = tmp_path / "stopped.fp16.pt"
    assert adapter.run(out) is None and not out.exists()
    again = Adapter(load_adapt_config(None, tiny(tmp_path, pairs)), resume="auto")
    assert again.step == 0 and again.before == adapter.before  # the start's score was kept


def write_bag(path: Path, n: int, **kw: object) -> list[tuple[np.ndarray, np.ndarray]]:
    """A rosbag2 of ``n`` generated 64×128 scenes on the four topics, as a camera driver writes it."""
    from rosbags.rosbag2 import StoragePlugin

    from tests.recordings.support import STAMP0, write_stereo_bag

    ds = SyntheticDataset(SyntheticConfig(**SCENES), length=n, seed=5)  # type: ignore[arg-type]
    frames = [(ds[i].left, ds[i].right) for i in range(n)]
    stamps = [STAMP0 + i * 100_000_000 for i in range(n)]
    write_stereo_bag(path, StoragePlugin.MCAP, stamps, 100.0, 0.12, frames=frames, **kw)  # type: ignore[arg-type]
    return frames


def test_bag_source_reads_the_pairs_and_their_camera(tmp_path: Path) -> None:
    from model.adapt.sources import BagSource, build_source

    frames = write_bag(tmp_path / "run1", 5)
    src = build_source({"type": "rosbag2", "paths": [str(tmp_path / "run1")]})
    assert isinstance(src, BagSource) and len(src) == 5
    for i, (left, right) in enumerate(frames):  # lossless, in stamp order, no ground truth
        s = src[i]
        assert np.array_equal(s.left, left) and np.array_equal(s.right, right) and s.disparity is None
    assert "5 pairs; f 100 px, baseline 0.12 m" in src.describe()
    assert check_source(src, 4, (64, 128)) == (64, 128)
    # the fingerprint is the recording's bytes: the same bag gives the same, another bag another
    assert src.fingerprint() == BagSource(tmp_path / "run1").fingerprint()
    write_bag(tmp_path / "run2", 4)
    both = BagSource([tmp_path / "run1", tmp_path / "run2"])
    assert len(both) == 9 and both.fingerprint() != src.fingerprint()
    scratch = src._scratch
    assert scratch.is_dir()
    del src
    import gc

    gc.collect()
    assert not scratch.exists()  # the PNG copies go with the source


def test_bag_errors_are_clear_and_write_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    def adapt(bag: Path) -> str:
        out = tmp_path / "never.fp16.pt"
        args = ["--out", str(out), "--bag", str(bag), *tiny(tmp_path, tmp_path)[2:]]  # tiny()'s settings, no folder
        assert main(args) == EXIT_INPUT
        assert not out.exists() and not (tmp_path / "run").exists()
        return capsys.readouterr().err

    write_bag(tmp_path / "noinfo", 5, infos=None)
    assert "no camera_info on" in adapt(tmp_path / "noinfo")
    write_bag(tmp_path / "sizes", 5, right_size=(64, 120))
    assert "the left image is 128x64 but the right one 120x64" in adapt(tmp_path / "sizes")
    write_bag(tmp_path / "short", 3)
    assert "3 pair(s), too short" in adapt(tmp_path / "short")
    write_bag(tmp_path / "corrupt", 5)
    for f in (tmp_path / "corrupt").glob("*.mcap"):
        f.write_bytes(f.read_bytes()[:200])
    assert "not a readable bag" in adapt(tmp_path / "corrupt")
    assert "no such bag" in adapt(tmp_path / "nowhere")
    (tmp_path / "folder").mkdir()
    assert "a folder without metadata.yaml, not a rosbag2 recording" in adapt(tmp_path / "folder")
