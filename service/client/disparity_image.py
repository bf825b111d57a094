"""The conventions of ``stereo_msgs/DisparityImage``, shared by the bag writer
(:mod:`service.client.bag`) and the ROS 2 node (:mod:`service.ros2`), so that a recorded bag and
a live topic carry the same message for the same pair.

image_pipeline's definition: disparities are "pre-adjusted for any x-offset between the
principal points", ``d = x_l - x_r - (cx_l - cx_r)``, so that ``Z = f·T / d`` holds for every
pixel. The network answers ``x_l - x_r`` over ``[0, max_disparity]``; ``doffs = cx_l - cx_r``
(px, 0 for the usual rig, Middlebury's ``-doffs``) is subtracted from the map and its range.
Numpy only: the client imports no ROS.
"""

from __future__ import annotations

import numpy as np


def adjusted_disparity(disparity: np.ndarray, doffs: float, out: np.ndarray | None = None) -> np.ndarray:
    """float32 (H, W) disparity of DisparityImage: the network's minus ``doffs`` (px).

    ``doffs == 0``: the network's map itself (no copy), or copied into ``out``; ``out``: a float32
    (H, W) array to write into (a message buffer), returned."""
    if out is None:
        return disparity if doffs == 0 else np.subtract(disparity, np.float32(doffs), dtype=np.float32)
    if doffs == 0:
        np.copyto(out, disparity)
    else:
        np.subtract(disparity, np.float32(doffs), out=out, dtype=np.float32)
    return out


def disparity_range(max_disparity: float, doffs: float) -> tuple[float, float, float]:
    """``(min_disparity, max_disparity, delta_d)`` of DisparityImage, px.

    The network searches ``[0, max_disparity]`` of ``x_l - x_r``; the message's range is shifted
    like its disparities. ``delta_d`` is the smallest disparity step the float32 map can represent
    over the whole range: the float32 spacing at the range's largest magnitude (the map is a
    soft-argmin, not a quantised matcher like SGBM's 1/16 px)."""
    low, high = 0.0 - doffs, float(max_disparity) - doffs
    top = max(abs(low), abs(high), 1.0)
    return low, high, float(np.spacing(np.float32(top)))
