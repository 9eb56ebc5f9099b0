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

:class:`TruthJudge` accumulates what the harness reports: collisions (entries into contact),
minimum clearance, path length and whether the goal was reached.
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

    ``update(north_m, east_m, down_m)`` per truth sample in world NED. Ground vehicles use the
    horizontal footprint clearance; with ``three_d`` the 3-D clearance of a ball (copters).
    """

    def __init__(self, world: Any, radius_m: float, goal_radius_m: float = 1.0, three_d: bool = False):
        self.world = world
        self.radius_m = float(radius_m)
        self.goal_radius_m = float(goal_radius_m)
        self.three_d = three_d
        self.samples = 0
        self.collisions = 0
        self.min_clearance_m = math.inf
        self.path_length_m = 0.0
        self.reached_goal = False
        self.final_goal_distance_m = math.inf
        self._in_contact = False
        self._last: NDArray[np.float64] | None = None

    def update(self, north_m: float, east_m: float, down_m: float) -> None:
        p = np.array([north_m, east_m, down_m], dtype=np.float64)
        if self.three_d:
            c = float(self.world.clearance_m(north_m, east_m, down_m))
        else:
            c = float(self.world.clearance_m(north_m, east_m))
        # clearance of the footprint's edge: distance from the centre minus the radius
        edge = c - self.radius_m
        self.min_clearance_m = min(self.min_clearance_m, edge)
        contact = edge < 0.0
        if contact and not self._in_contact:
            self.collisions += 1
            log.warning("truth: collision #%d at N %.2f E %.2f (clearance %.2f m)", self.collisions, north_m,
                        east_m, edge)
        self._in_contact = contact
        if self._last is not None:
            d = p - self._last
            self.path_length_m += float(np.linalg.norm(d if self.three_d else d[:2]))
        self._last = p
        g = float(np.hypot(north_m - self.world.goal_ne_m[0], east_m - self.world.goal_ne_m[1]))
        self.final_goal_distance_m = g
        if g <= self.goal_radius_m:
            self.reached_goal = True
        self.samples += 1

    def summary(self) -> dict[str, Any]:
        return {
            "collisions": self.collisions,
            "min_clearance_m": None if math.isinf(self.min_clearance_m) else round(self.min_clearance_m, 4),
            "path_length_m": round(self.path_length_m, 4),
            "reached_goal": self.reached_goal,
            "final_goal_distance_m": None if math.isinf(self.final_goal_distance_m) else round(self.final_goal_distance_m, 4),
            "samples": self.samples,
            "footprint_radius_m": self.radius_m,
            "goal_radius_m": self.goal_radius_m,
        }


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
