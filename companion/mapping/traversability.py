"""Traversability of the elevation map against the vehicle's limits.

Per cell (``[size, size]`` arrays on the map grid):

- rover: step height (largest ground difference to a 3x3 neighbour, up *or down*: ground dropping
  away is a step too), slope of the ground (Sobel on 3x3 all-known windows), roughness (std of the top
  surface in a 3x3 window) and obstacle height (top minus ground) against ``max_step_m``,
  ``max_slope_deg`` and ``max_roughness_m``; beyond any limit the cell is lethal, below it the largest
  of the ratios is its traversal cost in [0, 1);
- copter: it flies at ``cruise_height_m`` above the mapped ground, so only obstacles taller than that
  minus ``copter_vertical_clearance_m`` are lethal; lower ones cost in proportion to their height;
- negative obstacles: *hidden* cells (ground that should have been visible but was not, see
  :mod:`companion.mapping.ground`) and drops beyond the step limit are lethal for the rover and
  costly for the copter; never free;
- unknown cells are not lethal (the goal is usually beyond what has been seen) but cost
  ``unknown_cost`` extra, except within ``unknown_allowance_m`` of the vehicle, the camera's blind
  zone under and beside it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.mapping.config import MappingConfig
from companion.mapping.elevation_map import ElevationMap
from companion.mapping.grid import GridSpec
from companion.vehicle import VehicleConfig

log = logging.getLogger(__name__)

_BIG = np.float32(1e6)
_K3 = np.ones((3, 3), np.uint8)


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
    known = count > 0
    g = np.where(known, ground, 0.0).astype(np.float32)
    e = np.where(known, elevation, 0.0).astype(np.float32)
    oh = np.where(known, e - g, 0.0).astype(np.float32)
    gmax = cv2.dilate(np.where(known, g, -_BIG), _K3)
    gmin = cv2.erode(np.where(known, g, _BIG), _K3)
    step_up = np.where(known, gmax - g, 0.0)
    step_down = np.where(known, g - gmin, 0.0)
    step = np.maximum(step_up, step_down).astype(np.float32)
    known3 = cv2.erode(known.astype(np.uint8), _K3, borderValue=0).astype(bool)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / (8.0 * res)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / (8.0 * res)
    slope = np.where(known3, np.degrees(np.arctan(np.hypot(gx, gy))), 0.0).astype(np.float32)
    m1 = cv2.blur(e, (3, 3))
    m2 = cv2.blur(e * e, (3, 3))
    rough = np.where(known3, np.sqrt(np.maximum(m2 - m1 * m1, 0.0)), 0.0).astype(np.float32)
    negative = hidden & ~known
    if vehicle.kind == "rover":
        negative = negative | (known & (step_down > vehicle.max_step_m))
        r_step = np.maximum(step, oh) / vehicle.max_step_m
        r_slope = slope / vehicle.max_slope_deg
        r_rough = rough / cfg.max_roughness_m
        ratio = np.maximum(np.maximum(r_step, r_slope), r_rough)
        lethal = (known & (ratio > 1.0)) | negative
        cost = np.where(known, np.clip(ratio, 0.0, 0.999), 0.0).astype(np.float32)
    else:
        h_lethal = max(vehicle.cruise_height_m - cfg.copter_vertical_clearance_m, 0.05)
        ratio = oh / h_lethal
        lethal = known & (ratio > 1.0)
        cost = np.where(known, np.clip(ratio, 0.0, 0.999), 0.0).astype(np.float32)
        cost = np.where(negative, np.float32(0.5), cost).astype(np.float32)
    unknown = ~known & ~negative
    extra = np.where(unknown, np.float32(cfg.unknown_cost), np.float32(0.0))
    if vehicle_ne_m is not None and cfg.unknown_allowance_m > 0:
        ci, cj = grid.frac_cell_of(*vehicle_ne_m)
        ii = np.arange(grid.size, dtype=np.float32)[:, None]
        jj = np.arange(grid.size, dtype=np.float32)[None, :]
        near = (ii - ci) ** 2 + (jj - cj) ** 2 <= (cfg.unknown_allowance_m / res) ** 2
        extra = np.where(near, np.float32(0.0), extra)
    cost = (cost + extra).astype(np.float32)
    sigma = np.where(known, np.sqrt(elevation_var), np.inf).astype(np.float32)
    return Traversability(grid, cost, lethal, unknown, negative, sigma, step, slope, rough, oh,
                          np.where(known, g, np.nan).astype(np.float32))


def assess(emap: ElevationMap, vehicle: VehicleConfig, vehicle_ne_m: tuple[float, float] | None = None) -> Traversability:
    """:func:`assess_layers` on the map's current layers."""
    return assess_layers(emap.grid, emap.elevation, emap.elevation_var, emap.ground, emap.count, emap.hidden,
                         vehicle, emap.config, vehicle_ne_m)


