"""Traversability of the elevation map against the vehicle's limits.

Per cell (``[size, size]`` arrays on the map grid):

- rover: step height (largest ground difference to a 3x3 neighbour, up *or down*: ground dropping
  away is a step too), slope of the ground (Sobel on 3x3 all-known windows), roughness (std of the top
  surface in a 3x3 window) and obstacle height (top minus ground) against ``max_step_m``,
  ``max_slope_deg``, ``max_roughness_m`` and ``max_obstacle_height_m`` (no higher than the step limit:
  the map reads a small object's height low, see the config); beyond any limit the cell is lethal, below it the largest
  of the ratios is its traversal cost in [0, 1);
- copter: it flies at ``cruise_height_m`` above the mapped ground, so only obstacles taller than that
  minus ``copter_vertical_clearance_m`` are lethal; lower ones cost in proportion to their height;
- negative obstacles are never free: drops beyond the step limit are lethal for the rover; *hidden*
  cells (ground that should have been visible but was not, see :mod:`companion.mapping.ground`) are
  lethal for the rover when hidden under a ray steeper than its slope limit (a drop it cannot
  drive), and cost ``hidden_cost`` extra when hidden under a shallower one, where a gap is as likely
  a valley behind a crest as a ditch (the flag clears as soon as the cell is seen; the setpoints
  keep the rover able to stop before such cells, :class:`~companion.mapping.costmap.Costmap`'s
  ``stop_clearance_m``); the copter pays a small cost for them. (A lethal range of 4 m for every
  hidden cell blocked bands across the way behind each crest of an undulating forest floor, with
  true depth as much as with the network's.)
- unknown cells are not lethal (the goal is usually beyond what has been seen) but cost
  ``unknown_cost`` extra, except within ``unknown_allowance_m`` of the vehicle, the camera's blind
  zone under and beside it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import math

import numba
import numpy as np
from numpy.typing import NDArray

from companion.mapping.config import MappingConfig
from companion.mapping.elevation_map import ElevationMap
from companion.mapping.grid import GridSpec
from companion.mapping.ground import HIDDEN_STEEP
from companion.vehicle import VehicleConfig

log = logging.getLogger(__name__)



@dataclass(frozen=True, eq=False)
class Traversability:
    """Per-cell assessment; see the module doc. ``sigma_m`` is the height 1-sigma (inf where unknown)."""

    grid: GridSpec
    cost: NDArray[np.float32]
    lethal: NDArray[np.bool_]
    unknown: NDArray[np.bool_]
    negative: NDArray[np.bool_]
    sigma_m: NDArray[np.float32]
    step_m: NDArray[np.float32]
    slope_deg: NDArray[np.float32]
    roughness_m: NDArray[np.float32]
    obstacle_height_m: NDArray[np.float32]
    ground: NDArray[np.float32]


@numba.njit(cache=True, nogil=True)
def _assess_kernel(elev, evar, gnd, count, hidden, rover, max_step, max_slope_deg, max_rough, h_lethal,
                   res, unknown_cost, vi, vj, allow_r2, hidden_cost, max_obst):  # pragma: no cover - numba
    n0, n1 = elev.shape
    cost = np.zeros((n0, n1), dtype=np.float32)
    lethal = np.zeros((n0, n1), dtype=np.bool_)
    unknown = np.zeros((n0, n1), dtype=np.bool_)
    negative = np.zeros((n0, n1), dtype=np.bool_)
    sigma = np.full((n0, n1), np.inf, dtype=np.float32)
    step = np.zeros((n0, n1), dtype=np.float32)
    slope = np.zeros((n0, n1), dtype=np.float32)
    rough = np.zeros((n0, n1), dtype=np.float32)
    oh = np.zeros((n0, n1), dtype=np.float32)
    ground = np.full((n0, n1), np.nan, dtype=np.float32)
    rad2deg = 180.0 / math.pi
    for i in range(n0):
        for j in range(n1):
            if count[i, j] == 0:
                di = i - vi
                dj = j - vj
                r2 = di * di + dj * dj
                if hidden[i, j]:
                    negative[i, j] = True
                    if rover and hidden[i, j] == HIDDEN_STEEP:
                        lethal[i, j] = True
                    else:
                        cost[i, j] = hidden_cost
                else:
                    unknown[i, j] = True
                    if r2 > allow_r2:
                        cost[i, j] = unknown_cost
                continue
            g = gnd[i, j]
            e = elev[i, j]
            ground[i, j] = g
            sigma[i, j] = math.sqrt(evar[i, j])
            h = e - g
            oh[i, j] = h
            gmax = g
            gmin = g
            all_known = i > 0 and j > 0 and i < n0 - 1 and j < n1 - 1
            s1 = 0.0
            s2 = 0.0
            for a in range(max(i - 1, 0), min(i + 2, n0)):
                for b in range(max(j - 1, 0), min(j + 2, n1)):
                    if count[a, b] == 0:
                        all_known = False
                        continue
                    gg = gnd[a, b]
                    if gg > gmax:
                        gmax = gg
                    if gg < gmin:
                        gmin = gg
                    ee = elev[a, b]
                    s1 += ee
                    s2 += ee * ee
            up = gmax - g
            down = g - gmin
            st = max(up, down)
            step[i, j] = st
            sl = 0.0
            ro = 0.0
            if all_known:
                # Sobel: d/di and d/dj of the ground over the 3x3 window, / (8 res)
                gi = (gnd[i + 1, j - 1] + 2.0 * gnd[i + 1, j] + gnd[i + 1, j + 1]
                      - gnd[i - 1, j - 1] - 2.0 * gnd[i - 1, j] - gnd[i - 1, j + 1]) / (8.0 * res)
                gj = (gnd[i - 1, j + 1] + 2.0 * gnd[i, j + 1] + gnd[i + 1, j + 1]
                      - gnd[i - 1, j - 1] - 2.0 * gnd[i, j - 1] - gnd[i + 1, j - 1]) / (8.0 * res)
                sl = math.atan(math.sqrt(gi * gi + gj * gj)) * rad2deg
                m1 = s1 / 9.0
                ro = math.sqrt(max(s2 / 9.0 - m1 * m1, 0.0))
            slope[i, j] = sl
            rough[i, j] = ro
            if rover:
                if down > max_step:
                    negative[i, j] = True
                ratio = max(max(st / max_step, h / max_obst), max(sl / max_slope_deg, ro / max_rough))
                if ratio > 1.0 or negative[i, j]:
                    lethal[i, j] = True
            else:
                ratio = h / h_lethal
                if ratio > 1.0:
                    lethal[i, j] = True
            cost[i, j] = min(max(ratio, 0.0), 0.999)
    return cost, lethal, unknown, negative, sigma, step, slope, rough, oh, ground


def assess_layers(
    grid: GridSpec,
    elevation: NDArray,
    elevation_var: NDArray,
    ground: NDArray,
    count: NDArray,
    hidden: NDArray,
    vehicle: VehicleConfig,
    cfg: MappingConfig,
    vehicle_ne_m: tuple[float, float] | None = None,
) -> Traversability:
    """Assess map layers (see :class:`~companion.mapping.elevation_map.ElevationMap`) for ``vehicle``."""
    res = float(grid.resolution_m)
    if vehicle_ne_m is not None:
        vi, vj = grid.frac_cell_of(*vehicle_ne_m)
        allow_r2 = (cfg.unknown_allowance_m / res) ** 2 if cfg.unknown_allowance_m > 0 else -1.0
    else:
        vi, vj, allow_r2 = 0.0, 0.0, -1.0
    h_lethal = max(vehicle.cruise_height_m - cfg.copter_vertical_clearance_m, 0.05)
    out = _assess_kernel(
        np.ascontiguousarray(elevation, dtype=np.float32), np.ascontiguousarray(elevation_var, dtype=np.float32),
        np.ascontiguousarray(ground, dtype=np.float32), np.ascontiguousarray(count, dtype=np.int32),
        np.ascontiguousarray(hidden, dtype=np.uint8), vehicle.kind == "rover", float(vehicle.max_step_m),
        float(vehicle.max_slope_deg), float(cfg.max_roughness_m), float(h_lethal), res, float(cfg.unknown_cost),
        float(vi), float(vj), float(allow_r2), float(cfg.hidden_cost if vehicle.kind == "rover" else 0.5),
        float(min(cfg.max_obstacle_height_m, vehicle.max_step_m)))
    cost, lethal, unknown, negative, sigma, step, slope, rough, oh, g = out
    return Traversability(grid, cost, lethal, unknown, negative, sigma, step, slope, rough, oh, g)


def assess(emap: ElevationMap, vehicle: VehicleConfig, vehicle_ne_m: tuple[float, float] | None = None) -> Traversability:
    """:func:`assess_layers` on the map's current layers."""
    return assess_layers(emap.grid, emap.elevation, emap.elevation_var, emap.ground, emap.count, emap.hidden,
                         vehicle, emap.config, vehicle_ne_m)


