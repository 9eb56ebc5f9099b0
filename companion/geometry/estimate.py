"""Living with the autopilot's EKF as it is: jumps in its estimate, and a rover's height.

An EKF's estimate jumps: its initial yaw alignment (ArduPilot: about 13 deg about a second after
boot), a yaw reset, a position reset, the local z reading the altitude above sea level until the
origin is set and then about 0. ArduPilot's LOCAL_POSITION_NED, ATTITUDE and EKF_STATUS_REPORT carry
no reset counters, so :class:`EstimateJumps` finds the jumps in the samples themselves: a position
step the reported velocity does not explain, a heading step faster than any vehicle turns. Whatever
was built on the estimate before a jump (the map, the pose history) is then in another frame.

A rover's EKF z is its least trustworthy number: the barometer wanders by about +-0.1 m while it
stands still, a fifth of its camera's height. :class:`GroundTrack` gives a rover's height from
what it knows better: on its wheels, it moves along the ground plane its attitude gives (its body's
z axis is the ground's normal), so its height changes by the slope times the distance driven, and
not at all while it stands; the EKF z only pulls the track back over ``anchor_distance_m`` of
driving, which bounds the drift of the integration without letting the barometer's short-term
wander into the map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.geometry.se3 import R_from_quat


@dataclass(frozen=True)
class EstimateJump:
    """A jump of the EKF's estimate: ``kind`` "position" or "yaw", its size [m or deg], its stamp."""

    stamp_s: float
    kind: str
    size: float

    def describe(self) -> str:
        unit = "m" if self.kind == "position" else "deg"
        return f"EKF {self.kind} jump of {self.size:.2f} {unit}"


class EstimateJumps:
    """Finds jumps in consecutive EKF samples (one reader thread).

    Position: the step between two samples less their mean reported velocity times their interval, above
    ``position_jump_m``. Yaw: the heading step above ``yaw_jump_deg`` plus ``max_yaw_rate_deg_s``
    times the interval. Samples further apart than ``max_gap_s`` are not compared (a link gap, not
    a jump).
    """

    def __init__(self, position_jump_m: float = 0.75, yaw_jump_deg: float = 5.0, max_yaw_rate_deg_s: float = 150.0,
                 max_gap_s: float = 1.0) -> None:
        self.position_jump_m = position_jump_m
        self.yaw_jump_deg = yaw_jump_deg
        self.max_yaw_rate_deg_s = max_yaw_rate_deg_s
        self.max_gap_s = max_gap_s
        self._pos: tuple[float, NDArray[np.float64], NDArray[np.float64]] | None = None
        self._yaw: tuple[float, float] | None = None
        self.count = 0

    def position(self, stamp_s: float, position_ned_m: NDArray, velocity_ned_m_s: NDArray) -> EstimateJump | None:
        """The step from the last sample less the mean of the two reported velocities times the interval."""
        p = np.asarray(position_ned_m, dtype=np.float64)
        v = np.asarray(velocity_ned_m_s, dtype=np.float64)
        prev, self._pos = self._pos, (stamp_s, p, v)
        if prev is None:
            return None
        dt = stamp_s - prev[0]
        if not 0.0 < dt <= self.max_gap_s:
            return None
        err = float(np.linalg.norm(p - prev[1] - 0.5 * (v + prev[2]) * dt))
        if err <= self.position_jump_m:
            return None
        self.count += 1
        return EstimateJump(stamp_s, "position", err)

    def attitude(self, stamp_s: float, q_wxyz: NDArray) -> EstimateJump | None:
        R = R_from_quat(np.asarray(q_wxyz, dtype=np.float64))
        yaw = math.atan2(R[1, 0], R[0, 0])
        prev, self._yaw = self._yaw, (stamp_s, yaw)
        if prev is None:
            return None
        dt = stamp_s - prev[0]
        if not 0.0 < dt <= self.max_gap_s:
            return None
        step = abs(math.degrees((yaw - prev[1] + math.pi) % (2.0 * math.pi) - math.pi))
        if step <= self.yaw_jump_deg + self.max_yaw_rate_deg_s * dt:
            return None
        self.count += 1
        return EstimateJump(stamp_s, "yaw", step)


class GroundTrack:
    """A rover's height [m, down] from its attitude and horizontal motion (see the module docstring).

    ``update(position_ned_m, q_wxyz)`` per position sample returns the height to use instead of the
    EKF's z; ``reset()`` re-anchors on the next EKF z (after an estimate jump).
    """

    def __init__(self, anchor_distance_m: float = 30.0, max_step_m: float = 1.0) -> None:
        self.anchor_distance_m = anchor_distance_m
        self.max_step_m = max_step_m
        self.reset()

    def reset(self) -> None:
        self._ne: NDArray[np.float64] | None = None
        self.down_m: float | None = None

    def update(self, position_ned_m: NDArray, q_wxyz: NDArray | None) -> float:
        p = np.asarray(position_ned_m, dtype=np.float64)
        if self._ne is None or self.down_m is None:
            self._ne, self.down_m = p[:2].copy(), float(p[2])
            return self.down_m
        d = p[:2] - self._ne
        self._ne = p[:2].copy()
        ds = float(np.hypot(d[0], d[1]))
        if ds > self.max_step_m:  # not driving: a jump; start again from the EKF
            self.down_m = float(p[2])
            return self.down_m
        if q_wxyz is not None and ds > 0.0:
            n = R_from_quat(np.asarray(q_wxyz, dtype=np.float64))[:, 2]  # the body's down axis: the ground's normal
            if n[2] > 0.5:  # upright (tilted less than 60 deg)
                self.down_m -= float(n[0] * d[0] + n[1] * d[1]) / float(n[2])
        self.down_m += (float(p[2]) - self.down_m) * min(1.0, ds / self.anchor_distance_m)
        return self.down_m
