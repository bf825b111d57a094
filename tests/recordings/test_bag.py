"""Recordings read as stereo pairs (cfnet_recordings.bag): pairing, each pair's camera by the one
rule, and the errors that name the path and why."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from cfnet_recordings import (
    ImageSizeMismatchError,
    MissingCameraInfoError,
    RecordingError,
    StereoBag,
    SyncConfig,
    read_stereo_pairs,
)
from tests.recordings.support import LEFT, LEFT_INFO, RIGHT, RIGHT_INFO, STAMP0, write_stereo_bag
from tests.service.fakes import pair
from tests.service.helpers import REPO, encode

FRAMES = [STAMP0 + i * 100_000_000 for i in range(4)]


def test_pairs_wait_for_their_own_camera_info(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Infos after the images, a frame whose info never comes (warned, camera None, never the
    previous frame's calibration), and the nearest info within the slop rather than the latest."""
    focals = [720.0, 710.0, 700.0, 690.0]
    write_stereo_bag(tmp_path / "run", StoragePlugin.MCAP, FRAMES, focals, 0.54, without_info=frozenset({1}))
    with caplog.at_level(logging.WARNING, logger="cfnet_recordings.bag"):
        got = list(read_stereo_pairs(tmp_path / "run", LEFT, RIGHT))  # infos beside the images
    assert [p.stamp_ns for p in got] == FRAMES
    assert [p.right_stamp_ns - p.stamp_ns for p in got] == [0, 1000, 2000, 3000]
    assert [p.camera and p.camera.fx for p in got] == [720.0, None, 700.0, 690.0]
    assert [p.camera and p.camera.baseline_m for p in got] == [pytest.approx(0.54), None, *[pytest.approx(0.54)] * 2]
    latest = "the latest is stamped 1700000000.000000000 s"
    assert got[1].camera_problem == (
        f"no left camera_info stamped 1700000000.100000000 s (within 5 ms): {latest}; "
        f"no right camera_info stamped 1700000000.100001000 s (within 5 ms): {latest}"
    )
    assert all(p.frame_id == "left_optical" and p.name == f"{p.stamp_ns:019d}" for p in got)
    warned = [r.getMessage() for r in caplog.records]
    assert any(f"pair {FRAMES[1]:019d}: no left camera_info stamped" in m for m in warned), warned
    assert any("1 of 4 pair(s) had no usable camera_info" in m for m in warned), warned
    # The nearest info within the slop, not the latest one: infos 2 ms after their images.
    write_stereo_bag(tmp_path / "late", StoragePlugin.SQLITE3, FRAMES, focals, 0.54, info_offset_ns=2_000_000)
    infos = {"left_info_topic": LEFT_INFO, "right_info_topic": RIGHT_INFO}
    got = list(read_stereo_pairs(tmp_path / "late", LEFT, RIGHT, **infos))
    assert [p.camera and p.camera.fx for p in got] == focals
    # 2 ms is outside a 1 ms slop: no pair has a camera.
    tight = SyncConfig(approximate=True, slop_s=0.001, queue_size=30, camera_info_wait_s=2.0)
    bag = StereoBag(tmp_path / "late", LEFT, RIGHT, sync=tight)
    assert [p.camera for p in bag.pairs()] == [None] * 4
    assert (bag.counts.pairs, bag.counts.without_camera, bag.counts.unpaired) == (4, 4, 0)


def test_pairs_carry_the_principal_point_offset_and_the_images(tmp_path: Path) -> None:
    write_stereo_bag(tmp_path / "run", StoragePlugin.SQLITE3, FRAMES[:3], 700.0, 0.54, cx_right=60.0)
    got = list(read_stereo_pairs(tmp_path / "run", LEFT, RIGHT))
    assert [p.camera and p.camera.doffs for p in got] == [4.0] * 3
    assert got[0].camera is not None and (got[0].camera.width, got[0].camera.height) == (128, 64)
    for i, p in enumerate(got):
        left, right = pair(300 + i)
        assert np.array_equal(p.left.array(), left) and np.array_equal(p.right.array(), right)  # bgr8 -> RGB
        assert p.left.array().dtype == np.uint8
    # camera_info=False: no camera_info read, every camera unknown.
    got = list(read_stereo_pairs(tmp_path / "run", LEFT, RIGHT, camera_info=False))
    assert [p.camera for p in got] == [None] * 3 and got[0].camera_problem == "read without camera_info"


