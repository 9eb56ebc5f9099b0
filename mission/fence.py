"""The autopilot's geofence (mission protocol, MISSION_TYPE_FENCE) as geometry in the world frame.

Fence items (MAV_CMD): 5001 polygon vertex, inclusion (param1: the polygon's vertex count),
5002 polygon vertex, exclusion, 5003 circle, inclusion (param1: radius [m]), 5004 circle,
exclusion, 5000 return point (ignored here). Consecutive vertices of one kind form one polygon of
param1 vertices.

:class:`Fence` answers "may the vehicle be here?": inside every inclusion zone (the conservative
reading of several inclusion zones: their intersection) and outside every exclusion zone.
:meth:`Fence.allowed_mask` evaluates it on many points at once (the costmap marks the cells it
forbids lethal, so the planner plans inside the fence).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.errors import MissionError
from companion.geometry.geodetic import GeoOrigin
from mission.items import MissionItem

FENCE_RETURN_POINT = 5000
FENCE_POLYGON_INCLUSION = 5001
FENCE_POLYGON_EXCLUSION = 5002
FENCE_CIRCLE_INCLUSION = 5003
FENCE_CIRCLE_EXCLUSION = 5004


def points_in_polygon(north_m: NDArray[np.float64], east_m: NDArray[np.float64],
                      polygon_ne_m: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Even-odd rule: which of the points (any shape) lie inside ``polygon_ne_m`` [K, 2]."""
    n = np.asarray(north_m, dtype=np.float64)
    e = np.asarray(east_m, dtype=np.float64)
    inside = np.zeros(np.broadcast(n, e).shape, dtype=bool)
    k = len(polygon_ne_m)
    for i in range(k):
        n1, e1 = polygon_ne_m[i]
        n2, e2 = polygon_ne_m[(i + 1) % k]
        # the edge crosses the horizontal line through the point, east of it
        crosses = (n1 > n) != (n2 > n)
        with np.errstate(divide="ignore", invalid="ignore"):
            e_at = e1 + (n - n1) * (e2 - e1) / (n2 - n1)
        inside ^= crosses & (e < e_at)
    return inside


@dataclass(frozen=True)
class Fence:
    """Zones in world north/east metres."""

    inclusion_polygons: tuple[NDArray[np.float64], ...] = ()
    exclusion_polygons: tuple[NDArray[np.float64], ...] = ()
    inclusion_circles: tuple[tuple[float, float, float], ...] = ()  # (north, east, radius) [m]
    exclusion_circles: tuple[tuple[float, float, float], ...] = ()
    item_count: int = field(default=0, compare=False)

    @property
    def empty(self) -> bool:
        return not (self.inclusion_polygons or self.exclusion_polygons or self.inclusion_circles
                    or self.exclusion_circles)

    def allowed_mask(self, north_m: NDArray[np.float64], east_m: NDArray[np.float64]) -> NDArray[np.bool_]:
        n = np.asarray(north_m, dtype=np.float64)
        e = np.asarray(east_m, dtype=np.float64)
        ok = np.ones(np.broadcast(n, e).shape, dtype=bool)
        for poly in self.inclusion_polygons:
            ok &= points_in_polygon(n, e, poly)
        for poly in self.exclusion_polygons:
            ok &= ~points_in_polygon(n, e, poly)
        for cn, ce, r in self.inclusion_circles:
            ok &= (n - cn) ** 2 + (e - ce) ** 2 <= r * r
        for cn, ce, r in self.exclusion_circles:
            ok &= (n - cn) ** 2 + (e - ce) ** 2 > r * r
        return ok

    def allows(self, north_m: float, east_m: float) -> bool:
        return bool(self.allowed_mask(np.array(north_m), np.array(east_m)))

    def why_not(self, north_m: float, east_m: float) -> str:
        """"" when allowed; otherwise which kind of zone forbids the point (for an operator)."""
        n, e = np.array(north_m), np.array(east_m)
        if any(not points_in_polygon(n, e, p) for p in self.inclusion_polygons) or any(
                (north_m - cn) ** 2 + (east_m - ce) ** 2 > r * r for cn, ce, r in self.inclusion_circles):
            return "outside the fence"
        if any(points_in_polygon(n, e, p) for p in self.exclusion_polygons) or any(
                (north_m - cn) ** 2 + (east_m - ce) ** 2 <= r * r for cn, ce, r in self.exclusion_circles):
            return "inside a fence exclusion zone"
        return ""


def fence_from_items(items: list[MissionItem] | tuple[MissionItem, ...], origin: GeoOrigin) -> Fence:
    """Build the fence from downloaded fence items; :class:`MissionError` names a malformed item."""
    inc_p: list[NDArray[np.float64]] = []
    exc_p: list[NDArray[np.float64]] = []
    inc_c: list[tuple[float, float, float]] = []
    exc_c: list[tuple[float, float, float]] = []
    vertices: list[tuple[float, float]] = []
    need = 0
    kind = 0
    for it in items:
        where = f"fence item {it.seq}"
        if it.command == FENCE_RETURN_POINT:
            continue
        if it.command not in (FENCE_POLYGON_INCLUSION, FENCE_POLYGON_EXCLUSION, FENCE_CIRCLE_INCLUSION,
                              FENCE_CIRCLE_EXCLUSION):
            raise MissionError(f"{where}: command {it.command} is not a fence item")
        if not all(math.isfinite(v) for v in (it.x, it.y, it.param1)) or not (-90 <= it.x <= 90 and -180 <= it.y <= 180):
            raise MissionError(f"{where}: coordinates not valid ({it.x}, {it.y}, {it.param1})")
        n, e, _ = origin.to_ned(it.x, it.y, origin.alt_m)
        if it.command in (FENCE_CIRCLE_INCLUSION, FENCE_CIRCLE_EXCLUSION):
            if vertices:
                raise MissionError(f"{where}: circle inside an unfinished polygon ({len(vertices)} of {need} vertices)")
            if not it.param1 > 0:
                raise MissionError(f"{where}: circle radius must be > 0 m, got {it.param1}")
            (inc_c if it.command == FENCE_CIRCLE_INCLUSION else exc_c).append((n, e, float(it.param1)))
            continue
        if not vertices:
            need, kind = int(it.param1), it.command
            if need < 3:
                raise MissionError(f"{where}: a polygon needs at least 3 vertices, got {need}")
        elif it.command != kind or int(it.param1) != need:
            raise MissionError(f"{where}: polygon ended after {len(vertices)} of {need} vertices")
        vertices.append((n, e))
        if len(vertices) == need:
            (inc_p if kind == FENCE_POLYGON_INCLUSION else exc_p).append(np.array(vertices, dtype=np.float64))
            vertices = []
    if vertices:
        raise MissionError(f"fence: last polygon has {len(vertices)} of {need} vertices")
    return Fence(tuple(inc_p), tuple(exc_p), tuple(inc_c), tuple(exc_c), item_count=len(items))
