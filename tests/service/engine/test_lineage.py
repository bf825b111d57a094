"""Adapted weights' lineage from the weights file to GET /v1/model and GetModelInfo (no processes)."""

from __future__ import annotations

import json
from dataclasses import asdict
from types import SimpleNamespace
from typing import Any

import pytest

from model.checkpoint import WeightsLineage as FileLineage
from service.engine.model_info import build_model_info
from service.grpc.builders import model_info_message
from service.settings import Settings
from service.workers.messages import LoadedModel, WeightsLineage

SCORE_BEFORE = {"photometric": 0.21, "lr_inconsistent": 12.5, "sgbm_disagree": 8.0, "sgbm_pixels": 4100.0, "pairs": 4.0}
SCORE_AFTER = {"photometric": 0.19, "lr_inconsistent": 10.0, "sgbm_disagree": 6.5, "sgbm_pixels": 4100.0, "pairs": 4.0}


def _file_lineage() -> dict[str, Any]:
    """What model.adapt writes into the weights file's cfnet.lineage (the model side's dataclass)."""
    return asdict(
        FileLineage(
            parent_weights_id="9209773bcd90",
            recordings_sha256="ab" * 32,
            recordings="folder /data/fleet7 (40 pairs)",
            pairs=32,
            heldout_pairs=8,
            steps=120,
            losses={
                "photometric": {"weight": 1.0, "first": 0.2, "last": 0.15},
                "proxy": {"weight": 0.05, "first": 1.5, "last": 1.1},
            },
            settings={"name": "fleet7", "lr": 5e-5, "losses": {"photometric": 1.0, "proxy": 0.05}},
            heldout_before=SCORE_BEFORE,
            heldout_after=SCORE_AFTER,
        )
    )


def _worker(lineage: WeightsLineage | None) -> Any:
    """What build_model_info reads of a WorkerHandle, with a loaded model that reports ``lineage``."""
    loaded = LoadedModel(
        weights_id="5d1c0ffee123", random_weights=False, device="cpu", max_disparity=96, activation="relu",
        precision="fp32", precision_note=None, backend="torch", pid=1, threads=1, load_s=0.1, lineage=lineage,
    )  # fmt: skip
    return SimpleNamespace(
        loaded=loaded,
        spec=SimpleNamespace(index=0, device="cpu", num_threads=1),
        state=SimpleNamespace(value="ready"),
        pid=1,
        restarts=0,
        batches_in_flight=0,
        fatal_error=None,
    )


def test_the_lineage_reaches_both_documents() -> None:
    lineage = WeightsLineage.from_report(_file_lineage())
    assert lineage is not None
    assert lineage.parent_weights_id == "9209773bcd90" and lineage.steps == 120 and lineage.heldout_before.pairs == 4
    assert [(x.name, x.weight, x.last) for x in lineage.losses] == [("photometric", 1.0, 0.15), ("proxy", 0.05, 1.1)]
    settings = Settings(allow_random_weights=True)
    info = build_model_info(settings, [_worker(lineage)], ready=True, draining=False)
    doc = json.loads(info.model_dump_json())
    assert doc["weights_id"] == "5d1c0ffee123"
    assert doc["lineage"]["parent_weights_id"] == "9209773bcd90"
    assert doc["lineage"]["recordings_sha256"] == "ab" * 32
    assert (
        doc["lineage"]["heldout_after"]["photometric"] == 0.19
        and doc["lineage"]["heldout_after"]["sgbm_pixels"] == 4100
    )
    assert doc["lineage"]["losses"][1] == {"name": "proxy", "weight": 0.05, "first": 1.5, "last": 1.1}
    assert doc["lineage"]["settings"]["lr"] == 5e-5
    message = model_info_message(info, settings)
    assert message.HasField("lineage") and message.lineage.parent_weights_id == "9209773bcd90"
    assert message.lineage.steps == 120 and message.lineage.heldout_before.lr_inconsistent == 12.5
    assert [x.name for x in message.lineage.losses] == ["photometric", "proxy"]
    assert json.loads(message.lineage.settings_json) == doc["lineage"]["settings"]


def test_other_weights_have_no_lineage() -> None:
    assert WeightsLineage.from_report(None) is None
    settings = Settings(allow_random_weights=True)
    info = build_model_info(settings, [_worker(None)], ready=True, draining=False)
    assert json.loads(info.model_dump_json())["lineage"] is None
    assert not model_info_message(info, settings).HasField("lineage")
    with pytest.raises(KeyError):
        WeightsLineage.from_report({"parent_weights_id": "x"})