def test_the_one_camera_rule_refuses_k_only_and_a_negative_baseline(tmp_path: Path) -> None:
    """A recording with P zeroed (K set) or left and right swapped (negative baseline) gives no
    camera, with the reason: the node's rule, no fallback to K."""
    write_stereo_bag(tmp_path / "kp", StoragePlugin.MCAP, FRAMES[:1], 700.0, 0.54, zero_p=True)
    (only,) = read_stereo_pairs(tmp_path / "kp", LEFT, RIGHT)
    assert only.camera is None and only.camera_problem.startswith("left camera_info P has no focal length")
    write_stereo_bag(tmp_path / "swapped", StoragePlugin.MCAP, FRAMES[:1], 700.0, -0.54)
    (only,) = read_stereo_pairs(tmp_path / "swapped", LEFT, RIGHT)
    assert only.camera is None and "negative baseline (-0.54 m): are left and right swapped?" in only.camera_problem


def test_unpaired_images_are_counted(tmp_path: Path) -> None:
    """A left image 20 ms away from any right one pairs with nothing: counted, not given."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    t = store.types
    left, right = pair(300)
    with Writer(tmp_path / "run", version=9) as writer:
        conns = {t: writer.add_connection(t, "sensor_msgs/msg/Image", typestore=store) for t in (LEFT, RIGHT)}
        for k, (topic, ns) in enumerate(((LEFT, STAMP0), (RIGHT, STAMP0 + 20_000_000), (LEFT, STAMP0 + 10**8),
                                         (RIGHT, STAMP0 + 10**8), (LEFT, STAMP0 + 2 * 10**8))):  # fmt: skip
            stamp = t["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
            msg = t["sensor_msgs/msg/Image"](
                header=t["std_msgs/msg/Header"](stamp=stamp, frame_id="cam"), height=64, width=128, encoding="rgb8",
                is_bigendian=0, step=384, data=(left if topic == LEFT else right).ravel(),
            )  # fmt: skip
            writer.write(conns[topic], ns + k, store.serialize_cdr(msg, msg.__msgtype__))
    bag = StereoBag(tmp_path / "run", LEFT, RIGHT, camera_info=False)
    assert [p.stamp_ns for p in bag.pairs()] == [STAMP0 + 10**8]
    assert (bag.counts.pairs, bag.counts.unpaired) == (1, 3)  # the first two, and the last left one at the end


def test_compressed_images_keep_their_bytes(tmp_path: Path) -> None:
    store = get_typestore(Stores.ROS2_HUMBLE)
    t = store.types
    left, right = pair(301)
    data = {LEFT: encode(left), RIGHT: encode(right, "JPEG", quality=90)}
    with Writer(tmp_path / "run", version=9) as writer:
        for topic, encoded in data.items():
            conn = writer.add_connection(f"{topic}/compressed", "sensor_msgs/msg/CompressedImage", typestore=store)
            stamp = t["builtin_interfaces/msg/Time"](sec=STAMP0 // 10**9, nanosec=0)
            msg = t["sensor_msgs/msg/CompressedImage"](
                header=t["std_msgs/msg/Header"](stamp=stamp, frame_id="cam"), format="png",
                data=np.frombuffer(encoded, np.uint8),
            )  # fmt: skip
            writer.write(conn, STAMP0, store.serialize_cdr(msg, msg.__msgtype__))
    (only,) = read_stereo_pairs(tmp_path / "run", f"{LEFT}/compressed", f"{RIGHT}/compressed", camera_info=False)
    assert only.left.encoded == data[LEFT] and only.left.payload == data[LEFT] and only.left.pixels is None
    assert np.array_equal(only.left.array(), left) and (only.right.height, only.right.width) == (64, 128)


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_a_rosbag2_folder_named_dot_bag_is_read(tmp_path: Path, storage: StoragePlugin) -> None:
    """rosbags takes every path ending in .bag for a ROS 1 bag file; the reader tells a rosbag2
    recording by its metadata.yaml, whatever the folder's name."""
    write_stereo_bag(tmp_path / "run.bag", storage, FRAMES[:2], 700.0, 0.54)
    got = list(read_stereo_pairs(tmp_path / "run.bag", LEFT, RIGHT))
    assert [p.stamp_ns for p in got] == FRAMES[:2] and [p.camera and p.camera.fx for p in got] == [700.0, 700.0]
    assert np.array_equal(got[0].left.array(), pair(300)[0])


