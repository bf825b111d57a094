"""The texture bank's registry (model/data/photo_sources.py): its sources, their files, the docs, the names."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from model.data.photos import PHOTO_SOURCES, check_not_stereo_view, normalize_sources, photo_texture
from tests.model.data.fakes import COUNTS

REPO = Path(__file__).resolve().parents[3]


def test_the_registry() -> None:
    assert {n: len(s.files) for n, s in PHOTO_SOURCES.items()} == COUNTS
    assert sum(COUNTS.values()) - COUNTS["skimage"] == 37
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
