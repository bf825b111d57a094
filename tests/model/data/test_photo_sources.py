"""The texture bank's registry (model/data/photo_sources.py): its sources, their files, the docs, the names."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from model.data.photo_sources import training_sources
from model.data.photos import PHOTO_SOURCES, check_not_stereo_view, load_photos, normalize_sources, photo_texture
from model.train import TrainConfig
from tests.model.data.fakes import COUNTS, need_source

REPO = Path(__file__).resolve().parents[3]


def test_the_registry() -> None:
    assert {n: len(s.files) for n, s in PHOTO_SOURCES.items()} == COUNTS
    # the training bank beyond scikit-image's (round three's 55 photographs), and the held-out source
    training = {n for n, s in PHOTO_SOURCES.items() if not s.held_out}
    assert sum(COUNTS[n] for n in training) - COUNTS["skimage"] == 37
    assert [n for n, s in PHOTO_SOURCES.items() if s.held_out] == ["opencv"]
    for name, source in PHOTO_SOURCES.items():
        assert source.name == name and source.install and source.package and source.licence_text
        assert source.pypi is not None or source.debian is not None
        paths = [f.path for f in source.files]
        assert len(set(paths)) == len(paths)
        for f in source.files:
            assert re.fullmatch(r"[0-9a-f]{64}", f.sha256) and f.licence
            check_not_stereo_view(f"{name}:{f.path}", None, f.sha256)  # no listed name or file is refused
    hashes = [f.sha256 for s in PHOTO_SOURCES.values() for f in s.files]
    assert len(set(hashes)) == len(hashes), "the same photograph in two sources"


def test_docs_list_every_photograph() -> None:
    doc = (REPO / "docs" / "textures.md").read_text()
    for source in PHOTO_SOURCES.values():
        assert f"`{source.name}`" in doc
        for f in source.files:
            assert (f.path.split("/")[0] if "/" in f.path else f.path) in doc, f.path


def test_source_names_are_checked() -> None:
    assert normalize_sources("skimage") == ("skimage",)
    assert normalize_sources(["mate", "lomiri", "skimage"]) == ("skimage", "lomiri", "mate")
    for bad in ([], ["skimage", "skimage"], ["flickr"]):
        with pytest.raises(ValueError, match="photo source"):
            normalize_sources(bad)
    with pytest.raises(ValueError, match="known: skimage"):
        photo_texture(np.random.default_rng(0), 8, 8, sources=("imagenet",))


def test_a_held_out_source_never_textures_a_training_stream() -> None:
    """The new-camera set's photographs must not be in any training stream: refused by name, in a
    plain spec and inside a concat, while evaluation specs may use them."""
    assert training_sources(["skimage", "mate"]) == ("skimage", "mate")
    with pytest.raises(ValueError, match="held out"):
        training_sources(["skimage", "opencv"])
    spec = {"type": "synthetic", "length": 4, "photo_prob": 0.5, "photo_sources": ["opencv"]}
    with pytest.raises(ValueError, match="held out"):
        TrainConfig(train=spec, max_steps=1)
    with pytest.raises(ValueError, match="held out"):
        TrainConfig(train={"type": "concat", "parts": [{"type": "synthetic", "length": 1}, spec]}, max_steps=1)
    TrainConfig(train={**spec, "photo_sources": ["skimage"]}, val=spec, max_steps=1)  # validation may


def test_the_held_out_photographs_load() -> None:
    need_source("opencv")
    photos = load_photos(("opencv",))
    assert len(photos) == COUNTS["opencv"]
    assert all(p.image.dtype == np.float32 and p.image.ndim == 3 and p.image.shape[2] == 3 for p in photos)
    names = {p.path for p in photos}
    assert not any(n.startswith(("aloe", "tsukuba", "rubberwhale", "left", "right")) for n in names)


def test_the_suite_validates_but_never_trains() -> None:
    from model.data.datasets import build_dataset

    suite = {"type": "suite", "path": str(REPO / "configs" / "suites" / "heldout.yaml"), "pairs": 1}
    ds = build_dataset({**suite, "sets": ["fullrange", "thin"]})
    assert len(ds) == 2 and ds.name == "suite/heldout(fullrange,thin)"
    assert ds[0].disparity is not None and ds[0].left.shape == (256, 512, 3)
    with pytest.raises(ValueError, match="unknown set"):
        build_dataset({**suite, "sets": ["nope"]})
    TrainConfig(train={"type": "synthetic", "length": 1}, val=suite, max_steps=1)
    with pytest.raises(ValueError, match="held-out suite"):
        TrainConfig(train=suite, max_steps=1)
