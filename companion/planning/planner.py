"""The planner: a thin class that replans from the latest costmap to a goal in world north/east.

Each :meth:`Planner.plan` call:

1. finds the start cell under the vehicle; if it is blocked (the vehicle is inside an inflated
   obstacle, e.g. after the map learnt something new), escapes to the nearest free cell within
   ``escape_radius_m`` (the path then starts with that escape segment);
2. finds the goal cell; for a goal beyond the map every free border cell is an exit whose rest of the
   way is the straight line to the goal (:func:`~companion.planning.astar.astar_to_beyond`: the path
   ends at the best exit, an intermediate goal, as the map will move); a blocked goal moves to the
   nearest free cell within ``escape_radius_m``;
3. runs A*, shortcuts the grid path with line-of-sight checks (optional), checks the rover's
   turning radius on the result, and for the copter sets each waypoint's height to the cruise height
   above the highest mapped ground within the footprint (obstacles taller than the flight height are
   lethal in the copter's costmap and so avoided laterally).

It never returns a path that crosses a blocked cell (beyond the escape segment) and raises
:class:`~companion.errors.PlanningError` with the reason when no path exists.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.errors import PlanningError
from companion.mapping.costmap import Costmap
from companion.planning.astar import (TurnCheck, astar, astar_to_beyond, check_turning_radius, nearest_free_cell,
                                      shortcut)
from companion.planning.config import PlanningConfig
from companion.types import Path
from companion.vehicle import VehicleConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class PlanResult:
    """A planned :class:`~companion.types.Path` and how it came about.

    ``goal_reached_in_map``: False when the goal lay outside the map or was blocked and the path ends at
    an intermediate goal; ``escaped``: the start was blocked; ``turn``: turning-radius check of the path.
    """

    path: Path
    cells: NDArray[np.int64]
    goal_reached_in_map: bool
    escaped: bool
    turn: TurnCheck
    costmap_stamp_s: float


def copter_down_profile(costmap: Costmap, waypoints_ne: NDArray, cruise_height_m: float, radius_m: float,
                        fallback_ground_elev_m: float) -> NDArray[np.float64]:
    """Target down [m] per waypoint: -(highest known ground within ``radius_m`` + cruise height).

    Only cells the costmap does not block give ground: under a trunk or a canopy the ground is the
    ground split's guess (its envelope climbs a trunk by a metre), and a copter routed past a trunk
    climbed on it into the canopy above. Where no such ground is known near a waypoint the previous
    waypoint's ground is kept (the first falls back to ``fallback_ground_elev_m``).
    """
    g = costmap.grid
    r = max(int(math.ceil(radius_m / g.resolution_m)), 0)
    known = np.isfinite(costmap.ground) & np.isfinite(costmap.cost)
    # highest known ground within the footprint square around every cell (unknown -> -1e6)
    top = cv2.dilate(np.where(known, costmap.ground, np.float32(-1e6)).astype(np.float32),
                     np.ones((2 * r + 1, 2 * r + 1), np.uint8))
    out = np.empty(len(waypoints_ne))
    last = fallback_ground_elev_m
    for k, (n, e) in enumerate(waypoints_ne):
        i, j = g.cell_of(float(n), float(e))
        if g.contains(i, j) and top[i, j] > -1e5:
            last = float(top[i, j])
        out[k] = -(last + cruise_height_m)
    return out


def densify(waypoints: NDArray, step_m: float) -> NDArray[np.float64]:
    """Polyline ``[N, 2]`` resampled so that no segment is longer than ``step_m`` (vertices kept)."""
    p = np.asarray(waypoints, dtype=np.float64)
    if len(p) < 2:
        return p.copy()
    out = [p[0]]
    for a, b in zip(p[:-1], p[1:]):
        L = float(np.hypot(*(b - a)))
        m = max(int(math.ceil(L / step_m)), 1)
        for k in range(1, m + 1):
            out.append(a + (b - a) * (k / m))
    return np.array(out)


class Planner:
    """Replans at ``replan_hz`` from the latest costmap (see the module doc)."""

    def __init__(self, planning: PlanningConfig, vehicle: VehicleConfig):
        planning.validate()
        vehicle.validate()
        self.planning = planning
        self.vehicle = vehicle
        self.last: PlanResult | None = None
        self._last_plan_s = -math.inf

    @property
    def period_s(self) -> float:
        return 1.0 / self.planning.replan_hz

    def due(self, now_s: float) -> bool:
        """True when the replanning period has elapsed since the last successful or failed plan."""
        return now_s - self._last_plan_s >= self.period_s

    def plan(self, costmap: Costmap, start_ned_m: tuple[float, float, float], goal_ne_m: tuple[float, float],
             stamp_s: float) -> PlanResult:
        """Plan from the vehicle at ``start_ned_m`` to ``goal_ne_m``; raises PlanningError when impossible."""
        self._last_plan_s = stamp_s
        try:
            result = self._plan(costmap, start_ned_m, goal_ne_m, stamp_s)
        except PlanningError:
            self.last = None
            raise
        self.last = result
        return result

    def _with_hysteresis(self, costmap: Costmap) -> NDArray[np.float32]:
        """The cost A* searches: ``costmap.cost`` plus ``path_hysteresis`` per metre on free cells more
        than a cell away from the previous path (none without one). Two routes of nearly equal cost
        round an obstacle (left or right of a trunk) otherwise swap from one replan to the next as the
        map's noise moves their costs, and a car that is told to turn the other way mid-manoeuvre swings
        its body towards the obstacle between them; the new route now has to be cheaper by that much.
        The surcharge keeps every cost >= 1 per metre, so A*'s heuristic stays admissible; blocked cells
        stay blocked and the previous path's blocked cells are not made free.
        """
        h = self.planning.path_hysteresis
        last = self.last
        if h <= 0 or last is None or len(last.path.waypoints_ne_m) < 2:
            return costmap.cost
        g = costmap.grid
        pts = np.array([g.frac_cell_of(float(n), float(e)) for n, e in last.path.waypoints_ne_m])
        near = np.zeros(costmap.cost.shape, np.uint8)
        # (i, j) -> cv2's (x = j, y = i); fixed point with 4 fractional bits for sub-cell vertices
        poly = np.round(pts[:, ::-1] * 16).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(near, [poly], False, 1, thickness=3, lineType=cv2.LINE_8, shift=4)
        cost = costmap.cost.copy()
        off = (near == 0) & np.isfinite(cost)
        cost[off] += np.float32(h)
        return cost

    def _plan(self, costmap: Costmap, start_ned_m: tuple[float, float, float], goal_ne_m: tuple[float, float],
              stamp_s: float) -> PlanResult:
        g = costmap.grid
        res = g.resolution_m
        if not all(math.isfinite(v) for v in (*start_ned_m, *goal_ne_m)):
            raise PlanningError(f"start {start_ned_m} and goal {goal_ne_m} must be finite")
        start_ne = (float(start_ned_m[0]), float(start_ned_m[1]))
        s_ij = g.cell_of(*start_ne)
        if not g.contains(*s_ij):
            raise PlanningError(f"vehicle at {start_ne} is outside the costmap (origin cell {g.origin_i},{g.origin_j})")
        escape_cells = int(math.ceil(self.planning.escape_radius_m / res))
        escaped = False
        if not np.isfinite(costmap.cost[s_ij]):
            free = nearest_free_cell(costmap.cost, s_ij, escape_cells)
            if free is None:
                raise PlanningError(f"vehicle is boxed in: no free cell within {self.planning.escape_radius_m} m")
            log.info("start cell %s blocked, escaping to %s", s_ij, free)
            s_ij = free
            escaped = True
        cost = self._with_hysteresis(costmap)
        g_ij = g.cell_of(*goal_ne_m)
        in_map = g.contains(*g_ij)
        if not in_map:
            gp = astar_to_beyond(cost, s_ij, g.frac_cell_of(*goal_ne_m), res)
            if gp is None:
                raise PlanningError(f"no path from cell {s_ij} to the map's edge towards goal {goal_ne_m}: "
                                    "every route is blocked")
        else:
            if not np.isfinite(costmap.cost[g_ij]):
                free = nearest_free_cell(costmap.cost, g_ij, escape_cells)
                if free is None:
                    raise PlanningError(f"goal {goal_ne_m} is blocked and no free cell lies within "
                                        f"{escape_cells * res:.1f} m")
                if math.hypot(free[0] - g_ij[0], free[1] - g_ij[1]) * res > self.planning.goal_tolerance_m:
                    in_map = False
                g_ij = free
            gp = astar(cost, s_ij, g_ij, res)
            if gp is None:
                raise PlanningError(f"no path from cell {s_ij} to cell {g_ij}: every route is blocked")
        cells = shortcut(costmap.cost, gp.cells) if self.planning.smoothing else gp.cells
        wp = g.centres_ne(cells)
        # the path starts at the vehicle itself, and ends exactly at the goal when it is reachable
        wp[0] = start_ne if not escaped else wp[0]
        if escaped:
            wp = np.vstack([np.array(start_ne)[None, :], wp])
        if in_map:
            wp[-1] = goal_ne_m
        turn = check_turning_radius(wp, self.vehicle.turning_radius_m)
        if self.vehicle.kind == "rover" and not turn.ok:
            log.debug("path corner %d allows radius %.2f m < %.2f m", turn.worst_index, turn.min_radius_m,
                      turn.required_m)
        if self.vehicle.kind == "copter":
            wp = densify(wp, 4.0 * res)
            fallback = -float(start_ned_m[2]) - self.vehicle.cruise_height_m
            down = copter_down_profile(costmap, wp, self.vehicle.cruise_height_m, self.vehicle.footprint_radius_m,
                                       fallback)
        else:
            down = np.full(len(wp), float(start_ned_m[2]))
        path = Path(stamp_s, wp, down, gp.cost)
        return PlanResult(path, cells, in_map, escaped, turn, costmap.stamp_s)
