"""Costmap for the planner: traversal cost plus inflation around lethal cells, grown by uncertainty.

A cell is blocked (``inf``) when its clearance to the nearest lethal cell, less ``k`` x that cell's
height 1-sigma, is below ``footprint radius + clearance margin``:

    clearance(c) = min_o ( |c - o| - res/2 - k sigma(o) )  over lethal cells o
    blocked(c)   = clearance(c) < r_footprint + margin

The minimum over o is one weighted distance transform (two raster passes of a 5x5 chamfer mask
started from ``-k sigma(o) - res/2`` at each lethal cell), exact for that metric per obstacle's own
sigma, with the metric scaled to never exceed the Euclidean distance: conservative. Free cells cost
``1 + traversal + unknown + w exp(-(clearance - r) / decay)`` per metre (>= 1, which keeps A*'s
octile heuristic admissible).

``stop_clearance_m`` is the same distance to the nearest lethal cell *or* hidden ground that may be
drivable (the traversability's non-lethal negative cells): the planner may route over such ground,
but the vehicle keeps able to stop before it until it is seen (it turns lethal when the ray over it
steepens past the slope limit, :mod:`companion.mapping.ground`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from companion.mapping.grid import GridSpec
from companion.mapping.traversability import Traversability

log = logging.getLogger(__name__)



@dataclass(frozen=True, eq=False)
class Costmap:
    """``cost`` float32 ``[size, size]`` per metre (>= 1; ``inf`` = blocked); ``clearance_m`` as in the
    module doc; ``ground`` elevation [m] (NaN unknown) for copter heights; ``stamp_s`` capture time of
    the newest depth behind it; ``robot_radius_m`` = footprint + margin used for blocking; ``negative``
    the traversability's negative cells (ground hidden where it should be seen, or a drop);
    ``ground_seen_from`` ``[4, size, size]`` the box of camera positions the ground was seen from
    (:class:`~companion.mapping.elevation_map.ElevationMap`; None: not known)."""

    stamp_s: float
    grid: GridSpec
    cost: NDArray[np.float32]
    clearance_m: NDArray[np.float32]
    ground: NDArray[np.float32]
    obstacle_height_m: NDArray[np.float32]
    unknown: NDArray[np.bool_]
    robot_radius_m: float
    stop_clearance_m: NDArray[np.float32]
    negative: NDArray[np.bool_]
    ground_seen_from: NDArray[np.float32] | None = None

    def cell_of(self, north_m: float, east_m: float) -> tuple[int, int]:
        return self.grid.cell_of(north_m, east_m)

    def level_at(self, points_ned_m: NDArray, tol_m: float = 0.2, unknown: bool = True) -> NDArray[np.bool_]:
        """``[N]`` bool for world points ``[N, 3]`` NED on a supposed level ground: False where the map
        knows otherwise: a lethal cell (an obstacle; clearance under half a cell), a negative cell
        (ground hidden behind a crest or an edge, lethal or not: it is not known to be level), or mapped
        ground more than ``tol_m`` from the point's height. Outside the map or never seen: ``unknown``."""
        p = np.asarray(points_ned_m, dtype=np.float64).reshape(-1, 3)
        ii, jj, inside = self._cells(p)
        out = np.full(len(p), bool(unknown))
        lethal = (self.clearance_m[ii, jj] < 0.5 * self.grid.resolution_m) | self.negative[ii, jj]
        gnd = self.ground[ii, jj].astype(np.float64)
        known = np.isfinite(gnd)
        off = known & (np.abs(gnd - (-p[inside, 2])) > tol_m)
        out[inside] = ~(lethal | off) & (known | bool(unknown))
        return out

    def _cells(self, p: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
        """Cell indices of the points ``p[:, :2]`` (north, east) that lie in the map, and which do."""
        g = self.grid
        i = np.floor(p[:, 0] / g.resolution_m).astype(np.int64) - g.origin_i
        j = np.floor(p[:, 1] / g.resolution_m).astype(np.int64) - g.origin_j
        inside = (i >= 0) & (i < g.size) & (j >= 0) & (j < g.size)
        return i[inside], j[inside], inside

    def ground_up_at(self, points_ned_m: NDArray, seen_away_from_ne_m: NDArray | None = None,
                     min_baseline_m: float = 0.0) -> NDArray[np.float64]:
        """``[N]`` mapped ground height up [m] under world points ``[N, 3]`` (or ``[N, 2]``) NED; NaN
        where unmapped or outside the map. With ``seen_away_from_ne_m`` (north, east [m]; e.g. the
        camera now) also NaN where every view of the cell's ground came from within ``min_baseline_m``
        of there, or where the map does not say (``ground_seen_from`` None or NaN): ground mapped
        from the very viewpoint of the depth it would judge is no independent reference."""
        p = np.asarray(points_ned_m, dtype=np.float64)
        p = p.reshape(-1, p.shape[-1])
        ii, jj, inside = self._cells(p)
        out = np.full(len(p), np.nan)
        g = self.ground[ii, jj].astype(np.float64)
        if seen_away_from_ne_m is not None:
            if self.ground_seen_from is None:
                g[:] = np.nan
            else:
                box = self.ground_seen_from[:, ii, jj].astype(np.float64)
                n0, e0 = float(seen_away_from_ne_m[0]), float(seen_away_from_ne_m[1])
                far_n = np.maximum(np.abs(box[0] - n0), np.abs(box[1] - n0))
                far_e = np.maximum(np.abs(box[2] - e0), np.abs(box[3] - e0))
                # the farthest corner of the viewpoints' box (NaN, unknown, compares False)
                g[~(far_n * far_n + far_e * far_e >= min_baseline_m * min_baseline_m)] = np.nan
        out[inside] = g
        return out

    def cost_at(self, north_m: float, east_m: float) -> float:
        """Cost of the cell holding the point; ``inf`` outside the map."""
        i, j = self.grid.cell_of(north_m, east_m)
        if not self.grid.contains(i, j):
            return float("inf")
        return float(self.cost[i, j])


@numba.njit(cache=True, nogil=True)
def _weighted_chamfer(lethal, offset, w1, w2, w3):  # pragma: no cover - numba
    """min over lethal o of (offset[o] + chamfer distance(c, o)) with the 5x5 mask (w1, w2, w3)."""
    n0, n1 = lethal.shape
    big = np.float32(1e6)
    # two cells of padding on every side: the mask needs no bounds checks
    f = np.full((n0 + 4, n1 + 4), big, dtype=np.float32)
    for i in range(n0):
        for j in range(n1):
            if lethal[i, j]:
                f[i + 2, j + 2] = offset[i, j]
    # each pass: first the rows above (below), independent across j so the compiler vectorises it,
    # then the single in-row dependency chain; equivalent to the classic raster scan
    for i in range(2, n0 + 2):
        for j in range(2, n1 + 2):
            v = min(f[i, j], f[i - 1, j] + w1)
            v = min(v, min(f[i - 1, j - 1], f[i - 1, j + 1]) + w2)
            v = min(v, min(min(f[i - 1, j - 2], f[i - 1, j + 2]), min(f[i - 2, j - 1], f[i - 2, j + 1])) + w3)
            f[i, j] = v
        for j in range(2, n1 + 2):
            f[i, j] = min(f[i, j], f[i, j - 1] + w1)
    for i in range(n0 + 1, 1, -1):
        for j in range(2, n1 + 2):
            v = min(f[i, j], f[i + 1, j] + w1)
            v = min(v, min(f[i + 1, j - 1], f[i + 1, j + 1]) + w2)
            v = min(v, min(min(f[i + 1, j - 2], f[i + 1, j + 2]), min(f[i + 2, j - 1], f[i + 2, j + 1])) + w3)
            f[i, j] = v
        for j in range(n1 + 1, 1, -1):
            f[i, j] = min(f[i, j], f[i, j + 1] + w1)
    return np.ascontiguousarray(f[2:n0 + 2, 2:n1 + 2])


# the 5x5 chamfer metric with weights (1, sqrt 2, sqrt 5) over-estimates the Euclidean distance by
# at most this factor (checked in the tests); dividing the weights by it gives a lower bound
_CHAMFER5_MAX_OVER = 1.028


def clearance_map(lethal: NDArray[np.bool_], sigma_m: NDArray, resolution_m: float, k_sigma: float) -> NDArray[np.float32]:
    """Clearance [m] per cell: ``min_o (|c - o| - res/2 - k sigma(o))`` over lethal cells o (module doc).

    ``|c - o|`` is a 5x5 chamfer distance scaled to never exceed the Euclidean one (within 3 % of it),
    so the clearance is conservative. Non-finite sigma counts as 0 (e.g. hidden ground, lethal anyway).
    Cells far from everything get a large finite value (~1e6).
    """
    sig = np.where(np.isfinite(sigma_m), sigma_m, 0.0).astype(np.float32)
    offset = (-0.5 * resolution_m - k_sigma * sig).astype(np.float32)
    s = resolution_m / _CHAMFER5_MAX_OVER
    return _weighted_chamfer(np.ascontiguousarray(lethal, dtype=np.bool_), offset, np.float32(s),
                             np.float32(s * np.sqrt(2.0)), np.float32(s * np.sqrt(5.0)))


def build_costmap(
    trav: Traversability,
    stamp_s: float,
    footprint_radius_m: float,
    clearance_margin_m: float,
    k_sigma: float = 2.0,
    inflation_decay_m: float = 0.6,
    inflation_weight: float = 1.0,
    stop_before_hidden: bool = True,
    ground_seen_from: NDArray[np.float32] | None = None,
) -> Costmap:
    """Inflate ``trav`` into a :class:`Costmap` (see the module doc). ``stop_before_hidden=False``
    (a copter, which flies over hidden ground) makes ``stop_clearance_m`` the plain clearance;
    ``ground_seen_from`` (a copy of the map's layer) goes into the costmap as it is."""
    res = float(trav.grid.resolution_m)
    r = float(footprint_radius_m + clearance_margin_m)
    clear = clearance_map(trav.lethal, trav.sigma_m, res, k_sigma)
    soft = inflation_weight * np.exp(-np.maximum(clear - r, 0.0) / inflation_decay_m)
    cost = (1.0 + trav.cost + soft).astype(np.float32)
    cost[clear < r] = np.inf
    soft_negative = trav.negative & ~trav.lethal
    stop_clear = (clearance_map(trav.lethal | soft_negative, trav.sigma_m, res, k_sigma)
                  if stop_before_hidden and soft_negative.any() else clear)
    return Costmap(stamp_s, trav.grid, cost, clear, trav.ground, trav.obstacle_height_m, trav.unknown, r, stop_clear,
                   trav.negative, ground_seen_from)
