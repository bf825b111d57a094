"""A numpy-only stand-in for ``model.predictor`` used by the engine tests (no torch).

``disparity`` is the left image's red channel and ``uncertainty`` the right image's green
channel, so every answer can be matched to its pair exactly. Environment knobs (inherited by
the spawned worker): ``CFNET_FAKE_DELAY_S`` (seconds per batch), ``CFNET_FAKE_FAIL_BUILD``
(raise while building), ``CFNET_FAKE_LOG`` (append the marker of each pair run, see
:func:`marker`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cfnet_geometry import padded_shape
from model.pipeline import DonePredictions
from service.workers.spec import WorkerSpec


@dataclass
class FakePrediction:
    disparity: np.ndarray
    uncertainty: np.ndarray


def marker(image: np.ndarray) -> int:
    """The id a test wrote into the first two bytes of an image."""
    return int(image[0, 0, 0]) + 256 * int(image[0, 0, 1])


class FakePredictor:
    def __init__(self, spec: WorkerSpec) -> None:
        if os.environ.get("CFNET_FAKE_FAIL_BUILD"):
            raise FileNotFoundError("fake checkpoint missing")
        self.weights_id = "fake-weights"
        self.random_weights = True
        self.device = spec.device
        self.max_disparity = spec.max_disparity
        self.activation = spec.activation
        self.precision = spec.precision
        self.precision_note: str | None = None
        self.lineage: Mapping[str, Any] | None = None
        self.delay = float(os.environ.get("CFNET_FAKE_DELAY_S", "0.2"))
        self.log = os.environ.get("CFNET_FAKE_LOG")

    def predict_batch(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> list[FakePrediction]:
        # The real predictor's contract: one padded shape per batch (sizes may differ).
        if len({padded_shape(x.shape[0], x.shape[1]) for x in [*lefts, *rights]}) != 1:
            raise ValueError("a batch needs one padded shape")
        time.sleep(self.delay)
        if self.log:
            with open(self.log, "a") as f:
                f.write(" ".join(str(marker(x)) for x in lefts) + "\n")
        return [
            FakePrediction(left[..., 0].astype(np.float32), right[..., 1].astype(np.float32))
            for left, right in zip(lefts, rights, strict=True)
        ]

    def submit(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> DonePredictions:
        """The batch run at once, as a CPU predictor's is."""
        t0 = time.perf_counter()
        predictions = self.predict_batch(lefts, rights)
        return DonePredictions(predictions, time.perf_counter() - t0)

    def device_info(self) -> None:
        return None

    def memory_stats(self) -> None:
        return None


def build_predictor(spec: WorkerSpec) -> FakePredictor:
    return FakePredictor(spec)
