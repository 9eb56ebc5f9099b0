"""Compile the depth, mapping and planning kernels before the daemon goes live.

The numba kernels are cached on disk (``cache=True``), but on a fresh install the first frame
compiles them inside the loop: tens of seconds on a 2-core machine, during which no map comes and
the gate holds the vehicle. :func:`warm_up_pipeline` drives throw-away copies of the stages (scale
recovery and checks, cloud, ground, elevation map, costmap, A*) through a few frames of an
analytic scene (flat ground with a box on it, seen by the configured camera from its mounting),
so every kernel is compiled, or loaded from the cache, before the daemon connects. The VIO's own
kernels have :func:`companion.vio.warmup.warm_up_estimator`.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from companion.config import Config
from companion.geometry import make_T
from companion.types import CameraIntrinsics, RelativeDepth, SparsePoints

if TYPE_CHECKING:
    from companion.mapping.costmap import Costmap

BOX_AHEAD_M = 4.0  # the box's near face ahead of the camera [m]
BOX_HALF_M = 0.5  # half its width [m]


def scene_depth(K: CameraIntrinsics, T_world_cam: NDArray, box_north_m: float) -> NDArray[np.float32]:
    """z-depth [m] of flat ground (down = 0) with a wall across ``|east| <= BOX_HALF_M`` at
    ``north = box_north_m``, seen from ``T_world_cam``; NaN where a ray meets neither."""
    v, u = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    rays_c = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)  # z = 1
    R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
    d = rays_c @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        z_ground = np.where(d[..., 2] > 1e-6, -o[2] / d[..., 2], np.inf)
        z_wall = np.where(d[..., 0] > 1e-6, (box_north_m - o[0]) / d[..., 0], np.inf)
    east_at_wall = o[1] + z_wall * d[..., 1]
    down_at_wall = o[2] + z_wall * d[..., 2]
    wall = (np.abs(east_at_wall) <= BOX_HALF_M) & (down_at_wall <= 0.0) & (down_at_wall > -1.0)
    z = np.minimum(z_ground, np.where(wall, z_wall, np.inf))
    return np.where(np.isfinite(z) & (z < 30.0), z, np.nan).astype(np.float32)


def warm_up_pipeline(cfg: Config, K: CameraIntrinsics, T_body_cam: NDArray, frames: int = 3) -> "Costmap":
    """Run copies of the depth, mapping and planning stages on the analytic scene (their log lines
    kept out of the daemon's log); returns the last costmap (the box across the way blocked)."""
    from companion.errors import PlanningError
    from companion.mapping.mapper import Mapper
    from companion.perception.ground_prior import flat_ground_points
    from companion.perception.pipeline import MetricDepthEstimator
    from companion.planning.planner import Planner

    quiet = [logging.getLogger(n) for n in ("companion.perception", "companion.mapping", "companion.planning")]
    levels = [q.level for q in quiet]
    for q in quiet:
        q.setLevel(logging.ERROR)
    try:
        estimator = MetricDepthEstimator(cfg.depth)
        mapper = Mapper(cfg.mapping, cfg.vehicle, cfg.planning.clearance_m)
        planner = Planner(cfg.planning, cfg.vehicle)
        height = max(-float(T_body_cam[2, 3]), 0.3) if cfg.vehicle.kind == "rover" else cfg.vehicle.cruise_height_m
        rng = np.random.default_rng(0)
        for k in range(frames):
            body = np.array([0.3 * k, 0.0, 0.0])
            T_wc = make_T(np.eye(3), body) @ T_body_cam
            T_wc[2, 3] = -height  # the camera this high over the ground
            z = scene_depth(K, T_wc, BOX_AHEAD_M)
            ok = np.isfinite(z)
            rr, cc = np.nonzero(ok & (z < 12.0))
            pick = rng.choice(len(rr), size=min(120, len(rr)), replace=False)
            zp = z[rr[pick], cc[pick]].astype(np.float64)
            points = SparsePoints(0.1 * k, np.stack([cc[pick], rr[pick]], 1).astype(np.float64), zp, 0.03 * zp, "warm-up")
            prior = flat_ground_points(K, T_wc[:3, :3], height, 0.1 * k)
            inv = np.where(ok, 0.5 / np.where(ok, z, 1.0), 0.0).astype(np.float32)  # a network's relative output
            dm = estimator.update(RelativeDepth(0.1 * k, inv, "warm-up"), points, T_wc, K, prior=prior)
            estimator.check_scale(dm, mounting_height_m=height, ekf_healthy=True)
            vehicle_ned = (float(body[0]), 0.0, 0.0 if cfg.vehicle.kind == "rover" else -height)
            cm = mapper.update(dm, vehicle_ned)
            try:
                planner.plan(cm, vehicle_ned, (float(body[0]) + 10.0, 0.5), 0.1 * k)
            except PlanningError:  # a warm-up plan may fail; its kernels have run
                pass
        return cm
    finally:
        for q, lv in zip(quiet, levels):
            q.setLevel(lv)
