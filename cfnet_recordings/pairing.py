"""Pairing left and right images by header stamp, and each pair with its camera_info: the one
rule of the robot's side, used live by the ROS 2 node and offline by the bag reader.

message_filters is not on PyPI; this is the part of it a stereo pair needs, as a plain algorithm
over ``(stamp_ns, payload)`` with an explicit clock ``now_ns`` (int nanoseconds: the node's ROS
clock live, a recording's log time offline), so the same messages at the same times give the
same pairs whoever feeds them.

* **Images** pair by exact stamp (``approximate=False``, image_pipeline's default) or, with
  ``approximate=True``, with the nearest image of the other side within ``slop_s``. Each side
  holds at most ``queue_size`` unmatched images; the oldest beyond that, and every unmatched
  image older than a pair just made (its partner can no longer come: stamps of a topic grow),
  are dropped and counted in :attr:`StereoSynchronizer.unpaired`, as are the images still
  unmatched when a recording ends (:meth:`StereoSynchronizer.flush`).
* **camera_info** of each side is the one of the pair's own stamp (exact, or within ``slop_s``
  when approximate), as stereo_image_proc's synchroniser of images and infos requires. A camera
  driver often publishes a frame's camera_info just after its image, so a pair whose infos have
  not come yet waits for them, at most ``camera_info_wait_s`` and never behind a newer pair.
  A pair whose info did not come gets None for that side and a reason
  (:attr:`MatchedPair.info_problem`); it is never given another frame's calibration (a zoom, or
  a recalibration, would make it wrong silently). Once a side had sent no camera_info at all
  when a wait ran out, pairs stop waiting for it (no latency for a camera without camera_info)
  until one arrives, or the other side's info for the same pair does.

Pairs come out in stamp order of completion, as :class:`MatchedPair` lists returned by each
call. :func:`pair_camera` turns a pair's two infos into its :class:`~cfnet_recordings.camera.StereoCamera`.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Generic, Literal, TypeVar

from cfnet_recordings.camera import CameraInfoError, StereoCamera, stereo_camera

Side = Literal["left", "right"]
SIDES: tuple[Side, Side] = ("left", "right")

I = TypeVar("I")  # an image, whatever the caller keeps
C = TypeVar("C")  # a camera_info, whatever the caller keeps
T = TypeVar("T")

_NEVER = -(2**63)  # a deadline already passed


def _nearest(queue: Iterable[tuple[int, T]], stamp_ns: int, slop_ns: int) -> tuple[int, T] | None:
    """The entry whose stamp is nearest ``stamp_ns`` within ``slop_ns`` (0: the same stamp)."""
    best: tuple[int, T] | None = None
    for entry in queue:
        gap = abs(entry[0] - stamp_ns)
        if gap <= slop_ns and (best is None or gap < abs(best[0] - stamp_ns)):
            best = entry
    return best


def _seconds(stamp_ns: int) -> str:
    return f"{stamp_ns // 1_000_000_000}.{stamp_ns % 1_000_000_000:09d} s"


@dataclass(frozen=True)
class SyncConfig:
    """How images pair: exact stamps, or within ``slop_s`` seconds with ``approximate``;
    ``queue_size`` unmatched images per side at most; ``camera_info_wait_s`` the longest a pair
    waits for its infos (seconds of the caller's clock)."""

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
    """A left and right image of one frame (stamps in ns) and each side's camera_info of that
    stamp (None: it did not come in time; ``info_problem`` says why, '' when both came)."""

    stamp_ns: int
    right_stamp_ns: int
    left: I
    right: I
    left_info: C | None = None
    right_info: C | None = None
    info_problem: str = ""

    @property
    def info_matched(self) -> bool:
        """Both camera_infos of the pair's stamps came."""
        return self.left_info is not None and self.right_info is not None


@dataclass
class _Held(Generic[I, C]):
    pair: MatchedPair[I, C]
    deadline_ns: int


class StereoSynchronizer(Generic[I, C]):
    """Pairs images and camera_infos as the module describes; not thread-safe (one caller)."""

    def __init__(self, config: SyncConfig) -> None:
        self.config = config
        self._slop_ns = round(config.slop_s * 1e9) if config.approximate else 0
        self._wait_ns = round(config.camera_info_wait_s * 1e9)
        self._images: dict[Side, deque[tuple[int, I]]] = {s: deque() for s in SIDES}
        self._infos: dict[Side, deque[tuple[int, C]]] = {s: deque(maxlen=max(config.queue_size, 2)) for s in SIDES}
        self._absent: dict[Side, bool] = {s: False for s in SIDES}
        self._held: deque[_Held[I, C]] = deque()
        #: images dropped without a partner
        self.unpaired = 0
        #: pairs released without both camera_infos of their stamp
        self.without_info = 0

    # ------------------------------------------------------------------ input

    def add_image(self, side: Side, stamp_ns: int, image: I, now_ns: int) -> list[MatchedPair[I, C]]:
        """Take one image; returns the pairs this completes or releases."""
        other: Side = "right" if side == "left" else "left"
        mine, theirs = self._images[side], self._images[other]
        partner = _nearest(theirs, stamp_ns, self._slop_ns)
        if partner is None:
            mine.append((stamp_ns, image))
            while len(mine) > self.config.queue_size:
                mine.popleft()
                self.unpaired += 1
            return self._release(now_ns)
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
            held.deadline_ns = now_ns
        self._held.append(_Held(pair, now_ns + self._wait_ns))
        return self._release(now_ns)

    def add_info(self, side: Side, stamp_ns: int, info: C, now_ns: int) -> list[MatchedPair[I, C]]:
        """Take one camera_info; returns the pairs it releases."""
        self._infos[side].append((stamp_ns, info))
        self._absent[side] = False
        return self._release(now_ns)

    def poll(self, now_ns: int) -> list[MatchedPair[I, C]]:
        """The pairs whose wait for camera_info ran out by ``now_ns``."""
        return self._release(now_ns)

    def flush(self) -> list[MatchedPair[I, C]]:
        """The end of the input (a recording's end): every waiting pair now, and the images still
        without a partner counted as unpaired."""
        for held in self._held:
            held.deadline_ns = _NEVER
        out = self._release(_NEVER)
        for queue in self._images.values():
            self.unpaired += len(queue)
            queue.clear()
        return out

    def clear(self) -> int:
        """Forget everything waiting (the node deactivated): returns the pairs dropped; the
        unmatched images count as unpaired, the infos are kept (calibrations outlive a pause)."""
        dropped = len(self._held)
        self._held.clear()
        for queue in self._images.values():
            self.unpaired += len(queue)
            queue.clear()
        return dropped

    @property
    def held(self) -> int:
        """Pairs waiting for their camera_info."""
        return len(self._held)

    def next_deadline_ns(self) -> int | None:
        """When the oldest waiting pair gives up waiting (the caller's clock, ns), if any."""
        return self._held[0].deadline_ns if self._held else None

    # ------------------------------------------------------------------ matching

    def _info_for(self, side: Side, stamp_ns: int) -> C | None:
        """The side's camera_info of ``stamp_ns`` (within the slop), if it came."""
        best = _nearest(self._infos[side], stamp_ns, self._slop_ns)
        return None if best is None else best[1]

    def _may_still_come(self, side: Side, stamp_ns: int, other_matched: bool) -> bool:
        """Whether a camera_info of ``stamp_ns`` can still arrive on ``side`` (stamps grow).

        A side marked absent is waited for again when the other side's info for this very pair
        came: a camera that just started sending camera_info sends both."""
        if self._absent[side] and not other_matched:
            return False
        infos = self._infos[side]
        return not infos or infos[-1][0] < stamp_ns - self._slop_ns

    def _problem(self, pair: MatchedPair[I, C]) -> str:
        """Why a pair lacks camera_info: the sides that never sent any, and those whose infos
        were of other stamps."""
        missing = [s for s, info in zip(SIDES, (pair.left_info, pair.right_info), strict=True) if info is None]
        never = [s for s in missing if not self._infos[s]]
        parts = [f"no {' and '.join(never)} camera_info received"] if never else []
        within = f" (within {self.config.slop_s * 1e3:g} ms)" if self._slop_ns else ""
        for side in missing:
            if side in never:
                continue
            stamp = pair.stamp_ns if side == "left" else pair.right_stamp_ns
            parts.append(
                f"no {side} camera_info stamped {_seconds(stamp)}{within}: "
                f"the latest is stamped {_seconds(self._infos[side][-1][0])}"
            )
        return "; ".join(parts)

    def _release(self, now_ns: int) -> list[MatchedPair[I, C]]:
        out: list[MatchedPair[I, C]] = []
        while self._held:
            held = self._held[0]
            pair = held.pair
            left = self._info_for("left", pair.stamp_ns)
            right = self._info_for("right", pair.right_stamp_ns)
            complete = left is not None and right is not None
            if not complete and now_ns < held.deadline_ns:
                waiting = (left is None and self._may_still_come("left", pair.stamp_ns, right is not None)) or (
                    right is None and self._may_still_come("right", pair.right_stamp_ns, left is not None)
                )
                if waiting:
                    break
            self._held.popleft()
            pair.left_info, pair.right_info = left, right
            if not complete:
                self.without_info += 1
                pair.info_problem = self._problem(pair)
                if now_ns >= held.deadline_ns:
                    for side in SIDES:
                        if not self._infos[side]:
                            self._absent[side] = True
            out.append(pair)
        return out


def pair_camera(pair: MatchedPair[I, C], height: int, width: int) -> StereoCamera:
    """The camera of a pair whose images are ``height`` x ``width`` px, by
    :mod:`cfnet_recordings.camera`'s rule; :class:`CameraInfoError` with the reason otherwise
    (no camera_info of the pair's stamp, an unusable P or baseline, another image size)."""
    if pair.info_problem:
        missing = [s for s, info in zip(SIDES, (pair.left_info, pair.right_info), strict=True) if info is None]
        raise CameraInfoError(pair.info_problem, kind=f"no {' and '.join(missing)} camera_info of the pair's stamp")
    camera = stereo_camera(pair.left_info, pair.right_info)
    camera.check_size(height, width)
    return camera
