"""Pinhole camera model (OpenCV optical frame), as pure array functions.

``u = fx * x / z + cx``, ``v = fy * y / z + cy`` for a point (x, y, z) in the camera frame.
Pixel centres sit at integer coordinates: pixel (row r, column c) has u = c, v = r.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError
from companion.types import CameraIntrinsics


def project(K: CameraIntrinsics, p_in_cam: NDArray) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Project camera-frame points ``[N, 3]`` -> (uv_px ``[N, 2]``, depth_m ``[N]``).

    Points with z <= 0 get NaN pixels. Distortion is ignored here (images are rectified upstream).
    """
    p = np.asarray(p_in_cam, dtype=np.float64).reshape(-1, 3)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(z > 0, K.fx * p[:, 0] / z + K.cx, np.nan)
        v = np.where(z > 0, K.fy * p[:, 1] / z + K.cy, np.nan)
    return np.stack([u, v], axis=1), z


def backproject(K: CameraIntrinsics, uv_px: NDArray, depth_m: NDArray) -> NDArray[np.float64]:
    """Lift pixels ``[N, 2]`` with z-depth ``[N]`` [m] to camera-frame points ``[N, 3]``.

    X = (u - cx) z / fx, Y = (v - cy) z / fy, Z = z.
    """
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    z = np.asarray(depth_m, dtype=np.float64).reshape(-1)
    if z.shape[0] != uv.shape[0]:
        raise ContractError(f"uv_px [N,2] and depth_m [N] disagree: {uv.shape} vs {z.shape}")
    x = (uv[:, 0] - K.cx) * z / K.fx
    y = (uv[:, 1] - K.cy) * z / K.fy
    return np.stack([x, y, z], axis=1)


def pixel_rays(K: CameraIntrinsics) -> NDArray[np.float32]:
    """Camera-frame rays ``[H, W, 3]`` with unit z component for every pixel centre."""
    u = (np.arange(K.width, dtype=np.float32) - np.float32(K.cx)) / np.float32(K.fx)
    v = (np.arange(K.height, dtype=np.float32) - np.float32(K.cy)) / np.float32(K.fy)
    rays = np.empty((K.height, K.width, 3), dtype=np.float32)
    rays[..., 0] = u[None, :]
    rays[..., 1] = v[:, None]
    rays[..., 2] = 1.0
    return rays


def backproject_depth_image(
    K: CameraIntrinsics, depth_m: NDArray, mask: NDArray | None = None, stride: int = 1
) -> tuple[NDArray[np.float32], NDArray[np.intp]]:
    """Lift a z-depth image ``[H, W]`` [m] to camera-frame points.

    Returns (points ``[N, 3]`` float32, flat pixel indices ``[N]`` into the full image) for the
    pixels on a ``stride`` grid where ``mask`` (default: finite and > 0) holds.
    """
    d = np.asarray(depth_m)
    if d.shape != (K.height, K.width):
        raise ContractError(f"depth_m must be [H, W] = ({K.height}, {K.width}), got {d.shape}")
    ok = np.isfinite(d) & (d > 0)
    if mask is not None:
        ok &= np.asarray(mask, dtype=bool)
    if stride > 1:
        sub = np.zeros_like(ok)
        sub[::stride, ::stride] = True
        ok &= sub
    idx = np.flatnonzero(ok)
    rows, cols = np.divmod(idx, K.width)
    z = d.reshape(-1)[idx].astype(np.float32)
    x = (cols.astype(np.float32) - np.float32(K.cx)) * z / np.float32(K.fx)
    y = (rows.astype(np.float32) - np.float32(K.cy)) * z / np.float32(K.fy)
    return np.stack([x, y, z], axis=1), idx
