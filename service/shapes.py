"""Torch-free shape arithmetic shared by the front-end and the worker.

It mirrors ``model.predictor.Predictor.padded_shape`` (pad to a multiple of 32) so that
the batcher can bucket requests without importing the model package.
"""

from __future__ import annotations

#: Pad multiple of the network (three stride-2 stages and the 1/32 hourglass).
PAD_MULTIPLE = 32
#: Smallest accepted image side, equal to ``model.predictor.MIN_SIDE``.
MIN_SIDE = 64


def padded_shape(height: int, width: int) -> tuple[int, int]:
    """Shape of an ``height`` x ``width`` image after padding up to a multiple of 32."""
    return (-(-height // PAD_MULTIPLE) * PAD_MULTIPLE, -(-width // PAD_MULTIPLE) * PAD_MULTIPLE)
