"""Transport-neutral request options, deadlines and the depth / validity post-processing.

The options' checks are :mod:`service.validation`'s, like every other check of a request.
"""

from __future__ import annotations

import re
import time
import uuid
from dataclasses import dataclass

import numpy as np

from service import validation
from service.settings import Settings


@dataclass(frozen=True)
class InferenceOptions:
    """What a request asks for beyond disparity and uncertainty.

    ``focal_px`` and ``baseline_m`` together add a depth map (metres); ``max_uncertainty``
    adds a validity mask (uncertainty <= the threshold) and zeroes masked depth.
    """

    focal_px: float | None = None
    baseline_m: float | None = None
    max_uncertainty: float | None = None

    @classmethod
    def create(
        cls,
        focal_px: float | None = None,
        baseline_m: float | None = None,
        max_uncertainty: float | None = None,
    ) -> InferenceOptions:
        """Validated options (:func:`service.validation.check_options`); raises
        :class:`~service.errors.InvalidParameterError` naming the bad value."""
        validation.check_options(focal_px, baseline_m, max_uncertainty)
        return cls(
            focal_px=None if focal_px is None else float(focal_px),
            baseline_m=None if baseline_m is None else float(baseline_m),
            max_uncertainty=None if max_uncertainty is None else float(max_uncertainty),
        )

    @property
    def wants_depth(self) -> bool:
        return self.focal_px is not None and self.baseline_m is not None


def resolve_deadline(timeout_s: float | None, settings: Settings, now: float | None = None) -> float:
    """Absolute ``time.monotonic()`` deadline for a request's ``timeout_s`` (default if None)."""
    start = time.monotonic() if now is None else now
    if timeout_s is None:
        return start + settings.default_timeout_s
    return start + validation.check_timeout(timeout_s, settings.max_timeout_s)


def validity_mask(uncertainty: np.ndarray, max_uncertainty: float) -> np.ndarray:
    """True where the uncertainty (px) is at most ``max_uncertainty``."""
    return np.asarray(uncertainty <= max_uncertainty)


def postprocess(
    disparity: np.ndarray, uncertainty: np.ndarray, options: InferenceOptions
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``(depth, valid)`` of one pair's maps as ``options`` ask (each None when not asked for)."""
    valid = None if options.max_uncertainty is None else validity_mask(uncertainty, options.max_uncertainty)
    depth = None
    if options.focal_px is not None and options.baseline_m is not None:
        depth = depth_from_disparity(disparity, options.focal_px, options.baseline_m, valid)
    return depth, valid


def depth_from_disparity(
    disparity: np.ndarray, focal_px: float, baseline_m: float, valid: np.ndarray | None = None
) -> np.ndarray:
    """float32 depth in metres, ``f * B / d``; 0 where ``d <= 0`` or ``valid`` is false."""
    positive = disparity > 0
    depth = np.zeros(disparity.shape, dtype=np.float32)
    np.divide(np.float32(focal_px * baseline_m), disparity, out=depth, where=positive)
    if valid is not None:
        depth[~valid] = 0.0
    return depth


_REQUEST_ID_RE = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")


def resolve_request_id(given: str | None) -> str:
    """The client's request id when it is a plain token (≤ 128 of ``A-Za-z0-9._:-``), else a new one."""
    return given if given and _REQUEST_ID_RE.match(given) else uuid.uuid4().hex
