"""What the costmap says is around the vehicle, as the sectors of MAVLink's OBSTACLE_DISTANCE.

:func:`sector_distances_m` bins the costmap's obstacle cells (those the obstacles themselves
occupy, not their inflation: clearance under half a cell) by bearing in the body frame, clockwise
from the vehicle's front, sector ``k`` centred on ``k * 360 / n`` degrees; each sector gets the
distance to its nearest obstacle cell centre within ``max_range_m``, ``inf`` when the sector's
cells are known and free, ``nan`` when the map knows nothing there (never seen).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray


def sector_distances_m(costmap: object, position_ne_m: tuple[float, float], yaw_rad: float, max_range_m: float,
                       n_sectors: int = 72) -> NDArray[np.float64]:
    """``[n_sectors]`` distances [m] (``inf`` free, ``nan`` unknown); see the module doc."""
    g = costmap.grid  # type: ignore[attr-defined]
    res = g.resolution_m
    idx = np.arange(g.size, dtype=np.float64)
    dn = (g.origin_i + idx + 0.5)[:, None] * res - position_ne_m[0]
    de = (g.origin_j + idx + 0.5)[None, :] * res - position_ne_m[1]
    dist = np.hypot(dn, de)
    near = dist <= max_range_m
    # bearing clockwise from the vehicle's front (NED: north 0, east +90 deg), then its sector
    bearing = np.mod(np.arctan2(de, dn) - yaw_rad, 2.0 * math.pi)
    width = 2.0 * math.pi / n_sectors
    sector = (np.floor(bearing / width + 0.5).astype(np.int64)) % n_sectors
    obstacle = near & (np.asarray(costmap.clearance_m) < 0.5 * res)  # type: ignore[attr-defined]
    known = near & ~np.asarray(costmap.unknown)  # type: ignore[attr-defined]
    out = np.full(n_sectors, np.nan)
    seen = np.bincount(sector[known], minlength=n_sectors) > 0
    out[seen] = np.inf
    if obstacle.any():
        nearest = np.full(n_sectors, np.inf)
        np.minimum.at(nearest, sector[obstacle], dist[obstacle])
        hit = np.isfinite(nearest)
        out[hit] = nearest[hit]
    return out
