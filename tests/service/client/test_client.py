"""The client package and ``python -m service.client`` against the real front-end (fake model)."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from service.client import Frame, HttpStereoClient, StereoClient
from tests.service.fakes import fake_server, pair
from tests.service.helpers import REPO, ServiceProcess, encode


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    proc = fake_server(tmp_path_factory.mktemp("client"), fake_delay_s="0.1")
    try:
        proc.wait_ready()
        yield proc
    finally:
        assert proc.stop() == 0, proc.log()


def cli(server: ServiceProcess, *args: str) -> subprocess.CompletedProcess[str]:
    command = [
        sys.executable, "-m", "service.client", "--insecure", "--grpc-target", server.grpc_target,
        "--http-url", server.url,
    ]  # fmt: skip
    return subprocess.run([*command, *args], cwd=REPO, capture_output=True, text=True, timeout=120)


def test_sync_grpc_and_http_clients_agree(server: ServiceProcess) -> None:
    left, right = pair(5)
    with StereoClient(server.grpc_target, plaintext=True) as grpc_client, HttpStereoClient(server.url) as http_client:
        a = grpc_client.predict(Frame(encode(left), encode(right), frame_id="a"))
        b = http_client.predict(Frame(encode(left), encode(right), frame_id="a"))
        streamed = list(grpc_client.stream_predict([Frame(left, right, frame_id=str(i)) for i in range(3)]))
        assert grpc_client.model_info()["max_disparity"] == http_client.model_info()["max_disparity"]
    assert a.ok and b.ok and a.disparity is not None and b.disparity is not None
    assert np.array_equal(a.disparity, left[..., 0].astype(np.float32)) and np.array_equal(a.disparity, b.disparity)
    assert [r.frame_id for r in streamed] == ["0", "1", "2"] and all(r.ok for r in streamed)


@pytest.mark.parametrize("transport", ["http", "grpc-unary", "grpc-stream"])
def test_cli_over_a_folder_writes_files_that_decode(server: ServiceProcess, tmp_path: Path, transport: str) -> None:
    pairs = {f"img{i}": pair(200 + i) for i in range(3)}
    folder = tmp_path / "in"
    (folder / "left").mkdir(parents=True)
    (folder / "right").mkdir()
    for name, (left, right) in pairs.items():
        (folder / "left" / f"{name}.png").write_bytes(encode(left))
        (folder / "right" / f"{name}.png").write_bytes(encode(right))
    out = tmp_path / "out"
    summary = tmp_path / "summary.json"
    done = cli(
        server, str(folder), "--transport", transport, "--out", str(out), "--concurrency", "2",
        "--summary-json", str(summary), "--max-uncertainty", "100",
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert "3 frame(s) over" in done.stdout and "throughput" in done.stdout and "ms (batch" in done.stdout
    stats = json.loads(summary.read_text())
    assert stats["frames"] == stats["ok"] == 3 and stats["throughput_fps"] > 0 and stats["latency_p50_s"] > 0
    for name, (left, right) in pairs.items():
        with np.load(out / f"{name}.npz") as npz:
            assert np.array_equal(npz["disparity"], left[..., 0].astype(np.float32))
            assert np.array_equal(npz["valid"], right[..., 1].astype(np.float32) <= 100)
        kitti = np.asarray(Image.open(out / f"{name}_disparity.png"))
        assert kitti.dtype == np.uint16
        expected = np.where(right[..., 1] <= 100, np.rint(left[..., 0].astype(np.float64) * 256), 0)
        assert np.array_equal(kitti, expected.astype(np.uint16))
        preview = np.asarray(Image.open(out / f"{name}_preview.png"))
        # three panels over a footer of colour bars; the first panel is the left image itself
        assert preview.shape[1] == 3 * 128 and preview.shape[0] > 64
        assert np.array_equal(preview[:64, :128], left)


def test_cli_one_pair_and_name_suffix_folder(server: ServiceProcess, tmp_path: Path) -> None:
    left, right = pair(210)
    (tmp_path / "a_left.png").write_bytes(encode(left))
    (tmp_path / "a_right.png").write_bytes(encode(right))
    done = cli(server, str(tmp_path), "--out", str(tmp_path / "o1"), "--formats", "npz")
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in (tmp_path / "o1").iterdir()) == ["a.npz"]
    done = cli(server, str(tmp_path / "a_left.png"), str(tmp_path / "a_right.png"), "--out", str(tmp_path / "o2"))
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "o2" / "a_left_disparity.png").is_file()
    (tmp_path / "b_left.png").write_bytes(b"junk")
    (tmp_path / "b_right.png").write_bytes(encode(right))
    done = cli(server, str(tmp_path), "--transport", "grpc-stream")
    assert done.returncode == 1 and "b: error INVALID_ARGUMENT bad_image" in done.stdout, done.stdout


LEFT, RIGHT = "/stereo/left/image_rect", "/stereo/right/image_rect"
LEFT_INFO, RIGHT_INFO = "/stereo/left/camera_info", "/stereo/right/camera_info"
STAMP0 = 1_700_000_000_000_000_000


def _write_bag(
    path: Path,
    storage: StoragePlugin,
    stamps: list[int],
    focal: float | list[float],
    baseline: float,
    infos: str | None = "after",
    without_info: frozenset[int] = frozenset(),
    info_offset_ns: int = 0,
    cx_right: float = 64.0,
) -> None:
    """A stereo bag as a camera driver writes one: per frame the left and right image (the right
    stamped up to 1 µs·i later) and, unless ``infos`` is None, each camera's CameraInfo at its
    image's stamp (+ ``info_offset_ns``), ``"before"`` or ``"after"`` the images; no info for
    frames in ``without_info``.
    ``focal`` may change per frame (a zoom), to show each pair gets the info of its own stamp;
    the left principal point is at x = 64 px, the right one at ``cx_right``."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    t = store.types
    focals = focal if isinstance(focal, list) else [focal] * len(stamps)
    topics = [(LEFT, "sensor_msgs/msg/Image"), (RIGHT, "sensor_msgs/msg/Image")]
    if infos is not None:
        topics += [(LEFT_INFO, "sensor_msgs/msg/CameraInfo"), (RIGHT_INFO, "sensor_msgs/msg/CameraInfo")]
    with Writer(path, version=9, storage_plugin=storage) as writer:
        conns = {topic: writer.add_connection(topic, msgtype, typestore=store) for topic, msgtype in topics}

        def header(ns: int, frame: str) -> Any:
            stamp = t["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
            return t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

        def info(side: str, ns: int, f: float) -> tuple[str, int, bytes]:
            tx = 0.0 if side == "left" else -f * baseline
            cx = 64.0 if side == "left" else cx_right
            message = t["sensor_msgs/msg/CameraInfo"](
                header=header(ns, f"{side}_optical"), height=64, width=128,
                distortion_model="plumb_bob", d=np.zeros(5), k=np.array([f, 0, cx, 0, f, 32, 0, 0, 1.0]),
                r=np.eye(3).ravel(), p=np.array([f, 0, cx, tx, 0, f, 32, 0, 0, 0, 1.0, 0]),
                binning_x=0, binning_y=0,
                roi=t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
            )  # fmt: skip
            return f"/stereo/{side}/camera_info", ns, store.serialize_cdr(message, "sensor_msgs/msg/CameraInfo")

        for i, ns in enumerate(stamps):
            left, right = pair(300 + i)
            messages = []
            for side, image, offset in (("left", left, 0), ("right", right[:, :, ::-1], 1000 * i)):
                msg = t["sensor_msgs/msg/Image"](
                    header=header(ns + offset, f"{side}_optical"), height=64, width=128,
                    encoding="rgb8" if side == "left" else "bgr8", is_bigendian=0, step=128 * 3,
                    data=np.ascontiguousarray(image).ravel(),
                )  # fmt: skip
                messages.append((f"/stereo/{side}/image_rect", ns + offset, store.serialize_cdr(msg, msg.__msgtype__)))
            if infos is not None and i not in without_info:
                side_infos = [
                    info("left", ns + info_offset_ns, focals[i]),
                    info("right", ns + 1000 * i + info_offset_ns, focals[i]),
                ]
                messages = side_infos + messages if infos == "before" else messages + side_infos
            for k, (topic, _, data) in enumerate(messages):
                # the recorder's log time: when the message arrived (infos "after": later)
                writer.write(conns[topic], ns + 100 * k, data)


def _read_bag(path: Path) -> dict[str, list[tuple[int, Any]]]:
    store = get_typestore(Stores.ROS2_HUMBLE)
    got: dict[str, list[tuple[int, Any]]] = {}
    with AnyReader([path], default_typestore=store) as reader:
        for conn, timestamp, raw in reader.messages():
            got.setdefault(conn.topic, []).append((timestamp, reader.deserialize(raw, conn.msgtype)))
    return got


def _bag_cli(server: ServiceProcess, bag: Path, out_bag: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return cli(
        server, "--bag", str(bag), "--left-topic", LEFT, "--right-topic", RIGHT, "--output-bag", str(out_bag), *extra
    )


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_cli_streams_a_bag_into_a_disparity_bag(server: ServiceProcess, tmp_path: Path, storage: StoragePlugin) -> None:
    """The driver's way: each CameraInfo at its image's stamp, written after the images. Every
    DisparityImage, the first included, carries that frame's f and T."""
    stamps = [STAMP0 + i * 100_000_000 for i in range(3)]
    focals = [720.0, 700.0, 680.0]
    _write_bag(tmp_path / "run", storage, stamps, focal=focals, baseline=0.54, infos="after")
    out_bag = tmp_path / "run_depth"
    done = _bag_cli(
        server, tmp_path / "run", out_bag, "--left-info-topic", LEFT_INFO, "--right-info-topic", RIGHT_INFO,
        "--output-storage", "mcap" if storage == StoragePlugin.MCAP else "sqlite3",
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert "3 frame(s) over grpc-stream: 3 ok" in done.stdout
    assert "CameraInfo" not in done.stderr, done.stderr  # no warning: every pair found its info
    got = _read_bag(out_bag)
    assert sorted(got) == ["/cfnet/disparity", "/cfnet/uncertainty"]
    assert [ts for ts, _ in got["/cfnet/disparity"]] == stamps
    pairs = zip(got["/cfnet/disparity"], got["/cfnet/uncertainty"], strict=True)
    for i, ((_, disparity), (_, uncertainty)) in enumerate(pairs):
        left, right = pair(300 + i)
        assert disparity.f == pytest.approx(focals[i]) and disparity.t == pytest.approx(0.54), i
        assert disparity.min_disparity == 0.0 and disparity.max_disparity == 64.0
        assert disparity.header.frame_id == "left_optical"
        image = disparity.image
        assert (image.encoding, image.height, image.width, image.step) == ("32FC1", 64, 128, 512)
        d = np.frombuffer(image.data.tobytes(), "<f4").reshape(64, 128)
        assert np.array_equal(d, left[..., 0].astype(np.float32))  # the service's map, bit for bit
        u = np.frombuffer(uncertainty.data.tobytes(), "<f4").reshape(64, 128)
        assert uncertainty.encoding == "32FC1" and np.array_equal(u, right[..., 1].astype(np.float32))


def test_cli_bag_without_camera_info_warns_and_writes_nan(server: ServiceProcess, tmp_path: Path) -> None:
    """No CameraInfo topic at all: a warning, the disparity maps still written, f and T NaN
    (unknown) instead of 0; --focal-px/--baseline-m fill them in."""
    stamps = [STAMP0 + i * 100_000_000 for i in range(2)]
    _write_bag(tmp_path / "run", StoragePlugin.MCAP, stamps, focal=720.0, baseline=0.54, infos=None)
    done = _bag_cli(server, tmp_path / "run", tmp_path / "out1")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "f and T are unknown, written as NaN" in done.stderr, done.stderr
    written = _read_bag(tmp_path / "out1")["/cfnet/disparity"]
    assert len(written) == 2
    for i, (_, disparity) in enumerate(written):
        assert np.isnan(disparity.f) and np.isnan(disparity.t)
        d = np.frombuffer(disparity.image.data.tobytes(), "<f4").reshape(64, 128)
        assert np.array_equal(d, pair(300 + i)[0][..., 0].astype(np.float32))
    done = _bag_cli(server, tmp_path / "run", tmp_path / "out2", "--focal-px", "650", "--baseline-m", "0.3")
    assert done.returncode == 0 and "unknown" not in done.stderr, done.stderr
    for _, disparity in _read_bag(tmp_path / "out2")["/cfnet/disparity"]:
        assert disparity.f == pytest.approx(650.0) and disparity.t == pytest.approx(0.3)


def test_bag_pairs_wait_for_their_own_camera_info(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """read_stereo_pairs: infos after the images, a frame whose info never comes (warned, None),
    and the nearest info within --max-dt-ms rather than the latest one."""
    from service.client.bag import read_stereo_pairs

    stamps = [STAMP0 + i * 100_000_000 for i in range(4)]
    focals = [720.0, 710.0, 700.0, 690.0]
    _write_bag(tmp_path / "run", StoragePlugin.MCAP, stamps, focals, 0.54, infos="after", without_info=frozenset({1}))
    with caplog.at_level(logging.WARNING, logger="service.client.bag"):
        got = list(read_stereo_pairs(tmp_path / "run", LEFT, RIGHT, LEFT_INFO, RIGHT_INFO, max_dt_s=0.005))
    assert [p.stamp_ns for p in got] == stamps
    assert [p.focal_px for p in got] == [720.0, None, 700.0, 690.0]
    assert [p.baseline_m for p in got] == [pytest.approx(0.54), None, pytest.approx(0.54), pytest.approx(0.54)]
    warned = [r.getMessage() for r in caplog.records]
    assert any(f"pair {stamps[1]:019d} has no {LEFT_INFO} within 5 ms" in m for m in warned), warned
    assert any("1 of 4 pair(s) had no CameraInfo" in m for m in warned), warned
    # the nearest info within the window, not the latest one: infos 2 ms after their images
    _write_bag(tmp_path / "late", StoragePlugin.SQLITE3, stamps, focals, 0.54, infos="after", info_offset_ns=2_000_000)
    got = list(read_stereo_pairs(tmp_path / "late", LEFT, RIGHT, LEFT_INFO, RIGHT_INFO, max_dt_s=0.005))
    assert [p.focal_px for p in got] == focals
    # 2 ms is outside a 1 ms window: every pair is warned about and has no f/T
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="service.client.bag"):
        got = list(read_stereo_pairs(tmp_path / "late", LEFT, RIGHT, LEFT_INFO, RIGHT_INFO, max_dt_s=0.001))
    assert [(p.focal_px, p.baseline_m) for p in got] == [(None, None)] * 4
    assert any("4 of 4 pair(s) had no CameraInfo" in r.getMessage() for r in caplog.records)


def test_cli_bag_disparity_follows_the_node_conventions(server: ServiceProcess, tmp_path: Path) -> None:
    """A rig whose principal points differ (cx_l - cx_r = -7.5 px): the output bag's
    DisparityImage is the service's map minus cx_l - cx_r, its range shifted the same way and
    delta_d the float32 step over it, as the ROS 2 node publishes it (stereo_msgs' convention)."""
    stamps = [STAMP0 + i * 100_000_000 for i in range(2)]
    _write_bag(tmp_path / "run", StoragePlugin.MCAP, stamps, focal=700.0, baseline=0.54, cx_right=71.5)
    done = _bag_cli(server, tmp_path / "run", tmp_path / "out", "--left-info-topic", LEFT_INFO,
                    "--right-info-topic", RIGHT_INFO)  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    written = _read_bag(tmp_path / "out")["/cfnet/disparity"]
    assert len(written) == 2
    for i, (_, disparity) in enumerate(written):
        d = np.frombuffer(disparity.image.data.tobytes(), "<f4").reshape(64, 128)
        network = pair(300 + i)[0][..., 0].astype(np.float32)  # the fake model's answer
        assert np.array_equal(d, network + np.float32(7.5))
        assert (disparity.min_disparity, disparity.max_disparity) == (7.5, 71.5)
        assert disparity.delta_d == np.spacing(np.float32(71.5))
    # Without CameraInfo the camera is unknown: no shift, the network's range.
    done = _bag_cli(server, tmp_path / "run", tmp_path / "plain")
    assert done.returncode == 0, done.stdout + done.stderr
    (_, first), _ = _read_bag(tmp_path / "plain")["/cfnet/disparity"]
    assert (first.min_disparity, first.max_disparity, first.delta_d) == (0.0, 64.0, np.spacing(np.float32(64.0)))
    d = np.frombuffer(first.image.data.tobytes(), "<f4").reshape(64, 128)
    assert np.array_equal(d, pair(300)[0][..., 0].astype(np.float32))


def test_bag_pairs_carry_the_principal_point_offset(tmp_path: Path) -> None:
    from service.client.bag import read_stereo_pairs

    stamps = [STAMP0 + i * 100_000_000 for i in range(3)]
    _write_bag(tmp_path / "run", StoragePlugin.SQLITE3, stamps, 700.0, 0.54, without_info=frozenset({1}), cx_right=60.0)
    got = list(read_stereo_pairs(tmp_path / "run", LEFT, RIGHT, LEFT_INFO, RIGHT_INFO))
    assert [p.doffs for p in got] == [4.0, 0.0, 4.0]  # unknown camera (no CameraInfo): no shift
    got = list(read_stereo_pairs(tmp_path / "run", LEFT, RIGHT))
    assert [p.doffs for p in got] == [0.0] * 3


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_a_rosbag2_folder_named_dot_bag_is_read(tmp_path: Path, storage: StoragePlugin) -> None:
    """rosbags takes every path ending in .bag for a ROS 1 bag file; the client tells a rosbag2
    recording by its metadata.yaml, whatever the folder's name."""
    from service.client.bag import read_stereo_pairs

    stamps = [STAMP0 + i * 100_000_000 for i in range(2)]
    _write_bag(tmp_path / "run.bag", storage, stamps, 700.0, 0.54)
    got = list(read_stereo_pairs(tmp_path / "run.bag", LEFT, RIGHT, LEFT_INFO, RIGHT_INFO))
    assert [p.stamp_ns for p in got] == stamps and [p.focal_px for p in got] == [700.0, 700.0]
    assert np.array_equal(got[0].left, pair(300)[0])


def test_bags_that_cannot_be_read_say_why(tmp_path: Path) -> None:
    from service.client.bag import BagError, read_stereo_pairs

    def error(path: Path) -> str:
        with pytest.raises(BagError) as caught:
            list(read_stereo_pairs(path, LEFT, RIGHT))
        assert isinstance(caught.value, ValueError)
        return str(caught.value)

    stamps = [STAMP0]
    _write_bag(tmp_path / "run", StoragePlugin.MCAP, stamps, 700.0, 0.54)
    (mcap,) = (tmp_path / "run").glob("*.mcap")
    assert "one file of a rosbag2 recording: give its folder" in error(mcap)
    (tmp_path / "run" / "metadata.yaml").unlink()
    message = error(tmp_path / "run")
    assert "without metadata.yaml" in message and mcap.name in message and "ros2 bag reindex" in message
    (tmp_path / "empty").mkdir()
    assert "a folder without metadata.yaml, not a rosbag2 recording" in error(tmp_path / "empty")
    assert "no such bag" in error(tmp_path / "missing")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 9}\n")
    assert "not a readable bag" in error(tmp_path / "broken")
    (tmp_path / "ros1.bag").write_bytes(b"#ROSBAG V2.0\n truncated")
    assert "not a readable bag" in error(tmp_path / "ros1.bag")


@pytest.mark.parametrize("transport", ["grpc-stream", "grpc-unary"])
def test_cli_reports_a_bag_it_cannot_read_and_exits_2(server: ServiceProcess, tmp_path: Path, transport: str) -> None:
    """The reader's own error and exit status 2, not grpc.aio's bare CancelledError (the stream
    is cancelled when its request iterator fails) and exit 1."""
    _write_bag(tmp_path / "run", StoragePlugin.MCAP, [STAMP0], 700.0, 0.54)
    done = cli(server, "--bag", str(tmp_path / "run"), "--left-topic", "/nope", "--right-topic", RIGHT,
               "--transport", transport)  # fmt: skip
    assert done.returncode == 2, done.stdout + done.stderr
    assert "no topic(s) ['/nope']" in done.stderr and "CancelledError" not in done.stderr, done.stderr
    (tmp_path / "run" / "metadata.yaml").write_text("not: [a, bag\n")
    done = cli(server, "--bag", str(tmp_path / "run"), "--left-topic", LEFT, "--right-topic", RIGHT,
               "--transport", transport)  # fmt: skip
    assert done.returncode == 2 and "not a readable bag" in done.stderr, done.stdout + done.stderr
