"""Costmap for the planner: traversal cost plus inflation around lethal cells, grown by uncertainty.

A cell is blocked (``inf``) when its clearance to the nearest lethal cell, less ``k`` x that cell's
height 1-sigma, is below ``footprint radius + clearance margin``:

    clearance(c) = min_o ( |c - o| - res/2 - k sigma(o) )  over lethal cells o
    blocked(c)   = clearance(c) < r_footprint + margin

The minimum over o is evaluated exactly per sigma bin (one distance transform per bin, using the
bin's upper sigma edge, so the result is conservative). Free cells cost
``1 + traversal + unknown + w exp(-(clearance - r) / decay)`` per metre (>= 1, which keeps A*'s
octile heuristic admissible).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.mapping.grid import GridSpec
from companion.mapping.traversability import Traversability

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Costmap:
    """``cost`` float32 ``[size, size]`` per metre (>= 1; ``inf`` = blocked); ``clearance_m`` as in the
    module doc; ``ground`` elevation [m] (NaN unknown) for copter heights; ``stamp_s`` capture time of
    the newest depth behind it; ``robot_radius_m`` = footprint + margin used for blocking."""

    stamp_s: float
    grid: GridSpec
    cost: NDArray[np.float32]
    clearance_m: NDArray[np.float32]
    ground: NDArray[np.float32]
    obstacle_height_m: NDArray[np.float32]
    unknown: NDArray[np.bool_]
    robot_radius_m: float

    def cell_of(self, north_m: float, east_m: float) -> tuple[int, int]:
        return self.grid.cell_of(north_m, east_m)

    def cost_at(self, north_m: float, east_m: float) -> float:
        """Cost of the cell holding the point; ``inf`` outside the map."""
        i, j = self.grid.cell_of(north_m, east_m)
        if not self.grid.contains(i, j):
            return float("inf")
        return float(self.cost[i, j])


def clearance_map(lethal: NDArray[np.bool_], sigma_m: NDArray, resolution_m: float, k_sigma: float,
                  sigma_bins_m: tuple[float, ...]) -> NDArray[np.float32]:
    """Clearance [m] per cell to the nearest lethal cell, less k x its sigma (see module doc).

    ``sigma_m`` above the last bin edge is counted at its own maximum. Cells far from everything get
    a large finite value (1e6).
    """
    out = np.full(lethal.shape, 1e6, dtype=np.float32)
    if not lethal.any():
        return out
    sig = np.where(np.isfinite(sigma_m), sigma_m, 0.0)
    lo = -np.inf
    edges = list(sigma_bins_m)
    top = float(sig[lethal].max())
    if top > edges[-1]:
        edges.append(top)
    for hi in edges:
        sel = lethal & (sig > lo) & (sig <= hi)
        lo = hi
        if not sel.any():
            continue
        src = np.where(sel, 0, 255).astype(np.uint8)
        dist = cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * resolution_m
        np.minimum(out, dist - 0.5 * resolution_m - k_sigma * hi, out=out)
    # the lethal cells themselves
    out[lethal] = np.minimum(out[lethal], -0.5 * resolution_m)
    return out


def build_costmap(
    trav: Traversability,
    stamp_s: float,
    footprint_radius_m: float,
    clearance_margin_m: float,
    k_sigma: float = 2.0,
    inflation_decay_m: float = 0.6,
    inflation_weight: float = 1.0,
    sigma_bins_m: tuple[float, ...] = (0.05, 0.1, 0.2, 0.4, 0.6),
) -> Costmap:
    """Inflate ``trav`` into a :class:`Costmap` (see the module doc)."""
    res = float(trav.grid.resolution_m)
    r = float(footprint_radius_m + clearance_margin_m)
    clear = clearance_map(trav.lethal, trav.sigma_m, res, k_sigma, sigma_bins_m)
    soft = inflation_weight * np.exp(-np.maximum(clear - r, 0.0) / inflation_decay_m)
    cost = (1.0 + trav.cost + soft).astype(np.float32)
    cost[clear < r] = np.inf
    return Costmap(stamp_s, trav.grid, cost, clear, trav.ground, trav.obstacle_height_m, trav.unknown, r)
