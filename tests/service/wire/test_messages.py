"""The wire's message conversions that the client sends with: the single-copy request bytes and
the frames they stand for, checked against protobuf's own serialisation."""

from __future__ import annotations

import numpy as np
import pytest

from service.client import Frame
from service.wire.messages import frame_message, request_bytes
from service.wire.stubs import pb

_IMAGES = {
    "rgb": np.arange(5 * 7 * 3, dtype=np.uint8).reshape(5, 7, 3),
    "gray": np.arange(4 * 6, dtype=np.uint8).reshape(4, 6),
    "rgba": np.arange(64 * 96 * 4, dtype=np.uint32).astype(np.uint8).reshape(64, 96, 4),
    "strided": np.arange(6 * 8 * 3, dtype=np.uint8).reshape(6, 8, 3)[:, ::2],
    "empty": np.zeros((0, 4, 3), dtype=np.uint8),
    "png": b"\x89PNG\r\n\x1a\n not decoded by the client",
    "no_bytes": b"",
}


@pytest.mark.parametrize("left, right", [("rgb", "rgb"), ("gray", "png"), ("rgba", "strided"), ("empty", "no_bytes")])
@pytest.mark.parametrize(
    "extra", [{}, {"frame_id": "x" * 300, "focal_px": 500, "baseline_m": 0.1}, {"max_uncertainty": 0.0, "timeout_s": 2}]
)
@pytest.mark.parametrize("skip_stale", [False, True])
def test_requests_are_the_bytes_protobuf_serialises(left: str, right: str, extra: dict, skip_stale: bool) -> None:
    """request_bytes writes each image once into the request, and gives the very bytes protobuf
    serialises for the message built the plain way (constructors, each copying the images)."""
    frame = Frame(_IMAGES[left], _IMAGES[right], skip_stale=skip_stale, **extra)
    policy = pb.SKIP_POLICY_SKIP_STALE if skip_stale else pb.SKIP_POLICY_NEVER
    for cls, fields in ((pb.PredictRequest, {}), (pb.PredictSequenceRequest, {}),
                        (pb.StreamPredictRequest, {"skip_policy": policy})):  # fmt: skip
        plain = cls(frame=frame_message(frame), **fields)  # the constructor copies the frame
        in_place = cls(**fields)
        frame_message(frame, in_place.frame)
        assert in_place == plain
        assert request_bytes(cls(**fields), frame) == plain.SerializeToString()


def test_requests_refuse_what_the_service_would() -> None:
    for bad, match in ((np.zeros((4, 4, 3), np.float32), "uint8"), (np.zeros((2, 2, 2, 2), np.uint8), "shape")):
        with pytest.raises(ValueError, match=match):
            request_bytes(pb.PredictRequest(), Frame(bad, bad))
        with pytest.raises(ValueError, match=match):
            frame_message(Frame(bad, bad))
