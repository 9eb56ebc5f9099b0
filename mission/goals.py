"""Mission goals and where they come from: the command line, QGroundControl ``.plan`` files.

A goal is a point in the world frame (local NED of the EKF origin). Goals given as latitude and
longitude are converted through :class:`companion.geometry.geodetic.GeoOrigin`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from companion.errors import MissionError
from companion.geometry.geodetic import GeoOrigin

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_LAND = 21


@dataclass(frozen=True)
class Goal:
    """Reach ``(north_m, east_m)`` within ``acceptance_radius_m``; ``down_m`` None = keep the cruise height."""

    north_m: float
    east_m: float
    down_m: float | None = None
    acceptance_radius_m: float = 1.0
    land_at_goal: bool = False  # copter: land there once reached (only if the gate allows descent)

    def __post_init__(self) -> None:
        vals = [self.north_m, self.east_m, self.acceptance_radius_m] + ([self.down_m] if self.down_m is not None else [])
        if not all(math.isfinite(v) for v in vals):
            raise MissionError(f"goal coordinates must be finite, got {self}")
        if self.acceptance_radius_m <= 0:
            raise MissionError(f"acceptance radius must be > 0 m, got {self.acceptance_radius_m}")

    def distance_m(self, north_m: float, east_m: float) -> float:
        return math.hypot(self.north_m - north_m, self.east_m - east_m)


def parse_cli_goal(text: str, acceptance_radius_m: float = 1.0) -> Goal:
    """``"NORTH_M,EAST_M"`` (or ``"NORTH_M,EAST_M,DOWN_M"``) in local NED metres from the EKF origin."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (2, 3):
        raise MissionError(f"goal must be NORTH_M,EAST_M[,DOWN_M] in metres, got {text!r}")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise MissionError(f"goal must be numbers NORTH_M,EAST_M[,DOWN_M], got {text!r}") from None
    return Goal(vals[0], vals[1], vals[2] if len(vals) == 3 else None, acceptance_radius_m)


def load_plan(path: str | Path, origin: GeoOrigin, acceptance_radius_m: float = 1.0) -> list[Goal]:
    """Waypoints of a QGroundControl ``.plan`` file (JSON, ``mission.items`` of SimpleItems).

    NAV_WAYPOINT items become goals; NAV_TAKEOFF is skipped (the executor takes off by itself);
    NAV_LAND marks the previous goal ``land_at_goal``. Altitudes are relative to home
    (``AltitudeMode``/frame 3) and become ``down_m = -alt`` relative to the origin's altitude.
    Anything else (unknown commands, complex items, wrong frames) is rejected with its index.
    """
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except OSError as e:
        raise MissionError(f"cannot read plan file {p}: {e}") from e
    except json.JSONDecodeError as e:
        raise MissionError(f"plan file {p} is not valid JSON: {e}") from e
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        raise MissionError(f"{p}: not a QGroundControl plan (fileType must be 'Plan')")
    items = doc.get("mission", {}).get("items")
    if not isinstance(items, list) or not items:
        raise MissionError(f"{p}: mission.items must be a non-empty list")
    goals: list[Goal] = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or item.get("type") != "SimpleItem":
            raise MissionError(f"{p}: item {i}: only SimpleItem is supported, got {item.get('type') if isinstance(item, dict) else item!r}")
        cmd = item.get("command")
        params = item.get("params")
        if cmd == MAV_CMD_NAV_TAKEOFF:
            continue
        if cmd == MAV_CMD_NAV_LAND:
            if not goals:
                raise MissionError(f"{p}: item {i}: LAND before any waypoint")
            last = goals[-1]
            goals[-1] = Goal(last.north_m, last.east_m, last.down_m, last.acceptance_radius_m, land_at_goal=True)
            continue
        if cmd != MAV_CMD_NAV_WAYPOINT:
            raise MissionError(f"{p}: item {i}: unsupported command {cmd} (waypoint 16, takeoff 22, land 21)")
        if item.get("frame") not in (3, 6):
            raise MissionError(f"{p}: item {i}: frame must be 3 (relative altitude), got {item.get('frame')}")
        if not isinstance(params, list) or len(params) != 7:
            raise MissionError(f"{p}: item {i}: params must be a list of 7 numbers")
        lat, lon, alt = params[4], params[5], params[6]
        if not all(isinstance(v, (int, float)) for v in (lat, lon, alt)):
            raise MissionError(f"{p}: item {i}: latitude/longitude/altitude must be numbers")
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise MissionError(f"{p}: item {i}: latitude/longitude out of range: {lat}, {lon}")
        north, east, _ = origin.to_ned(lat, lon, origin.alt_m)
        goals.append(Goal(north, east, -float(alt) if alt else None, acceptance_radius_m))
    if not goals:
        raise MissionError(f"{p}: no waypoint in the mission")
    return goals
