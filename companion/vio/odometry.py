"""The VIO's estimate as MAVLink ODOMETRY (331) for the autopilot's EKF: GPS-denied flight, opt-in.

What ArduPilot reads (``VISO_TYPE = 3``, ``EK3_SRC1_POSXY/VELXY/POSZ/YAW = 6``): ``frame_id``
``MAV_FRAME_LOCAL_FRD`` (20) and ``child_frame_id`` ``MAV_FRAME_BODY_FRD`` (12), anything else is
dropped; position in the estimator's own gravity-aligned frame, whose heading is arbitrary (the VIO's
world is level, its yaw the one it was initialised with: exactly LOCAL_FRD); ``q`` (w, x, y, z) the
body's orientation in that frame; velocity in the body frame (ArduPilot rotates it by ``q``); the
upper triangles of the 6x6 pose covariance (x, y, z, roll, pitch, yaw) and of the velocity
covariance, ``NaN`` first where unknown (ours: the window does not export its velocity covariance);
angular speeds NaN (the autopilot has its own gyros).

``quality`` (-1 failed, 0 unknown, 1 worst .. 100 best): -1 whenever the daemon cannot vouch for the
metric scale (the scale consensus failed: the same condition that holds the vehicle) or the VIO has
not initialised; else it falls linearly from 100 at a scale 1-sigma of zero (the sliding window's,
``VioOutput.scale_rel_sigma``) to 1 at ``max_scale_rel_sigma``, 0 when that sigma is unknown, and is
capped at 50 while the health says the scale is not observable (driving straight at constant speed:
the scale is kept, not refreshed). A monocular VIO's absolute position drifts without bound, so its
position covariance says nothing about how far to trust the estimate now; the scale does. ArduPilot
drops estimates below ``VISO_QUAL_MIN``. Nothing is sent before the VIO has a pose.

``reset_counter`` counts the estimator's re-initialisations plus every jump of the position by more
than ``jump_m`` from where the previous estimate and its velocity put it, modulo 256, as MAVLink
specifies (the EKF then resets its vision offsets instead of fusing a step).

The EKF-triangulation source is never sent: its pose *is* the autopilot's own EKF.
"""

from __future__ import annotations

import math
import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError
from companion.geometry import quat_from_R
from companion.types import OdometryMessage, Pose, VioHealth

QUALITY_FAILED = -1
QUALITY_UNKNOWN = 0
QUALITY_UNOBSERVABLE_CAP = 50


def upper_triangle(C: NDArray) -> tuple[float, ...]:
    """The 21 upper-triangle entries of a 6x6 matrix, row by row (MAVLink's covariance layout)."""
    C = np.asarray(C, dtype=np.float64)
    if C.shape != (6, 6):
        raise ContractError(f"covariance must be 6x6, got {C.shape}")
    return tuple(float(C[i, j]) for i in range(6) for j in range(i, 6))


def pose_covariance_xyz_rpy(pose: Pose) -> NDArray[np.float64]:
    """``Pose.cov_6x6`` (body-side rotation vector, then position) as (position, world-side rotation):
    the rotation block turned into the world frame, ``R Sigma R^T``, the small-angle roll/pitch/yaw
    covariance near level flight."""
    R = pose.T_world_body[:3, :3]
    J = np.zeros((6, 6))
    J[:3, 3:] = np.eye(3)  # position first
    J[3:, :3] = R  # then the rotation, perturbed on the world side
    C = J @ np.asarray(pose.cov_6x6, dtype=np.float64) @ J.T
    return 0.5 * (C + C.T)


def odometry_quality(health: VioHealth, scale_rel_sigma: float, scale_trusted: bool, max_scale_rel_sigma: float) -> int:
    """``quality`` as the module doc says."""
    if not scale_trusted or not health.initialised:
        return QUALITY_FAILED
    if not math.isfinite(scale_rel_sigma):
        return QUALITY_UNKNOWN
    q = min(max(int(round(100.0 * (1.0 - scale_rel_sigma / max_scale_rel_sigma))), 1), 100)
    return q if health.scale_observable else min(q, QUALITY_UNOBSERVABLE_CAP)


class OdometryReporter:
    """Turns each VIO estimate into an :class:`OdometryMessage`, counting resets and jumps."""

    def __init__(self, max_scale_rel_sigma: float = 0.2, jump_m: float = 0.5, settle_s: float = 0.0):
        if not (max_scale_rel_sigma > 0 and jump_m > 0 and settle_s >= 0):
            raise ContractError(f"max_scale_rel_sigma and jump_m must be > 0 and settle_s >= 0, got "
                                f"{max_scale_rel_sigma}, {jump_m}, {settle_s}")
        self.max_scale_rel_sigma = float(max_scale_rel_sigma)
        self.jump_m = float(jump_m)
        self.settle_s = float(settle_s)
        self.jumps = 0
        self._last: Pose | None = None
        self._last_estimator_resets = 0
        self._world: tuple[int, float] | None = None  # (estimator resets, first pose stamp) of this VIO world

    def message(self, pose: Pose | None, health: VioHealth, scale_rel_sigma: float, estimator_resets: int,
                scale_trusted: bool, time_usec: int) -> OdometryMessage | None:
        """The message for this estimate (None before the VIO has a pose). ``scale_rel_sigma``: the
        window's scale 1-sigma (``VioOutput.scale_rel_sigma``); ``estimator_resets``: the estimator's
        own re-initialisation count (``VioEstimator.reset_counter``). None too for the first ``settle_s``
        of each initialisation."""
        if pose is None:
            self._last = self._world = None
            return None
        if self._world is None or self._world[0] != estimator_resets:
            self._world = (estimator_resets, pose.stamp_s)
        if pose.stamp_s - self._world[1] < self.settle_s:
            # a fresh initialisation's first poses are the alignment's and move by up to a metre as the
            # window settles (with a velocity as rough, so no jump shows): not sent
            return None
        p = pose.position_ned_m
        if self._last is not None and estimator_resets == self._last_estimator_resets:
            dt = pose.stamp_s - self._last.stamp_s
            predicted = self._last.position_ned_m + self._last.velocity_world_m_s * max(dt, 0.0)
            if float(np.linalg.norm(p - predicted)) > self.jump_m:
                self.jumps += 1
        self._last = pose
        self._last_estimator_resets = estimator_resets
        R = pose.T_world_body[:3, :3]
        v_body = R.T @ np.asarray(pose.velocity_world_m_s, dtype=np.float64)
        vel_cov = (math.nan,) + (0.0,) * 20
        return OdometryMessage(
            time_usec=int(time_usec),
            position_frd_m=(float(p[0]), float(p[1]), float(p[2])),
            q_wxyz=tuple(float(x) for x in quat_from_R(R)),  # type: ignore[arg-type]
            velocity_body_frd_m_s=(float(v_body[0]), float(v_body[1]), float(v_body[2])),
            pose_covariance=upper_triangle(pose_covariance_xyz_rpy(pose)),
            velocity_covariance=vel_cov,
            reset_counter=(int(estimator_resets) + self.jumps) % 256,
            quality=odometry_quality(health, scale_rel_sigma, scale_trusted, self.max_scale_rel_sigma))
