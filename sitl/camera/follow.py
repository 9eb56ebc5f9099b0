"""Following an external SITL vehicle's true pose (SIM_STATE), and judging its run from the truth side.

ArduPilot SITL (and ``sitl.vehicle``) send SIM_STATE (108) with the simulator's true attitude
(quaternion), position (lat/lon in 1e7 degrees, altitude AMSL [m]) and NED velocity at the rate
SET_MESSAGE_INTERVAL asks for. :class:`SimStateFollower` turns those into
:class:`sitl.truth.VehicleTruth` in *our* world's frame:

- horizontal: local NED around the first fix (or the HOME_POSITION), placed at the world's start;
- vertical (``altitude``): ``terrain`` puts a ground vehicle on our terrain and tilts it with the
  terrain normal, keeping the external heading (ArduPilot's own ground is flat and knows nothing of
  our hills); ``mavlink`` keeps the external altitude change relative to the first fix (copters);
  ``auto`` picks ``terrain`` for ground vehicles (HEARTBEAT type rover / boat) and ``mavlink`` else;
- time: SIM_STATE carries no stamp; the boot time is the latest SYSTEM_TIME.time_boot_ms (requested
  at the same rate) plus the wall time since it arrived (at most one interval).

:class:`TruthJudge` accumulates what the harness reports: collisions (entries into contact; for a
copter, not its own ground under it: standing, taking off and landing are counted apart), minimum
clearance, path length and whether the goal was reached.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from companion.errors import LinkError
from companion.geometry import R_from_quat, euler_from_R
from companion.geometry.geodetic import GeoOrigin
from sitl.truth import VehicleTruth

log = logging.getLogger(__name__)

MSG_SYSTEM_TIME = 2
MSG_SIM_STATE = 108
MSG_HOME_POSITION = 242
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
GROUND_TYPES = (10, 11)  # MAV_TYPE_GROUND_ROVER, MAV_TYPE_SURFACE_BOAT


class TruthJudge:
    """Judges a run from true positions: collisions, minimum clearance, path length, goal reached.

    ``update(north_m, east_m, down_m, velocity_ned_m_s)`` per truth sample in world NED. Ground
    vehicles use the horizontal footprint clearance. With ``three_d`` (copters) the vehicle is a
    ball of ``radius_m`` around its body origin, which rests on the terrain on its legs: while it is
    within ``radius_m + ground_band_m`` of the terrain (standing, taking off, landing; the band keeps
    a sloped terrain under a ball just clear of it from counting) it is *on the ground*, judged
    by its footprint against trunks, rocks, logs, holes and ditches as a ground vehicle is (the
    ground it stands on is not an obstacle); above that, by the 3-D clearance of the ball to
    everything, the terrain included. Each arrival on the ground is a touchdown, each departure a
    takeoff; a touchdown faster than ``hard_touchdown_m_s`` (vertical) or ``hard_touchdown_slide_m_s``
    (horizontal) is a crash into the ground, and counts as a collision.
    """

    def __init__(self, world: Any, radius_m: float, goal_radius_m: float = 1.0, three_d: bool = False,
                 hard_touchdown_m_s: float = 1.5, hard_touchdown_slide_m_s: float = 1.0, ground_band_m: float = 0.25):
        self.world = world
        self.radius_m = float(radius_m)
        self.goal_radius_m = float(goal_radius_m)
        self.three_d = three_d
        self.hard_touchdown_m_s = hard_touchdown_m_s
        self.hard_touchdown_slide_m_s = hard_touchdown_slide_m_s
        self.ground_band_m = ground_band_m
        self.samples = 0
        self.collisions = 0
        self.obstacle_contacts = 0  # entries into contact with an obstacle
        self.touchdowns = 0
        self.hard_touchdowns = 0
        self.takeoffs = 0
        self.ground_samples = 0  # samples judged on the ground
        self.min_clearance_m = math.inf
        self.path_length_m = 0.0
        self.reached_goal = False
        self.final_goal_distance_m = math.inf
        self._in_contact = False
        self._on_ground: bool | None = None
        self._last: NDArray[np.float64] | None = None
        self._last_on_ground = False

    def update(self, north_m: float, east_m: float, down_m: float, velocity_ned_m_s: Any = None) -> None:
        p = np.array([north_m, east_m, down_m], dtype=np.float64)
        on_ground = False
        if self.three_d:
            height = float(self.world.terrain_down_m(north_m, east_m)) - down_m
            on_ground = height < self.radius_m + self.ground_band_m
            if self._on_ground is not None and on_ground != self._on_ground:
                self._ground_change(on_ground, north_m, east_m, velocity_ned_m_s)
            self._on_ground = on_ground
        if on_ground:
            self.ground_samples += 1
            c = float(self.world.clearance_m(north_m, east_m))
        elif self.three_d:
            c = float(self.world.clearance_m(north_m, east_m, down_m))
        else:
            c = float(self.world.clearance_m(north_m, east_m))
        # clearance of the footprint's edge: distance from the centre minus the radius
        edge = c - self.radius_m
        self.min_clearance_m = min(self.min_clearance_m, edge)
        contact = edge < 0.0
        if contact and not self._in_contact:
            self.collisions += 1
            self.obstacle_contacts += 1
            log.warning("truth: collision #%d at N %.2f E %.2f (clearance %.2f m%s)", self.collisions, north_m,
                        east_m, edge, ", on the ground" if on_ground else "")
        self._in_contact = contact
        if self._last is not None and not (on_ground and self._last_on_ground):  # a copter's path is its flight
            d = p - self._last
            self.path_length_m += float(np.linalg.norm(d if self.three_d else d[:2]))
        self._last = p
        self._last_on_ground = on_ground
        g = float(np.hypot(north_m - self.world.goal_ne_m[0], east_m - self.world.goal_ne_m[1]))
        self.final_goal_distance_m = g
        if g <= self.goal_radius_m:
            self.reached_goal = True
        self.samples += 1

    def _ground_change(self, on_ground: bool, north_m: float, east_m: float, velocity_ned_m_s: Any) -> None:
        if not on_ground:
            self.takeoffs += 1
            log.info("truth: takeoff at N %.2f E %.2f", north_m, east_m)
            return
        self.touchdowns += 1
        v = np.zeros(3) if velocity_ned_m_s is None else np.asarray(velocity_ned_m_s, dtype=np.float64)
        down_speed, slide = float(v[2]), float(np.hypot(v[0], v[1]))
        if down_speed > self.hard_touchdown_m_s or slide > self.hard_touchdown_slide_m_s:
            self.hard_touchdowns += 1
            self.collisions += 1
            log.warning("truth: hard touchdown (collision #%d) at N %.2f E %.2f: %.2f m/s down, %.2f m/s across",
                        self.collisions, north_m, east_m, down_speed, slide)
        else:
            log.info("truth: touchdown at N %.2f E %.2f (%.2f m/s down)", north_m, east_m, down_speed)

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "collisions": self.collisions,
            "min_clearance_m": None if math.isinf(self.min_clearance_m) else round(self.min_clearance_m, 4),
            "path_length_m": round(self.path_length_m, 4),
            "reached_goal": self.reached_goal,
            "final_goal_distance_m": None if math.isinf(self.final_goal_distance_m) else round(self.final_goal_distance_m, 4),
            "samples": self.samples,
            "footprint_radius_m": self.radius_m,
            "goal_radius_m": self.goal_radius_m,
        }
        if self.three_d:
            out.update({
                "obstacle_contacts": self.obstacle_contacts, "takeoffs": self.takeoffs, "touchdowns": self.touchdowns,
                "hard_touchdowns": self.hard_touchdowns, "ground_samples": self.ground_samples,
                "counted": (f"collisions = contacts with obstacles ({self.obstacle_contacts}) + touchdowns faster than "
                            f"{self.hard_touchdown_m_s:g} m/s down or {self.hard_touchdown_slide_m_s:g} m/s across "
                            f"({self.hard_touchdowns}); resting on the ground, taking off ({self.takeoffs}) and "
                            f"landing ({self.touchdowns - self.hard_touchdowns}) are not collisions: within "
                            f"{self.radius_m + self.ground_band_m:g} m of the terrain the copter is judged by its footprint, as a ground "
                            "vehicle"),
            })
        return out


def terrain_attitude(world: Any, north_m: float, east_m: float, yaw_rad: float) -> NDArray[np.float64]:
    """``R_world_body`` of a ground vehicle resting on the terrain with heading ``yaw_rad``."""
    n_up = np.asarray(world.terrain_normal(north_m, east_m), dtype=np.float64).reshape(3)
    z_b = -n_up  # body down = against the upward normal
    heading = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    x_b = heading - np.dot(heading, z_b) * z_b
    x_b /= np.linalg.norm(x_b)
    y_b = np.cross(z_b, x_b)
    return np.column_stack([x_b, y_b, z_b])


@dataclass
class FollowState:
    origin: GeoOrigin | None = None
    vehicle_type: int | None = None
    last_boot_ms: int | None = None
    last_boot_wall_s: float = 0.0


class SimStateFollower:
    """Connects to an external SITL with pymavlink and yields :class:`VehicleTruth` from SIM_STATE.

    ``connection``: a pymavlink connection string (``tcp:127.0.0.1:5762``, ``udpin:0.0.0.0:14550``).
    Raises :class:`LinkError` when no HEARTBEAT arrives within ``heartbeat_timeout_s``.
    """

    def __init__(self, connection: str, world: Any, rate_hz: float = 30.0,
                 origin: Literal["first", "home"] = "first",
                 altitude: Literal["auto", "terrain", "mavlink"] = "auto",
                 source_system: int = 245, source_component: int = 100, heartbeat_timeout_s: float = 10.0):
        self.connection = connection
        self.world = world
        self.rate_hz = rate_hz
        self.origin_mode = origin
        self.altitude_mode = altitude
        self.source_system = source_system
        self.source_component = source_component
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.state = FollowState()
        self._link: Any = None
        self._target = (1, 1)
        self._start_down_m = float(world.terrain_down_m(*world.start_ne_m))

    def open(self) -> None:
        from pymavlink import mavutil

        try:
            self._link = mavutil.mavlink_connection(self.connection, source_system=self.source_system,
                                                    source_component=self.source_component, autoreconnect=False)
        except Exception as e:  # pymavlink raises bare OSError / socket errors / ValueError
            raise LinkError(f"cannot open MAVLink connection {self.connection!r}: {e}") from e
        hb = self._link.wait_heartbeat(timeout=self.heartbeat_timeout_s)
        if hb is None:
            raise LinkError(f"no HEARTBEAT on {self.connection!r} within {self.heartbeat_timeout_s:.0f} s")
        self._target = (hb.get_srcSystem(), hb.get_srcComponent())
        self.state.vehicle_type = int(hb.type)
        interval_us = int(1e6 / self.rate_hz)
        for mid in (MSG_SIM_STATE, MSG_SYSTEM_TIME):
            self._command(MAV_CMD_SET_MESSAGE_INTERVAL, mid, interval_us)
        if self.origin_mode == "home":
            self._command(MAV_CMD_REQUEST_MESSAGE, MSG_HOME_POSITION, 0)
        log.info("following SIM_STATE of system %d (type %d) on %s at %.0f Hz", self._target[0],
                 self.state.vehicle_type, self.connection, self.rate_hz)

    @property
    def ground_vehicle(self) -> bool:
        return self.state.vehicle_type in GROUND_TYPES

    @property
    def uses_terrain(self) -> bool:
        if self.altitude_mode == "auto":
            return self.ground_vehicle
        return self.altitude_mode == "terrain"

    def _command(self, cmd: int, p1: float, p2: float) -> None:
        self._link.mav.command_long_send(self._target[0], self._target[1], cmd, 0, p1, p2, 0, 0, 0, 0, 0)

    def link_closed(self) -> bool:
        """True when a TCP link's peer has closed the connection."""
        port = getattr(self._link, "port", None)
        if not isinstance(port, socket.socket):
            return False
        try:
            r, _, _ = select.select([port], [], [], 0)
            return bool(r) and port.recv(1, socket.MSG_PEEK) == b""
        except (OSError, ValueError):
            return True

    def poll(self, timeout_s: float = 0.5) -> VehicleTruth | None:
        """Wait for the next SIM_STATE and return it as truth in world NED (None on timeout).

        Raises :class:`LinkError` when the link has closed.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            try:
                msg = self._link.recv_match(type=["SIM_STATE", "SYSTEM_TIME", "HOME_POSITION"], blocking=True,
                                            timeout=min(left, 0.1))
            except OSError as e:
                raise LinkError(f"MAVLink link {self.connection!r} failed: {e}") from e
            if msg is None:
                if self.link_closed():
                    raise LinkError(f"MAVLink link {self.connection!r} closed by the peer")
                continue
            t = msg.get_type()
            if t == "SYSTEM_TIME":
                self.state.last_boot_ms = int(msg.time_boot_ms)
                self.state.last_boot_wall_s = time.monotonic()
            elif t == "HOME_POSITION" and self.origin_mode == "home" and self.state.origin is None:
                self.state.origin = GeoOrigin(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
                log.info("follow origin: home %.7f %.7f %.2f m", self.state.origin.lat_deg,
                         self.state.origin.lon_deg, self.state.origin.alt_m)
            elif t == "SIM_STATE":
                truth = self._truth(msg)
                if truth is not None:
                    return truth

    def _boot_s(self) -> float | None:
        st = self.state
        if st.last_boot_ms is None:
            return None
        elapsed = min(time.monotonic() - st.last_boot_wall_s, 1.0 / self.rate_hz)
        return st.last_boot_ms * 1e-3 + elapsed

    def _truth(self, m: Any) -> VehicleTruth | None:
        boot_s = self._boot_s()
        if boot_s is None:
            return None  # no clock yet
        lat = m.lat_int * 1e-7 if m.lat_int else float(m.lat)
        lon = m.lon_int * 1e-7 if m.lon_int else float(m.lon)
        alt = float(m.alt)
        if self.state.origin is None:
            if self.origin_mode == "home":
                return None  # wait for HOME_POSITION
            self.state.origin = GeoOrigin(lat, lon, alt)
            log.info("follow origin: first fix %.7f %.7f %.2f m", lat, lon, alt)
        dn, de, dd = self.state.origin.to_ned(lat, lon, alt)
        n = float(self.world.start_ne_m[0] + dn)
        e = float(self.world.start_ne_m[1] + de)
        R = R_from_quat(np.array([m.q1, m.q2, m.q3, m.q4], dtype=np.float64))
        if self.uses_terrain:
            d = float(self.world.terrain_down_m(n, e))
            _, _, yaw = euler_from_R(R)
            R = terrain_attitude(self.world, n, e, yaw)
        else:
            d = self._start_down_m + dd
        return VehicleTruth(boot_s=boot_s, position_ned_m=np.array([n, e, d]),
                            velocity_ned_m_s=np.array([m.vn, m.ve, m.vd], dtype=np.float64), R_world_body=R)

    def close(self) -> None:
        if self._link is not None:
            try:
                self._link.close()
            except Exception as e:  # closing a dead link may fail; nothing left to do then
                log.debug("closing MAVLink link: %s", e)
            self._link = None


def static_truth(world: Any, boot_s: float) -> VehicleTruth:
    """The vehicle standing at the world's start with its start heading (for serving without a vehicle)."""
    n, e = (float(v) for v in world.start_ne_m)
    R = terrain_attitude(world, n, e, world.start_yaw_rad)
    return VehicleTruth(boot_s=boot_s, position_ned_m=np.array([n, e, float(world.terrain_down_m(n, e))]),
                        velocity_ned_m_s=np.zeros(3), R_world_body=R)


__all__ = ["SimStateFollower", "TruthJudge", "static_truth", "terrain_attitude"]