def error(path: Path, kind: type[RecordingError] = RecordingError, **kw: object) -> str:
    with pytest.raises(kind) as caught:
        list(read_stereo_pairs(path, LEFT, RIGHT, **kw))  # type: ignore[arg-type]
    assert isinstance(caught.value, ValueError) and caught.value.path == path
    return str(caught.value)


def test_recordings_that_cannot_be_read_say_why(tmp_path: Path) -> None:
    write_stereo_bag(tmp_path / "run", StoragePlugin.MCAP, FRAMES[:1], 700.0, 0.54)
    (mcap,) = (tmp_path / "run").glob("*.mcap")
    assert "one file of a rosbag2 recording: give its folder" in error(mcap)
    (tmp_path / "run" / "metadata.yaml").unlink()
    message = error(tmp_path / "run")
    assert message.startswith(f"{tmp_path / 'run'}: ")
    assert "without metadata.yaml" in message and mcap.name in message and "ros2 bag reindex" in message
    (tmp_path / "empty").mkdir()
    assert "a folder without metadata.yaml, not a rosbag2 recording" in error(tmp_path / "empty")
    assert "no such bag" in error(tmp_path / "missing")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 9}\n")
    assert "not a readable bag" in error(tmp_path / "broken")
    (tmp_path / "ros1.bag").write_bytes(b"#ROSBAG V2.0\n truncated")
    assert "not a readable bag" in error(tmp_path / "ros1.bag")


def test_a_recording_without_camera_info_or_with_unequal_images_is_an_error(tmp_path: Path) -> None:
    write_stereo_bag(tmp_path / "bare", StoragePlugin.MCAP, FRAMES[:2], 700.0, 0.54, infos=None)
    message = error(tmp_path / "bare", MissingCameraInfoError)
    assert f"no camera_info on ['{LEFT_INFO}', '{RIGHT_INFO}']" in message and f"'{LEFT}'" in message
    assert [p.camera for p in read_stereo_pairs(tmp_path / "bare", LEFT, RIGHT, camera_info=False)] == [None] * 2
    message = error(tmp_path / "bare", left_info_topic="/other/camera_info")
    assert "no camera_info on ['/other/camera_info'" in message
    with pytest.raises(RecordingError, match=r"no topic\(s\) \['/nope'\]"):
        list(read_stereo_pairs(tmp_path / "bare", "/nope", RIGHT, camera_info=False))
    write_stereo_bag(tmp_path / "crop", StoragePlugin.MCAP, FRAMES[:2], 700.0, 0.54, right_size=(64, 120))
    message = error(tmp_path / "crop", ImageSizeMismatchError)
    assert f"pair {FRAMES[0]:019d}: the left image is 128x64 but the right one 120x64" in message


def test_the_package_imports_nothing_of_ours_and_no_torch() -> None:
    """Neutral ground at run time, as the import contract says statically: model and the robot's
    room both import it."""
    code = (
        "import sys, cfnet_recordings, cfnet_recordings.bag\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('service', 'model', 'cfnet_geometry', 'torch')))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
