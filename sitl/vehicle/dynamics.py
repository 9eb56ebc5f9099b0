"""Vehicle dynamics: a kinematic car (rover) and a point-mass multicopter with attitude lag.

Both integrate with a fixed step, over a terrain given as ``terrain_down_m(north_m, east_m) ->
down_m`` (the ground's NED down coordinate; flat ground at 0 when ``None``). Outputs are the true
state in local NED of the simulator origin: position, velocity, ``R_world_body`` (body FRD), body
rates and the body-frame specific force ``f = R^T (a - g)`` an ideal IMU would measure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from companion.geometry import R_from_euler, euler_from_R, so3_log
from sitl.vehicle.geo import wrap_pi

GRAVITY_M_S2 = 9.80665
TerrainFn = Callable[[float, float], float]


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def terrain_frame(terrain: TerrainFn, north_m: float, east_m: float, yaw_rad: float, half_span_m: float = 0.25) -> NDArray[np.float64]:
    """``R_world_body`` of a vehicle resting on the terrain with heading ``yaw_rad``.

    The body z axis is the downward terrain normal (from central differences over
    ``2 * half_span_m``); body x is the heading projected onto the ground plane.
    """
    h = half_span_m
    dn = (terrain(north_m + h, east_m) - terrain(north_m - h, east_m)) / (2 * h)
    de = (terrain(north_m, east_m + h) - terrain(north_m, east_m - h)) / (2 * h)
    # surface d = D(n, e): upward normal is (D_n, D_e, -1) normalised; body z points down: -up
    z = np.array([-dn, -de, 1.0])
    z /= np.linalg.norm(z)
    heading = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    x = heading - np.dot(heading, z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


@dataclass
class RigidState:
    """True state after a step. Arrays are float64: position/velocity [3] NED, R [3, 3], rates [3]."""

    position_ned_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    velocity_ned_m_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    R_world_body: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    gyro_rad_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    specific_force_m_s2: NDArray[np.float64] = field(default_factory=lambda: np.array([0.0, 0.0, -GRAVITY_M_S2]))
    on_ground: bool = True


@dataclass
class RoverLimits:
    max_speed_m_s: float = 4.0  # physical top speed [m/s]
    accel_m_s2: float = 1.0  # acceleration limit [m/s^2]
    decel_m_s2: float = 1.0  # deceleration limit [m/s^2]
    turn_rate_rad_s: float = math.radians(120.0)  # turn-rate limit [rad/s]
    turn_radius_m: float = 0.9  # minimum turning radius [m]; yaw rate <= |v| / radius


class RoverModel:
    """Kinematic car: speed along the heading, yaw rate bounded by the turning radius.

    ``step(dt, speed_cmd, yaw_rate_cmd)`` applies acceleration, speed and turn-rate limits. The rover
    sits on the terrain; its attitude follows the slope. On flat ground (``terrain=None``) the
    outputs are closed-form; on a terrain they are finite differences of the resting pose.
    """

    def __init__(self, terrain: TerrainFn | None = None, limits: RoverLimits | None = None, yaw_rad: float = 0.0) -> None:
        self.terrain = terrain
        self.limits = limits or RoverLimits()
        self.north_m = 0.0
        self.east_m = 0.0
        self.yaw_rad = yaw_rad
        self.speed_m_s = 0.0
        self.yaw_rate_rad_s = 0.0
        self.state = RigidState()
        self._init_pose()

    def _down(self, n: float, e: float) -> float:
        return 0.0 if self.terrain is None else float(self.terrain(n, e))

    def _R(self) -> NDArray[np.float64]:
        if self.terrain is None:
            return R_from_euler(0.0, 0.0, self.yaw_rad)
        return terrain_frame(self.terrain, self.north_m, self.east_m, self.yaw_rad)

    def _init_pose(self) -> None:
        s = self.state
        s.position_ned_m = np.array([self.north_m, self.east_m, self._down(self.north_m, self.east_m)])
        s.R_world_body = self._R()
        s.velocity_ned_m_s = np.zeros(3)
        s.gyro_rad_s = np.zeros(3)
        s.specific_force_m_s2 = s.R_world_body.T @ np.array([0.0, 0.0, -GRAVITY_M_S2])

    def place(self, north_m: float, east_m: float, yaw_rad: float) -> None:
        """Teleport (at rest) to a pose; used at start-up only."""
        self.north_m, self.east_m, self.yaw_rad = north_m, east_m, yaw_rad
        self.speed_m_s = 0.0
        self._init_pose()

    def step(self, dt_s: float, speed_cmd_m_s: float, yaw_rate_cmd_rad_s: float) -> RigidState:
        lim = self.limits
        v0 = self.speed_m_s
        target = _clip(speed_cmd_m_s, -lim.max_speed_m_s, lim.max_speed_m_s)
        # accelerating away from zero uses accel, towards zero uses decel
        rate = lim.accel_m_s2 if abs(target) > abs(v0) and target * v0 >= 0 else lim.decel_m_s2
        dv = _clip(target - v0, -rate * dt_s, rate * dt_s)
        v1 = v0 + dv
        max_rate = min(lim.turn_rate_rad_s, abs(v1) / max(lim.turn_radius_m, 1e-6))
        # a car turns the other way round when reversing at the same steering
        r = _clip(yaw_rate_cmd_rad_s, -max_rate, max_rate)
        self.yaw_rate_rad_s = r
        self.speed_m_s = v1
        accel = dv / dt_s
        s = self.state
        if self.terrain is None:
            yaw_mid = self.yaw_rad + 0.5 * r * dt_s
            v_mid = 0.5 * (v0 + v1)
            self.north_m += v_mid * math.cos(yaw_mid) * dt_s
            self.east_m += v_mid * math.sin(yaw_mid) * dt_s
            self.yaw_rad = wrap_pi(self.yaw_rad + r * dt_s)
            c, sn = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
            s.position_ned_m = np.array([self.north_m, self.east_m, 0.0])
            s.velocity_ned_m_s = np.array([v1 * c, v1 * sn, 0.0])
            s.R_world_body = R_from_euler(0.0, 0.0, self.yaw_rad)
            s.gyro_rad_s = np.array([0.0, 0.0, r])
            # a = dv/dt along x plus centripetal v * r along y; f = a - g in body
            s.specific_force_m_s2 = np.array([accel, v1 * r, -GRAVITY_M_S2])
            return s
        v_old = s.velocity_ned_m_s
        R_old = s.R_world_body
        # move along the ground: the horizontal part of the body x axis carries the speed
        x_axis = R_old[:, 0]
        horiz = math.hypot(x_axis[0], x_axis[1])
        yaw_mid = self.yaw_rad + 0.5 * r * dt_s
        v_mid = 0.5 * (v0 + v1)
        self.north_m += v_mid * horiz * math.cos(yaw_mid) * dt_s
        self.east_m += v_mid * horiz * math.sin(yaw_mid) * dt_s
        self.yaw_rad = wrap_pi(self.yaw_rad + r * dt_s)
        p_new = np.array([self.north_m, self.east_m, self._down(self.north_m, self.east_m)])
        R_new = self._R()
        # velocity along the ground: the speed along the new body x axis (tangent to the terrain)
        v_new = v1 * R_new[:, 0]
        a = (v_new - v_old) / dt_s
        s.position_ned_m = p_new
        s.velocity_ned_m_s = v_new
        s.R_world_body = R_new
        s.gyro_rad_s = so3_log(R_old.T @ R_new) / dt_s
        s.specific_force_m_s2 = R_new.T @ (a - np.array([0.0, 0.0, GRAVITY_M_S2]))
        return s


@dataclass
class CopterLimits:
    max_tilt_rad: float = math.radians(30.0)  # lean angle limit (ANGLE_MAX) [rad]
    attitude_tau_s: float = 0.12  # roll/pitch first-order lag [s]
    thrust_tau_s: float = 0.05  # collective thrust lag [s]
    max_thrust_m_s2: float = 2.0 * GRAVITY_M_S2  # thrust-to-weight limit as specific force [m/s^2]
    yaw_rate_rad_s: float = math.radians(90.0)  # yaw-rate limit [rad/s]
    drag_per_s: float = 0.05  # linear drag coefficient [1/s]


class CopterModel:
    """Point-mass multicopter: thrust along body -z, roll/pitch lagging the demanded tilt.

    ``step(dt, accel_cmd_ned, yaw_rate_cmd, motors_on)``: the demanded acceleration (gravity
    excluded) becomes a thrust vector ``f_d = a_d - g``; its direction gives the demanded roll/pitch
    (clipped to ``max_tilt_rad``), its magnitude the collective. The vehicle rests on the terrain
    whenever the net force pushes it into the ground.
    """

    def __init__(self, terrain: TerrainFn | None = None, limits: CopterLimits | None = None, yaw_rad: float = 0.0) -> None:
        self.terrain = terrain
        self.limits = limits or CopterLimits()
        self.pos = [0.0, 0.0, 0.0]
        self.vel = [0.0, 0.0, 0.0]
        self.roll = 0.0
        self.pitch = 0.0
        self.yaw = yaw_rad
        self.thrust = 0.0
        self.state = RigidState()
        self.pos[2] = self._down(0.0, 0.0)
        self._publish(np.zeros(3), 0.0, 0.0, 0.0, True, np.zeros(3))

    def _down(self, n: float, e: float) -> float:
        return 0.0 if self.terrain is None else float(self.terrain(n, e))

    def place(self, north_m: float, east_m: float, yaw_rad: float) -> None:
        self.pos = [north_m, east_m, self._down(north_m, east_m)]
        self.vel = [0.0, 0.0, 0.0]
        self.yaw = yaw_rad
        self.roll = self.pitch = 0.0
        self._publish(np.zeros(3), 0.0, 0.0, 0.0, True, np.zeros(3))

    def step(self, dt_s: float, accel_cmd_ned: tuple[float, float, float], yaw_rate_cmd_rad_s: float, motors_on: bool) -> RigidState:
        lim = self.limits
        g = GRAVITY_M_S2
        fN, fE, fD = accel_cmd_ned[0], accel_cmd_ned[1], accel_cmd_ned[2] - g
        norm = math.sqrt(fN * fN + fE * fE + fD * fD)
        if not motors_on:
            thrust_d, roll_d, pitch_d = 0.0, 0.0, 0.0
        else:
            thrust_d = min(norm, lim.max_thrust_m_s2)
            cy, sy = math.cos(self.yaw), math.sin(self.yaw)
            # demanded body z (down) axis u = -f/|f|, expressed in the heading frame
            ux = -(cy * fN + sy * fE) / max(norm, 1e-9)
            uy = -(-sy * fN + cy * fE) / max(norm, 1e-9)
            uz = -fD / max(norm, 1e-9)
            if uz < 0.05:
                ux, uy, uz = 0.0, 0.0, 1.0  # never demand upside-down; level instead
            tilt = math.acos(_clip(uz, -1.0, 1.0))
            if tilt > lim.max_tilt_rad:
                k = math.sin(lim.max_tilt_rad) / max(math.hypot(ux, uy), 1e-9)
                ux, uy, uz = ux * k, uy * k, math.cos(lim.max_tilt_rad)
                # hold the vertical component of the demand with the reduced tilt
                thrust_d = min(abs(fD) / uz if fD < 0 else thrust_d, lim.max_thrust_m_s2)
            # heading-frame body z of Rz(yaw)Ry(pitch)Rx(roll) is (sp cr, -sr, cp cr)
            roll_d = math.asin(_clip(-uy, -1.0, 1.0))
            pitch_d = math.atan2(ux, uz)
        roll0, pitch0, yaw0 = self.roll, self.pitch, self.yaw
        ka = min(dt_s / lim.attitude_tau_s, 1.0)
        self.roll += (roll_d - self.roll) * ka
        self.pitch += (pitch_d - self.pitch) * ka
        self.thrust += (thrust_d - self.thrust) * min(dt_s / lim.thrust_tau_s, 1.0)
        if not motors_on:
            self.thrust = 0.0
        r = _clip(yaw_rate_cmd_rad_s, -lim.yaw_rate_rad_s, lim.yaw_rate_rad_s) if motors_on else 0.0
        self.yaw = wrap_pi(self.yaw + r * dt_s)
        R = R_from_euler(self.roll, self.pitch, self.yaw)
        # a = R (0, 0, -T) + g - drag v
        a = R[:, 2] * (-self.thrust) + np.array([0.0, 0.0, g]) - lim.drag_per_s * np.array(self.vel)
        ground = self._down(self.pos[0], self.pos[1])
        on_ground = self.pos[2] >= ground - 1e-3 and a[2] >= 0.0
        if on_ground:
            # ground reaction: no motion; a landed copter levels out on its legs
            self.vel = [0.0, 0.0, 0.0]
            self.pos[2] = ground
            self.roll += (0.0 - self.roll) * min(dt_s / 0.05, 1.0)
            self.pitch += (0.0 - self.pitch) * min(dt_s / 0.05, 1.0)
            if not motors_on:
                self.yaw = yaw0
                r = 0.0
            a = np.zeros(3)
        else:
            for i in range(3):
                v_new = self.vel[i] + a[i] * dt_s
                self.pos[i] += 0.5 * (self.vel[i] + v_new) * dt_s
                self.vel[i] = v_new
            if self.pos[2] > ground:  # touched down during this step
                self.pos[2] = ground
                self.vel = [0.0, 0.0, 0.0]
                on_ground = True
        # body rates from Euler-angle rates: omega = W(roll, pitch) (roll', pitch', yaw')
        dr = (self.roll - roll0) / dt_s
        dp = (self.pitch - pitch0) / dt_s
        dy = wrap_pi(self.yaw - yaw0) / dt_s
        cr, sr = math.cos(self.roll), math.sin(self.roll)
        cp, sp = math.cos(self.pitch), math.sin(self.pitch)
        gyro = np.array([dr - sp * dy, cr * dp + sr * cp * dy, -sr * dp + cr * cp * dy])
        self._publish(a, self.roll, self.pitch, self.yaw, on_ground, gyro, R)
        return self.state

    def _publish(self, a: NDArray, roll: float, pitch: float, yaw: float, on_ground: bool, gyro: NDArray, R: NDArray | None = None) -> None:
        s = self.state
        R = R_from_euler(roll, pitch, yaw) if R is None else R
        if on_ground:
            R = R_from_euler(self.roll, self.pitch, self.yaw)
        s.position_ned_m = np.array(self.pos)
        s.velocity_ned_m_s = np.array(self.vel)
        s.R_world_body = R
        s.gyro_rad_s = gyro
        s.specific_force_m_s2 = R.T @ (np.asarray(a) - np.array([0.0, 0.0, GRAVITY_M_S2]))
        s.on_ground = on_ground


def euler_of(state: RigidState) -> tuple[float, float, float]:
    """(roll, pitch, yaw) [rad] of a state's attitude."""
    return euler_from_R(state.R_world_body)
