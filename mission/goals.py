"""Mission goals and where they come from: the command line, QGroundControl ``.plan`` and Mission
Planner ``.waypoints`` files (their items are converted by :mod:`mission.items`).

A goal is a point in the world frame (local NED of the EKF origin). Goals given as latitude and
longitude are converted through :class:`companion.geometry.geodetic.GeoOrigin`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from companion.errors import MissionError

if TYPE_CHECKING:
    from mission.items import MissionContext, MissionItem, MissionPlan


@dataclass(frozen=True)
class Goal:
    """Reach ``(north_m, east_m)`` within ``acceptance_radius_m``; ``down_m`` None = keep the cruise height."""

    north_m: float
    east_m: float
    down_m: float | None = None
    acceptance_radius_m: float = 1.0
    land_at_goal: bool = False  # copter: land there once reached (only if the gate allows descent)
    item_seq: int | None = None  # the mission item it came from (progress to the autopilot and the operator)
    loiter_s: float = 0.0  # hold there this long once reached [s]
    speed_m_s: float | None = None  # speed limit on the way there (DO_CHANGE_SPEED); None: the vehicle's [m/s]

    def __post_init__(self) -> None:
        vals = [self.north_m, self.east_m, self.acceptance_radius_m, self.loiter_s] + ([self.down_m] if self.down_m is not None else [])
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


def _num(v: object, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise MissionError(f"{where}: expected a number, got {v!r}")
    return float(v)


def _whole(v: float, where: str, what: str) -> int:
    """A field that must be a whole number (an index, a command, a frame, a flag)."""
    if not math.isfinite(v) or v != int(v) or abs(v) > 2**31:
        raise MissionError(f"{where}: {what} must be a whole number, got {v!r}")
    return int(v)


def read_plan_items(path: str | Path) -> list["MissionItem"]:
    """The mission items of a QGroundControl ``.plan`` file (JSON, ``mission.items`` of SimpleItems;
    a null param, QGC's NaN, becomes NaN). Complex items (surveys) are refused with their index."""
    from mission.items import MissionItem

    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise MissionError(f"cannot read plan file {p}: {e}") from e
    except (json.JSONDecodeError, RecursionError) as e:
        raise MissionError(f"plan file {p} is not valid JSON: {e}") from e
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        raise MissionError(f"{p}: not a QGroundControl plan (fileType must be 'Plan')")
    items = doc.get("mission", {}).get("items") if isinstance(doc.get("mission"), dict) else None
    if not isinstance(items, list) or not items:
        raise MissionError(f"{p}: mission.items must be a non-empty list")
    out: list[MissionItem] = []
    for i, item in enumerate(items):
        where = f"{p}: item {i + 1}"
        if not isinstance(item, dict) or item.get("type") != "SimpleItem":
            kind = item.get("complexItemType", item.get("type")) if isinstance(item, dict) else item
            raise MissionError(f"{where}: only SimpleItem is supported, got {kind!r}")
        params = item.get("params")
        if not isinstance(params, list) or len(params) != 7:
            raise MissionError(f"{where}: params must be a list of 7 numbers")
        vals = [math.nan if v is None else _num(v, where) for v in params]
        out.append(MissionItem(i + 1, _whole(_num(item.get("command"), where), where, "command"),
                               _whole(_num(item.get("frame"), where), where, "frame"),
                               *vals[:4], x=vals[4], y=vals[5], z=vals[6],
                               autocontinue=int(bool(item.get("autoContinue", True)))))
    return out


def read_waypoints_items(path: str | Path) -> list["MissionItem"]:
    """The mission items of a Mission Planner ``.waypoints`` file (``QGC WPL 110``: one item a line,
    tab-separated: index, current, frame, command, param1-4, x, y, z, autocontinue). Line 1 after the
    header is home, as ArduPilot numbers it (item 0); it is dropped by the conversion."""
    from mission.items import MissionItem

    p = Path(path)
    try:
        lines = p.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise MissionError(f"cannot read waypoints file {p}: {e}") from e
    if not lines or not lines[0].strip().startswith("QGC WPL 110"):
        raise MissionError(f"{p}: line 1 must be 'QGC WPL 110' (a Mission Planner waypoints file)")
    out: list[MissionItem] = []
    for n, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        f = line.split("\t") if "\t" in line else line.split()
        if len(f) != 12:
            raise MissionError(f"{p}: line {n}: 12 fields expected (index current frame command p1-p4 x y z "
                               f"autocontinue), got {len(f)}")
        try:
            v = [float(x) for x in f]
        except ValueError:
            raise MissionError(f"{p}: line {n}: fields must be numbers: {line.strip()!r}") from None
        where = f"{p}: line {n}"
        index, current, frame, command = (_whole(v[k], where, what) for k, what in
                                          ((0, "index"), (1, "current"), (2, "frame"), (3, "command")))
        if index != len(out):
            raise MissionError(f"{where}: index {index}, expected {len(out)}")
        out.append(MissionItem(index, command, frame, v[4], v[5], v[6], v[7], x=v[8], y=v[9], z=v[10],
                               current=current, autocontinue=_whole(v[11], where, "autocontinue")))
    if len(out) < 2:
        raise MissionError(f"{p}: no mission item after the home line")
    return out


def read_mission_items(path: str | Path) -> tuple[list["MissionItem"], bool]:
    """The items of a ``.plan`` or ``.waypoints`` file, and whether item 0 is home (.waypoints)."""
    p = Path(path)
    if p.suffix == ".plan":
        return read_plan_items(p), False
    if p.suffix in (".waypoints", ".txt"):
        return read_waypoints_items(p), True
    raise MissionError(f"{p}: mission files are .plan (QGroundControl) or .waypoints (Mission Planner)")


def load_mission_file(path: str | Path, ctx: "MissionContext") -> "MissionPlan":
    """A ``.plan`` (QGroundControl) or ``.waypoints`` (QGC WPL 110) file, converted and checked by
    :func:`mission.items.plan_from_items` exactly as a mission downloaded from the autopilot."""
    from mission.items import plan_from_items

    items, skip_home = read_mission_items(path)
    return plan_from_items(items, ctx, skip_home=skip_home, source=Path(path).name)
