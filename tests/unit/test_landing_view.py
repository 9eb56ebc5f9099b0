"""Where a copter waiting to land hovers so that its forward camera sees the spot."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.app import landing_view_offset_m
from companion.geometry import R_body_cam_forward
from companion.geometry.camera import project
from companion.types import CameraIntrinsics


@pytest.mark.parametrize("pitch_deg,height_m", [(10.0, 3.5), (0.0, 3.0), (30.0, 6.0)])
def test_the_spot_appears_on_the_asked_for_image_row(pitch_deg: float, height_m: float) -> None:
    K = CameraIntrinsics.from_fov(320, 240, 90.0)
    d = landing_view_offset_m(height_m, math.radians(pitch_deg), K, row_fraction=0.6)
    # the spot, d ahead and height_m below the camera (body FRD, level), in the camera's optical frame
    R_bc = R_body_cam_forward(math.radians(pitch_deg))
    p_cam = R_bc.T @ np.array([d, 0.0, height_m])
    uv, z = project(K, p_cam[None, :])
    assert z[0] > 0
    assert uv[0, 0] == pytest.approx(K.cx, abs=1e-6)
    assert uv[0, 1] == pytest.approx(K.cy + 0.6 * (K.height - K.cy), abs=1e-6)


def test_a_camera_that_does_not_look_down_is_refused() -> None:
    K = CameraIntrinsics.from_fov(320, 240, 90.0)
    with pytest.raises(ValueError, match="does not see the ground"):
        landing_view_offset_m(3.0, math.radians(-40.0), K)
    # a near-vertical camera would put the spot under the vehicle: at least 0.5 m short
    assert landing_view_offset_m(3.0, math.radians(85.0), K) == 0.5
