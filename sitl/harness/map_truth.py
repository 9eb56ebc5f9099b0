"""The daemon's map judged cell by cell against the truth: obstacles it missed, lethal cells it invented.

Harness only: the truth (:class:`sitl.world.World`) never reaches the daemon; this reads what the
daemon wrote at the end of a mission (``daemon/daemon_map.npz``, :mod:`companion.run_stats`) and the
configuration it ran with (``daemon_config.yaml``).

Frames: the daemon's map lies in its local NED, whose origin is the EKF origin at the vehicle's start,
i.e. the simulator's frame; a cell's world position is its own plus the start offset (``T_world_sim``,
as the report picture draws it). The daemon's cells are judged where the daemon put them, so an EKF
error that displaces its map counts against it, as it would on a real vehicle.

The truth raster (:func:`truth_obstacle_raster`), on the daemon's grid (cells of the map's resolution):
a cell is a *true obstacle* when, at any of ``subsamples`` x ``subsamples`` points spread over it, the
world holds something the vehicle cannot pass (:class:`ObstacleBand`, from the daemon's own config):

- rover: a solid (trunk, rock, log) occupying some height between
  ``min(mapping.max_obstacle_height_m, vehicle.max_step_m)`` and ``vehicle.height_m +
  mapping.overhead_margin_m`` above the local ground (the heights the daemon's traversability calls
  lethal, below its overhead cut: canopies, at least 1.5 m up, pass over), or ground carved (a hole
  or ditch) deeper than ``vehicle.max_step_m`` below its rim;
- copter: a solid (trunks, canopies, rocks, logs) occupying some height between
  ``cruise_height_m - mapping.copter_vertical_clearance_m`` (at least 0.05 m, as the traversability
  takes it) and the daemon's overhead cut ``cruise_height_m + vehicle.height_m / 2 +
  mapping.copter_vertical_clearance_m`` (:func:`~companion.mapping.elevation_map.overhead_cut_m`);
  holes and ditches are flown over.

Terrain slope is not judged (the generated worlds stay below the rover's 20 deg), and a log's column
is taken as that of a level capsule at its axis height (exact for level logs).

Counts (:func:`cell_counts`):

- ``missed_obstacle_cells``: true-obstacle cells that the final map had observed (``count > 0``) and
  the final costmap left passable (not blocked), within ``range_m`` (the camera's mapping range,
  10 m) of the driven (true) track: obstacles the daemon saw and called free;
  ``missed_obstacle_cells_near``: those within ``near_m`` (3 m) of the vehicle's final position,
  the cases that end in a collision.
- ``phantom_lethal_cells``: cells any of the daemon's costmaps blocked during the mission
  (``ever_blocked_ne_m``) farther than :func:`phantom_distance_m` from every true-obstacle cell;
  ``phantom_lethal_cells_final``: the same for the final costmap. The distance is the costmap's
  inflation of a real obstacle: footprint radius + ``planning.clearance_m`` + one map cell (the half
  cell the clearance formula subtracts and half a cell for where an edge falls) +
  ``mapping.sigma_inflation_k`` x :data:`PHANTOM_SIGMA_M`; a cell blocked only by a larger height
  sigma than that counts as a phantom.
- ``seen_obstacle_cells`` (the missed count's denominator: true-obstacle cells observed within
  ``range_m`` of the track) and ``ever_blocked_cells`` (the phantom count's).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from companion.config import Config, load_config
from companion.mapping.elevation_map import overhead_cut_m
from sitl.world.model import HOLE_WALL_M

PHANTOM_SIGMA_M = 0.1  # the obstacle height 1-sigma whose inflation is not a phantom [m]
MAPPING_RANGE_M = 10.0  # obstacles are judged within this of the driven track: the camera's mapping range [m]
NEAR_M = 3.0  # "near": within this of the vehicle's final position [m]


@dataclass(frozen=True)
class ObstacleBand:
    """What the vehicle cannot pass, as heights above the local ground [m]: a solid occupying any
    height in ``(low_m, high_m)``; with ``max_drop_m``, also ground carved deeper than that."""

    low_m: float
    high_m: float
    max_drop_m: float | None


@dataclass(frozen=True)
class MapCellCounts:
    """See the module doc; cells of the daemon's map resolution."""

    missed_obstacle_cells: int
    missed_obstacle_cells_near: int
    phantom_lethal_cells: int
    phantom_lethal_cells_final: int
    seen_obstacle_cells: int
    ever_blocked_cells: int


