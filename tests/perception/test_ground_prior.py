import math

import numpy as np
import pytest

from companion.errors import ContractError
from companion.geometry import R_body_cam_forward, R_from_euler, make_T
from companion.perception.ground_prior import flat_ground_points
from companion.types import CameraIntrinsics


@pytest.mark.parametrize("pitch_deg,roll_deg", [(20.0, 0.0), (10.0, 5.0)])
def test_points_lie_on_the_ground_plane(pitch_deg, roll_deg):
    K = CameraIntrinsics.from_fov(320, 240, 90.0)
    h = 0.6
    # the vehicle stands on a slope (rolled): the ground under it is its own body plane
    R_wb = R_from_euler(math.radians(roll_deg), 0.0, math.radians(30))
    R_bc = R_body_cam_forward(math.radians(pitch_deg))
    T_wc = make_T(R_wb @ R_bc, (3.0, -2.0, 0.0))
    pts = flat_ground_points(K, R_bc, h, 1.0)
    assert len(pts) > 30
    # back-project each pixel at its depth and check it lands on the ground (down = 0)
    x = (pts.uv_px[:, 0] - K.cx) / K.fx * pts.depth_m
    y = (pts.uv_px[:, 1] - K.cy) / K.fy * pts.depth_m
    p_body = np.stack([x, y, pts.depth_m], 1) @ R_bc.T
    np.testing.assert_allclose(p_body[:, 2], h, atol=1e-9)  # body z = down: h below the camera
    assert np.isfinite(T_wc).all()
    assert (pts.depth_m <= 8.0).all() and (pts.sigma_m > 0).all()
    assert pts.source == "ground_prior"


def test_camera_looking_up_gives_no_ground_and_bad_height_is_rejected():
    K = CameraIntrinsics.from_fov(160, 120, 60.0)
    R_bc = R_body_cam_forward(math.radians(-40))
    assert len(flat_ground_points(K, R_bc, 1.0, 0.0)) == 0
    with pytest.raises(ContractError, match="height above ground"):
        flat_ground_points(K, R_bc, 0.0, 0.0)


def test_the_prior_skips_pixels_the_map_says_are_not_level_ground() -> None:
    from companion.perception.ground_prior import level_ground_mask

    K = CameraIntrinsics.from_fov(320, 240, 90.0)
    R = np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]])  # level camera: world north = z, east = x, down = y
    T = np.eye(4)
    T[:3, :3] = R
    T[2, 3] = -0.5

    def level_at(p: np.ndarray) -> np.ndarray:
        assert np.allclose(p[:, 2], 0.0)  # the hits lie on the ground plane 0.5 m below the camera
        return p[:, 1] < 0.0  # the map: the ground east of the camera's axis is not level

    mask = level_ground_mask(K, R, 0.5, T, level_at)
    full = flat_ground_points(K, R, 0.5, 0.0)
    kept = flat_ground_points(K, R, 0.5, 0.0, pixel_mask=mask)
    assert 0 < len(kept) < len(full)
    assert np.all(kept.uv_px[:, 0] < K.cx + 4)  # only the west (left) half of the image is left
    assert np.all(mask[:100])  # nothing is assumed above the lower region
