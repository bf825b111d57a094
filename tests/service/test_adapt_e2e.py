"""A fleet's path end to end on small data (docs/adapt.md): record, adapt a few steps, serve, answer.

The recording is a rosbag2 of the four topics (rectified images and camera_info, as ``ros2 bag
record`` writes a camera driver's), ``python -m model.adapt --bag`` adapts the shipped weights on
it in a subprocess, exactly as the walk-through runs it; ``python -m service`` then serves the
adapted weights, and both transports name them: the weights id of every answer and the lineage of
GET /v1/model and GetModelInfo.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin

from model.adapt.sources import BagSource
from model.checkpoint import load_checkpoint
from model.data.datasets import SyntheticDataset
from model.data.synthetic import SyntheticConfig
from service.client import Frame, StereoClient
from tests.recordings.support import STAMP0, write_stereo_bag
from tests.service.helpers import REPO, ServiceProcess, encode

SHIPPED = REPO / "weights" / "cfnet_synthetic.fp16.pt"


def record(bag: Path, n: int) -> None:
    """A rosbag2 of ``n`` rectified 64×128 frames of a camera that the training scenes do not have
    (gamma, noise, blur), 10 Hz, with each camera's camera_info."""
    cfg = SyntheticConfig(
        height=64, width=128, max_disparity=30, gamma_range=(0.6, 0.8), noise_range=(0.015, 0.03), blur_prob=0.9
    )
    scenes = SyntheticDataset(cfg, length=n, seed=2424)
    frames = [(scenes[i].left, scenes[i].right) for i in range(n)]
    stamps = [STAMP0 + i * 100_000_000 for i in range(n)]
    write_stereo_bag(bag, StoragePlugin.MCAP, stamps, 100.0, 0.12, frames=frames)


@pytest.fixture(scope="module")
def adapted(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, Path, Path]]:
    """(recording, adapted weights, run folder) after ``python -m model.adapt`` ran on the recording."""
    tmp = tmp_path_factory.mktemp("adapt_e2e")
    bag = tmp / "run1"
    record(bag, 6)
    out = tmp / "fleet.fp16.pt"
    command = [
        sys.executable, "-m", "model.adapt", "--weights", str(SHIPPED), "--bag", str(bag), "--out", str(out),
        "steps=2", "crop=[64, 128]", "num_threads=1", "num_workers=0", f"out_dir={tmp / 'run'}",
        "sgbm_max_disparity=32", "safety.min_pairs=4", "safety.max_pairs=2",
        # two steps move the held-out score by noise either way; what the refusal does is tested
        # on its own (tests/model/adapt): here the written path is the one under test
        "safety.tolerance_photometric=0.05", "safety.tolerance_lr=20", "safety.tolerance_sgbm=20",
    ]  # fmt: skip
    done = subprocess.run(
        command, cwd=REPO, capture_output=True, text=True, timeout=300,
        env={"PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE", "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "weights id" in done.stdout and "held-out (2 pairs), before -> after" in done.stdout
    yield bag, out, tmp / "run"


@pytest.fixture(scope="module")
def server(adapted: tuple[Path, Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServiceProcess]:
    _, out, _ = adapted
    proc = ServiceProcess(
        tmp_path_factory.mktemp("adapt_serve") / "service.log",
        checkpoint=str(out), allow_random_weights="false", max_disparity="96",
    )  # fmt: skip
    try:
        proc.wait_ready()
        yield proc
    finally:
        assert proc.stop() == 0, proc.log()


def test_record_adapt_serve_answer(adapted: tuple[Path, Path, Path], server: ServiceProcess) -> None:
    bag, out, run = adapted
    adapted_id = load_checkpoint(out).weights_id
    parent_id = load_checkpoint(SHIPPED).weights_id
    assert adapted_id != parent_id
    # GET /v1/model names the adapted weights and how they were made
    doc = server.client.get("/v1/model").json()
    assert doc["weights_id"] == adapted_id and doc["random_weights"] is False and doc["max_disparity"] == 96
    lineage = doc["lineage"]
    assert lineage["parent_weights_id"] == parent_id
    recording = BagSource(bag)
    assert lineage["recordings_sha256"] == recording.fingerprint()
    assert "rosbag2" in lineage["recordings"] and "f 100 px, baseline 0.12 m" in lineage["recordings"]
    assert (lineage["pairs"], lineage["heldout_pairs"], lineage["steps"]) == (4, 2, 2)
    assert {x["name"]: x["weight"] for x in lineage["losses"]} == {
        "photometric": 1.0,
        "smoothness": 0.05,
        "proxy": 0.05,
    }
    assert lineage["settings"]["source"] == {"type": "rosbag2", "paths": [str(bag)]}
    assert lineage["heldout_after"]["pairs"] == 2
    report = json.loads((run / "report.json").read_text())
    assert report["lineage"]["heldout_after"] == {k: float(v) for k, v in lineage["heldout_after"].items()}
    # an answer over HTTP names them as every answer names its weights
    left, right = recording[5].left, recording[5].right  # a held-out frame of the recording
    r = server.client.post("/disparity", files={"left": encode(left), "right": encode(right)}, data={"format": "npz"})
    assert r.status_code == 200 and r.headers["x-cfnet-weights-id"] == adapted_id
    with np.load(io.BytesIO(r.content)) as npz:
        disparity = npz["disparity"]
    assert (
        disparity.shape == (64, 128) and np.isfinite(disparity).all() and 0 <= disparity.min() <= disparity.max() < 96
    )
    # ... and over gRPC, with the same lineage
    with StereoClient(server.grpc_target, plaintext=True) as client:
        answer = client.predict(Frame(encode(left), encode(right), frame_id="f5"))
        info = client.model_info()
    assert answer.ok and answer.metadata.weights_id == adapted_id
    assert info["weights_id"] == adapted_id and info["lineage"]["parent_weights_id"] == parent_id
    assert info["lineage"]["steps"] == 2 and json.loads(info["lineage"]["settings_json"]) == lineage["settings"]
    assert answer.disparity is not None and np.allclose(answer.disparity, disparity, atol=1e-4)
