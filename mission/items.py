"""Mission items (as the mission protocol and mission files carry them) and their one conversion
into the executor's goals, with every check an operator needs to hear about before a start.

A :class:`MissionItem` is transport-free: coordinates are degrees (global frames) or metres (local
NED), never MAVLink's scaled integers. :func:`plan_from_items` is the only way items become goals:
the autopilot's downloaded mission, ``.plan`` and ``.waypoints`` files all go through it, so the
same item is accepted or refused the same way whichever way it came. A refusal is a
:class:`MissionError` whose text names the item (``"item 3: DO_SET_SERVO (183) not supported"``),
short enough for a STATUSTEXT; nothing of a refused mission is kept (no half-applied mission).

Items understood (ArduPilot's meaning):
- NAV_WAYPOINT (16): frames GLOBAL (0) / GLOBAL_INT (5) altitude above mean sea level,
  GLOBAL_RELATIVE_ALT (3) / _INT (6) above home, LOCAL_NED (1) metres from the EKF origin (z down);
  param2 the acceptance radius (0: the autopilot's WP_RADIUS / WPNAV_RADIUS);
- NAV_TAKEOFF (22): a copter's takeoff height (its altitude); nothing for a rover;
- NAV_LAND (21): land there (lat/lon 0 = at the previous waypoint); the gate still decides; copter only;
- NAV_LOITER_TIME (19): hold there param1 seconds (lat/lon 0 = at the previous waypoint);
- NAV_RETURN_TO_LAUNCH (20): back to home, planned around obstacles like any goal;
- DO_CHANGE_SPEED (178): param2 m/s for the following waypoints, capped at the vehicle's limit
  (-1 or 0: back to the default).

A copter flies every waypoint at its cruise height above the ground it maps (the obstacle map is
made for that height); waypoint altitudes that differ are named in a note before the start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from companion.errors import MissionError
from companion.geometry.geodetic import GeoOrigin
from mission.goals import Goal

NAV_WAYPOINT = 16
NAV_LOITER_TIME = 19
NAV_RETURN_TO_LAUNCH = 20
NAV_LAND = 21
NAV_TAKEOFF = 22
DO_CHANGE_SPEED = 178

FRAME_GLOBAL = 0
FRAME_LOCAL_NED = 1
FRAME_GLOBAL_RELATIVE_ALT = 3
FRAME_GLOBAL_INT = 5
FRAME_GLOBAL_RELATIVE_ALT_INT = 6
GLOBAL_FRAMES = (FRAME_GLOBAL, FRAME_GLOBAL_INT)
RELATIVE_FRAMES = (FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT)

# names of the commands an operator is likely to put in a mission (for the refusal's text)
COMMAND_NAMES = {
    16: "WAYPOINT", 17: "LOITER_UNLIM", 18: "LOITER_TURNS", 19: "LOITER_TIME", 20: "RETURN_TO_LAUNCH",
    21: "LAND", 22: "TAKEOFF", 31: "LOITER_TO_ALT", 82: "SPLINE_WAYPOINT", 84: "VTOL_TAKEOFF", 85: "VTOL_LAND",
    92: "GUIDED_ENABLE", 93: "DELAY", 112: "CONDITION_DELAY", 114: "CONDITION_DISTANCE", 115: "CONDITION_YAW",
    177: "DO_JUMP", 178: "DO_CHANGE_SPEED", 179: "DO_SET_HOME", 181: "DO_SET_RELAY", 183: "DO_SET_SERVO",
    189: "DO_LAND_START", 201: "DO_SET_ROI", 203: "DO_DIGICAM_CONTROL", 205: "DO_MOUNT_CONTROL",
    206: "DO_SET_CAM_TRIGG_DIST", 207: "DO_FENCE_ENABLE", 211: "DO_GRIPPER", 2000: "IMAGE_START_CAPTURE",
}


def command_name(command: int) -> str:
    return COMMAND_NAMES.get(command, f"MAV_CMD {command}")


@dataclass(frozen=True)
class MissionItem:
    """One mission item. ``x``/``y``: latitude/longitude [deg] in global frames, north/east [m] in
    LOCAL_NED; ``z``: altitude [m] (above what, the frame says), down [m] in LOCAL_NED."""

    seq: int
    command: int
    frame: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    mission_type: int = 0
    current: int = 0
    autocontinue: int = 1


@dataclass(frozen=True)
class MissionContext:
    """What the conversion needs to know about the vehicle and its autopilot."""

    origin: GeoOrigin  # the EKF origin (the world frame's 0, 0, 0)
    vehicle_kind: str = "rover"
    home_ned_m: tuple[float, float, float] | None = None  # home in the world frame (RTL, relative altitudes)
    default_radius_m: float = 1.0  # WP_RADIUS (rover) / WPNAV_RADIUS (copter, cm / 100) when an item has none [m]
    max_speed_m_s: float = 2.0  # the vehicle's (and the gate's) speed limit [m/s]
    max_range_m: float = 500.0  # a waypoint farther than this from home (or the origin) is refused [m]
    cruise_height_m: float = 3.0  # copter: the height above the mapped ground it flies at (its map is built for it) [m]


@dataclass(frozen=True)
class MissionPlan:
    """A converted, checked mission: the goals in order and what else the items said."""

    goals: tuple[Goal, ...]
    takeoff_height_m: float | None = None  # copter: NAV_TAKEOFF's height above home [m]
    item_count: int = 0  # items of the mission (without the autopilot's home item)
    notes: tuple[str, ...] = field(default_factory=tuple)  # what an operator should hear (speed capped, ...)


def _finite(*vals: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals)


def _position(it: MissionItem, ctx: MissionContext) -> tuple[float, float, float | None]:
    """North, east and down (None: keep the cruise height) of an item's position in the world frame."""
    where = f"item {it.seq}: {command_name(it.command)}"
    if not _finite(it.x, it.y, it.z):
        raise MissionError(f"{where}: coordinates are not finite numbers ({it.x}, {it.y}, {it.z})")
    if it.frame == FRAME_LOCAL_NED:
        north, east, down = float(it.x), float(it.y), float(it.z)
        return north, east, (down if ctx.vehicle_kind == "copter" and down != 0.0 else None)
    if it.frame not in GLOBAL_FRAMES + RELATIVE_FRAMES:
        raise MissionError(f"{where}: frame {it.frame} not supported (global 0/5, relative altitude 3/6, local NED 1)")
    if not (-90.0 <= it.x <= 90.0 and -180.0 <= it.y <= 180.0):
        raise MissionError(f"{where}: latitude/longitude out of range ({it.x}, {it.y})")
    if it.x == 0.0 and it.y == 0.0:
        raise MissionError(f"{where}: latitude/longitude 0, 0 (no position)")
    north, east, _ = ctx.origin.to_ned(it.x, it.y, ctx.origin.alt_m)
    if ctx.vehicle_kind != "copter" or it.z == 0.0:
        return north, east, None
    if it.frame in RELATIVE_FRAMES:
        home_down = ctx.home_ned_m[2] if ctx.home_ned_m is not None else 0.0
        return north, east, home_down - float(it.z)
    return north, east, ctx.origin.alt_m - float(it.z)


