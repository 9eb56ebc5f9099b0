"""The metric-odometry stage as the daemon sees it: one object, chosen by ``VioConfig.source``.

- ``vio``: front end + :class:`~companion.vio.estimator.VioEstimator` (camera + autopilot IMU); until
  it initialises (and while it re-initialises) the EKF triangulation stands in where the EKF has a
  healthy absolute position: the vehicle moves on those points, and its motion is what the VIO
  initialises from (a hovering copter whose VIO has no points gets none: it waited for drift, 50 s on
  medium seed 1). The output then says so (``VioHealth.reasons``, the pose's source "ekf");
- ``ekf``: front end + :class:`~companion.vio.ekf_triangulation.EkfTriangulator` (camera + the
  autopilot's EKF pose, only while the EKF reports a healthy absolute position).

Both give :class:`~companion.vio.estimator.VioOutput` per frame (pose, SparsePoints, VioHealth), so
the perception stage does not know which one it is fed by. Simulation and replay may call
``process_tracks`` directly with known tracks (same code path after the front end).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from companion.geometry import so3_exp
from companion.types import CameraIntrinsics, Frame, ImuSample, Pose, VioHealth
from companion.vio.config import VioConfig
from companion.vio.ekf_triangulation import EkfTriangulator
from companion.vio.estimator import VioEstimator, VioOutput
from companion.vio.frontend import FeatureTracker, Tracks
from companion.vio.imu_buffer import PushResult


class MetricOdometry:
    """Feed ``add_imu`` (always: the IMU also predicts rotation for the tracker) and ``add_frame``."""

    def __init__(self, cfg: VioConfig, intrinsics: CameraIntrinsics, T_body_cam: NDArray):
        self.cfg = cfg
        self.cfg.frontend.max_features = cfg.max_features
        self.tracker = FeatureTracker(intrinsics, cfg.frontend)
        self.vio = VioEstimator(cfg, intrinsics, T_body_cam)
        self.ekf = EkfTriangulator(intrinsics, T_body_cam, cfg.ekf)
        self._standing_in = False
        self.R_bc = np.asarray(T_body_cam, dtype=np.float64)[:3, :3]
        self._last_stamp: float | None = None
        self.frontend_ms = 0.0

    def add_imu(self, s: ImuSample) -> PushResult:
        return self.vio.add_imu(s)

    def _R_cur_prev_cam(self, stamp_s: float) -> NDArray | None:
        """Camera rotation since the previous frame from the gyro (bias from the estimator when known)."""
        if self._last_stamp is None or not self.vio.imu.covers(self._last_stamp, stamp_s):
            return None
        t, g, _ = self.vio.imu.window(self._last_stamp, stamp_s)
        bg = self.vio.window[-1].bg if self.vio.window else np.zeros(3)
        R = np.eye(3)
        for k in range(len(t) - 1):
            dt = min(t[k + 1], stamp_s) - max(t[k], self._last_stamp)
            if dt > 0:
                R = R @ so3_exp((0.5 * (g[k] + g[k + 1]) - bg) * dt)
        # R = R_prev_cur (body); camera: R_cur_prev = R_bc^T R^T R_bc
        return self.R_bc.T @ R.T @ self.R_bc

    def track(self, frame: Frame) -> Tracks:
        """The front end alone: track ``frame`` (its tracks stay alive for the next frame the back end
        solves; a frame that is tracked but not solved costs the front end's time only)."""
        t0 = time.perf_counter()
        tracks = self.tracker.track(frame.image, self._R_cur_prev_cam(frame.stamp_s))
        self.frontend_ms = (time.perf_counter() - t0) * 1e3
        self._last_stamp = frame.stamp_s
        return tracks

    def add_frame(self, frame: Frame, ekf_pose: Pose | None = None, ekf_healthy: bool = False) -> VioOutput:
        """Track ``frame`` and run the configured back end."""
        tracks = self.track(frame)
        return self.process_tracks(frame.stamp_s, tracks.ids, tracks.uv_px, ekf_pose, ekf_healthy)

    def process_tracks(self, stamp_s: float, ids: NDArray, uv_px: NDArray, ekf_pose: Pose | None = None,
                       ekf_healthy: bool = False) -> VioOutput:
        if self.cfg.source == "vio":
            out = self.vio.add_tracks(stamp_s, ids, uv_px)
            if self.vio.initialised:
                self._standing_in = False
                return out
            if not self._standing_in:
                self._standing_in = True
                self.ekf.reset("standing in while the VIO initialises")  # no tracks from before the VIO's time
            stand_in = self._triangulate(stamp_s, ids, uv_px, ekf_pose, ekf_healthy)
            if not stand_in.health.initialised:
                return out
            why = "; ".join(out.health.reasons) or "VIO not initialised"
            return replace(stand_in, backend_ms=out.backend_ms + stand_in.backend_ms,
                           health=replace(stand_in.health, reasons=(f"EKF triangulation stands in: {why}",)))
        return self._triangulate(stamp_s, ids, uv_px, ekf_pose, ekf_healthy)

    def _triangulate(self, stamp_s: float, ids: NDArray, uv_px: NDArray, ekf_pose: Pose | None,
                     ekf_healthy: bool) -> VioOutput:
        t0 = time.perf_counter()
        pts = self.ekf.add(stamp_s, ekf_pose, ids, uv_px, ekf_healthy=ekf_healthy)
        assess = self.vio.imu.assess(now_s=stamp_s)
        ok = ekf_pose is not None and ekf_healthy
        health = VioHealth(stamp_s, ok, int(len(ids)), 0.0, ok and len(pts) > 0, assess.rate_hz,
                           self.ekf.reasons)
        return VioOutput(ekf_pose if ok else None, pts, health, (time.perf_counter() - t0) * 1e3)