def obstacle_band(cfg: Config) -> ObstacleBand:
    """The daemon's own limits (module doc) as an :class:`ObstacleBand`."""
    v, m = cfg.vehicle, cfg.mapping
    top = overhead_cut_m(m, v)
    if v.kind == "copter":
        return ObstacleBand(max(v.cruise_height_m - m.copter_vertical_clearance_m, 0.05), top, None)
    return ObstacleBand(min(m.max_obstacle_height_m, v.max_step_m), top, v.max_step_m)


def phantom_distance_m(cfg: Config) -> float:
    """How far from a true obstacle a blocked cell is still its inflation [m] (module doc)."""
    return (cfg.vehicle.footprint_radius_m + cfg.planning.clearance_m + cfg.mapping.resolution_m
            + cfg.mapping.sigma_inflation_k * PHANTOM_SIGMA_M)


def truth_obstacle_raster(world: Any, corner_ne_m: tuple[float, float], shape: tuple[int, int], resolution_m: float,
                          band: ObstacleBand, subsamples: int = 3) -> NDArray[np.bool_]:
    """``[H, W]`` bool: true-obstacle cells (module doc) of the raster whose cell (0, 0) has its
    south-west corner at world ``corner_ne_m`` (north, east [m]) and cells of ``resolution_m``.

    Each primitive is sampled only over its own bounding box of the ``subsamples``-finer lattice."""
    H, W = int(shape[0]), int(shape[1])
    s = int(subsamples)
    if H < 0 or W < 0 or s < 1 or not resolution_m > 0:
        raise ValueError(f"shape must be >= 0, subsamples >= 1 and resolution_m > 0, got {shape}, {subsamples}, "
                         f"{resolution_m}")
    step = resolution_m / s
    n0, e0 = float(corner_ne_m[0]), float(corner_ne_m[1])
    hit = np.zeros((H * s, W * s), dtype=bool)

    def lattice(n_lo: float, n_hi: float, e_lo: float, e_hi: float) -> tuple[slice, slice, NDArray, NDArray] | None:
        """The lattice points within a box: their slices and world north/east ``[h, w]``."""
        a0 = max(int(math.floor((n_lo - n0) / step - 0.5)), 0)
        a1 = min(int(math.ceil((n_hi - n0) / step - 0.5)) + 1, H * s)
        b0 = max(int(math.floor((e_lo - e0) / step - 0.5)), 0)
        b1 = min(int(math.ceil((e_hi - e0) / step - 0.5)) + 1, W * s)
        if a1 <= a0 or b1 <= b0:
            return None
        nn = n0 + (np.arange(a0, a1)[:, None] + 0.5) * step + np.zeros((1, b1 - b0))
        ee = e0 + (np.arange(b0, b1)[None, :] + 0.5) * step + np.zeros((a1 - a0, 1))
        return slice(a0, a1), slice(b0, b1), nn, ee

    def mark(box: tuple[slice, slice, NDArray, NDArray], inside: NDArray, down_top: NDArray, down_bottom: NDArray) -> None:
        """Mark the points inside whose solid's column [top, bottom] (down) meets the band."""
        rows, cols, nn, ee = box
        ground_down = np.asarray(world.terrain_down_m(nn, ee))
        up_top, up_bottom = ground_down - down_top, ground_down - down_bottom
        hit[rows, cols] |= inside & (up_top > band.low_m) & (up_bottom < band.high_m)

    for n, e, r, d_top, d_bottom in world.cyl:  # trunks
        box = lattice(n - r, n + r, e - r, e + r)
        if box is not None:
            inside = np.hypot(box[2] - n, box[3] - e) <= r
            mark(box, inside, np.full(inside.shape, d_top), np.full(inside.shape, d_bottom))
    for n, e, d, rh, rv, _label in world.sph:  # rocks and canopies
        box = lattice(n - rh, n + rh, e - rh, e + rh)
        if box is not None:
            q2 = ((box[2] - n) ** 2 + (box[3] - e) ** 2) / (rh * rh)
            half = rv * np.sqrt(np.clip(1.0 - q2, 0.0, None))
            mark(box, q2 < 1.0, d - half, d + half)
    for na, ea, da, nb, eb, db, r in world.cap:  # logs: a level capsule's column at the axis height
        box = lattice(min(na, nb) - r, max(na, nb) + r, min(ea, eb) - r, max(ea, eb) + r)
        if box is not None:
            dn, de = nb - na, eb - ea
            t = np.clip(((box[2] - na) * dn + (box[3] - ea) * de) / max(dn * dn + de * de, 1e-12), 0.0, 1.0)
            dist = np.hypot(na + t * dn - box[2], ea + t * de - box[3])
            half = np.sqrt(np.clip(r * r - dist * dist, 0.0, None))
            axis_down = da + t * (db - da)
            mark(box, dist < r, axis_down - half, axis_down + half)
    if band.max_drop_m is not None:
        # the carve of sitl.world.model.build_terrain_grid: full depth inside, a wall of HOLE_WALL_M at the rim
        for n, e, r, depth in world.hole_arr:
            box = lattice(n - r, n + r, e - r, e + r)
            if box is not None:
                wall = min(HOLE_WALL_M, 0.5 * r)
                carve = depth * np.clip((r - np.hypot(box[2] - n, box[3] - e)) / wall, 0.0, 1.0)
                hit[box[0], box[1]] |= carve > band.max_drop_m
        for na, ea, nb, eb, half_w, depth in world.ditch_arr:
            box = lattice(min(na, nb) - half_w, max(na, nb) + half_w, min(ea, eb) - half_w, max(ea, eb) + half_w)
            if box is not None:
                dn, de = nb - na, eb - ea
                t = np.clip(((box[2] - na) * dn + (box[3] - ea) * de) / max(dn * dn + de * de, 1e-12), 0.0, 1.0)
                dist = np.hypot(na + t * dn - box[2], ea + t * de - box[3])
                wall = min(HOLE_WALL_M, 0.5 * half_w)
                hit[box[0], box[1]] |= depth * np.clip((half_w - dist) / wall, 0.0, 1.0) > band.max_drop_m
    return hit.reshape(H, s, W, s).any(axis=(1, 3))


