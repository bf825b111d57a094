"""Shared-memory transport of image batches between the front-end and a worker.

The front-end owns a few growable :class:`ShmSlot` buffers per worker (one per batch the
worker may hold). For a batch it writes both images of each pair into a slot, sends the
worker only the slot's name and a :class:`BatchLayout` (offsets, a few hundred bytes over
the pipe), the worker reads the images and writes disparity and uncertainty into the same
slot, and the front-end copies them out. No array is pickled.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Sized
from dataclasses import dataclass
from multiprocessing import resource_tracker, shared_memory

import numpy as np

logger = logging.getLogger(__name__)

_ALIGN = 64
_GROWTH_QUANTUM = 1 << 20  # slots grow in whole MiB


def _align(n: int) -> int:
    return -(-n // _ALIGN) * _ALIGN


@dataclass(frozen=True)
class PairLayout:
    """Byte offsets of one pair and its two output maps inside a slot."""

    height: int
    width: int
    left: int
    right: int
    disparity: int
    uncertainty: int


@dataclass(frozen=True)
class BatchLayout:
    pairs: tuple[PairLayout, ...]
    nbytes: int

    @classmethod
    def plan(cls, shapes: list[tuple[int, int]]) -> BatchLayout:
        """Layout for pairs of the given ``(height, width)``: images uint8 HxWx3, maps float32 HxW."""
        offset = 0
        pairs = []
        for height, width in shapes:
            image = _align(height * width * 3)
            plane = _align(height * width * 4)
            pairs.append(
                PairLayout(
                    height=height,
                    width=width,
                    left=offset,
                    right=offset + image,
                    disparity=offset + 2 * image,
                    uncertainty=offset + 2 * image + plane,
                )
            )
            offset += 2 * image + 2 * plane
        return cls(pairs=tuple(pairs), nbytes=max(offset, _ALIGN))


def image_view(buf: memoryview, pair: PairLayout, which: str) -> np.ndarray:
    """``H x W x 3`` uint8 view of the left or right image of ``pair``."""
    offset = pair.left if which == "left" else pair.right
    return np.ndarray((pair.height, pair.width, 3), dtype=np.uint8, buffer=buf, offset=offset)


def map_view(buf: memoryview, pair: PairLayout, which: str) -> np.ndarray:
    """``H x W`` float32 view of the disparity or uncertainty map of ``pair``."""
    offset = pair.disparity if which == "disparity" else pair.uncertainty
    return np.ndarray((pair.height, pair.width), dtype=np.float32, buffer=buf, offset=offset)


class ShmSlot:
    """A growable shared-memory buffer created and unlinked by the front-end."""

    def __init__(self, tag: str) -> None:
        self._tag = tag
        self._shm: shared_memory.SharedMemory | None = None

    @property
    def name(self) -> str:
        assert self._shm is not None, "slot not allocated"
        return self._shm.name

    @property
    def size(self) -> int:
        return 0 if self._shm is None else self._shm.size

    @property
    def buf(self) -> memoryview:
        assert self._shm is not None and self._shm.buf is not None, "slot not allocated"
        return self._shm.buf

    def ensure(self, nbytes: int) -> None:
        """Make the slot at least ``nbytes`` large (a new segment if it must grow)."""
        if self._shm is not None and self._shm.size >= nbytes:
            return
        size = -(-nbytes // _GROWTH_QUANTUM) * _GROWTH_QUANTUM
        self.close()
        shm = shared_memory.SharedMemory(create=True, size=size)
        fd = getattr(shm, "_fd", -1)
        if fd >= 0 and hasattr(os, "posix_fallocate"):
            # Reserve the pages now: on a too-small /dev/shm this fails here with ENOSPC
            # instead of killing the process with SIGBUS on the first write.
            try:
                os.posix_fallocate(fd, 0, size)
            except OSError:
                shm.close()
                shm.unlink()
                raise
        self._shm = shm
        logger.debug("shared-memory slot %s: %s (%d bytes)", self._tag, shm.name, size)

    def close(self) -> None:
        if self._shm is not None:
            self._shm.close()
            with contextlib.suppress(FileNotFoundError):
                self._shm.unlink()
            self._shm = None


def _ignore_shared_memory_registration() -> None:
    """Stop this (worker) process from registering segments it merely attaches to.

    Before Python 3.13 ``SharedMemory(name=...)`` registers the segment with the resource
    tracker, which the spawned worker shares with the front-end; the tracker would then
    complain and unlink segments the front-end still owns. The worker never creates
    segments, so skipping the registration of "shared_memory" resources is exact.
    """
    original = resource_tracker.register

    def register(name: Sized, rtype: str) -> None:
        if rtype != "shared_memory":
            original(name, rtype)

    resource_tracker.register = register


class SlotAttacher:
    """Worker side: attach to the front-end's slots by name, caching the mappings."""

    def __init__(self) -> None:
        if sys.version_info < (3, 13):
            _ignore_shared_memory_registration()
        self._attached: dict[str, shared_memory.SharedMemory] = {}

    def get(self, name: str) -> memoryview:
        shm = self._attached.get(name)
        if shm is None:
            if sys.version_info >= (3, 13):
                shm = shared_memory.SharedMemory(name=name, track=False)
            else:
                shm = shared_memory.SharedMemory(name=name)
            self._attached[name] = shm
        assert shm.buf is not None
        return shm.buf

    def forget(self, keep: set[str]) -> None:
        """Unmap every attached segment not in ``keep`` (the front-end replaced it)."""
        for name in list(self._attached):
            if name not in keep:
                try:
                    self._attached[name].close()
                except BufferError:  # a view is still alive; retry on the next call
                    continue
                del self._attached[name]

    def close(self) -> None:
        self.forget(set())
