"""The one pairing rule (cfnet_recordings.pairing): by stamp, each side's camera_info of the
pair's own stamp, the caller's clock (ns)."""

from __future__ import annotations

from typing import Any

import pytest

from cfnet_recordings import CameraInfoError, StereoSynchronizer, SyncConfig, camera_info_topic, pair_camera
from cfnet_recordings.topics import transport_topic
from tests.recordings.support import rig

S = 1_000_000_000  # ns
MS = 1_000_000


def sync(**kw: Any) -> StereoSynchronizer[str, str]:
    return StereoSynchronizer(SyncConfig(**kw))


def test_exact_pairs_and_counts_the_unpaired() -> None:
    s = sync(camera_info_wait_s=0.0)
    assert s.add_image("left", 1 * S, "L1", 0) == []
    assert s.add_image("left", 2 * S, "L2", 0) == []
    (pair,) = s.add_image("right", 2 * S, "R2", 0)
    assert (pair.stamp_ns, pair.left, pair.right, pair.left_info, pair.info_matched) == (2 * S, "L2", "R2", None, False)
    assert pair.info_problem == "no left and right camera_info received"
    assert s.unpaired == 1  # L1 can no longer pair: R2 came after R1 would have
    assert s.add_image("right", 3 * S + 1, "R3", 0) == []  # 1 ns off: not the same stamp
    assert s.add_image("left", 3 * S, "L3", 0) == []


def test_queue_size_bounds_each_side() -> None:
    s = sync(queue_size=3, camera_info_wait_s=0.0)
    for i in range(10):
        s.add_image("left", i * S, f"L{i}", 0)
    assert s.unpaired == 7
    (pair,) = s.add_image("right", 9 * S, "R9", 0)
    assert pair.left == "L9" and s.unpaired == 9  # L7, L8 are older than the pair


def test_approximate_pairs_nearest_within_slop() -> None:
    s = sync(approximate=True, slop_s=0.005, camera_info_wait_s=0.0)
    s.add_image("left", 10 * S, "L", 0)
    assert s.add_image("right", 10 * S + 6 * MS, "far", 0) == []  # 6 ms > slop
    s2 = sync(approximate=True, slop_s=0.005, camera_info_wait_s=0.0)
    s2.add_image("right", 10 * S - 4 * MS, "R-4ms", 0)
    s2.add_image("right", 10 * S + 1 * MS, "R+1ms", 0)
    (pair,) = s2.add_image("left", 10 * S, "L", 0)
    assert pair.right == "R+1ms" and pair.right_stamp_ns == 10 * S + 1 * MS
    assert s2.unpaired == 1


def test_a_pair_waits_for_camera_info_sent_after_its_images() -> None:
    s = sync(camera_info_wait_s=1.0)
    s.add_info("left", 1 * S, "infoL1", 0)
    s.add_info("right", 1 * S, "infoR1", 0)
    s.add_image("left", 2 * S, "L2", 0)
    assert s.add_image("right", 2 * S, "R2", 0) == [] and s.held == 1  # its infos may still come
    assert s.add_info("left", 2 * S, "infoL2", 100 * MS) == []
    (pair,) = s.add_info("right", 2 * S, "infoR2", 200 * MS)
    assert (pair.left_info, pair.right_info, pair.info_matched, pair.info_problem) == ("infoL2", "infoR2", True, "")
    # A pair whose infos never come leaves after the wait without them: never another frame's.
    s.add_image("left", 3 * S, "L3", 1 * S)
    s.add_image("right", 3 * S, "R3", 1 * S)
    assert s.poll(1500 * MS) == [] and s.next_deadline_ns() == 2 * S
    (late,) = s.poll(2 * S)
    assert (late.left_info, late.right_info, late.info_matched, s.without_info) == (None, None, False, 1)
    assert late.info_problem.startswith("no left camera_info stamped 3.000000000 s: the latest is stamped 2.0000")


