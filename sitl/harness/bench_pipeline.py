"""``companion bench pipeline``: per-stage milliseconds of mapping and planning at 640x480.

Stages timed on one core: cloud (depth -> world points), ground (binning + ground split + hidden
ground), map (fusion into the rolling elevation map), costmap (traversability + inflation), plan
(A* + smoothing + turning check) and setpoint (carrot + speed limit). The scene is the simulator's
rendered forest when ``sitl.world`` / ``sitl.camera.render`` are importable, else an analytic
scene (sloped ground, boxes and a ditch) ray-cast here. ``latency_ms`` is the end-to-end
camera-to-setpoint latency measured by the daemon loop; this benchmark leaves it ``null`` unless a
measurement is handed to :func:`run_benchmark`.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import statistics
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.geometry import R_body_cam_forward, R_from_euler, make_T
from companion.types import CameraIntrinsics, DepthMap

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------
# analytic scene (ray-cast, exact): sloped ground plane, axis-aligned boxes, rectangular ditches
# --------------------------------------------------------------------------------------------
@dataclass
class AnalyticScene:
    """Ground elevation ``z0 + slope_n * north + slope_e * east`` [m] (elevation = -down).

    ``boxes``: (north_min, north_max, east_min, east_max, height_m) standing on the ground (their base
    sits 1 m below the ground so a sloped ground meets them). ``ditches``: (north_min, north_max,
    east_min, east_max, depth_m) pits with vertical walls and a flat floor ``depth_m`` below the ground
    level at their centre (flat ground recommended). Depth sigma = ``sigma0_m + sigma_k * z^2``.
    """

    z0_m: float = 0.0
    slope_n: float = 0.0
    slope_e: float = 0.0
    boxes: list[tuple[float, float, float, float, float]] = field(default_factory=list)
    ditches: list[tuple[float, float, float, float, float]] = field(default_factory=list)
    sigma0_m: float = 0.02
    sigma_k: float = 0.005
    max_range_m: float = 30.0

    def ground_elev(self, north_m: NDArray | float, east_m: NDArray | float) -> NDArray:
        return self.z0_m + self.slope_n * np.asarray(north_m) + self.slope_e * np.asarray(east_m)

    def raycast(self, o: NDArray, d: NDArray) -> NDArray[np.float64]:
        """Ray length ``t`` [m] to the first hit for origin ``o`` [3] and directions ``d`` [N, 3] (NED); inf = none."""
        on, oe, od = o
        dn, de, dd = d[:, 0], d[:, 1], d[:, 2]
        a, b, c = self.slope_n, self.slope_e, self.z0_m
        with np.errstate(divide="ignore", invalid="ignore"):
            den = -dd - a * dn - b * de
            t = (a * on + b * oe + c + od) / den
        t = np.where((t > 0) & np.isfinite(t), t, np.inf)
        for n0, n1, e0, e1, depth in self.ditches:
            pn, pe = on + t * dn, oe + t * de
            inside = np.isfinite(t) & (pn >= n0) & (pn <= n1) & (pe >= e0) & (pe <= e1)
            if not inside.any():
                continue
            floor = float(self.ground_elev((n0 + n1) / 2, (e0 + e1) / 2)) - depth
            with np.errstate(divide="ignore", invalid="ignore"):
                tf = (floor + od) / -dd
                # exit of the ray from the rectangle in north/east (slab method)
                tn = np.where(dn > 0, (n1 - on) / dn, np.where(dn < 0, (n0 - on) / dn, np.inf))
                te = np.where(de > 0, (e1 - oe) / de, np.where(de < 0, (e0 - oe) / de, np.inf))
            t_exit = np.minimum(tn, te)
            t_new = np.where(tf <= t_exit, tf, t_exit)
            t = np.where(inside, t_new, t)
        for n0, n1, e0, e1, height in self.boxes:
            base = float(self.ground_elev((n0 + n1) / 2, (e0 + e1) / 2)) - 1.0
            top = float(np.max(self.ground_elev(np.array([n0, n1, n0, n1]), np.array([e0, e0, e1, e1])))) + height
            lo = np.array([n0, e0, -top])
            hi = np.array([n1, e1, -base])
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / d
                t1 = (lo - o) * inv
                t2 = (hi - o) * inv
            tmin = np.nanmax(np.minimum(t1, t2), axis=1)
            tmax = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (tmax >= np.maximum(tmin, 0.0)) & (tmin > 0)
            t = np.where(hit & (tmin < t), tmin, t)
        return t

    def depth_map(self, K: CameraIntrinsics, T_world_cam: NDArray, stamp_s: float = 0.0) -> DepthMap:
        """Exact z-depth of the scene seen by the camera, with the scene's sigma model; NaN beyond range."""
        u = np.arange(K.width, dtype=np.float64) - K.cx
        v = np.arange(K.height, dtype=np.float64) - K.cy
        rays_cam = np.stack(np.broadcast_arrays(u[None, :] / K.fx, v[:, None] / K.fy, 1.0), axis=-1).reshape(-1, 3)
        R = T_world_cam[:3, :3]
        d_world = rays_cam @ R.T
        norm = np.linalg.norm(d_world, axis=1, keepdims=True)
        t = self.raycast(T_world_cam[:3, 3], d_world / norm)
        z = (t / norm[:, 0]).reshape(K.height, K.width)  # ray length -> z-depth (rays have unit z)
        valid = np.isfinite(z) & (z <= self.max_range_m)
        depth = np.where(valid, z, np.nan).astype(np.float32)
        sigma = np.where(valid, self.sigma0_m + self.sigma_k * z * z, np.nan).astype(np.float32)
        return DepthMap(stamp_s, depth, sigma, valid, K, T_world_cam, "analytic")


def camera_pose(north_m: float, east_m: float, height_m: float, yaw_rad: float = 0.0,
                pitch_down_rad: float = math.radians(15.0), ground_elev_m: float = 0.0) -> NDArray[np.float64]:
    """``T_world_cam`` of a forward camera ``height_m`` above ``ground_elev_m``, looking along ``yaw_rad``."""
    T_world_body = make_T(R_from_euler(0.0, 0.0, yaw_rad), [north_m, east_m, -(ground_elev_m + height_m)])
    T_body_cam = make_T(R_body_cam_forward(pitch_down_rad))
    return T_world_body @ T_body_cam
