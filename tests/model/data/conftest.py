"""Shared by the data tests: a clean texture-bank cache around tests that change the photo sources."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from model.data import photos


@pytest.fixture
def fresh_cache() -> Iterator[None]:
    """Tests that change the sources must not see (or leave) a bank loaded before."""
    photos._load.cache_clear()
    photos._bank.cache_clear()
    yield
    photos._load.cache_clear()
    photos._bank.cache_clear()