def test_a_newer_pair_releases_the_waiting_one_in_order() -> None:
    s = sync(camera_info_wait_s=10.0)
    s.add_info("left", 1 * S, "iL", 0)
    s.add_info("right", 1 * S, "iR", 0)
    s.add_image("left", 2 * S, "L2", 0)
    s.add_image("right", 2 * S, "R2", 0)
    s.add_image("left", 3 * S, "L3", 100 * MS)
    (released,) = s.add_image("right", 3 * S, "R3", 100 * MS)
    assert released.left == "L2" and released.left_info is None  # L3's pair still waits
    assert s.held == 1


def test_no_wait_for_a_camera_that_never_sends_camera_info() -> None:
    s = sync(camera_info_wait_s=0.5)
    s.add_image("left", 1 * S, "L1", 0)
    assert s.add_image("right", 1 * S, "R1", 0) == []  # the first pair waits: infos may come
    (first,) = s.poll(500 * MS)
    assert first.left_info is None and first.right_info is None
    s.add_image("left", 2 * S, "L2", 1 * S)
    (second,) = s.add_image("right", 2 * S, "R2", 1 * S)  # no more waiting
    assert second.left_info is None
    s.add_info("left", 3 * S, "iL3", 2 * S)  # a camera_info arrives: waiting resumes for that side
    s.add_image("left", 4 * S, "L4", 2 * S)
    assert s.add_image("right", 4 * S, "R4", 2 * S) == []
    # Its left info came: the right one may come too (a camera that starts sending camera_info).
    assert s.add_info("left", 4 * S, "iL4", 2100 * MS) == []
    (fourth,) = s.add_info("right", 4 * S, "iR4", 2200 * MS)
    assert fourth.info_matched


def test_flush_gives_the_waiting_pairs_and_counts_the_rest() -> None:
    s = sync(camera_info_wait_s=10.0)
    s.add_info("left", 1 * S, "iL", 0)
    s.add_image("left", 1 * S, "L1", 0)
    s.add_image("right", 1 * S, "R1", 0)
    s.add_image("left", 2 * S, "L2", 0)
    (pair,) = s.flush()
    assert (pair.left_info, pair.right_info) == ("iL", None) and pair.info_problem == "no right camera_info received"
    assert (s.held, s.unpaired) == (0, 1)


def test_clear_drops_what_waits() -> None:
    s = sync(camera_info_wait_s=10.0)
    s.add_image("left", 1 * S, "L1", 0)
    s.add_image("right", 1 * S, "R1", 0)
    s.add_image("left", 2 * S, "L2", 0)
    assert s.clear() == 1 and (s.held, s.unpaired) == (0, 1)
    assert s.poll(20 * S) == []


def test_the_pair_camera_follows_the_one_rule() -> None:
    left, right = rig()
    s: StereoSynchronizer[str, Any] = StereoSynchronizer(SyncConfig(camera_info_wait_s=0.0))
    s.add_info("left", 1 * S, left, 0)
    s.add_info("right", 1 * S, right, 0)
    s.add_image("left", 1 * S, "L", 0)
    (pair,) = s.add_image("right", 1 * S, "R", 0)
    assert pair_camera(pair, 96, 160).fx == 200.0
    with pytest.raises(CameraInfoError, match="for 160x96 images but the images are 128x64"):
        pair_camera(pair, 64, 128)
    s.add_image("left", 2 * S, "L", 0)
    (bare,) = s.add_image("right", 2 * S, "R", 0)
    with pytest.raises(CameraInfoError, match=r"no left camera_info stamped 2\.000000000 s") as caught:
        pair_camera(bare, 96, 160)
    assert caught.value.kind == "no left and right camera_info of the pair's stamp"


def test_topic_names_follow_image_transport() -> None:
    assert camera_info_topic("/cam/left/image_rect_color") == "/cam/left/camera_info"
    assert camera_info_topic("left/image_rect") == "left/camera_info"
    assert camera_info_topic("image") == "camera_info" and camera_info_topic("/image") == "/camera_info"
    assert transport_topic("/cam/left/image_rect", "compressed") == "/cam/left/image_rect/compressed"
    assert transport_topic("left/image_rect", "raw") == "left/image_rect"
    with pytest.raises(ValueError, match="needs a name"):
        camera_info_topic("/")
