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
from rosbags.rosbag2 import StoragePlugin
from rosbags.typesys import Stores, get_typestore

from service.client import Frame, HttpStereoClient, StereoClient
from tests.recordings.support import LEFT, LEFT_INFO, RIGHT, RIGHT_INFO, STAMP0, write_stereo_bag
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
    write_stereo_bag(tmp_path / "run", storage, stamps, focal=focals, baseline=0.54, infos="after")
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
    write_stereo_bag(tmp_path / "run", StoragePlugin.MCAP, stamps, focal=720.0, baseline=0.54, infos=None)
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


def test_cli_bag_disparity_follows_the_node_conventions(server: ServiceProcess, tmp_path: Path) -> None:
    """A rig whose principal points differ (cx_l - cx_r = -7.5 px): the output bag's
    DisparityImage is the service's map minus cx_l - cx_r, its range shifted the same way and
    delta_d the float32 step over it, as the ROS 2 node publishes it (stereo_msgs' convention)."""
    stamps = [STAMP0 + i * 100_000_000 for i in range(2)]
    write_stereo_bag(tmp_path / "run", StoragePlugin.MCAP, stamps, focal=700.0, baseline=0.54, cx_right=71.5)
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


@pytest.mark.parametrize("transport", ["grpc-stream", "grpc-unary"])
def test_cli_reports_a_bag_it_cannot_read_and_exits_2(server: ServiceProcess, tmp_path: Path, transport: str) -> None:
    """The reader's own error and exit status 2, not grpc.aio's bare CancelledError (the stream
    is cancelled when its request iterator fails) and exit 1."""
    write_stereo_bag(tmp_path / "run", StoragePlugin.MCAP, [STAMP0], 700.0, 0.54)
    done = cli(server, "--bag", str(tmp_path / "run"), "--left-topic", "/nope", "--right-topic", RIGHT,
               "--transport", transport)  # fmt: skip
    assert done.returncode == 2, done.stdout + done.stderr
    assert "no topic(s) ['/nope']" in done.stderr and "CancelledError" not in done.stderr, done.stderr
    (tmp_path / "run" / "metadata.yaml").write_text("not: [a, bag\n")
    done = cli(server, "--bag", str(tmp_path / "run"), "--left-topic", LEFT, "--right-topic", RIGHT,
               "--transport", transport)  # fmt: skip
    assert done.returncode == 2 and "not a readable bag" in done.stderr, done.stdout + done.stderr
