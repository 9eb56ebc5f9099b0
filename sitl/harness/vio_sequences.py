"""Synthetic visual-inertial sequences with analytic ground truth (for the VIO tests and benchmark).

A trajectory is a sum of sinusoids in position and in the Euler angles, so velocity, acceleration
and body rates are exact: gyro = body rate, accelerometer = ``R^T (a - g)`` (NED, g down). IMU
noise and bias random walk are added like a simulator's IMU model. Landmarks are random 3D points
along the path, projected into a pinhole camera with pixel noise; each point keeps its id, so
the back end can be fed "tracks" without a front end.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.geometry import R_body_cam_forward, R_from_euler
from companion.types import CameraIntrinsics

GRAVITY_M_S2 = 9.80665
G_WORLD = np.array([0.0, 0.0, GRAVITY_M_S2])


@dataclass(frozen=True)
class Sinusoids:
    """``x(t) = c + r t + sum_k a_k sin(w_k t + phi_k)`` per axis; arrays ``[3, K]`` (amplitude, rad/s, rad)."""

    c: NDArray
    r: NDArray
    a: NDArray
    w: NDArray
    phi: NDArray

    def eval(self, t: NDArray, order: int = 0) -> NDArray:
        t = np.asarray(t, dtype=np.float64)[:, None, None]
        arg = self.w[None] * t + self.phi[None]
        if order == 0:
            return self.c[None] + self.r[None] * t[:, :, 0] + np.sum(self.a[None] * np.sin(arg), axis=2)
        if order == 1:
            return self.r[None] + np.sum(self.a[None] * self.w[None] * np.cos(arg), axis=2)
        if order == 2:
            return np.sum(-self.a[None] * self.w[None] ** 2 * np.sin(arg), axis=2)
        raise ValueError(order)


@dataclass
class Trajectory:
    """Analytic body trajectory: position (NED) and Euler angles (roll, pitch, yaw) as sinusoid sums.

    ``yaw_from_velocity``: yaw follows the horizontal velocity direction (a car), computed
    analytically from velocity and acceleration.
    """

    pos: Sinusoids
    euler: Sinusoids
    yaw_from_velocity: bool = False

    def state(self, t: NDArray) -> dict[str, NDArray]:
        """Truth at times ``[N]``: R_wb ``[N,3,3]``, p, v, a ``[N,3]`` (world), gyro, accel ``[N,3]`` (body)."""
        t = np.asarray(t, dtype=np.float64)
        p, v, a = self.pos.eval(t, 0), self.pos.eval(t, 1), self.pos.eval(t, 2)
        e, ed = self.euler.eval(t, 0).copy(), self.euler.eval(t, 1).copy()
        if self.yaw_from_velocity:
            e[:, 2] = np.arctan2(v[:, 1], v[:, 0]) + e[:, 2]
            ed[:, 2] = (v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / np.maximum(v[:, 0] ** 2 + v[:, 1] ** 2, 1e-9) + ed[:, 2]
        roll, pitch, yaw = e[:, 0], e[:, 1], e[:, 2]
        rd, pd, yd = ed[:, 0], ed[:, 1], ed[:, 2]
        R = np.stack([R_from_euler(r_, p_, y_) for r_, p_, y_ in zip(roll, pitch, yaw)])
        # ZYX Euler rates -> body rates
        gyro = np.stack(
            [
                rd - yd * np.sin(pitch),
                pd * np.cos(roll) + yd * np.sin(roll) * np.cos(pitch),
                -pd * np.sin(roll) + yd * np.cos(roll) * np.cos(pitch),
            ],
            axis=1,
        )
        accel = np.einsum("nji,nj->ni", R, a - G_WORLD)
        return {"R": R, "p": p, "v": v, "a": a, "gyro": gyro, "accel": accel}


def _s(c, r, a, w, phi) -> Sinusoids:
    return Sinusoids(np.asarray(c, float), np.asarray(r, float), np.asarray(a, float), np.asarray(w, float), np.asarray(phi, float))


def copter_trajectory(duration_s: float = 40.0) -> Trajectory:
    """Figure-eight of ~20 x 12 m with 3 m height changes, yaw swinging, and gentle tilts."""
    w = 2 * np.pi / duration_s * 2.0
    pos = _s(
        c=[0.0, 0.0, -5.0], r=[0.0, 0.0, 0.0],
        a=[[10.0, 1.0], [6.0, 0.8], [1.5, 0.5]],
        w=[[w, 3.1 * w], [2 * w, 4.3 * w], [1.3 * w, 3.7 * w]],
        phi=[[0.0, 0.3], [0.0, 1.0], [0.5, 0.2]],
    )
    euler = _s(
        c=[0.0, 0.0, 0.0], r=[0.0, 0.0, 0.0],
        a=[[0.08, 0.03], [0.08, 0.03], [0.9, 0.3]],
        w=[[2 * w, 5.1 * w], [2.3 * w, 4.7 * w], [w, 2.9 * w]],
        phi=[[0.0, 0.4], [1.2, 0.0], [0.0, 0.7]],
    )
    return Trajectory(pos, euler)


def rover_trajectory(distance_m: float = 100.0, speed_m_s: float = 2.0) -> Trajectory:
    """A drive of about ``distance_m`` with weaving turns, speed changes and rough ground (pitch/roll/heave)."""
    T = distance_m / speed_m_s
    pos = _s(
        c=[0.0, 0.0, 0.0], r=[speed_m_s, 0.0, 0.0],
        a=[[3.0, 0.0, 0.0], [4.0, 1.5, 0.0], [0.05, 0.03, 0.02]],
        w=[[2 * np.pi / T * 3, 0.0, 0.0], [2 * np.pi / T * 4, 2 * np.pi / T * 9, 0.0], [1.3, 3.1, 7.3]],
        phi=[[0.0, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.5, 1.0]],
    )
    euler = _s(
        c=[0.0, 0.0, 0.0], r=[0.0, 0.0, 0.0],
        a=[[0.03, 0.015], [0.03, 0.015], [0.0, 0.0]],
        w=[[1.1, 5.3], [0.9, 4.1], [1.0, 1.0]],
        phi=[[0.0, 1.0], [0.5, 0.2], [0.0, 0.0]],
    )
    return Trajectory(pos, euler, yaw_from_velocity=True)


def rover_loop_trajectory(semi_axes_m: tuple[float, float] = (26.0, 18.0), cruise_m_s: float = 2.0,
                          start_ne_m: tuple[float, float] = (0.0, 0.0)) -> Trajectory:
    """A rover drive as the simulator's rover drives (cruise 2 m/s, about 1 m/s^2), on a loop that stays
    inside a world of modest size: an ellipse (``semi_axes_m`` north, east; about 140 m around) starting
    at ``start_ne_m``, speeding up and braking between about 0.45 and 1.55 x ``cruise_m_s`` every 12 s,
    weaving +-0.8 m across it, with rough-ground heave and pitch/roll vibration on top (terrain height
    and slope come from :func:`terrain_following_trajectory`)."""
    A, B = float(semi_axes_m[0]), float(semi_axes_m[1])
    r_eff = 0.5 * (A + B)
    w_s = 2 * np.pi / 12.0
    n0, e0 = float(start_ne_m[0]) + A, float(start_ne_m[1])

    def pos(t):
        th = np.pi + (cruise_m_s * t + 0.55 * cruise_m_s / w_s * np.sin(w_s * t)) / r_eff
        return np.stack([n0 + A * np.cos(th), e0 + B * np.sin(th) + 0.8 * np.sin(0.9 * t + 0.5),
                         0.01 * np.sin(5.1 * t) + 0.005 * np.sin(11.3 * t + 0.5)], axis=1)

    euler = _s(
        c=[0.0, 0.0, 0.0], r=[0.0, 0.0, 0.0],
        a=[[0.01, 0.005], [0.01, 0.005], [0.0, 0.0]],
        w=[[4.1, 9.3], [3.7, 8.1], [1.0, 1.0]],
        phi=[[0.0, 1.0], [0.5, 0.2], [0.0, 0.0]],
    )
    return Trajectory(NumericSignal(pos), euler, yaw_from_velocity=True)  # type: ignore[arg-type]


def constant_velocity_trajectory(speed_m_s: float = 2.0) -> Trajectory:
    """Straight, level, constant velocity north: the degenerate case for monocular scale."""
    z = np.zeros((3, 1))
    pos = _s(c=[0.0, 0.0, -1.0], r=[speed_m_s, 0.0, 0.0], a=z, w=z, phi=z)
    eul = _s(c=[0.0, 0.0, 0.0], r=[0.0, 0.0, 0.0], a=z, w=z, phi=z)
    return Trajectory(pos, eul)


@dataclass(frozen=True)
class ImuModel:
    """Simulator-like IMU errors: white noise densities and bias random walks, initial biases."""

    gyro_noise: float = 2.0e-3  # rad/s/sqrt(Hz)
    accel_noise: float = 2.0e-2  # m/s^2/sqrt(Hz)
    gyro_bias_rw: float = 2.0e-5  # rad/s^2/sqrt(Hz)
    accel_bias_rw: float = 5.0e-4  # m/s^3/sqrt(Hz)
    gyro_bias0: tuple[float, float, float] = (0.003, -0.002, 0.004)
    accel_bias0: tuple[float, float, float] = (0.03, -0.02, 0.04)

    @staticmethod
    def perfect() -> "ImuModel":
        return ImuModel(0.0, 0.0, 0.0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


@dataclass
class Sequence:
    """A synthetic sequence: IMU samples, camera frames with tracks, the truth of both."""

    imu_t: NDArray
    imu_gyro: NDArray
    imu_accel: NDArray
    cam_t: NDArray
    T_world_body: NDArray  # [F, 4, 4] truth at camera times
    velocity: NDArray  # [F, 3]
    tracks: list[tuple[NDArray, NDArray]]  # per frame: (ids [N], uv_px [N, 2])
    depths: list[NDArray]  # per frame: true z-depth [N] of the tracks
    landmarks: NDArray  # [L, 3] world
    intrinsics: CameraIntrinsics
    T_body_cam: NDArray
    trajectory: Trajectory
    gyro_bias: NDArray = field(default_factory=lambda: np.zeros((0, 3)))  # [M, 3] true bias at IMU times
    accel_bias: NDArray = field(default_factory=lambda: np.zeros((0, 3)))


def make_landmarks(traj: Trajectory, duration_s: float, rng: np.random.Generator, per_m: float = 6.0,
                   ground_down_m: float | None = None) -> NDArray:
    """Random points around the path: a ring 3-25 m from the trajectory, heights around it."""
    t = np.linspace(0.0, duration_s, 400)
    p = traj.pos.eval(t)
    length = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) + 30.0
    n = int(per_m * length) + 400
    idx = rng.integers(0, len(t), n)
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = rng.uniform(3.0, 25.0, n)
    pts = p[idx].copy()
    pts[:, 0] += rad * np.cos(ang)
    pts[:, 1] += rad * np.sin(ang)
    if ground_down_m is None:
        pts[:, 2] += rng.uniform(-4.0, 4.0, n)
    else:
        pts[:, 2] = ground_down_m + rng.uniform(-4.0, 0.3, n)
    return pts


def make_sequence(
    traj: Trajectory,
    duration_s: float,
    imu_rate_hz: float = 200.0,
    cam_rate_hz: float = 10.0,
    imu: ImuModel | None = None,
    pixel_sigma_px: float = 0.0,
    seed: int = 0,
    max_tracks: int = 150,
    intrinsics: CameraIntrinsics | None = None,
    cam_pitch_down_rad: float = 0.15,
    landmarks: NDArray | None = None,
    cam_position_body_m: tuple[float, float, float] = (0.1, 0.0, -0.05),
    ground_down_m: float | None = None,
) -> Sequence:
    """Sample IMU and camera tracks along ``traj`` for ``duration_s`` seconds (seeded)."""
    rng = np.random.default_rng(seed)
    imu = imu or ImuModel()
    K = intrinsics or CameraIntrinsics.from_fov(640, 480, 90.0)
    T_bc = np.eye(4)
    T_bc[:3, :3] = R_body_cam_forward(cam_pitch_down_rad)
    T_bc[:3, 3] = cam_position_body_m
    # IMU
    dt = 1.0 / imu_rate_hz
    imu_t = np.arange(0.0, duration_s + 0.5 + 1e-9, dt)
    st = traj.state(imu_t)
    n = imu_t.size
    bg = np.asarray(imu.gyro_bias0) + np.cumsum(rng.normal(0, imu.gyro_bias_rw * np.sqrt(dt), (n, 3)), axis=0)
    ba = np.asarray(imu.accel_bias0) + np.cumsum(rng.normal(0, imu.accel_bias_rw * np.sqrt(dt), (n, 3)), axis=0)
    gyro = st["gyro"] + bg + rng.normal(0, imu.gyro_noise / np.sqrt(dt), (n, 3))
    accel = st["accel"] + ba + rng.normal(0, imu.accel_noise / np.sqrt(dt), (n, 3))
    # camera
    cam_t = np.arange(0.25, duration_s + 1e-9, 1.0 / cam_rate_hz)
    sc = traj.state(cam_t)
    if landmarks is None:
        landmarks = make_landmarks(traj, duration_s + 0.5, rng, ground_down_m=ground_down_m)
    T_wb = np.tile(np.eye(4), (cam_t.size, 1, 1))
    T_wb[:, :3, :3] = sc["R"]
    T_wb[:, :3, 3] = sc["p"]
    R_bc, t_bc = T_bc[:3, :3], T_bc[:3, 3]
    tracks: list[tuple[NDArray, NDArray]] = []
    depths: list[NDArray] = []
    priority = rng.permutation(len(landmarks))  # stable subset choice: lower rank kept first
    rank = np.empty_like(priority)
    rank[priority] = np.arange(len(landmarks))
    for f in range(cam_t.size):
        R_wc = sc["R"][f] @ R_bc
        p_wc = sc["p"][f] + sc["R"][f] @ t_bc
        pc = (landmarks - p_wc) @ R_wc
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K.fx * pc[:, 0] / z + K.cx
            v = K.fy * pc[:, 1] / z + K.cy
        ok = (z > 0.5) & (z < 40.0) & (u >= 2) & (u <= K.width - 3) & (v >= 2) & (v <= K.height - 3)
        ids = np.flatnonzero(ok)
        ids = ids[np.argsort(rank[ids])][:max_tracks]
        ids.sort()
        uv = np.stack([u[ids], v[ids]], axis=1) + rng.normal(0, pixel_sigma_px, (ids.size, 2))
        tracks.append((ids, uv))
        depths.append(z[ids])
    return Sequence(imu_t, gyro, accel, cam_t, T_wb, sc["v"], tracks, depths, landmarks, K, T_bc, traj, bg, ba)


class NumericSignal:
    """A smooth vector signal ``f(t) -> [N, 3]`` with derivatives by central differences (h = 1e-4 s).

    Duck-types :class:`Sinusoids` for :class:`Trajectory`; the difference error (~1e-8 in the
    second derivative for signals varying over seconds) is far below the IMU noise of the tests.
    """

    def __init__(self, f):
        self.f = f

    def eval(self, t: NDArray, order: int = 0) -> NDArray:
        t = np.asarray(t, dtype=np.float64)
        h = 1e-4
        if order == 0:
            return self.f(t)
        if order == 1:
            return (self.f(t + h) - self.f(t - h)) / (2 * h)
        if order == 2:
            return (self.f(t + h) - 2 * self.f(t) + self.f(t - h)) / (h * h)
        raise ValueError(order)


def excite_then_cruise_trajectory(t_cruise_s: float = 4.0, speed_m_s: float = 2.0) -> Trajectory:
    """Weaving, speed and height changes until ``t_cruise_s``, then straight, level and at constant velocity."""

    def fade(t):
        return 1.0 / (1.0 + np.exp((t - t_cruise_s) / 0.25))

    def pos(t):
        b = fade(t)
        return np.stack([speed_m_s * t + b * 1.2 * np.sin(1.3 * t), b * 1.5 * np.sin(0.9 * t + 0.3),
                         -3.0 + b * 0.6 * np.sin(1.7 * t)], axis=1)

    def eul(t):
        b = fade(t)
        return np.stack([b * 0.05 * np.sin(2.1 * t), b * 0.05 * np.sin(1.9 * t + 1.0), b * 0.3 * np.sin(0.8 * t)], axis=1)

    return Trajectory(NumericSignal(pos), NumericSignal(eul))  # type: ignore[arg-type]


def terrain_following_trajectory(base: Trajectory, terrain_down_m, duration_s: float, origin_ne_m=(0.0, 0.0),
                                 wheelbase_m: float = 0.6, dt_s: float = 0.05) -> Trajectory:
    """A ground vehicle driving ``base``'s horizontal path (offset by ``origin_ne_m``) on real terrain.

    The body origin rides on the terrain averaged over the wheelbase (the height a suspension gives;
    body FRD at ground level, like the simulator's rover), pitch and roll follow the terrain slope
    under the wheels, and ``base``'s own heave, pitch and roll ride on top as vibration. Height and
    slopes are sampled every ``dt_s`` along the path and interpolated by cubic splines (continuous
    acceleration, so the IMU stays physical). ``terrain_down_m(north, east)`` is vectorised.
    """
    from scipy.interpolate import CubicSpline

    t = np.arange(-1.0, duration_s + 2.0, dt_s)
    p = base.pos.eval(t)
    v = base.pos.eval(t, 1)
    n0, e0 = float(origin_ne_m[0]), float(origin_ne_m[1])
    n, e = p[:, 0] + n0, p[:, 1] + e0
    yaw = np.arctan2(v[:, 1], v[:, 0])
    fwd = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
    lat = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    h = 0.5 * wheelbase_m

    def at(dn, de):
        return np.asarray(terrain_down_m(n + dn, e + de), dtype=np.float64)

    d_f, d_b = at(h * fwd[:, 0], h * fwd[:, 1]), at(-h * fwd[:, 0], -h * fwd[:, 1])
    d_r, d_l = at(h * lat[:, 0], h * lat[:, 1]), at(-h * lat[:, 0], -h * lat[:, 1])
    down = 0.25 * (d_f + d_b + d_r + d_l)
    pitch = np.arctan2(d_b - d_f, wheelbase_m)  # uphill ahead (down decreasing) = nose up
    roll = np.arctan2(d_r - d_l, wheelbase_m)
    cs_d, cs_p, cs_r = CubicSpline(t, down), CubicSpline(t, pitch), CubicSpline(t, roll)
    base_pos, base_eul = base.pos, base.euler

    def pos(tt):
        b = base_pos.eval(tt)
        return np.stack([b[:, 0] + n0, b[:, 1] + e0, cs_d(tt) + b[:, 2]], axis=1)

    def eul(tt):
        b = base_eul.eval(tt)
        return np.stack([cs_r(tt) + b[:, 0], cs_p(tt) + b[:, 1], b[:, 2]], axis=1)

    return Trajectory(NumericSignal(pos), NumericSignal(eul), yaw_from_velocity=base.yaw_from_velocity)  # type: ignore[arg-type]
