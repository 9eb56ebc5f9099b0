"""GUIDED targets as ArduPilot interprets them, and the small controllers that track them.

Pure functions over floats: :func:`resolve_local_target` turns a SET_POSITION_TARGET_LOCAL_NED
(frame + type_mask + fields) into a :class:`GuidedTarget` in the EKF-origin NED frame, following
ArduPilot's rules for copters and rovers; :func:`copter_accel_command` and
:func:`rover_drive_command` are the tracking laws the simulated autopilot uses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl.vehicle.geo import wrap_pi

# type_mask bits (set = ignore)
POS_IGNORE = 0x007
VEL_IGNORE = 0x038
ACC_IGNORE = 0x1C0
FORCE_SET = 0x200
YAW_IGNORE = 0x400
YAW_RATE_IGNORE = 0x800

FRAME_LOCAL_NED = 1
FRAME_LOCAL_OFFSET_NED = 7
FRAME_BODY_NED = 8
FRAME_BODY_OFFSET_NED = 9
LOCAL_FRAMES = (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)


@dataclass
class GuidedTarget:
    """What GUIDED is tracking. ``kind``: 'pos', 'posvel', 'vel', 'accel', 'heading_speed',
    'turnrate_speed' (rover), 'yaw_only' (copter, hold position and turn).

    Vectors are NED [m, m/s, m/s^2] relative to the EKF origin; ``yaw_rad`` / ``yaw_rate_rad_s`` are
    ``None`` when not commanded; ``speed_m_s`` is the rover's signed speed; ``stamp_s`` is the
    autopilot boot time at which it was received (for the velocity timeout).
    """

    kind: str
    pos: tuple[float, float, float] | None = None
    vel: tuple[float, float, float] | None = None
    acc: tuple[float, float, float] | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None
    speed_m_s: float = 0.0
    stamp_s: float = 0.0
    frame: int = FRAME_LOCAL_NED
    type_mask: int = 0

    @property
    def times_out(self) -> bool:
        return self.kind in ("vel", "accel", "heading_speed", "turnrate_speed", "posvel")


def _rot(yaw_rad: float, x: float, y: float) -> tuple[float, float]:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return c * x - s * y, s * x + c * y


def resolve_local_target(
    vehicle: str,
    frame: int,
    type_mask: int,
    pos: tuple[float, float, float],
    vel: tuple[float, float, float],
    acc: tuple[float, float, float],
    yaw_rad: float,
    yaw_rate_rad_s: float,
    current_pos: tuple[float, float, float],
    current_yaw_rad: float,
    stamp_s: float,
) -> GuidedTarget | str:
    """A GuidedTarget, or a string saying why the message is ignored (bad frame, mask, NaN).

    Frames (ArduPilot): 1 LOCAL_NED relative to the EKF origin; 7 LOCAL_OFFSET_NED relative to the
    current position; 8 BODY_NED position from the origin, velocity/acceleration along the current
    heading; 9 BODY_OFFSET_NED position and velocity relative to the current position and heading
    (and yaw relative to the current heading on a copter).
    """
    if frame not in LOCAL_FRAMES:
        return f"frame {frame} not supported (expected 1, 7, 8 or 9)"
    pos_ignore = (type_mask & POS_IGNORE) == POS_IGNORE
    vel_ignore = (type_mask & VEL_IGNORE) == VEL_IGNORE
    acc_ignore = (type_mask & ACC_IGNORE) == ACC_IGNORE
    yaw_ignore = bool(type_mask & YAW_IGNORE)
    yaw_rate_ignore = bool(type_mask & YAW_RATE_IGNORE)
    used = []
    if not pos_ignore:
        used += list(pos if vehicle == "copter" else pos[:2])
    if not vel_ignore:
        used += list(vel)
    if not acc_ignore:
        used += list(acc)
    if not yaw_ignore:
        used.append(yaw_rad)
    if not yaw_rate_ignore:
        used.append(yaw_rate_rad_s)
    if not all(math.isfinite(v) for v in used):
        return "non-finite value in a field the type_mask uses"
    body = frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)
    # position
    px, py, pz = pos
    if frame == FRAME_BODY_OFFSET_NED:
        px, py = _rot(current_yaw_rad, px, py)
    if frame in (FRAME_LOCAL_OFFSET_NED, FRAME_BODY_OFFSET_NED):
        px, py, pz = px + current_pos[0], py + current_pos[1], pz + current_pos[2]
    # velocity / acceleration
    vx, vy, vz = vel
    ax, ay, az = acc
    if body:
        vx, vy = _rot(current_yaw_rad, vx, vy)
        ax, ay = _rot(current_yaw_rad, ax, ay)
    if vehicle == "copter":
        yaw_t = None if yaw_ignore else yaw_rad
        if yaw_t is not None and frame == FRAME_BODY_OFFSET_NED:
            yaw_t = wrap_pi(current_yaw_rad + yaw_t)
        rate_t = None if yaw_rate_ignore else yaw_rate_rad_s
        common = dict(yaw_rad=yaw_t, yaw_rate_rad_s=rate_t, stamp_s=stamp_s, frame=frame, type_mask=type_mask)
        if not pos_ignore and not vel_ignore:
            return GuidedTarget("posvel", pos=(px, py, pz), vel=(vx, vy, vz), acc=None if acc_ignore else (ax, ay, az), **common)
        if pos_ignore and not vel_ignore:
            return GuidedTarget("vel", vel=(vx, vy, vz), acc=None if acc_ignore else (ax, ay, az), **common)
        if pos_ignore and vel_ignore and not acc_ignore:
            return GuidedTarget("accel", acc=(ax, ay, az), **common)
        if not pos_ignore and vel_ignore and acc_ignore:
            return GuidedTarget("pos", pos=(px, py, pz), **common)
        if pos_ignore and vel_ignore and acc_ignore and (yaw_t is not None or rate_t is not None):
            return GuidedTarget("yaw_only", **common)
        return f"type_mask {type_mask} combination not supported"
    # rover: position wins; then velocity with heading / turn rate / neither; then turn rate alone
    speed = math.copysign(math.hypot(vel[0], vel[1]), vel[0]) if not vel_ignore else 0.0
    yaw_t = None
    if not yaw_ignore:
        yaw_t = wrap_pi(yaw_rad + current_yaw_rad) if body else wrap_pi(yaw_rad)
    rate_t = None if yaw_rate_ignore else yaw_rate_rad_s
    common = dict(stamp_s=stamp_s, frame=frame, type_mask=type_mask)
    if not pos_ignore:
        return GuidedTarget("pos", pos=(px, py, 0.0), **common)
    if not vel_ignore and acc_ignore and yaw_ignore and yaw_rate_ignore:
        return GuidedTarget("heading_speed", yaw_rad=math.atan2(vy, vx), speed_m_s=math.hypot(vx, vy), vel=(vx, vy, 0.0), **common)
    speed_dir = -1.0 if (not vel_ignore and vel[0] < 0) else 1.0
    if not vel_ignore and acc_ignore and yaw_t is not None and yaw_rate_ignore:
        return GuidedTarget("heading_speed", yaw_rad=yaw_t, speed_m_s=speed_dir * abs(speed), **common)
    if not vel_ignore and acc_ignore and yaw_ignore and rate_t is not None:
        return GuidedTarget("turnrate_speed", yaw_rate_rad_s=rate_t, speed_m_s=speed_dir * abs(speed), **common)
    if vel_ignore and acc_ignore and yaw_ignore and rate_t is not None:
        return GuidedTarget("turnrate_speed", yaw_rate_rad_s=rate_t, speed_m_s=0.0, **common)
    return f"type_mask {type_mask} combination not supported by a rover"


def _sqrt_speed(dist_m: float, kp: float, accel_m_s2: float) -> float:
    """Speed that stops exactly at the target: linear near it, sqrt(2 a d) further out."""
    linear = kp * dist_m
    return min(linear, math.sqrt(2.0 * accel_m_s2 * dist_m)) if dist_m > 0 else 0.0


@dataclass
class CopterGains:
    kp_pos: float = 1.0  # position error -> velocity [1/s]
    kp_vel: float = 3.0  # velocity error -> acceleration [1/s]


def copter_accel_command(
    pos: tuple[float, float, float],
    vel: tuple[float, float, float],
    target_pos: tuple[float, float, float] | None,
    target_vel: tuple[float, float, float] | None,
    target_acc: tuple[float, float, float] | None,
    speed_h_m_s: float,
    speed_up_m_s: float,
    speed_dn_m_s: float,
    accel_h_m_s2: float,
    accel_z_m_s2: float,
    gains: CopterGains | None = None,
) -> tuple[float, float, float]:
    """Demanded NED acceleration (gravity excluded) that tracks a position and/or velocity target.

    Velocity demand = feed-forward + sqrt-controller on the position error, limited to the speed
    limits; acceleration = feed-forward + P on the velocity error, limited to the accel limits.
    """
    g = gains or CopterGains()
    vx, vy, vz = target_vel if target_vel is not None else (0.0, 0.0, 0.0)
    if target_pos is not None:
        en, ee, ed = target_pos[0] - pos[0], target_pos[1] - pos[1], target_pos[2] - pos[2]
        dh = math.hypot(en, ee)
        if dh > 1e-6:
            s = _sqrt_speed(dh, g.kp_pos, accel_h_m_s2 * 0.8)
            vx += s * en / dh
            vy += s * ee / dh
        vz += math.copysign(_sqrt_speed(abs(ed), g.kp_pos, accel_z_m_s2 * 0.8), ed)
    sh = math.hypot(vx, vy)
    if sh > speed_h_m_s:
        vx, vy = vx * speed_h_m_s / sh, vy * speed_h_m_s / sh
    vz = max(-speed_up_m_s, min(speed_dn_m_s, vz))
    ax, ay, az = target_acc if target_acc is not None else (0.0, 0.0, 0.0)
    ax += g.kp_vel * (vx - vel[0])
    ay += g.kp_vel * (vy - vel[1])
    az += g.kp_vel * (vz - vel[2])
    ah = math.hypot(ax, ay)
    if ah > accel_h_m_s2:
        ax, ay = ax * accel_h_m_s2 / ah, ay * accel_h_m_s2 / ah
    az = max(-accel_z_m_s2, min(accel_z_m_s2, az))
    return ax, ay, az


def yaw_rate_towards(yaw_rad: float, target_yaw_rad: float, max_rate_rad_s: float, kp: float = 2.0) -> float:
    """Yaw-rate demand that turns the short way round onto a heading."""
    return max(-max_rate_rad_s, min(max_rate_rad_s, kp * wrap_pi(target_yaw_rad - yaw_rad)))


def rover_drive_command(
    pos: tuple[float, float],
    yaw_rad: float,
    target: tuple[float, float],
    cruise_m_s: float,
    decel_m_s2: float,
    max_turn_rate_rad_s: float,
) -> tuple[float, float]:
    """(speed, yaw_rate) demand that drives a car to a point: turn towards it, slow for the turn
    and for stopping there."""
    dn, de = target[0] - pos[0], target[1] - pos[1]
    dist = math.hypot(dn, de)
    if dist < 1e-3:
        return 0.0, 0.0
    err = wrap_pi(math.atan2(de, dn) - yaw_rad)
    speed = min(cruise_m_s, _sqrt_speed(dist, 1.0, decel_m_s2 * 0.8))
    # slow down for large heading errors, keep some speed so the car can turn at all
    speed *= max(0.25, math.cos(err)) if abs(err) < math.pi / 2 else 0.25
    return speed, yaw_rate_towards(yaw_rad, math.atan2(de, dn), max_turn_rate_rad_s)
