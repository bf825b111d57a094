"""The ITSA-style feature-invariance term (model/train/invariance.py) and its place in a step."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from torch import nn

from model.preprocess import IMAGENET_MEAN, IMAGENET_STD
from model.train import Trainer
from model.train.invariance import capture_features, feature_invariance_loss, shortcut_perturbed
from tests.model.train.fakes import tiny_config


class _Linear(nn.Module):
    """gw4 = Σ_c w_c·x_c: its input gradient is w at every pixel, known in closed form."""

    def __init__(self, w: tuple[float, float, float]) -> None:
        super().__init__()
        self.w = torch.tensor(w).view(1, 3, 1, 1)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"gw4": (x * self.w).sum(1, keepdim=True)}


def test_the_shortcut_perturbation_is_eps_along_the_squared_unit_gradient() -> None:
    x = torch.zeros(1, 3, 4, 5)  # the ImageNet mean: far from the clipping bounds
    w = (3.0, 0.0, 4.0)
    out = shortcut_perturbed(_Linear(w), x, eps=0.5)
    unit_sq = torch.tensor([0.36, 0.0, 0.64]).view(1, 3, 1, 1)  # (w/|w|)²
    torch.testing.assert_close(out, 0.5 * unit_sq.expand_as(x))
    assert float(out.sum(1).mean()) == pytest.approx(0.5)  # each pixel moves by ε in total
    # clipped to a uint8 image's normalised range
    hi = (1.0 - torch.tensor(IMAGENET_MEAN)) / torch.tensor(IMAGENET_STD)
    top = hi.view(1, 3, 1, 1).expand_as(x).clone()
    assert torch.equal(shortcut_perturbed(_Linear(w), top, eps=2.0), top)


def test_the_perturbation_leaves_the_extractor_in_its_mode_and_the_input_alone() -> None:
    feats = _Linear((1.0, 1.0, 1.0))
    feats.train()
    x = torch.randn(2, 3, 4, 4)
    before = x.clone()
    shortcut_perturbed(feats, x, 0.1)
    assert feats.training and torch.equal(x, before) and not x.requires_grad


def test_invariance_loss_and_capture() -> None:
    a, b = torch.ones(2, 4, 3, 3), torch.zeros(2, 4, 3, 3)
    assert float(feature_invariance_loss([a, a], [a, a])) == 0.0
    assert float(feature_invariance_loss([a, b], [b, b])) == pytest.approx(0.5)
    with pytest.raises(ValueError):
        feature_invariance_loss([a], [])
    feats = _Linear((1.0, 2.0, 3.0))
    with capture_features(feats) as seen:
        feats(torch.ones(1, 3, 2, 2))
        feats(torch.zeros(1, 3, 2, 2))
    feats(torch.ones(1, 3, 2, 2))  # after the block: no longer captured
    assert [float(t.mean()) for t in seen] == [6.0, 0.0]


def test_a_step_with_the_term_adds_it_and_logs_it(tmp_path: Path) -> None:
    """λ·invariance is added to the loss and logged; λ = 0 computes nothing extra (the reference
    step stays as tests/model/train/test_trainer.py checks it)."""
    torch.set_num_threads(1)
    off = Trainer(tiny_config(tmp_path / "off", max_steps=1, log_every=1))
    batch = next(off._loader())
    off.train_step(batch)
    assert off.last_invariance is None

    on = Trainer(tiny_config(tmp_path / "on", max_steps=2, log_every=1, invariance_weight=0.1, invariance_eps=0.5))
    on.fit()
    records = [json.loads(line) for line in (on.run_dir / "metrics.jsonl").read_text().splitlines()]
    assert all(r["invariance"] > 0 for r in records) and on.last_invariance == records[-1]["invariance"]
    with pytest.raises(ValueError, match="invariance_weight"):
        tiny_config(tmp_path, invariance_weight=-1.0)
