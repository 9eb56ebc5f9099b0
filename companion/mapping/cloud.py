"""World-frame point cloud from a metric :class:`~companion.types.DepthMap`.

Pixels are taken on a ``stride`` grid (rows and columns), which suits a map of 0.1-0.3 m cells at
640x480: the map bins the points per cell afterwards, so denser sampling buys little.

A depth error moves a point along its ray. Each point keeps the 1-sigma of its *height*: the depth
1-sigma projected on the vertical (``|ray_down|`` per metre of z-depth: a ground point far ahead,
seen at a grazing angle, is known in height far better than in range) combined with the attitude
uncertainty times the range. The acceptance bound applies to the larger of the horizontal and the
vertical projection, so a point whose *cell* is uncertain (a far point, an edge-smeared pixel) is
not mapped however well its height is known.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError
from companion.types import DepthMap

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class PointCloud:
    """Points in the world frame (local NED) [m], ``[N, 3]`` float32, with their 1-sigma ``[N]`` [m].

    ``camera_ned_m`` is the camera centre in the world frame; ``stamp_s`` the depth's capture time.
    """

    stamp_s: float
    points_ned_m: NDArray[np.float32]
    sigma_m: NDArray[np.float32]
    camera_ned_m: NDArray[np.float64]
    stride_px: int
    fy_px: float

    def __len__(self) -> int:
        return int(self.points_ned_m.shape[0])


@numba.njit(cache=True, nogil=True)
def _cloud_kernel(depth, sigma, valid, stride, fx, fy, cx, cy, R, t, min_range, max_range, max_sigma,
                  att_sigma):  # pragma: no cover - numba
    h, w = depth.shape
    n_max = ((h + stride - 1) // stride) * ((w + stride - 1) // stride)
    pts = np.empty((n_max, 3), dtype=np.float32)
    sig = np.empty(n_max, dtype=np.float32)
    n = 0
    for r in range(0, h, stride):
        y_n = (r - cy) / fy
        for c in range(0, w, stride):
            if not valid[r, c]:
                continue
            z = depth[r, c]
            s = sigma[r, c]
            # NaN fails every comparison, so it is rejected here too
            if not (z >= min_range and z <= max_range and s >= 0.0):
                continue
            x_n = (c - cx) / fx
            # ray per metre of z-depth, in the world frame
            d0 = R[0, 0] * x_n + R[0, 1] * y_n + R[0, 2]
            d1 = R[1, 0] * x_n + R[1, 1] * y_n + R[1, 2]
            d2 = R[2, 0] * x_n + R[2, 1] * y_n + R[2, 2]
            s_h = s * math.sqrt(d0 * d0 + d1 * d1)
            s_v = s * abs(d2)
            if s_h > max_sigma or s_v > max_sigma:
                continue
            rng = z * math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            pts[n, 0] = d0 * z + t[0]
            pts[n, 1] = d1 * z + t[1]
            pts[n, 2] = d2 * z + t[2]
            sig[n] = math.sqrt(s_v * s_v + (rng * att_sigma) ** 2)
            n += 1
    return pts[:n], sig[:n]


def depth_to_cloud(
    depth: DepthMap,
    stride_px: int = 4,
    min_range_m: float = 0.2,
    max_range_m: float = 15.0,
    max_sigma_m: float = 0.6,
    attitude_sigma_rad: float = 0.005,
) -> PointCloud:
    """Lift the valid pixels of ``depth`` on a ``stride_px`` grid into world-frame points.

    Kept: ``valid`` pixels with finite z-depth in [min_range_m, max_range_m] whose depth 1-sigma,
    projected on the horizontal and on the vertical, is <= max_sigma_m in both. ``sigma_m`` of the
    result is each point's height 1-sigma (see the module doc).
    Raises :class:`ContractError` on a non-rigid ``T_world_cam`` or a stride < 1.
    """
    if stride_px < 1:
        raise ContractError(f"stride_px must be >= 1, got {stride_px}")
    T = np.asarray(depth.T_world_cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ContractError(f"T_world_cam must be a finite 4x4 transform, got shape {T.shape}")
    R = np.ascontiguousarray(T[:3, :3])
    if abs(np.linalg.det(R) - 1.0) > 1e-3:
        raise ContractError(f"T_world_cam rotation must be orthonormal, det = {np.linalg.det(R):.4f}")
    K = depth.intrinsics
    pts, sig = _cloud_kernel(
        np.asarray(depth.depth_m, dtype=np.float32), np.asarray(depth.sigma_m, dtype=np.float32),
        np.asarray(depth.valid, dtype=np.bool_), int(stride_px), float(K.fx), float(K.fy), float(K.cx),
        float(K.cy), R, np.ascontiguousarray(T[:3, 3]), float(min_range_m), float(max_range_m), float(max_sigma_m),
        float(attitude_sigma_rad),
    )
    return PointCloud(depth.stamp_s, pts, sig, T[:3, 3].copy(), int(stride_px), float(K.fy))
