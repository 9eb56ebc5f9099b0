"""Sparse metric points from the flat-ground prior: the bootstrap scale of a vehicle on the ground.

A camera at a known height ``h`` above locally flat ground sees the ground along pixel ray ``r``
(camera frame, unit z) at z-depth ``z = h / (n . r)``, where ``n`` is the ground's downward normal in
the camera frame. A ground vehicle rests on the ground, so near it the ground's normal is the body's
down axis: ``n = R_body_cam^T e_z`` (on a slope this is better than gravity); airborne, gravity
(``R_world_cam``) with the height above the home point's level is a weaker version. Sampled in the
lower image, those points give a metric scale before the vehicle has moved (EKF triangulation and
VIO need parallax, i.e. motion). Obstacle pixels in the sample are outliers for the robust fit.

The prior is not an independent reference: while the daemon scales depth with it, the ground-plane
scale check compares the prior with itself, so the daemon reports the scale as *degraded* (slow
motion only) until sparse points from motion take over.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError
from companion.types import CameraIntrinsics, SparsePoints


def flat_ground_points(
    K: CameraIntrinsics,
    R_ground_cam: NDArray[np.float64],
    height_m: float,
    stamp_s: float,
    *,
    lower_fraction: float = 0.4,
    stride_px: int = 16,
    min_ray_dot: float = 0.08,
    max_depth_m: float = 6.0,
    slope_sigma_rad: float = 0.05,
) -> SparsePoints:
    """Flat-ground depths on a ``stride_px`` grid over the lower ``lower_fraction`` of the image.

    ``R_ground_cam`` rotates camera vectors into a frame whose +z is the ground's downward normal:
    ``R_body_cam`` for a vehicle standing on the ground, ``R_world_cam`` (gravity) otherwise.

    Rays closer to the horizon than ``min_ray_dot`` (n . r, about 4.6 deg) or giving a depth beyond
    ``max_depth_m`` are skipped. 1-sigma: a ground tilt of ``slope_sigma_rad`` changes n . r by about
    ``slope_sigma_rad * |r_perp|``, so sigma_z = z * slope_sigma_rad * |r_perp| / (n . r) [m].
    """
    if not (np.isfinite(height_m) and height_m > 0):
        raise ContractError(f"camera height above ground must be > 0 m, got {height_m}")
    if np.shape(R_ground_cam) != (3, 3):
        raise ContractError(f"R_ground_cam must be 3x3, got {np.shape(R_ground_cam)}")
    n_cam = np.asarray(R_ground_cam, dtype=np.float64).T @ np.array([0.0, 0.0, 1.0])
    v0 = int(K.height * (1.0 - lower_fraction))
    vs = np.arange(v0 + stride_px // 2, K.height, stride_px, dtype=np.float64)
    us = np.arange(stride_px // 2, K.width, stride_px, dtype=np.float64)
    uu, vv = np.meshgrid(us, vs)
    u, v = uu.ravel(), vv.ravel()
    r = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=1)
    dot = r @ n_cam
    ok = dot > min_ray_dot
    z = np.full_like(dot, np.inf)
    z[ok] = height_m / dot[ok]
    ok &= z <= max_depth_m
    r_perp = np.linalg.norm(r - dot[:, None] * n_cam[None, :], axis=1)
    sigma = z * slope_sigma_rad * r_perp / np.maximum(dot, 1e-9)
    sel = np.flatnonzero(ok)
    return SparsePoints(stamp_s, np.stack([u[sel], v[sel]], axis=1), z[sel], np.maximum(sigma[sel], 0.01 * z[sel]),
                        source="ground_prior")
