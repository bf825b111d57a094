"""Pairing left and right images by header stamp, and each pair with its camera_info.

message_filters is not on PyPI; this is the part of it the node needs, as plain Python with an
explicit clock (``now``, seconds of ``time.monotonic``) so tests drive it without ROS.

* **Images** pair by exact stamp (``approximate=False``, image_pipeline's default) or, with
  ``approximate=True``, with the nearest image of the other side within ``slop_s``. Each side
  holds at most ``queue_size`` unmatched images; the oldest beyond that, and every unmatched
  image older than a pair just made (its partner can no longer come: stamps of a topic grow),
  are dropped and counted in :attr:`StereoSynchronizer.unpaired`.
* **camera_info** of each side is matched to the pair's stamp the same way. A camera driver
  often publishes a frame's camera_info just after its image, so a pair whose infos have not
  come yet waits for them, at most ``camera_info_wait_s`` and never behind a newer pair; then it
  takes the latest info of that side (calibrations rarely change), or None when that side has
  never sent one. Once a side's info was missing when the wait ran out and none had ever come,
  pairs stop waiting for it (no latency for a camera without camera_info) until one arrives, or
  the other side's info for the same pair does.

Pairs come out in stamp order of completion, as :class:`MatchedPair` lists returned by each call.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Generic, Literal, TypeVar

Side = Literal["left", "right"]
SIDES: tuple[Side, Side] = ("left", "right")

I = TypeVar("I")  # an image, whatever the caller keeps
C = TypeVar("C")  # a camera_info, whatever the caller keeps
T = TypeVar("T")


def _nearest(queue: Iterable[tuple[int, T]], stamp_ns: int, slop_ns: int) -> tuple[int, T] | None:
    """The entry whose stamp is nearest ``stamp_ns`` within ``slop_ns`` (0: the same stamp)."""
    best: tuple[int, T] | None = None
    for entry in queue:
        gap = abs(entry[0] - stamp_ns)
        if gap <= slop_ns and (best is None or gap < abs(best[0] - stamp_ns)):
            best = entry
    return best


@dataclass(frozen=True)
class SyncConfig:
    """How images pair: exact stamps or within ``slop_s`` seconds; ``queue_size`` unmatched
    images per side at most; ``camera_info_wait_s`` the longest a pair waits for its infos."""

    approximate: bool = False
    slop_s: float = 0.01
    queue_size: int = 5
    camera_info_wait_s: float = 0.1

    def __post_init__(self) -> None:
        if self.queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {self.queue_size}")
        if self.slop_s < 0 or self.camera_info_wait_s < 0:
            raise ValueError("slop and camera_info_wait must be >= 0")


@dataclass
class MatchedPair(Generic[I, C]):
    """A left and right image of one frame (stamps in ns) and the camera_info each side had
    (None: that side never sent one). ``info_matched``: both infos carry the pair's stamps."""

    stamp_ns: int
    right_stamp_ns: int
    left: I
    right: I
    left_info: C | None = None
    right_info: C | None = None
    info_matched: bool = False


@dataclass
class _Held(Generic[I, C]):
    pair: MatchedPair[I, C]
    deadline: float


