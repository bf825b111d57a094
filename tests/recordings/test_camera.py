"""The one camera rule (cfnet_recordings.camera): P only, a positive baseline, one image size."""

from __future__ import annotations

import math
from typing import Any

import pytest

from cfnet_recordings import CameraInfoError, stereo_camera
from tests.recordings.support import info, rig


def test_camera_from_the_projection_matrices() -> None:
    cam = stereo_camera(*rig(cx_r=87.5))
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.baseline_m) == (200.0, 200.0, 80.0, 48.0, pytest.approx(0.1))
    assert cam.doffs == -7.5 and cam.focal_baseline == pytest.approx(20.0) and (cam.width, cam.height) == (160, 96)
    cam.check_size(96, 160)
    with pytest.raises(CameraInfoError, match="for 160x96 images but the images are 128x64"):
        cam.check_size(64, 128)


K = [200.0, 0, 80, 0, 200, 48, 0, 0, 1]


@pytest.mark.parametrize(
    "left, right, match",
    [
        (None, rig()[1], "no left camera_info"),
        (None, None, "no left and right camera_info"),
        (info([0.0] * 12, k=K), rig()[1], "left camera_info P has no focal length"),  # no fallback to K
        (info([]), rig()[1], "no 3x4 projection"),
        (rig()[0], rig()[0], r"right camera_info P\[0,3\] is 0"),
        (rig()[0], info([200, 0, 80, 20.0, 0, 200, 48, 0, 0, 0, 1, 0]), "negative baseline"),
        (rig()[0], info([200, 0, 80, -20, 0, 200, 48, 0, 0, 0, 1, 0], width=320), "different image sizes"),
        (info([math.nan] + [0.0] * 11), rig()[1], "non-finite"),
    ],
)
def test_bad_camera_info_says_why(left: Any, right: Any, match: str) -> None:
    with pytest.raises(CameraInfoError, match=match) as caught:
        stereo_camera(left, right)
    assert isinstance(caught.value, ValueError) and caught.value.reason == str(caught.value)
