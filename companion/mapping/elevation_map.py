"""Rolling elevation map around the vehicle.

Layers, all ``[size, size]`` on a :class:`~companion.mapping.grid.GridSpec` (elevations = -down [m]):

- ``elevation`` / ``elevation_var``: the top surface of the cell and its variance [m, m^2],
- ``ground`` / ``ground_var``: the ground under it (from :mod:`companion.mapping.ground`),
- ``count``: observations fused since the cell was last (re)set; 0 = unknown,
- ``last_update_s``: capture time of the last depth that observed the cell,
- ``ground_view``: the steepest angle below the horizontal the ground was seen at [rad] (see below),
- ``ground_seen_from``: ``[4, size, size]``, the bounding box (north min, north max, east min, east
  max [m]) of the camera positions whose views make the cell's ground estimate (NaN unknown; reset
  with the ground when a measurement replaces it): a check of new depth against the map needs ground
  seen from elsewhere (:meth:`~companion.mapping.costmap.Costmap.ground_up_at`),
- ``hidden``: ground that should have been visible but was not (negative-obstacle cue; uint8, 0,
  ``HIDDEN_SHALLOW`` or ``HIDDEN_STEEP`` of :mod:`companion.mapping.ground`, the worst seen so far),
  cleared when the cell is observed.

Fusion is a scalar Kalman update per cell, ``h += k (z - h)``, ``v = (1 - k) v`` with
``k = v / (v + r)``; a measurement more than ``fusion_gate_sigma`` combined sigma away replaces the
cell (something moved, or the old estimate was wrong). A frame with fewer than
``top_lower_min_points`` points in a cell lowers its top surface only as a fraction
``1 / top_lower_sparse_weight_inv`` of a measurement, and never replaces it (a sparse sample of a
small obstacle often misses its top: such a value is closer to a lower bound than a measurement).
That rule is for a ground vehicle, which must not drive into a low rock; it also ratchets the top of
noisy flat ground upwards (by about twice the noise), so a copter's map, whose only judgement of low
things is whether a landing spot is clear, fuses every frame alike. The ground is its steepest views': ``ground_view`` keeps the steepest angle below the
horizontal at which the camera has seen the cell's ground, and a frame that sees it more than
``ground_view_tol_deg`` shallower leaves the ground alone. A grazing view cannot see into what a
steeper one saw: a ditch seen from a metre is a drop; from three metres only its far wall's rim shows,
a few centimetres below the ground, and the phantoms the network smears over its lip are shallower
still; fused alike, a rover backing away from a ditch watched it fill in until the map offered a
route through it. That rule is a ground vehicle's: a copter looks down steeply from its cruise
height, and its map fuses every view alike (a frame mapped in the instant before the checks refuted
its scale could otherwise stand as a landing spot's steepest view). Every cell's variance grows by
``decay_var_rate_m2_s`` per second of age; above ``unknown_var_m2`` the cell becomes unknown again.
The map re-centres on the vehicle by an integer shift of all layers, keeping the overlap.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError
from companion.mapping.cloud import PointCloud, depth_to_cloud
from companion.mapping.config import MappingConfig
from companion.mapping.grid import GridSpec
from companion.mapping.ground import GroundSegmentation, segment_ground
from companion.types import DepthMap
from companion.vehicle import VehicleConfig

log = logging.getLogger(__name__)

_FLOAT_LAYERS = ("elevation", "elevation_var", "ground", "ground_var", "last_update_s")


@dataclass(frozen=True)
class GroundBelow:
    """The mapped ground within a radius of a point: what a descent decision needs.

    ``known_fraction`` of the disc's cells that are known; ``slope_deg`` of a least-squares plane
    through their ground; ``roughness_m`` the residual std about it; ``max_obstacle_m`` the tallest
    thing above the ground in the disc; ``max_sigma_m`` the largest ground 1-sigma; ``ground_elev_m``
    the mean ground elevation. NaN where nothing is known.
    """

    known_fraction: float
    slope_deg: float
    roughness_m: float
    max_obstacle_m: float
    max_sigma_m: float
    ground_elev_m: float


@numba.njit(cache=True, nogil=True, inline="always")
def _seen_reset(gseen, i, j, cam_n, cam_e):  # pragma: no cover - numba
    gseen[0, i, j] = cam_n
    gseen[1, i, j] = cam_n
    gseen[2, i, j] = cam_e
    gseen[3, i, j] = cam_e


@numba.njit(cache=True, nogil=True)
def _fuse_kernel(elev, evar, gnd, gvar, count, last, hidden, gview, gseen,
                 f_count, f_high, f_sigma, s_ground, s_hidden, stamp, min_var, gate, lower_min_pts,
                 lower_weight_inv, cam_n, cam_e, cam_elev, oi, oj, res, view_tol):  # pragma: no cover
    n0, n1 = elev.shape
    g2 = gate * gate
    for i in range(n0):
        for j in range(n1):
            if f_count[i, j] == 0:
                if s_hidden[i, j] > hidden[i, j]:
                    hidden[i, j] = s_hidden[i, j]
                continue
            s = f_sigma[i, j]
            r = max(s * s, min_var)
            z = f_high[i, j]
            zg = s_ground[i, j]
            hidden[i, j] = 0
            last[i, j] = stamp
            # how steeply the camera looks down at the cell's ground (angle below the horizontal) [rad]
            dn = (oi + i + 0.5) * res - cam_n
            de = (oj + j + 0.5) * res - cam_e
            tv = math.atan2(cam_elev - zg, max(math.sqrt(dn * dn + de * de), 0.5 * res))
            if count[i, j] == 0:
                elev[i, j] = z
                evar[i, j] = r
                gnd[i, j] = zg
                gvar[i, j] = r
                gview[i, j] = tv
                _seen_reset(gseen, i, j, cam_n, cam_e)
                count[i, j] = 1
                continue
            # top surface: S = v + r; reject-and-replace outside the gate. A frame that put only a
            # few points in the cell samples its lower part as often as its top (a small rock, the
            # thin top of a log): a lower value from it counts as 1/lower_weight_inv of a measurement
            # and never replaces the cell, so an occasionally missed top is not averaged away while
            # a phantom seen low frame after frame still sinks; a densely sampled cell lowers (or
            # clears) it as usual
            v = evar[i, j]
            d = z - elev[i, j]
            if d < 0.0 and f_count[i, j] < lower_min_pts:
                rs = r * lower_weight_inv
                k = v / (v + rs)
                elev[i, j] += k * d
                evar[i, j] = (1.0 - k) * v
            elif d * d > g2 * (v + r):
                elev[i, j] = z
                evar[i, j] = r
            else:
                k = v / (v + r)
                elev[i, j] += k * d
                evar[i, j] = (1.0 - k) * v
            v = gvar[i, j]
            d = zg - gnd[i, j]
            if tv < gview[i, j] - view_tol:
                pass  # the ground is its steepest views' (module doc)
            elif d * d > g2 * (v + r):
                gnd[i, j] = zg
                gvar[i, j] = r
                gview[i, j] = tv
                _seen_reset(gseen, i, j, cam_n, cam_e)
            else:
                k = v / (v + r)
                gnd[i, j] += k * d
                gvar[i, j] = (1.0 - k) * v
                gview[i, j] = max(gview[i, j], tv)
                gseen[0, i, j] = min(gseen[0, i, j], cam_n)
                gseen[1, i, j] = max(gseen[1, i, j], cam_n)
                gseen[2, i, j] = min(gseen[2, i, j], cam_e)
                gseen[3, i, j] = max(gseen[3, i, j], cam_e)
            # the ground never lies above the top surface
            if gnd[i, j] > elev[i, j]:
                gnd[i, j] = elev[i, j]
            count[i, j] = min(count[i, j] + 1, 1000000)


@numba.njit(cache=True, nogil=True)
def _decay_kernel(elev, evar, gnd, gvar, count, gseen, add_var, unknown_var):  # pragma: no cover - numba
    n0, n1 = elev.shape
    for i in range(n0):
        for j in range(n1):
            if count[i, j] == 0:
                continue
            evar[i, j] += add_var
            gvar[i, j] += add_var
            if evar[i, j] > unknown_var:
                count[i, j] = 0
                elev[i, j] = np.nan
                gnd[i, j] = np.nan
                evar[i, j] = np.inf
                gvar[i, j] = np.inf
                for k in range(4):
                    gseen[k, i, j] = np.nan


def shift_layer(a: NDArray, di: int, dj: int, fill: float | int | bool) -> NDArray:
    """Content of ``a`` moved so that old cell (i, j) lands at (i - di, j - dj); vacated cells = ``fill``."""
    n0, n1 = a.shape
    out = np.full_like(a, fill)
    if abs(di) >= n0 or abs(dj) >= n1:
        return out
    src_i = slice(max(di, 0), n0 + min(di, 0))
    dst_i = slice(max(-di, 0), n0 + min(-di, 0))
    src_j = slice(max(dj, 0), n1 + min(dj, 0))
    dst_j = slice(max(-dj, 0), n1 + min(-dj, 0))
    out[dst_i, dst_j] = a[src_i, src_j]
    return out


def overhead_cut_m(config: MappingConfig, vehicle: VehicleConfig) -> float:
    """How far above its cell's ground a point is overhead, passed under, not mapped [m] (see
    :class:`ElevationMap`)."""
    if vehicle.kind == "rover":
        return vehicle.height_m + config.overhead_margin_m
    return vehicle.cruise_height_m + 0.5 * vehicle.height_m + config.copter_vertical_clearance_m


class ElevationMap:
    """The rolling map (see the module doc). Not thread-safe: one writer, readers take :meth:`snapshot`."""

    def __init__(self, config: MappingConfig, north_m: float = 0.0, east_m: float = 0.0,
                 vehicle: VehicleConfig | None = None):
        """``vehicle``: points it passes under are not mapped: higher above the ground than its height
        + ``overhead_margin_m`` (rover), or than its cruise height + half its height +
        ``copter_vertical_clearance_m`` (copter: canopies above the flight level; the clearance it keeps
        below, kept above too, since its height over the true ground varies by decimetres: mapped
        ground under grass, the EKF's height, the climb over a rise). None maps everything."""
        config.validate()
        self.config = config
        self.overhead_m = math.inf if vehicle is None else overhead_cut_m(config, vehicle)
        self.hidden_steep_deg = (vehicle or VehicleConfig()).max_slope_deg  # see mapping.ground
        # the sparse-lower-sample rule (module doc) protects a ground vehicle from low rocks
        self.top_lower_min_points = 0 if vehicle is not None and vehicle.kind == "copter" else config.top_lower_min_points
        # the steepest-view rule (module doc) is for a ground vehicle's grazing views; a copter looks
        # down steeply from its cruise height, and its landing spot must follow the newest depth
        copter = vehicle is not None and vehicle.kind == "copter"
        self.ground_view_tol_rad = math.inf if copter else math.radians(config.ground_view_tol_deg)
        n = config.size_cells
        self.grid = GridSpec.centred(north_m, east_m, n, config.resolution_m)
        self.elevation = np.full((n, n), np.nan, dtype=np.float32)
        self.elevation_var = np.full((n, n), np.inf, dtype=np.float32)
        self.ground = np.full((n, n), np.nan, dtype=np.float32)
        self.ground_var = np.full((n, n), np.inf, dtype=np.float32)
        self.count = np.zeros((n, n), dtype=np.int32)
        self.last_update_s = np.full((n, n), -np.inf, dtype=np.float64)
        self.hidden = np.zeros((n, n), dtype=np.uint8)
        self.ground_view = np.full((n, n), -np.inf, dtype=np.float32)  # steepest view of the ground [rad] (module doc)
        self.ground_seen_from = np.full((4, n, n), np.nan, dtype=np.float32)  # viewpoints' box [m] (module doc)
        self.stamp_s = -math.inf  # capture time of the newest depth fused
        self._decay_stamp_s: float | None = None

    # --- geometry -------------------------------------------------------------------------------
    def recenter(self, north_m: float, east_m: float, slack_cells: int = 2) -> bool:
        """Move the map so the vehicle is within ``slack_cells`` of the centre; True if it moved."""
        g = self.grid
        ci, cj = g.cell_of(north_m, east_m)
        c = g.size // 2
        if abs(ci - c) <= slack_cells and abs(cj - c) <= slack_cells:
            return False
        new = GridSpec.centred(north_m, east_m, g.size, g.resolution_m)
        di, dj = new.origin_i - g.origin_i, new.origin_j - g.origin_j
        self.elevation = shift_layer(self.elevation, di, dj, np.nan)
        self.elevation_var = shift_layer(self.elevation_var, di, dj, np.inf)
        self.ground = shift_layer(self.ground, di, dj, np.nan)
        self.ground_var = shift_layer(self.ground_var, di, dj, np.inf)
        self.count = shift_layer(self.count, di, dj, 0)
        self.last_update_s = shift_layer(self.last_update_s, di, dj, -np.inf)
        self.hidden = shift_layer(self.hidden, di, dj, 0)
        self.ground_view = shift_layer(self.ground_view, di, dj, -np.inf)
        self.ground_seen_from = np.stack([shift_layer(a, di, dj, np.nan) for a in self.ground_seen_from])
        self.grid = new
        log.debug("map re-centred by (%d, %d) cells to origin (%d, %d)", di, dj, new.origin_i, new.origin_j)
        return True

    @property
    def known(self) -> NDArray[np.bool_]:
        return self.count > 0

    # --- updates --------------------------------------------------------------------------------
    def decay(self, stamp_s: float) -> None:
        """Grow every known cell's variance by the configured rate x the time since the last decay."""
        if self._decay_stamp_s is None:
            self._decay_stamp_s = stamp_s
            return
        dt = stamp_s - self._decay_stamp_s
        if dt <= 0:
            return
        self._decay_stamp_s = stamp_s
        _decay_kernel(self.elevation, self.elevation_var, self.ground, self.ground_var, self.count,
                      self.ground_seen_from, np.float32(self.config.decay_var_rate_m2_s * dt), np.float32(self.config.unknown_var_m2))

    def fuse(self, seg: GroundSegmentation, stamp_s: float) -> None:
        """Fuse one frame's segmentation (computed on this map's current grid) into the layers."""
        if seg.cells.grid != self.grid:
            raise ContractError(f"segmentation grid {seg.cells.grid} differs from the map grid {self.grid}")
        self.decay(stamp_s)
        c = seg.cells
        cam = seg.camera_ned_m
        _fuse_kernel(self.elevation, self.elevation_var, self.ground, self.ground_var, self.count,
                     self.last_update_s, self.hidden, self.ground_view, self.ground_seen_from, c.count, c.high, c.sigma, seg.ground,
                     seg.hidden, float(stamp_s), np.float32(self.config.min_height_var_m2),
                     np.float32(self.config.fusion_gate_sigma), int(self.top_lower_min_points),
                     np.float32(self.config.top_lower_sparse_weight_inv), float(cam[0]), float(cam[1]),
                     -float(cam[2]), int(self.grid.origin_i), int(self.grid.origin_j), float(self.grid.resolution_m),
                     float(self.ground_view_tol_rad))
        self.stamp_s = max(self.stamp_s, stamp_s)

    def cloud(self, depth: DepthMap) -> PointCloud:
        """``depth`` lifted into the world with this map's settings."""
        cfg = self.config
        return depth_to_cloud(depth, cfg.cloud_stride_px, cfg.min_range_m, cfg.max_range_m, cfg.max_point_sigma_m,
                              cfg.attitude_sigma_rad)

    def segment_cloud(self, cloud: PointCloud) -> GroundSegmentation:
        """Ground split of ``cloud`` on the current grid with this map's settings (no state change)."""
        cfg = self.config
        return segment_ground(cloud, self.grid, cfg.ground_slope_limit_deg, cfg.obstacle_threshold_m,
                              cfg.ground_smoothing, cfg.hidden_range_m, cfg.hidden_min_gap_m,
                              cfg.hidden_spacing_factor, self.overhead_m, self.hidden_steep_deg)

    def segment(self, depth: DepthMap) -> GroundSegmentation:
        """Cloud + ground split of ``depth`` on the current grid (no state change)."""
        return self.segment_cloud(self.cloud(depth))

    def integrate(self, depth: DepthMap, vehicle_ne_m: tuple[float, float] | None = None) -> GroundSegmentation:
        """Re-centre on the vehicle (default: below the camera), then segment and fuse ``depth``."""
        if vehicle_ne_m is None:
            vehicle_ne_m = (float(depth.T_world_cam[0, 3]), float(depth.T_world_cam[1, 3]))
        self.recenter(*vehicle_ne_m)
        seg = self.segment(depth)
        self.fuse(seg, depth.stamp_s)
        return seg

    # --- queries --------------------------------------------------------------------------------
    def obstacle_height(self) -> NDArray[np.float32]:
        """Top surface minus ground [m]; NaN where unknown."""
        return self.elevation - self.ground

    def ground_below(self, north_m: float, east_m: float, radius_m: float) -> GroundBelow:
        """Statistics of the mapped ground within ``radius_m`` of (north_m, east_m); see :class:`GroundBelow`."""
        g = self.grid
        res = g.resolution_m
        ci, cj = g.frac_cell_of(north_m, east_m)
        r = int(math.ceil(radius_m / res))
        i0, i1 = max(int(round(ci)) - r, 0), min(int(round(ci)) + r + 1, g.size)
        j0, j1 = max(int(round(cj)) - r, 0), min(int(round(cj)) + r + 1, g.size)
        nan = float("nan")
        if i1 <= i0 or j1 <= j0:
            return GroundBelow(0.0, nan, nan, nan, nan, nan)
        ii, jj = np.mgrid[i0:i1, j0:j1]
        disc = (ii - ci) ** 2 + (jj - cj) ** 2 <= (radius_m / res) ** 2
        known = disc & (self.count[i0:i1, j0:j1] > 0)
        n_disc = int(disc.sum())
        n_known = int(known.sum())
        if n_known < 3:
            return GroundBelow(n_known / max(n_disc, 1), nan, nan, nan, nan, nan)
        z = self.ground[i0:i1, j0:j1][known].astype(np.float64)
        x = ii[known] * res
        y = jj[known] * res
        # least-squares plane z = a x + b y + c
        A = np.stack([x - x.mean(), y - y.mean(), np.ones_like(x)], axis=1)
        coef, *_ = np.linalg.lstsq(A, z, rcond=None)
        resid = z - A @ coef
        slope = math.degrees(math.atan(math.hypot(coef[0], coef[1])))
        oh = (self.elevation - self.ground)[i0:i1, j0:j1][known]
        sig = np.sqrt(self.ground_var[i0:i1, j0:j1][known])
        return GroundBelow(n_known / n_disc, slope, float(resid.std()), float(np.max(oh)), float(np.max(sig)),
                           float(z.mean()))