def cell_counts(true_obstacle: NDArray, known: NDArray, blocked: NDArray, ever_blocked: NDArray,
                track_ij: NDArray, final_ij: tuple[float, float], resolution_m: float, phantom_m: float,
                range_m: float = MAPPING_RANGE_M, near_m: float = NEAR_M) -> MapCellCounts:
    """The counts of the module doc on aligned ``[H, W]`` rasters of ``resolution_m`` cells.

    ``true_obstacle`` (:func:`truth_obstacle_raster`); ``known``: the final map observed the cell and
    the final costmap covers it; ``blocked``: the final costmap blocked it; ``ever_blocked``: any
    costmap did. ``track_ij`` ``[N, 2]``: the driven track in fractional cell coordinates (cell
    centres at integers; points off the raster are ignored); ``final_ij``: the final position so;
    ``phantom_m``: :func:`phantom_distance_m`."""
    rasters = [np.asarray(a, dtype=bool) for a in (true_obstacle, known, blocked, ever_blocked)]
    shape = rasters[0].shape
    if len(shape) != 2 or any(a.shape != shape for a in rasters):
        raise ValueError(f"true_obstacle, known, blocked and ever_blocked must be [H, W] alike, got "
                         f"{[a.shape for a in rasters]}")
    truth, known_, blocked_, ever = rasters
    H, W = shape
    track = np.rint(np.asarray(track_ij, dtype=np.float64).reshape(-1, 2)).astype(np.int64)
    track = track[(track[:, 0] >= 0) & (track[:, 0] < H) & (track[:, 1] >= 0) & (track[:, 1] < W)]
    on_track = np.zeros(shape, dtype=bool)
    on_track[track[:, 0], track[:, 1]] = True
    if on_track.any():
        in_range = ndimage.distance_transform_edt(~on_track) * resolution_m <= range_m
    else:
        in_range = np.zeros(shape, dtype=bool)
    ii, jj = np.indices(shape)
    near = np.hypot(ii - final_ij[0], jj - final_ij[1]) * resolution_m <= near_m
    if truth.any():
        # distance [m] from each cell's centre to the nearest true-obstacle cell's centre
        to_truth = ndimage.distance_transform_edt(~truth) * resolution_m
    else:
        to_truth = np.full(shape, np.inf)
    seen = truth & known_ & in_range
    missed = seen & ~blocked_
    return MapCellCounts(
        missed_obstacle_cells=int(missed.sum()),
        missed_obstacle_cells_near=int((missed & near).sum()),
        phantom_lethal_cells=int((ever & (to_truth > phantom_m)).sum()),
        phantom_lethal_cells_final=int((blocked_ & (to_truth > phantom_m)).sum()),
        seen_obstacle_cells=int(seen.sum()),
        ever_blocked_cells=int(ever.sum()),
    )


