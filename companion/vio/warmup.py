"""Compile the odometry's numba kernels before the daemon goes live.

The kernels are cached on disk (``cache=True``), but on a fresh install the first frames compile
them inside the loop: about 17 s for the back end and several seconds for the front end's affine
refinement on a 2-core machine, during which (numba holds the GIL while it compiles) every stage
stalls and the odometry falls seconds behind. :func:`warm_up_estimator` drives a throw-away
estimator through a few seconds of an analytic sideways sway in front of a wall of points (exact
IMU and pixels), which initialises it and runs the window solve, so every kernel of the back end is
compiled (or loaded from the cache) before the daemon reports ready; :func:`warm_up_frontend`
tracks a few frames of a shifting random texture through the front end for the same reason.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.geometry import R_body_cam_forward, make_T
from companion.geometry.camera import project
from companion.types import CameraIntrinsics, ImuSample
from companion.vio.config import VioConfig
from companion.vio.estimator import VioEstimator
from companion.vio.frontend import FeatureTracker
from companion.vio.preintegration import G_WORLD

SWAY_M = 0.6  # amplitude of the sideways sway [m]
SWAY_PERIOD_S = 2.0
DURATION_S = 4.0


def _sway(t: NDArray) -> tuple[NDArray, NDArray]:
    """Body position [N, 3] (NED) and acceleration [N, 3] of a sway along east plus a slow climb."""
    w = 2.0 * np.pi / SWAY_PERIOD_S
    p = np.stack([0.1 * t, SWAY_M * np.sin(w * t), -0.2 * np.sin(0.5 * w * t)], axis=1)
    a = np.stack([0.0 * t, -SWAY_M * w * w * np.sin(w * t), 0.2 * 0.25 * w * w * np.sin(0.5 * w * t)], axis=1)
    return p, a


def warm_up_estimator(cfg: VioConfig | None = None, frame_hz: float = 10.0, imu_hz: float = 200.0) -> bool:
    """Run the back end on the analytic sway; True when it initialised (every kernel then ran).
    The throw-away estimator's own log lines are kept out of the daemon's log."""
    quiet = logging.getLogger("companion.vio")
    level = quiet.level
    quiet.setLevel(logging.WARNING)
    try:
        return _sway_through(cfg or VioConfig(), frame_hz, imu_hz)
    finally:
        quiet.setLevel(level)


def _sway_through(cfg: VioConfig, frame_hz: float, imu_hz: float) -> bool:
    K = CameraIntrinsics.from_fov(640, 480, 90.0)
    T_bc = make_T(R_body_cam_forward(0.0), np.zeros(3))
    est = VioEstimator(cfg, K, T_bc)
    rng = np.random.default_rng(0)
    n_pts = 150
    pts_w = np.stack([rng.uniform(5.0, 9.0, n_pts), rng.uniform(-5.0, 5.0, n_pts), rng.uniform(-3.0, 3.0, n_pts)], axis=1)
    t_imu = np.arange(0.0, DURATION_S + 0.1, 1.0 / imu_hz)
    _, a_imu = _sway(t_imu)
    f_body = a_imu - G_WORLD  # specific force; the body stays level and facing north
    j = 0
    for t in np.arange(0.2, DURATION_S, 1.0 / frame_hz):
        while j < t_imu.size and t_imu[j] <= t + 0.02:
            est.add_imu(ImuSample(float(t_imu[j]), (0.0, 0.0, 0.0), tuple(f_body[j])))
            j += 1
        p, _ = _sway(np.array([t]))
        uv, _ = project(K, (pts_w - p[0]) @ T_bc[:3, :3])  # camera at the body origin: R_bc^T (P - p) per row
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height)
        est.add_tracks(float(t), np.flatnonzero(inside), uv[inside])
        if est.initialised and est.window and len(est.window) >= est.ec.window_size:
            return True
    return est.initialised


def warm_up_frontend(cfg: VioConfig | None = None, n_frames: int = 4) -> int:
    """Track ``n_frames`` of a random texture sliding 2 px a frame through a throw-away front end
    (its affine refinement is compiled on the first tracked frame); returns the tracks alive at the end."""
    cfg = cfg or VioConfig()
    K = CameraIntrinsics.from_fov(320, 240, 90.0)
    tracker = FeatureTracker(K, cfg.frontend)
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (K.height, K.width + 2 * n_frames), dtype=np.uint8), (5, 5), 1.5)
    tracks = None
    for k in range(n_frames):
        tracks = tracker.track(np.ascontiguousarray(texture[:, 2 * k : 2 * k + K.width]))
    return 0 if tracks is None else len(tracks.ids)
