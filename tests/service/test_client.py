"""The client package and ``python -m service.client`` against the real front-end (fake model)."""

from __future__ import annotations

import json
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
from tests.service.helpers import REPO, ServiceProcess, encode
from tests.service.test_grpc_behaviour import fake_server, pair


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    proc = fake_server(tmp_path_factory.mktemp("client"), fake_delay_s="0.1")
    try:
        proc.wait_ready()
        yield proc
    finally:
        assert proc.stop() == 0, proc.log()


def cli(server: ServiceProcess, *args: str) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-m", "service.client", "--grpc-target", server.grpc_target, "--http-url", server.url]
    return subprocess.run([*command, *args], cwd=REPO, capture_output=True, text=True, timeout=120)


def test_sync_grpc_and_http_clients_agree(server: ServiceProcess) -> None:
    left, right = pair(5)
    with StereoClient(server.grpc_target) as grpc_client, HttpStereoClient(server.url) as http_client:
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
        preview = Image.open(out / f"{name}_preview.png")
        assert preview.size == (3 * 128, 64)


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


def _write_bag(path: Path, storage: StoragePlugin, stamps: list[int], focal: float, baseline: float) -> None:
    store = get_typestore(Stores.ROS2_HUMBLE)
    t = store.types
    with Writer(path, version=9, storage_plugin=storage) as writer:
        conns = {
            topic: writer.add_connection(topic, msgtype, typestore=store)
            for topic, msgtype in (
                ("/stereo/left/image_rect", "sensor_msgs/msg/Image"),
                ("/stereo/right/image_rect", "sensor_msgs/msg/Image"),
                ("/stereo/left/camera_info", "sensor_msgs/msg/CameraInfo"),
                ("/stereo/right/camera_info", "sensor_msgs/msg/CameraInfo"),
            )
        }

        def header(ns: int, frame: str) -> Any:
            stamp = t["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
            return t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

        for side, tx in (("left", 0.0), ("right", -focal * baseline)):
            info = t["sensor_msgs/msg/CameraInfo"](
                header=header(stamps[0] - 1000, f"{side}_optical"), height=64, width=128,
                distortion_model="plumb_bob", d=np.zeros(5), k=np.array([focal, 0, 64, 0, focal, 32, 0, 0, 1.0]),
                r=np.eye(3).ravel(), p=np.array([focal, 0, 64, tx, 0, focal, 32, 0, 0, 0, 1.0, 0]),
                binning_x=0, binning_y=0,
                roi=t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
            )  # fmt: skip
            topic = f"/stereo/{side}/camera_info"
            writer.write(conns[topic], stamps[0] - 1000, store.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))
        for i, ns in enumerate(stamps):
            left, right = pair(300 + i)
            for side, image, offset in (("left", left, 0), ("right", right[:, :, ::-1], 1000 * i)):
                msg = t["sensor_msgs/msg/Image"](
                    header=header(ns + offset, f"{side}_optical"), height=64, width=128,
                    encoding="rgb8" if side == "left" else "bgr8", is_bigendian=0, step=128 * 3,
                    data=np.ascontiguousarray(image).ravel(),
                )  # fmt: skip
                topic = f"/stereo/{side}/image_rect"
                writer.write(conns[topic], ns + offset, store.serialize_cdr(msg, "sensor_msgs/msg/Image"))


@pytest.mark.parametrize("storage", [StoragePlugin.MCAP, StoragePlugin.SQLITE3])
def test_cli_streams_a_bag_into_a_disparity_bag(server: ServiceProcess, tmp_path: Path, storage: StoragePlugin) -> None:
    stamps = [1_700_000_000_000_000_000 + i * 100_000_000 for i in range(3)]
    _write_bag(tmp_path / "run", storage, stamps, focal=720.0, baseline=0.54)
    out_bag = tmp_path / "run_depth"
    done = cli(
        server, "--bag", str(tmp_path / "run"), "--left-topic", "/stereo/left/image_rect",
        "--right-topic", "/stereo/right/image_rect", "--left-info-topic", "/stereo/left/camera_info",
        "--right-info-topic", "/stereo/right/camera_info", "--output-bag", str(out_bag),
        "--output-storage", "mcap" if storage == StoragePlugin.MCAP else "sqlite3",
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert "3 frame(s) over grpc-stream: 3 ok" in done.stdout
    store = get_typestore(Stores.ROS2_HUMBLE)
    got: dict[str, list[tuple[int, Any]]] = {}
    with AnyReader([out_bag], default_typestore=store) as reader:
        for conn, timestamp, raw in reader.messages():
            got.setdefault(conn.topic, []).append((timestamp, reader.deserialize(raw, conn.msgtype)))
    assert sorted(got) == ["/cfnet/disparity", "/cfnet/uncertainty"]
    assert [ts for ts, _ in got["/cfnet/disparity"]] == stamps
    pairs = zip(got["/cfnet/disparity"], got["/cfnet/uncertainty"], strict=True)
    for i, ((_, disparity), (_, uncertainty)) in enumerate(pairs):
        left, right = pair(300 + i)
        assert disparity.f == pytest.approx(720.0) and disparity.t == pytest.approx(0.54)
        assert disparity.min_disparity == 0.0 and disparity.max_disparity == 64.0
        assert disparity.header.frame_id == "left_optical"
        image = disparity.image
        assert (image.encoding, image.height, image.width, image.step) == ("32FC1", 64, 128, 512)
        d = np.frombuffer(image.data.tobytes(), "<f4").reshape(64, 128)
        assert np.array_equal(d, left[..., 0].astype(np.float32))  # the service's map, bit for bit
        u = np.frombuffer(uncertainty.data.tobytes(), "<f4").reshape(64, 128)
        assert uncertainty.encoding == "32FC1" and np.array_equal(u, right[..., 1].astype(np.float32))