def judge_daemon_map(report_dir: Path, world: Any, offset_ne_m: tuple[float, float],
                     track_world_ne_m: NDArray) -> dict[str, int | None]:
    """The counts of :class:`MapCellCounts` for a mission's report folder (``daemon_config.yaml`` and
    ``daemon/daemon_map.npz``), the world, the daemon frame's offset in it (the start's north/east
    [m]) and the true track ``[N, 2]`` (world north/east [m]). Every count is None when the daemon
    left no map and costmap (it died or never mapped)."""
    none: dict[str, int | None] = dict.fromkeys(MapCellCounts.__dataclass_fields__)
    path = report_dir / "daemon" / "daemon_map.npz"
    if not path.is_file():
        return none
    z = np.load(path)
    if not {"map_count", "map_origin_ij", "map_resolution_m", "costmap_blocked", "costmap_origin_ij"} <= set(z.files):
        return none
    cfg = load_config(report_dir / "daemon_config.yaml")
    res = float(z["map_resolution_m"])
    off = np.asarray(offset_ne_m, dtype=np.float64)
    count, blocked = z["map_count"], z["costmap_blocked"]
    map_o, cost_o = z["map_origin_ij"].astype(np.int64), z["costmap_origin_ij"].astype(np.int64)
    ever_ij = (np.rint(z["ever_blocked_ne_m"] / res - 0.5).astype(np.int64)
               if "ever_blocked_ne_m" in z.files else np.zeros((0, 2), np.int64)).reshape(-1, 2)
    track = np.asarray(track_world_ne_m, dtype=np.float64).reshape(-1, 2) - off  # in the daemon's frame
    track_ij = track / res - 0.5  # fractional world-cell indices
    final_ij = track_ij[-1] if len(track_ij) else np.array([np.nan, np.nan])
    # one window (world-cell indices) over the map, the costmap, the ever-blocked cells and the track,
    # padded by the phantom distance so that every true obstacle within it of a judged cell is in it
    phantom_m = phantom_distance_m(cfg)
    pad = int(math.ceil(phantom_m / res)) + 2
    track_cells = np.floor(track_ij[np.isfinite(track_ij).all(axis=1)]).astype(np.int64)
    firsts = np.concatenate([map_o[None], cost_o[None], ever_ij, track_cells])  # each one's first cell
    lasts = np.concatenate([(map_o + count.shape)[None], (cost_o + blocked.shape)[None], ever_ij + 1, track_cells + 1])
    lo, hi = firsts.min(axis=0) - pad, lasts.max(axis=0) + pad
    shape = (int(hi[0] - lo[0]), int(hi[1] - lo[1]))

    def place(layer: NDArray, origin: NDArray) -> NDArray[np.bool_]:
        out = np.zeros(shape, dtype=bool)
        i0, j0 = int(origin[0] - lo[0]), int(origin[1] - lo[1])
        out[i0:i0 + layer.shape[0], j0:j0 + layer.shape[1]] = layer
        return out

    in_costmap = place(np.ones(blocked.shape, dtype=bool), cost_o)
    known = place(count > 0, map_o) & in_costmap
    blocked_w = place(blocked.astype(bool), cost_o)
    ever = np.zeros(shape, dtype=bool)
    ever[ever_ij[:, 0] - lo[0], ever_ij[:, 1] - lo[1]] = True
    corner = (float(lo[0] * res + off[0]), float(lo[1] * res + off[1]))
    truth = truth_obstacle_raster(world, corner, shape, res, obstacle_band(cfg))
    counts = cell_counts(truth, known, blocked_w, ever, track_ij - lo, (float(final_ij[0] - lo[0]),
                         float(final_ij[1] - lo[1])), res, phantom_m)
    return asdict(counts)
