"""The checks of what a request brings, the same for both transports: its bytes, its images, its options.

Each limit is checked here, and its message written, once. The HTTP API (the body counted by
:mod:`service.http.middleware`, the uploads decoded by :mod:`service.uploads`, the form fields
of :mod:`service.http.routes`) and gRPC (a frame's images in :mod:`service.grpc.images`, its
fields in :mod:`service.grpc.frames`) call the same functions, so a request over a limit gets the
same error, with the same text, through either. Every check raises the service's own error
(:mod:`service.errors`), naming the bad value. The predictor's input check (dtype, rank) is the
model's (:mod:`model.pipeline`); a pair that passed these always passes it.
"""

from __future__ import annotations

import math

from cfnet_geometry import MIN_SIDE
from service.errors import ImageSizeMismatchError, ImageTooSmallError, InvalidParameterError, PayloadTooLargeError

#: An image's size: (width, height), px.
Size = tuple[int, int]


def check_bytes(what: str, size: int, limit: int) -> None:
    """:class:`PayloadTooLargeError` when ``what`` (a request body, a frame's encoded images) has
    more than ``limit`` bytes; ``size`` is its byte count (or as much of it as was read)."""
    if size > limit:
        raise PayloadTooLargeError(f"{what} exceeds the limit of {limit} bytes ({size} bytes)")


def check_pixels(name: str, size: Size, max_pixels: int) -> None:
    """:class:`PayloadTooLargeError` when image ``name`` has more than ``max_pixels`` pixels
    (checked from its header or its declared shape, before any pixel buffer is allocated)."""
    width, height = size
    if width * height > max_pixels:
        raise PayloadTooLargeError(
            f"{name}: {width}x{height} = {width * height} pixels exceeds the limit of {max_pixels}"
        )


def check_min_side(name: str, size: Size) -> None:
    """:class:`ImageTooSmallError` when a side of image ``name`` is under :data:`~cfnet_geometry.MIN_SIDE`."""
    width, height = size
    if min(width, height) < MIN_SIDE:
        raise ImageTooSmallError(f"{name}: {width}x{height} is smaller than {MIN_SIDE} px on a side")


def check_pair(left: Size, right: Size) -> None:
    """A stereo pair's sizes: each side at least :data:`~cfnet_geometry.MIN_SIDE`, left equal to right."""
    check_min_side("left", left)
    check_min_side("right", right)
    if left != right:
        raise ImageSizeMismatchError(
            f"left is {left[0]}x{left[1]} but right is {right[0]}x{right[1]}; a rectified pair has equal sizes"
        )


def finite(name: str, value: float) -> float:
    """``value`` as a float when it is a finite number, else :class:`InvalidParameterError`."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidParameterError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise InvalidParameterError(f"{name} must be finite, got {value!r}")
    return float(value)


def check_options(focal_px: float | None, baseline_m: float | None, max_uncertainty: float | None) -> None:
    """What a request asks beyond the maps: ``focal_px`` (px) and ``baseline_m`` (m) together and
    positive, ``max_uncertainty`` (px) at least 0; :class:`InvalidParameterError` naming the bad one."""
    if (focal_px is None) != (baseline_m is None):
        raise InvalidParameterError(
            f"focal_px and baseline_m go together (got focal_px={focal_px}, baseline_m={baseline_m})"
        )
    if focal_px is not None and finite("focal_px", focal_px) <= 0:
        raise InvalidParameterError(f"focal_px must be > 0, got {focal_px}")
    if baseline_m is not None and finite("baseline_m", baseline_m) <= 0:
        raise InvalidParameterError(f"baseline_m must be > 0, got {baseline_m}")
    if max_uncertainty is not None and finite("max_uncertainty", max_uncertainty) < 0:
        raise InvalidParameterError(f"max_uncertainty must be >= 0, got {max_uncertainty}")


def check_timeout(timeout_s: float, max_timeout_s: float) -> float:
    """A request's ``timeout_s`` (s): finite, positive and at most ``max_timeout_s``."""
    value = finite("timeout_s", timeout_s)
    if value <= 0:
        raise InvalidParameterError(f"timeout_s must be > 0, got {timeout_s}")
    if value > max_timeout_s:
        raise InvalidParameterError(f"timeout_s {timeout_s} exceeds the maximum of {max_timeout_s}")
    return value
