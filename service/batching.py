"""A bounded queue that hands out batches of same-shaped requests (after Ray Serve's _BatchQueue).

* One future per request; the caller awaits it.
* A batch's wait window starts at the arrival of its oldest request and lasts ``max_wait_s``;
  a bucket that reaches ``max_batch_size`` goes at once.
* Requests are bucketed by padded shape (each side up to a multiple of 32), so two padded shapes
  never share a batch. ``Predictor.predict_batch`` pads each pair on its own, exactly as it would
  alone, so images of different sizes but one padded shape batch together.
* Requests whose future is done (the caller was cancelled or timed out) or whose deadline has
  passed are dropped before a batch is formed; expired ones get :class:`DeadlineExceededError`.
* The queue is bounded: :meth:`put` raises :class:`OverloadedError` when it is full.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cfnet_geometry import padded_shape
from service.errors import DeadlineExceededError, OverloadedError, ServiceError

_ids = itertools.count(1)


@dataclass(eq=False)
class QueuedRequest:
    """A decoded pair waiting for a worker."""

    left: np.ndarray
    right: np.ndarray
    deadline: float
    future: asyncio.Future[Any]
    request_id: str = ""
    enqueued_at: float = field(default_factory=time.monotonic)
    seq: int = field(default_factory=lambda: next(_ids))

    @property
    def key(self) -> tuple[int, int]:
        return padded_shape(int(self.left.shape[0]), int(self.left.shape[1]))


def fail_requests(requests: Iterable[QueuedRequest], error: ServiceError) -> int:
    """Set ``error`` on every request not answered yet (the others were cancelled, timed out or
    answered); returns how many it failed. The one place a waiting request is failed."""
    failed = 0
    for request in requests:
        if not request.future.done():
            request.future.set_exception(error)
            failed += 1
    return failed


class ShapeBatchQueue:
    """Pending requests grouped by shape. Create it inside the running event loop."""

    def __init__(
        self,
        capacity: int,
        max_batch_size: int,
        max_wait_s: float,
        retry_after_s: Callable[[], float] = lambda: 1.0,
    ) -> None:
        self.capacity = capacity
        self.max_batch_size = max_batch_size
        self.max_wait_s = max_wait_s
        self._retry_after_s = retry_after_s
        self._buckets: dict[tuple[int, int], deque[QueuedRequest]] = {}
        self._count = 0
        self._changed = asyncio.Event()
        #: When set (draining), batches go without waiting for their window.
        self.flush = False

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[QueuedRequest]:
        for bucket in self._buckets.values():
            yield from bucket

    def put(self, request: QueuedRequest) -> None:
        """Enqueue, or raise :class:`OverloadedError` (with a retry hint) when full."""
        if self._count >= self.capacity:
            raise OverloadedError(
                f"the queue is full ({self.capacity} requests waiting); retry later",
                retry_after_s=self._retry_after_s(),
            )
        request.enqueued_at = time.monotonic()
        request.seq = next(_ids)
        self._buckets.setdefault(request.key, deque()).append(request)
        self._count += 1
        self._changed.set()

    def wake(self) -> None:
        """Re-evaluate the buckets now (e.g. after ``flush`` changed)."""
        self._changed.set()

    def fail_all(self, error: ServiceError) -> int:
        """Set ``error`` on every queued request and empty the queue; returns how many."""
        failed = fail_requests(self, error)
        self._buckets.clear()
        self._count = 0
        return failed

    def _purge(self, now: float) -> None:
        for key in list(self._buckets):
            bucket = self._buckets[key]
            kept: deque[QueuedRequest] = deque()
            for request in bucket:
                if request.future.done():
                    continue
                if now >= request.deadline:
                    request.future.set_exception(
                        DeadlineExceededError(f"deadline passed after {now - request.enqueued_at:.3f} s in the queue")
                    )
                    continue
                kept.append(request)
            self._count -= len(bucket) - len(kept)
            if kept:
                self._buckets[key] = kept
            else:
                del self._buckets[key]

    def _pick(self, now: float) -> tuple[tuple[int, int] | None, float | None]:
        """The ready bucket with the oldest head, and when the next window closes."""
        best: tuple[int, int] | None = None
        best_seq = 0
        next_due: float | None = None
        for key, bucket in self._buckets.items():
            head = bucket[0]
            due = head.enqueued_at + self.max_wait_s
            if self.flush or len(bucket) >= self.max_batch_size or now >= due:
                if best is None or head.seq < best_seq:
                    best, best_seq = key, head.seq
            elif next_due is None or due < next_due:
                next_due = due
        return best, next_due

    def pop_ready(self, now: float | None = None) -> list[QueuedRequest] | None:
        """A batch if one is ready now (no waiting), else None."""
        now = time.monotonic() if now is None else now
        self._purge(now)
        key, _ = self._pick(now)
        if key is None:
            return None
        bucket = self._buckets[key]
        batch = [bucket.popleft() for _ in range(min(self.max_batch_size, len(bucket)))]
        if not bucket:
            del self._buckets[key]
        self._count -= len(batch)
        return batch

    async def get_batch(self) -> list[QueuedRequest]:
        """Wait for the next batch: full, or its window closed, or the queue flushing."""
        while True:
            self._changed.clear()
            now = time.monotonic()
            batch = self.pop_ready(now)
            if batch:
                return batch
            _, next_due = self._pick(now)
            timeout = None if next_due is None else max(0.0, next_due - now)
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._changed.wait(), timeout)
