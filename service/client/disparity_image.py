"""The conventions of ``stereo_msgs/DisparityImage``, shared by the bag writer
(:mod:`service.client.bag`) and the ROS 2 node (:mod:`service.ros2`), so that a recorded bag and
a live topic carry the same message for the same pair.

image_pipeline's definition: disparities are "pre-adjusted for any x-offset between the
principal points", ``d = x_l - x_r - (cx_l - cx_r)``, so that ``Z = f·T / d`` holds for every
pixel. The network answers ``x_l - x_r`` over ``[0, max_disparity]``; ``doffs = cx_l - cx_r``
(px, 0 for the usual rig, Middlebury's ``-doffs``) is subtracted from the map and its range.
Pixels that are no measurement (:func:`measured`) are set just below ``min_disparity``, the
message's mark of an invalid pixel, exactly where the node's depth and points are NaN.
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


#: DisparityImage's ``delta_d``, px: the step a consumer may count levels by.
DELTA_D = 1.0 / 16.0


def disparity_range(max_disparity: float, doffs: float) -> tuple[float, float, float]:
    """``(min_disparity, max_disparity, delta_d)`` of DisparityImage, px.

    The network searches ``[0, max_disparity]`` of ``x_l - x_r``; the message's range is shifted
    like its disparities. ``delta_d`` is :data:`DELTA_D`, 1/16 px: what consumers that count
    levels as ``(max - min) / delta_d`` (colour maps, lookup tables) can rely on, and the
    resolution stereo_image_proc's matchers publish, so such consumers work unchanged. The map
    itself is a soft-argmin, continuous in float32: its values are not multiples of ``delta_d``,
    and rounding them to it moves a disparity by 1/32 px at most, well below the network's error."""
    return 0.0 - doffs, float(max_disparity) - doffs, DELTA_D


def depth_floor(focal_baseline: float) -> np.float32:
    """The smallest disparity (px) whose depth ``f·T/d`` is a finite float32 (rounded up)."""
    fb = np.float32(focal_baseline)
    return np.nextafter(np.float32(fb / np.finfo(np.float32).max), np.float32(np.inf))


def measured(disparity: np.ndarray, adjusted: np.ndarray, focal_baseline: float | None) -> np.ndarray:
    """bool (H, W): the pixels that are a measurement (the others are invalid in every output).

    The network's disparity (px) and the adjusted one must be > 0 (in front of the camera) and,
    when ``f·T`` (px·m) is known, large enough that the depth ``f·T/d`` is a finite float32 (a
    network can answer 1e-45 px: no measurement, and no infinite point). NaN compares false, so
    non-finite values are invalid too. ``adjusted`` may be ``disparity`` itself (no offset)."""
    if focal_baseline is not None:  # the floor is > 0: it makes the adjusted disparity positive too
        floor = depth_floor(focal_baseline)
        return disparity > floor if adjusted is disparity else (disparity > 0) & (adjusted > floor)
    positive = disparity > 0
    if adjusted is not disparity:
        positive &= adjusted > 0
    return positive


def mark_invalid(values: np.ndarray, valid: np.ndarray, value: float) -> None:
    """``values[~valid] = value`` for a float32 array, in place and branch-free: a masked
    assignment is several times slower for an irregular mask (as a validity mask is), so the bits
    are kept where valid and ``value``'s OR-ed in where not. Nothing to write (the usual frame of a
    soft-argmin network, whose disparities are all > 0) costs one look at the mask."""
    if valid.all():
        return
    bits = values.view(np.uint32)
    keep = np.multiply(valid, np.uint32(0xFFFFFFFF), dtype=np.uint32)
    np.bitwise_and(bits, keep, out=bits)
    np.invert(keep, out=keep)
    np.bitwise_and(keep, np.float32(value).view(np.uint32), out=keep)
    np.bitwise_or(bits, keep, out=bits)