def _at_previous(it: MissionItem, goals: list[Goal]) -> bool:
    """A LAND / LOITER_TIME with no position of its own (lat/lon 0) acts at the previous waypoint."""
    return it.frame != FRAME_LOCAL_NED and it.x == 0.0 and it.y == 0.0 and bool(goals)


def plan_from_items(items: list[MissionItem], ctx: MissionContext, skip_home: bool = False,
                    source: str = "mission") -> MissionPlan:
    """Convert and check ``items`` (``skip_home``: item 0 is the autopilot's home, as ArduPilot sends it).

    Raises :class:`MissionError` naming the first item that cannot be flown (unknown command, wrong
    frame, NaN or out-of-range coordinates, farther than ``ctx.max_range_m``, a landing for a rover,
    a return home without a home), or an empty mission.
    """
    body = [it for it in items if not (skip_home and it.seq == 0)]
    goals: list[Goal] = []
    notes: list[str] = []
    speed: float | None = None
    takeoff_height: float | None = None
    ref = ctx.home_ned_m or (0.0, 0.0, 0.0)
    for it in body:
        name = command_name(it.command)
        where = f"item {it.seq}: {name}"
        # the params each command reads must be numbers (NaN means "unchanged" only elsewhere)
        used = {NAV_WAYPOINT: (it.param2,), NAV_LOITER_TIME: (it.param1,), DO_CHANGE_SPEED: (it.param2,)}
        if not _finite(*used.get(it.command, ())):
            raise MissionError(f"{where}: a parameter is not a number ({it.param1}, {it.param2})")
        if it.command == NAV_TAKEOFF:
            if ctx.vehicle_kind == "copter":
                if not _finite(it.z) or it.z < 0 or it.z > 120:
                    raise MissionError(f"{where}: takeoff altitude {it.z} m out of range (0-120 m)")
                takeoff_height = float(it.z) if it.z > 0 else None
            continue
        if it.command == DO_CHANGE_SPEED:
            v = float(it.param2)
            if v <= 0:
                speed = None
            elif v > ctx.max_speed_m_s:
                speed = ctx.max_speed_m_s
                notes.append(f"item {it.seq}: speed {v:.1f} m/s capped at {ctx.max_speed_m_s:.1f} m/s")
            else:
                speed = v
            continue
        if it.command == NAV_RETURN_TO_LAUNCH:
            if ctx.home_ned_m is None:
                raise MissionError(f"{where}: no home position known")
            goals.append(Goal(ctx.home_ned_m[0], ctx.home_ned_m[1], None, ctx.default_radius_m,
                              land_at_goal=ctx.vehicle_kind == "copter", item_seq=it.seq, speed_m_s=speed))
            continue
        if it.command not in (NAV_WAYPOINT, NAV_LAND, NAV_LOITER_TIME):
            raise MissionError(f"{where} ({it.command}) not supported")
        if it.command == NAV_LAND and ctx.vehicle_kind != "copter":
            raise MissionError(f"{where}: a rover cannot land")
        if it.command == NAV_LOITER_TIME and not (0 <= it.param1 <= 3600):
            raise MissionError(f"{where}: loiter time {it.param1} s out of range (0-3600 s)")
        if it.command in (NAV_LAND, NAV_LOITER_TIME) and _at_previous(it, goals):
            last = goals[-1]
            goals[-1] = (replace(last, land_at_goal=True) if it.command == NAV_LAND
                         else replace(last, loiter_s=last.loiter_s + float(it.param1)))
            continue
        north, east, down = _position(it, ctx)
        if math.hypot(north - ref[0], east - ref[1]) > ctx.max_range_m:
            raise MissionError(f"{where}: {math.hypot(north - ref[0], east - ref[1]):.0f} m from home, "
                               f"beyond the {ctx.max_range_m:.0f} m the companion plans within")
        radius = float(it.param2) if it.command == NAV_WAYPOINT and it.param2 > 0 else ctx.default_radius_m
        goals.append(Goal(north, east, down, radius, land_at_goal=it.command == NAV_LAND, item_seq=it.seq,
                          loiter_s=float(it.param1) if it.command == NAV_LOITER_TIME else 0.0, speed_m_s=speed))
    if not goals:
        raise MissionError(f"{source}: no waypoint to fly ({len(body)} items)")
    if ctx.vehicle_kind == "copter":
        # the companion flies its cruise height above the ground it maps (its obstacle map is made
        # for that height): an operator who planned other altitudes hears so before the start
        heights = [ref[2] - g.down_m for g in goals if g.down_m is not None and not g.land_at_goal]
        off = [h for h in heights if abs(h - ctx.cruise_height_m) > 0.5]
        if off:
            notes.append(f"WP altitudes {min(off):.0f}-{max(off):.0f} m above home not flown: the companion "
                         f"flies {ctx.cruise_height_m:.1f} m above the mapped ground")
    return MissionPlan(tuple(goals), takeoff_height, len(body), tuple(notes))