class StereoSynchronizer(Generic[I, C]):
    """Pairs images and camera_infos as the module describes; not thread-safe (one executor)."""

    def __init__(self, config: SyncConfig) -> None:
        self.config = config
        self._slop_ns = round(config.slop_s * 1e9) if config.approximate else 0
        self._images: dict[Side, deque[tuple[int, I]]] = {s: deque() for s in SIDES}
        self._infos: dict[Side, deque[tuple[int, C]]] = {s: deque(maxlen=max(config.queue_size, 2)) for s in SIDES}
        self._absent: dict[Side, bool] = {s: False for s in SIDES}
        self._held: deque[_Held[I, C]] = deque()
        #: images dropped without a partner
        self.unpaired = 0
        #: pairs released with a camera_info of another stamp (the latest of that side)
        self.info_unmatched = 0

    # ------------------------------------------------------------------ input

    def add_image(self, side: Side, stamp_ns: int, image: I, now: float) -> list[MatchedPair[I, C]]:
        """Take one image; returns the pairs this completes or releases."""
        other: Side = "right" if side == "left" else "left"
        mine, theirs = self._images[side], self._images[other]
        partner = _nearest(theirs, stamp_ns, self._slop_ns)
        if partner is None:
            mine.append((stamp_ns, image))
            while len(mine) > self.config.queue_size:
                mine.popleft()
                self.unpaired += 1
            return self._release(now)
        theirs.remove(partner)
        # Older unmatched images of either side can no longer find a partner.
        for queue, limit in ((mine, stamp_ns), (theirs, partner[0])):
            while queue and queue[0][0] < limit:
                queue.popleft()
                self.unpaired += 1
        if side == "left":
            pair: MatchedPair[I, C] = MatchedPair(stamp_ns, partner[0], image, partner[1])
        else:
            pair = MatchedPair(partner[0], stamp_ns, partner[1], image)
        # A newer pair releases the ones still waiting for their camera_info.
        for held in self._held:
            held.deadline = now
        self._held.append(_Held(pair, now + self.config.camera_info_wait_s))
        return self._release(now)

    def add_info(self, side: Side, stamp_ns: int, info: C, now: float) -> list[MatchedPair[I, C]]:
        """Take one camera_info; returns the pairs it releases."""
        self._infos[side].append((stamp_ns, info))
        self._absent[side] = False
        return self._release(now)

    def poll(self, now: float) -> list[MatchedPair[I, C]]:
        """The pairs whose wait for camera_info ran out by ``now``."""
        return self._release(now)

    @property
    def held(self) -> int:
        """Pairs waiting for their camera_info."""
        return len(self._held)

    def next_deadline(self) -> float | None:
        """When the oldest waiting pair gives up waiting (``time.monotonic`` seconds), if any."""
        return self._held[0].deadline if self._held else None

    # ------------------------------------------------------------------ matching

    def _info_for(self, side: Side, stamp_ns: int) -> tuple[C | None, bool]:
        """The side's camera_info for ``stamp_ns``: (matched info, True), else (latest, False)."""
        infos = self._infos[side]
        best = _nearest(infos, stamp_ns, self._slop_ns)
        if best is not None:
            return best[1], True
        return (infos[-1][1] if infos else None), False

    def _may_still_come(self, side: Side, stamp_ns: int, other_matched: bool) -> bool:
        """Whether a camera_info of ``stamp_ns`` can still arrive on ``side`` (stamps grow).

        A side marked absent is waited for again when the other side's info for this very pair
        came: a camera that just started sending camera_info sends both."""
        if self._absent[side] and not other_matched:
            return False
        infos = self._infos[side]
        return not infos or infos[-1][0] < stamp_ns - self._slop_ns

    def _release(self, now: float) -> list[MatchedPair[I, C]]:
        out: list[MatchedPair[I, C]] = []
        while self._held:
            held = self._held[0]
            pair = held.pair
            left, left_ok = self._info_for("left", pair.stamp_ns)
            right, right_ok = self._info_for("right", pair.right_stamp_ns)
            complete = left_ok and right_ok
            if not complete and now < held.deadline:
                waiting = (not left_ok and self._may_still_come("left", pair.stamp_ns, right_ok)) or (
                    not right_ok and self._may_still_come("right", pair.right_stamp_ns, left_ok)
                )
                if waiting:
                    break
            self._held.popleft()
            if now >= held.deadline:
                for side, info in zip(SIDES, (left, right), strict=True):
                    if info is None:
                        self._absent[side] = True
            pair.left_info, pair.right_info, pair.info_matched = left, right, complete
            if not complete and left is not None and right is not None:
                self.info_unmatched += 1
            out.append(pair)
        return out
