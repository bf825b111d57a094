"""The trainer: a few steps lower the loss, resume is bit-exact, export loads back, workers and signals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from model.checkpoint import load_checkpoint, load_into
from model.preprocess import to_normalized_tensor
from model.train import Trainer, export_weights, find_latest_checkpoint, load_config
from tests.model.train.fakes import TINY, tiny_config


@pytest.mark.slow
def test_few_steps_lower_the_loss_and_resume_is_exact(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    # one fixed scene: a few Adam steps must fit it markedly better
    tr = Trainer(tiny_config(tmp_path, max_steps=12, checkpoint_every=10))
    batch = next(tr._loader())
    losses = [tr.train_step(batch)[0] for _ in range(12)]
    assert min(losses[-3:]) < 0.6 * losses[0], losses

    # resume: a run that checkpoints at step 2 continues with the same step-3 loss, bit for bit
    cfg = tiny_config(
        tmp_path / "b",
        max_steps=3,
        checkpoint_every=2,
        keep_checkpoints=5,
        train={**TINY, "length": 50},
        augment={
            "crop": [64, 128],
            "occlusion_prob": 0.5,
            "occlusion_row_half": [5, 15],
            "occlusion_col_half": [5, 15],
        },
    )
    first = Trainer(cfg)
    first.fit(max_new_steps=2)  # saves checkpoint_000002
    step3 = first.train_step(next(first._loader()))[0]
    ck = find_latest_checkpoint(cfg.run_dir)
    assert ck is not None and ck.name == "checkpoint_000002.ckpt"
    again = Trainer(cfg, resume="auto")
    assert again.step == 2
    assert again.train_step(next(again._loader()))[0] == step3

    # the checkpoint is in the reference format
    raw = torch.load(ck, map_location="cpu", weights_only=True)
    assert set(raw) >= {"epoch", "model", "optimizer", "trainer"}
    assert all(k.startswith("module.") for k in raw["model"])

    # export: fp16, reference format, loads back into CFNet
    out = tmp_path / "w.fp16.pt"
    export_weights(ck, out)
    loaded = load_checkpoint(out)
    assert loaded.extra["cfnet"]["activation"] == "relu"
    assert all(v.dtype in (torch.float16, torch.int64) for v in loaded.state_dict.values())
    from model.cfnet import CFNet
    from model.config import CFNetConfig

    load_into(CFNet(CFNetConfig(max_disparity=64, activation="relu")), loaded.state_dict)


@pytest.mark.slow
def test_relu_to_mish_switch_keeps_weights(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    tr = Trainer(tiny_config(tmp_path, max_steps=2, switch_to_mish_at=1))
    tr.fit()
    assert tr.activation == "mish" and tr.net.config.activation == "mish"  # type: ignore[union-attr]
    ck = find_latest_checkpoint(tr.cfg.run_dir)
    assert ck is not None
    assert load_checkpoint(ck).extra["trainer"]["activation"] == "mish"
    before = {k: v.clone() for k, v in tr.net.state_dict().items()}
    tr.switch_to_mish()  # same layout: a state dict moves between activations unchanged
    for k, v in tr.net.state_dict().items():
        assert torch.equal(v, before[k])


def test_cpu_bf16_autocast_and_monitor_are_logged(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """bf16 autocast where the CPU runs bf16 natively; elsewhere (AVX2 only, or oneDNN capped below
    bf16, which this test sets where the CPU has it, so both branches run on every CPU kind in
    turn) the run trains in fp32, with a warning. The monitor is logged either way."""
    import json

    from model.precision import cpu_bf16_native
    from model.train.trainer import _autocast_dtype

    assert _autocast_dtype(torch.device("cpu"), "bf16") is torch.bfloat16
    assert _autocast_dtype(torch.device("cpu"), "fp32") is None
    with pytest.raises(ValueError, match="fp16 needs CUDA"):
        _autocast_dtype(torch.device("cpu"), "fp16")
    torch.set_num_threads(1)
    if cpu_bf16_native():
        tr = Trainer(tiny_config(tmp_path / "native", max_steps=1, precision="bf16", val=None))
        assert tr.autocast_dtype is torch.bfloat16
        loss, terms = tr.train_step(next(tr._loader()))
        assert np.isfinite(loss) and len(terms) == 9
        # master weights and Adam state stay fp32 under autocast
        assert all(p.dtype == torch.float32 for p in tr.net.parameters())
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    tr = Trainer(tiny_config(tmp_path, max_steps=2, precision="bf16", monitor=dict(TINY), monitor_every=2, val=None))
    assert tr.autocast_dtype is None  # not native: fp32
    tr.fit()
    assert all(p.dtype == torch.float32 for p in tr.net.parameters())
    records = [json.loads(line) for line in (tr.run_dir / "metrics.jsonl").read_text().splitlines()]
    monitors = [r for r in records if "monitor" in r]
    assert len(monitors) == 1 and monitors[0]["step"] == 2
    assert monitors[0]["monitor"]["pixels"] == 64 * 128 and monitors[0]["monitor"]["epe"] > 0


def _worker_survives_sigterm(queue: object) -> None:
    import os
    import signal as sig

    from model.train.trainer import _data_worker_init

    _data_worker_init(0)
    os.kill(os.getpid(), sig.SIGTERM)  # a group-wide SIGTERM reaches the data workers too
    queue.put(torch.get_num_threads())  # type: ignore[attr-defined]


def test_data_workers_leave_sigterm_to_the_trainer() -> None:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_worker_survives_sigterm, args=(q,))
    p.start()
    p.join(120)
    assert p.exitcode == 0 and q.get(timeout=5) == 1


@pytest.mark.slow
def test_subpixel_weight_zero_is_the_reference_step_bit_for_bit(tmp_path: Path) -> None:
    """With the default (weight 0) a Trainer step is the reference loss and its Adam step exactly, and
    the distributions are never asked for; with a weight, the term is added and logged."""
    import json

    from model.losses import cfnet_loss, subpixel_loss

    torch.set_num_threads(1)
    tr = Trainer(tiny_config(tmp_path / "a", max_steps=1))
    batch = next(tr._loader())

    def _no_extra(*args: object) -> None:
        raise AssertionError("the distributions were computed with subpixel_weight 0")

    tr.net.forward_train_with_distributions = _no_extra  # type: ignore[method-assign,assignment]
    # the reference step by hand on copies of the same network and optimizer state
    import copy

    ref_net = copy.deepcopy(tr.net)
    ref_opt = torch.optim.Adam(ref_net.parameters(), lr=1e-3, betas=(0.9, 0.999), weight_decay=0.0)
    left = to_normalized_tensor(batch["left"])
    right = to_normalized_tensor(batch["right"])
    ref_loss = cfnet_loss(ref_net.forward_train(left, right), batch["disparity"], 64)
    ref_loss.backward()
    ref_opt.step()
    loss, terms = tr.train_step(batch)
    assert loss == float(ref_loss.detach()) and len(terms) == 9 and tr.last_subpixel == {}
    for (name, p), q in zip(tr.net.named_parameters(), ref_net.parameters(), strict=True):
        assert torch.equal(p, q), name

    # weight 0.5 on both stages: loss = reference + 0.5·(s2 + s3), from the same starting weights
    w = Trainer(
        tiny_config(tmp_path / "b", max_steps=1, subpixel_weight=0.5, subpixel_stages=["s2", "s3"], log_every=1)
    )
    gt = batch["disparity"]
    with torch.no_grad():
        out = copy.deepcopy(w.net).forward_train_with_distributions(left, right)
        expected_sub = {
            s: float(subpixel_loss(d.logits, d.planes, gt, d.scale, 64)) for s, d in (("s2", out.s2), ("s3", out.s3))
        }
        expected = float(cfnet_loss(out.disparities, gt, 64)) + 0.5 * sum(expected_sub.values())
    w.fit()
    assert w.last_subpixel == pytest.approx(expected_sub, rel=1e-5) and all(v > 0 for v in expected_sub.values())
    record = json.loads((w.run_dir / "metrics.jsonl").read_text().splitlines()[0])
    assert record["loss"] == pytest.approx(expected, rel=1e-5) and record["subpixel"] == w.last_subpixel
    assert len(record["terms"]) == 9


@pytest.mark.slow
def test_resume_of_a_checkpoint_without_the_subpixel_keys_is_exact(tmp_path: Path) -> None:
    """A checkpoint written before the sub-pixel keys existed (the running photo_cpu_r3's), resumed
    from a recipe without them, continues bit for bit; with the term on, resuming is exact too."""
    import yaml

    torch.set_num_threads(1)
    for weight in (0.0, 0.7):
        run = tmp_path / f"w{weight}"
        spec = {
            "name": "tiny",
            "out_dir": str(run),
            "train": {**TINY, "length": 50},
            "augment": None,
            "max_disparity": 64,
            "activation": "relu",
            "max_steps": 3,
            "num_workers": 0,
            "num_threads": 1,
            "checkpoint_every": 2,
            "checkpoint_minutes": 1e9,
            "val_every": 1000,
            "schedule_unit": "step",
        }
        if weight:
            spec["subpixel_weight"] = weight
        recipe = tmp_path / f"recipe{weight}.yaml"
        recipe.write_text(yaml.safe_dump(spec))
        first = Trainer(load_config(recipe))
        first.fit(max_new_steps=2)
        step3 = first.train_step(next(first._loader()))[0]
        ck = find_latest_checkpoint(run)
        assert ck is not None and ck.name == "checkpoint_000002.ckpt"
        raw = torch.load(ck, map_location="cpu", weights_only=True)
        assert raw["trainer"]["config"]["subpixel_weight"] == weight
        if not weight:  # rewrite it as the code before the keys wrote it
            for key in ("subpixel_weight", "subpixel_stages"):
                del raw["trainer"]["config"][key]
            torch.save(raw, ck)
        again = Trainer(load_config(recipe), resume="auto")
        assert again.step == 2
        assert again.train_step(next(again._loader()))[0] == step3


def test_pairs_handed_over_instead_of_a_spec(tmp_path: Path) -> None:
    """``train_set`` (model.adapt's recordings) replaces ``cfg.train``: exactly one of them is given,
    and the stream reads the handed-over pairs."""
    from model.data.datasets import SyntheticDataset
    from model.data.synthetic import SyntheticConfig

    pairs = SyntheticDataset(SyntheticConfig(height=64, width=128, max_disparity=48), length=3, seed=11)
    with pytest.raises(ValueError, match="either as cfg"):
        Trainer(tiny_config(tmp_path, train=None))
    with pytest.raises(ValueError, match="either as cfg"):
        Trainer(tiny_config(tmp_path), train_set=pairs)
    tr = Trainer(tiny_config(tmp_path, train=None), train_set=pairs)
    assert tr.train_set is pairs and tr.samples_per_epoch == 3
    batch = next(tr._loader())
    # no augmentation: position 0 is one of the three scenes, unchanged
    assert any(np.array_equal(batch["left"][0].numpy(), pairs[i].left) for i in range(3))
