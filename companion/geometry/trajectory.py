"""Pose history with interpolation at arbitrary stamps (e.g. a camera frame's capture time).

Positions are interpolated linearly, attitudes by slerp; the two series are kept apart because an
autopilot stamps them separately (LOCAL_POSITION_NED vs ATTITUDE_QUATERNION).
"""

from __future__ import annotations

import bisect
import threading

import numpy as np
from numpy.typing import NDArray

from companion.clock import wall_s
from companion.geometry.se3 import R_from_quat


def slerp(q0: NDArray, q1: NDArray, a: float) -> NDArray[np.float64]:
    """Spherical interpolation between unit quaternions (w, x, y, z), ``a`` in [0, 1]."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    d = float(np.dot(q0, q1))
    if d < 0.0:  # take the short way round
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(theta)
    return (np.sin((1 - a) * theta) * q0 + np.sin(a * theta) * q1) / s


class _Series:
    def __init__(self, maxlen: int) -> None:
        self.t: list[float] = []
        self.v: list[NDArray[np.float64]] = []
        self.maxlen = maxlen

    def add(self, t: float, v: NDArray) -> None:
        if self.t and t <= self.t[-1]:
            if t == self.t[-1]:
                return
            # time went backwards (autopilot reboot or a clock step): start again
            self.t.clear()
            self.v.clear()
        self.t.append(t)
        self.v.append(np.asarray(v, dtype=np.float64))
        if len(self.t) > self.maxlen:
            del self.t[0], self.v[0]

    def bracket(self, t: float, max_extrapolation_s: float) -> tuple[int, int, float] | None:
        if not self.t:
            return None
        if t <= self.t[0]:
            return (0, 0, 0.0) if self.t[0] - t <= max_extrapolation_s else None
        if t >= self.t[-1]:
            n = len(self.t) - 1
            return (n, n, 0.0) if t - self.t[-1] <= max_extrapolation_s else None
        i = bisect.bisect_right(self.t, t)
        t0, t1 = self.t[i - 1], self.t[i]
        return i - 1, i, (t - t0) / (t1 - t0)


class PoseHistory:
    """Thread-safe recent trajectory; :meth:`T_world_body_at` answers for any stamp inside it.

    Outside the stored span the nearest sample is used if it lies within ``max_extrapolation_s``,
    else the answer is None (the caller must not invent a pose).
    """

    def __init__(self, maxlen: int = 400, max_extrapolation_s: float = 0.1) -> None:
        self._pos = _Series(maxlen)
        self._att = _Series(maxlen)
        self._lock = threading.Lock()
        self._added = threading.Condition(self._lock)
        self.max_extrapolation_s = max_extrapolation_s

    def add_position(self, stamp_s: float, position_ned_m: NDArray) -> None:
        with self._lock:
            self._pos.add(stamp_s, position_ned_m)
            self._added.notify_all()

    def add_attitude(self, stamp_s: float, q_wxyz: NDArray) -> None:
        with self._lock:
            self._att.add(stamp_s, q_wxyz)
            self._added.notify_all()

    def clear(self) -> None:
        """Forget every sample (the estimate jumped: the old ones are in another frame)."""
        with self._lock:
            for series in (self._pos, self._att):
                series.t.clear()
                series.v.clear()

    def wait_covering(self, stamp_s: float, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` until both position and attitude have a sample at or after
        ``stamp_s`` (so the pose at ``stamp_s`` is interpolated, not held from an older sample).

        A camera frame usually arrives before the telemetry sample that follows its capture; holding
        the older attitude instead tilts the whole cloud by whatever the vehicle pitched meanwhile (a
        rover on rough ground: degrees in 50 ms, decimetres of phantom height at 10 m). Returns
        whether the stamp is covered.
        """
        def covered() -> bool:
            return bool(self._pos.t and self._att.t and min(self._pos.t[-1], self._att.t[-1]) >= stamp_s)

        with self._lock:
            return self._added.wait_for(covered, timeout=wall_s(timeout_s))

    def T_world_body_at(self, stamp_s: float) -> NDArray[np.float64] | None:
        with self._lock:
            bp = self._pos.bracket(stamp_s, self.max_extrapolation_s)
            ba = self._att.bracket(stamp_s, self.max_extrapolation_s)
            if bp is None or ba is None:
                return None
            i0, i1, a = bp
            p = (1 - a) * self._pos.v[i0] + a * self._pos.v[i1]
            j0, j1, b = ba
            q = slerp(self._att.v[j0], self._att.v[j1], b)
        T = np.eye(4)
        T[:3, :3] = R_from_quat(q)
        T[:3, 3] = p
        return T

    def latest_stamp_s(self) -> float | None:
        with self._lock:
            if not self._pos.t or not self._att.t:
                return None
            return min(self._pos.t[-1], self._att.t[-1])
