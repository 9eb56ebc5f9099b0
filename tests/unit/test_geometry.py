import numpy as np
import pytest

from companion.errors import ContractError
from companion.geometry import (
    R_body_cam_forward,
    R_from_euler,
    R_from_quat,
    backproject,
    backproject_depth_image,
    euler_from_R,
    invert,
    make_T,
    project,
    quat_from_R,
    quat_multiply,
    so3_exp,
    so3_log,
    transform_points,
)
from companion.types import CameraIntrinsics


def test_so3_exp_log_roundtrip(rng):
    for _ in range(200):
        phi = rng.normal(size=3)
        phi *= rng.uniform(0, np.pi - 1e-3) / np.linalg.norm(phi)
        R = so3_exp(phi)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(so3_log(R), phi, atol=1e-9)


def test_euler_quat_agree(rng):
    for _ in range(100):
        r, p, y = rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)
        R = R_from_euler(r, p, y)
        np.testing.assert_allclose(euler_from_R(R), (r, p, y), atol=1e-9)
        np.testing.assert_allclose(R_from_quat(quat_from_R(R)), R, atol=1e-12)


def test_quaternion_product_matches_matrix_product(rng):
    a, b = rng.normal(size=4), rng.normal(size=4)
    a /= np.linalg.norm(a)
    b /= np.linalg.norm(b)
    np.testing.assert_allclose(R_from_quat(quat_multiply(a, b)), R_from_quat(a) @ R_from_quat(b), atol=1e-12)


def test_yaw_90_maps_body_forward_to_east():
    R = R_from_euler(0, 0, np.pi / 2)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_transform_inverse(rng):
    T = make_T(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    p = rng.normal(size=(10, 3))
    np.testing.assert_allclose(transform_points(invert(T), transform_points(T, p)), p, atol=1e-12)


def test_forward_camera_axes():
    R = R_body_cam_forward(0.0)
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0])  # optical axis = body forward
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0])  # image right = body right
    tilted = R_body_cam_forward(np.radians(30))
    axis = tilted @ [0, 0, 1]
    assert axis[2] > 0  # optical axis points below the horizon (down is +z in FRD)
    np.testing.assert_allclose(np.degrees(np.arcsin(axis[2])), 30, atol=1e-9)


def test_project_backproject_roundtrip(rng):
    K = CameraIntrinsics(500, 510, 319.5, 239.5, 640, 480)
    uv = rng.uniform([0, 0], [640, 480], size=(50, 2))
    z = rng.uniform(0.5, 30, size=50)
    uv2, z2 = project(K, backproject(K, uv, z))
    np.testing.assert_allclose(uv2, uv, atol=1e-9)
    np.testing.assert_allclose(z2, z)


def test_depth_image_backprojection_matches_pointwise():
    K = CameraIntrinsics.from_fov(64, 48, 90)
    d = np.full((48, 64), 5.0, dtype=np.float32)
    d[10, 20] = np.nan
    pts, idx = backproject_depth_image(K, d)
    assert len(idx) == 64 * 48 - 1
    r, c = np.divmod(idx, 64)
    ref = backproject(K, np.stack([c, r], 1), d.reshape(-1)[idx])
    np.testing.assert_allclose(pts, ref, rtol=1e-5)
    with pytest.raises(ContractError, match=r"depth_m must be \[H, W\]"):
        backproject_depth_image(K, d.T)


def test_geodetic_roundtrip_and_scale():
    from companion.geometry.geodetic import GeoOrigin

    o = GeoOrigin(-35.363261, 149.165230, 584.0)
    lat, lon, alt = o.to_geodetic(100.0, -250.0, -10.0)
    np.testing.assert_allclose(o.to_ned(lat, lon, alt), (100.0, -250.0, -10.0), atol=1e-6)
    # one arc-minute of latitude is about one nautical mile (1852 m) at mid latitudes
    n, e, d = o.to_ned(o.lat_deg + 1.0 / 60.0, o.lon_deg, o.alt_m)
    assert abs(n - 1848.0) < 10.0 and abs(e) < 1e-9 and d == 0.0
