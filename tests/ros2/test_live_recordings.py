"""One rule for the robot's side: the same camera messages, published to the live node and
recorded as a bag read by ``cfnet_recordings``, give the same pairs, the same cameras and the
same unpaired images (issue 26: the bag path used to fall back to K and accept a negative
baseline, the node did not)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from cfnet_recordings import StereoBag, SyncConfig
from tests.ros2.graph import CX, CY, FX, T0, B, H, Live, W
from tests.ros2.support import camera_infos, image_message, wait_for
from tests.service.helpers import random_pair

FRAME = 100_000_000  # ns between frames


def frames() -> list[tuple[str, int, list[tuple[str, Any]]]]:
    """(case, stamp, [(topic, message), ...] in publishing order): a good frame, one whose P is
    zero but K is set, a left image without its right one, one with left and right swapped (a
    negative baseline), one whose camera_info carries another stamp, and a good one again."""
    out = []
    for i, case in enumerate(("good", "k_only", "unpaired", "swapped", "other_stamp", "good_again")):
        stamp_ns = T0 + i * FRAME
        left, right = random_pair(H, W, 80 + i)
        info_stamp = stamp_ns + 1_000_000 if case == "other_stamp" else stamp_ns
        infos = camera_infos(info_stamp, (H, W), FX, CX, CY, -B if case == "swapped" else B)
        if case == "k_only":
            for info in infos:
                info.p = [0.0] * 12
        messages: list[tuple[str, Any]] = [("left/image_rect", image_message(left, "rgb8", stamp_ns))]
        if case != "unpaired":
            messages += [("right/image_rect", image_message(right, "rgb8", stamp_ns))]
            messages += [("left/camera_info", infos[0]), ("right/camera_info", infos[1])]
        out.append((case, stamp_ns, messages))
    return out


def record(path: Path, namespace: str, published: list[tuple[str, Any]]) -> None:
    """The messages as ``ros2 bag record`` keeps them: CDR bytes, in arrival order."""
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {"image_rect": "sensor_msgs/msg/Image", "camera_info": "sensor_msgs/msg/CameraInfo"}
    with Writer(path, version=9) as writer:
        conns = {}
        for topic in ("left/image_rect", "right/image_rect", "left/camera_info", "right/camera_info"):
            conns[topic] = writer.add_connection(f"{namespace}/{topic}", types[topic.split("/")[1]], typestore=store)
        for k, (topic, msg) in enumerate(published):
            writer.write(conns[topic], T0 + k * 1_000_000, serialize_message(msg))


def test_a_recording_and_the_live_node_give_the_same_pairs_and_cameras(live: Live) -> None:
    namespace = "/live/same"
    node = live.node(namespace, camera_info_wait=0.5)
    cam = live.harness.camera(namespace, outputs=("disparity",))
    live.ready(node, cam)
    published: list[tuple[str, Any]] = []
    for case, stamp_ns, messages in frames():
        for topic, msg in messages:
            side, kind = topic.split("/")
            cam.publish(side, image=msg if kind == "image_rect" else None, info=msg if kind == "camera_info" else None)
            published.append((topic, msg))
        # Each frame taken in (and a pair answered: a newer pair would replace it in the mailbox)
        # before the next: the order the recording keeps is the node's order.
        images = sum(1 for t, _ in published if t.endswith("image_rect"))
        wait_for(lambda n=images: live.counts(node, "images_in")["images_in"] == n, 30, f"{images} images not in")
        if case != "unpaired":
            cam.wait("disparity", stamp_ns)
    pair_stamps = [stamp for case, stamp, _ in frames() if case != "unpaired"]
    live_cameras = {s: (cam.got("disparity", s).f, cam.got("disparity", s).t) for s in pair_stamps}
    status = wait_for(lambda: (s := live.status(node)).get("frames_out") == "5" and s, 30, "not every pair out")

    record(live.tmp / "same", namespace, published)
    bag = StereoBag(live.tmp / "same", f"{namespace}/left/image_rect", f"{namespace}/right/image_rect",
                    sync=SyncConfig(camera_info_wait_s=0.5))  # the node's options  # fmt: skip
    pairs = list(bag.pairs())
    assert [p.stamp_ns for p in pairs] == pair_stamps == sorted(cam.stamps("disparity"))
    bag_cameras = {p.stamp_ns: (p.camera.fx, p.camera.baseline_m) if p.camera else (math.nan, math.nan) for p in pairs}
    for stamp_ns in pair_stamps:  # the message's float32 f and T; NaN where the camera is unknown
        np.testing.assert_array_equal(np.float32(bag_cameras[stamp_ns]), np.float32(live_cameras[stamp_ns]))
    known = [not math.isnan(live_cameras[s][0]) for s in pair_stamps]
    assert known == [True, False, False, False, True]
    assert int(status["images_unpaired"]) == bag.counts.unpaired == 1
    problems = [p.camera_problem for p in pairs if p.camera is None]
    assert problems[0].startswith("left camera_info P has no focal length")
    assert "negative baseline" in problems[1] and problems[2].startswith("no left camera_info stamped")
    log = node.log()
    assert all(problem in log for problem in problems), log  # the node names each reason too
