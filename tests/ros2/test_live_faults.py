"""The node in a live ROS 2 graph against the real CPU service: what it survives.

CompressedImage, missing and bad camera_info, unusable encodings, bad images, frames without a
partner, a burst faster than the service, and a restart of the service under the node.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from cfnet_recordings.images import decode
from service.ros2.cloud import unpack_points
from tests.ros2.graph import CX, CY, FX, T0, B, H, Live, W
from tests.ros2.support import NodeProcess, camera_infos, compressed_message, float_map, image_message, wait_for
from tests.service.helpers import encode, random_pair


def test_compressed_images_and_bad_or_missing_camera_info(live: Live) -> None:
    """CompressedImage (PNG, JPEG) goes to the service as its bytes. Without camera_info, or
    with a zero P, DisparityImage has f = T = NaN, no depth or points2 are published, and the
    reason is logged once and shown in /diagnostics."""
    node = live.node("/live/png", image_transport="compressed", camera_info_wait=0.5)
    cam = live.harness.camera("/live/png", transport="compressed")
    live.ready(node, cam)
    pairs = [random_pair(H, W, 20 + i) for i in range(4)]

    def send(i: int, fmt: str, infos: Any = None) -> tuple[int, bytes, bytes]:
        stamp_ns = T0 + i * 100_000_000
        kind = {"png": "PNG", "jpeg": "JPEG"}[fmt]
        data = [encode(image, kind, **({"quality": 90} if kind == "JPEG" else {})) for image in pairs[i]]
        cam.publish_pair(*(compressed_message(d, f"rgb8; {fmt} compressed bgr8", stamp_ns) for d in data), infos)
        return stamp_ns, data[0], data[1]

    def no_geometry(stamp_ns: int, left: bytes, right: bytes, reason: str) -> None:
        msg = cam.wait("disparity", stamp_ns)
        assert math.isnan(msg.f) and math.isnan(msg.t)
        assert np.array_equal(float_map(msg.image), live.direct(left, right).disparity)
        cam.wait("uncertainty", stamp_ns)

        def shown() -> dict[str, str] | None:
            s = live.status(node)
            return s if s.get("camera_info") == reason else None

        status = wait_for(shown, 30, lambda: f"camera_info {live.status(node).get('camera_info')!r}")
        assert status["_level"] == "1" and reason in status["_message"]

    # No camera_info at all (two frames: the reason is logged once).
    for i in (0, 1):
        no_geometry(*send(i, "png"), "no left and right camera_info received")
    # camera_info with a zero P (an uncalibrated driver).
    stamp_ns = T0 + 2 * 100_000_000
    zero = camera_infos(stamp_ns, (H, W), FX, CX, CY, B)
    for info in zero:
        info.p = [0.0] * 12
    for side, info in zip(("left", "right"), zero, strict=True):  # the first infos: let them arrive first
        cam.publish(side, info=info)
    wait_for(lambda: live.counts(node, "infos_in")["infos_in"] == 2, 30, "camera_infos not received")
    no_geometry(*send(2, "png"), "left camera_info P has no focal length (P[0,0] = 0, P[1,1] = 0): "
                "is the camera calibrated and its images rectified?")  # fmt: skip
    # Then a calibrated JPEG pair: geometry again, colours from the decoded JPEG.
    stamp_ns, left, right = send(3, "jpeg", camera_infos(T0 + 3 * 100_000_000, (H, W), FX, CX, CY, B))
    disparity = cam.wait("disparity", stamp_ns)
    assert (disparity.f, disparity.t) == (np.float32(FX), np.float32(B))
    assert np.array_equal(float_map(disparity.image), live.direct(left, right).disparity)
    points = unpack_points(bytes(cam.wait("points2", stamp_ns).data), H, W)
    assert np.array_equal(points["g"], decode(left)[:, :, 1])
    # Depth and points only for the calibrated frame (each topic arrives in order).
    cam.wait("depth", stamp_ns)
    assert cam.stamps("depth") == cam.stamps("points2") == [stamp_ns]
    wait_for(lambda: live.status(node).get("camera_info") == "ok", 30, "camera_info not ok again")
    log = node.log()
    assert log.count("no left and right camera_info received") == 1, log
    assert log.count("left camera_info P has no focal length") == 1, log


def test_bad_and_unpaired_frames_are_dropped_and_counted(live: Live) -> None:
    """Unusable encodings (one warning), a wrong step, truncated data, left and right of
    different sizes, and images without a partner: each dropped and counted; the next good
    pair is answered as usual."""
    node = live.node("/live/bad", queue_size=3, camera_info_wait=0.0)
    cam = live.harness.camera("/live/bad")
    live.ready(node, cam)
    left, right = random_pair(H, W, 40)
    yuv = np.zeros((H, W, 2), dtype=np.uint8)

    def at(i: int) -> int:
        return T0 + i * 100_000_000

    sent = 0

    def publish(*images: Any) -> None:
        """One frame's images, then wait until the node took them: a burst would overflow the
        input queue (3 deep here), and DDS drops what overflows without a trace."""
        nonlocal sent
        for side, image in zip(("left", "right"), images, strict=False):
            cam.publish(side, image=image)
        sent += len(images)
        wait_for(lambda: live.counts(node, "images_in")["images_in"] == sent, 30, f"{sent} images not in")

    for i in (1, 2):  # yuv422 twice: one warning
        publish(image_message(yuv, "yuv422", at(i)), image_message(yuv, "yuv422", at(i)))
    bad_step = image_message(left, "rgb8", at(3))
    bad_step.step = 3 * W - 1
    publish(bad_step, image_message(right, "rgb8", at(3)))  # the right one waits in vain
    truncated = image_message(right, "rgb8", at(4))
    truncated.data = bytes(truncated.data)[: H * W * 3 - W]
    publish(image_message(left, "rgb8", at(4)), truncated)
    publish(image_message(left, "rgb8", at(5)), image_message(right[:, :128], "rgb8", at(5)))
    publish(image_message(left, "rgb8", at(6)))  # no right image at all
    publish(image_message(left, "rgb8", at(7)), image_message(right, "rgb8", at(7)))
    disparity = cam.wait("disparity", at(7))
    assert math.isnan(disparity.f)  # this camera sends no camera_info
    assert np.array_equal(float_map(disparity.image), live.direct(left, right).disparity)
    expected = {
        "images_in": 13, "dropped_encoding": 4, "dropped_bad_image": 2, "images_unpaired": 3,
        "frames_in": 2, "dropped_size_mismatch": 1, "frames_out": 1, "failed": 0, "lost_in_transport": 0,
    }  # fmt: skip
    wait_for(lambda: live.counts(node, *expected) == expected, 30,
             lambda: f"{live.counts(node, *expected)} != {expected}")  # fmt: skip
    assert cam.stamps("disparity") == [at(7)]
    log = node.log()
    assert log.count("'yuv422' is not one the service takes") == 2, log  # once per topic
    assert "step 479 is less than width x channels x bytes = 480" in log and "pair dropped" in log


def test_stale_frames_are_skipped_and_approximate_stamps_pair(live: Live) -> None:
    """A burst faster than the service: with one frame in flight, the mailbox keeps only the
    newest pair, so the last frame of the burst always comes out and the others are counted as
    skipped; right images 1 ms late pair within the slop, 20 ms late ones do not."""
    node = live.node("/live/burst", approximate_sync=True, slop=0.005, max_in_flight=1, queue_size=20)
    cam = live.harness.camera("/live/burst")
    live.ready(node, cam)
    burst = [T0 + i * 33_000_000 for i in range(8)]
    for i, stamp_ns in enumerate(burst):
        left, right = random_pair(H, W, 50 + i)
        infos = camera_infos(stamp_ns, (H, W), FX, CX, CY, B)
        cam.publish_pair(
            image_message(left, "rgb8", stamp_ns), image_message(right, "rgb8", stamp_ns + 1_000_000), infos
        )
    cam.wait("disparity", burst[-1])
    names = ("frames_in", "frames_out", "frames_skipped", "failed", "in_flight", "pending")
    status = wait_for(lambda: (c := live.counts(node, *names))["frames_out"] + c["frames_skipped"] == 8 and c,
                      60, lambda: f"{live.counts(node, *names)}")  # fmt: skip
    assert status["frames_in"] == 8 and status["failed"] == 0 and status["frames_skipped"] >= 1
    out = cam.stamps("disparity")
    assert len(out) == status["frames_out"] and set(out) <= set(burst) and out[-1] == burst[-1]
    # 20 ms apart: no pair; the next good pair drops both as unpaired.
    late = T0 + 10 * 33_000_000
    left, right = random_pair(H, W, 60)
    cam.publish("left", image=image_message(left, "rgb8", late))
    cam.publish("right", image=image_message(right, "rgb8", late + 20_000_000))
    cam.publish_pair(image_message(left, "rgb8", late + 100_000_000), image_message(right, "rgb8", late + 101_000_000))
    cam.wait("disparity", late + 100_000_000)
    wait_for(lambda: live.counts(node, "images_unpaired")["images_unpaired"] == 2, 30,
             lambda: f"{live.status(node)}")  # fmt: skip


def test_the_node_survives_a_restart_of_the_service(live: Live) -> None:
    """The service stops (SIGTERM) and a new one starts behind the same target: the node keeps
    one pending pair while it is gone (bounded memory), reconnects with back-off, and its next
    answer is the new service's direct answer (which later tests then use)."""
    node = live.node("/live/restart", reconnect_max_backoff=2.0)
    cam = live.harness.camera("/live/restart")
    live.ready(node, cam)
    left, right = random_pair(H, W, 70)
    infos = camera_infos(T0, (H, W), FX, CX, CY, B)
    cam.publish_pair(image_message(left, "rgb8", T0), image_message(right, "rgb8", T0), infos)
    before = float_map(cam.wait("disparity", T0).image)
    live.restart_service()  # stopped now; the new one boots while the node waits
    wait_for(lambda: live.status(node).get("connection") in ("reconnecting", "connecting"), 60,
             lambda: f"{live.status(node)}")  # fmt: skip
    rss = node.rss_bytes()
    for i in range(1, 41):  # 40 pairs while the service is gone, each taken in before the next
        stamp_ns = T0 + i * 50_000_000
        infos = camera_infos(stamp_ns, (H, W), FX, CX, CY, B)
        cam.publish_pair(image_message(left, "rgb8", stamp_ns), image_message(right, "rgb8", stamp_ns), infos)
        wait_for(lambda i=i: live.counts(node, "frames_in")["frames_in"] == 1 + i, 30, f"pair {i} not in")
    names = ("frames_in", "frames_skipped", "pending", "in_flight")
    gone = {"frames_in": 41, "frames_skipped": 39, "pending": 1, "in_flight": 0}
    wait_for(lambda: live.counts(node, *names) == gone, 60, lambda: f"{live.counts(node, *names)}")
    assert node.rss_bytes() - rss < 50 * 2**20  # one pending pair, nothing queued
    status = live.status(node)
    assert status["_level"] == "2" and "service" in status["_message"] and node.alive()
    live.serve()
    last = T0 + 40 * 50_000_000
    after = float_map(cam.wait("disparity", last, timeout=180).image)  # the pending pair, sent on reconnection
    assert np.array_equal(after, before) and np.array_equal(after, live.direct(left, right).disparity)
    status = wait_for(lambda: (s := live.status(node)).get("connections") == "2" and s, 60, "?")
    assert status["connection"] == "connected" and status["_level"] == "0"
    assert "(reconnected)" in node.log()


def test_bad_configuration_exits_2(ros_env: dict[str, str], tmp_path: Path) -> None:
    """Settings that cannot work end the node at start, with the reason (exit 2)."""
    cases = {
        "tls": ({"target": "127.0.0.1:1", "ca_file": str(tmp_path / "missing-ca.crt")}, "missing-ca.crt"),
        "transport": ({"plaintext": True, "image_transport": "theora"}, "image_transport must be one of"),
        "tls_and_plaintext": ({"plaintext": True, "cert_file": "/x.crt"}, "given for a plaintext connection"),
    }
    for name, (params, reason) in cases.items():
        node = NodeProcess(f"/bad/{name}", params, ros_env, tmp_path / f"{name}.log")
        assert node.proc.wait(timeout=120) == 2, node.log()
        node.stop()
        assert reason in node.log(), node.log()
