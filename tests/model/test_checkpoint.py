"""Strict loading of the reference checkpoint format and clear errors for bad files."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest
import torch

from model.cfnet import CFNet
from model.checkpoint import CheckpointError, load_checkpoint, load_into, save_checkpoint
from model.config import CFNetConfig


def _manifest_state_dict(manifest: list[dict], seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    sd: dict[str, torch.Tensor] = {}
    for e in manifest:
        dtype = getattr(torch, e["dtype"].removeprefix("torch."))
        sd[e["name"]] = (
            torch.randn(e["shape"], generator=g).to(dtype)
            if dtype.is_floating_point
            else torch.zeros(e["shape"], dtype=dtype)
        )
    return sd


@pytest.mark.parametrize("prefix", ["", "module.", "_orig_mod.module."])
def test_reference_format_loads_strictly(tmp_path: Path, manifest: list[dict], prefix: str) -> None:
    sd = _manifest_state_dict(manifest)
    path = tmp_path / "checkpoint_000032.ckpt"
    optimizer = {"state": {}, "param_groups": []}
    torch.save({"epoch": 32, "model": {prefix + k: v for k, v in sd.items()}, "optimizer": optimizer}, path)
    ck = load_checkpoint(path)
    assert ck.epoch == 32 and len(ck.weights_id) == 12
    net = CFNet()
    load_into(net, ck.state_dict)
    got = net.state_dict()
    assert all(torch.equal(got[k], sd[k]) for k in sd)


def test_bare_state_dict_and_fp16_file(tmp_path: Path, manifest: list[dict]) -> None:
    sd = _manifest_state_dict(manifest, seed=1)
    path = tmp_path / "bare.pt"
    torch.save({k: (v.half() if v.is_floating_point() else v) for k, v in sd.items()}, path)
    net = CFNet()
    load_into(net, load_checkpoint(path).state_dict)
    w = net.state_dict()["classif2.2.weight"]
    assert w.dtype == torch.float32 and torch.equal(w, sd["classif2.2.weight"].half().float())


def test_save_then_load_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(3)
    net = CFNet(CFNetConfig(max_disparity=64))
    wid = save_checkpoint(tmp_path / "c.ckpt", net, epoch=5)
    raw = torch.load(tmp_path / "c.ckpt", weights_only=True)
    assert set(raw) == {"epoch", "model", "optimizer"} and all(k.startswith("module.") for k in raw["model"])
    ck = load_checkpoint(tmp_path / "c.ckpt")
    assert ck.weights_id == wid and ck.epoch == 5
    other = CFNet(CFNetConfig(max_disparity=64))
    load_into(other, ck.state_dict)
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), other.state_dict().values(), strict=True))


def test_weights_id_changes_with_content(tmp_path: Path) -> None:
    a = save_checkpoint(tmp_path / "a.pt", CFNet(CFNetConfig(max_disparity=64)))
    b = save_checkpoint(tmp_path / "b.pt", CFNet(CFNetConfig(max_disparity=64)))
    assert a != b


def test_corrupt_file_is_one_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "broken.ckpt"
    path.write_bytes(b"PK\x03\x04 this is not a torch file")
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.ckpt")


class _Evil:
    def __reduce__(self):  # type: ignore[no-untyped-def]
        return (print, ("pwned",))


# the hostile file is a plain pickle (protocol 4), which torch.load notes before refusing it
@pytest.mark.filterwarnings("ignore:Detected pickle protocol 4:UserWarning")
def test_unrestricted_pickle_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "evil.pt"
    with open(path, "wb") as f:
        pickle.dump({"model": _Evil()}, f)
    with pytest.raises(CheckpointError, match="cannot read"):
        load_checkpoint(path)


def test_wrong_state_dict_names_every_problem(tmp_path: Path, manifest: list[dict]) -> None:
    sd = _manifest_state_dict(manifest)
    del sd["gamma_s3"]
    sd["extra.weight"] = torch.zeros(1)
    sd["classif2.2.weight"] = torch.zeros(1, 16, 3, 3, 3)
    torch.save({"model": sd, "epoch": 0, "optimizer": None}, tmp_path / "wrong.ckpt")
    with pytest.raises(CheckpointError) as e:
        load_into(CFNet(), load_checkpoint(tmp_path / "wrong.ckpt").state_dict)
    msg = str(e.value)
    assert "1 missing keys: gamma_s3" in msg
    assert "1 unexpected keys: extra.weight" in msg
    assert "classif2.2.weight: checkpoint (1, 16, 3, 3, 3) vs model (1, 32, 3, 3, 3)" in msg
