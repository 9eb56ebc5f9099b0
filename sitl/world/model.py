"""The :class:`World`: terrain, obstacles, start/goal and the truth queries of the benchmark harness.

Built from a :class:`~sitl.world.spec.ScenarioSpec` (generated or loaded from YAML). All queries are
vectorised numpy/numba over the same packed arrays the renderer intersects (see
:mod:`sitl.world.geometry`), so what the camera sees is what the harness counts.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.config import to_dict as _plain
from companion.errors import ContractError
from sitl.world import geometry as g
from sitl.world.spec import ScenarioSpec

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

HOLE_WALL_M = 0.25  # horizontal width of a hole's or ditch's wall from rim to full depth [m]
TRUNK_BURY_M = 0.5  # trunks continue this far below the ground [m]
ROCK_VISIBLE_FRACTION = 0.75  # share of a rock's vertical axis above its centre's ground


def _as_1d(x: Any, name: str) -> tuple[FloatArray, bool]:
    a = np.asarray(x, dtype=np.float64)
    scalar = a.ndim == 0
    return a.reshape(-1), scalar


def _points3(points_ned: Any) -> FloatArray:
    p = np.ascontiguousarray(np.asarray(points_ned, dtype=np.float64))
    if p.ndim == 1 and p.shape[0] == 3:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ContractError(f"points_ned must be [N, 3] (north, east, down) in metres, got shape {p.shape}")
    return p


def build_terrain_grid(spec: ScenarioSpec) -> tuple[FloatArray, float, float, float]:
    """Heightfield ``down[i, j]`` [m] over the bounds plus margin: waves, then holes and ditches carved in.

    Returns (grid, n0, e0, res): node (i, j) sits at north ``n0 + i res``, east ``e0 + j res``.
    """
    t = spec.terrain
    (nmin, emin), (nmax, emax) = spec.bounds_ne_m
    res = t.resolution_m
    n0 = math.floor((nmin - t.margin_m) / res) * res
    e0 = math.floor((emin - t.margin_m) / res) * res
    ni = int(math.ceil((nmax + t.margin_m - n0) / res)) + 1
    nj = int(math.ceil((emax + t.margin_m - e0) / res)) + 1
    nn = n0 + res * np.arange(ni)[:, None]
    ee = e0 + res * np.arange(nj)[None, :]
    height = np.zeros((ni, nj))
    for w in t.waves:
        a = math.radians(w.direction_deg)
        k = 2 * math.pi / w.wavelength_m
        height += w.amplitude_m * np.sin(k * (math.cos(a) * nn + math.sin(a) * ee) + math.radians(w.phase_deg))
    carve = np.zeros((ni, nj))
    for h in spec.holes:
        dist = np.hypot(nn - h.north_m, ee - h.east_m)
        wall = min(HOLE_WALL_M, 0.5 * h.radius_m)
        carve = np.maximum(carve, h.depth_m * np.clip((h.radius_m - dist) / wall, 0.0, 1.0))
    for d in spec.ditches:
        dist = _seg_dist_grid(nn, ee, d.from_ne_m, d.to_ne_m)
        wall = min(HOLE_WALL_M, 0.5 * d.half_width_m)
        carve = np.maximum(carve, d.depth_m * np.clip((d.half_width_m - dist) / wall, 0.0, 1.0))
    return np.ascontiguousarray(-height + carve), float(n0), float(e0), float(res)


def _seg_dist_grid(nn: FloatArray, ee: FloatArray, a: tuple[float, float], b: tuple[float, float]) -> FloatArray:
    dn, de = b[0] - a[0], b[1] - a[1]
    L2 = dn * dn + de * de
    s = np.clip(((nn - a[0]) * dn + (ee - a[1]) * de) / max(L2, 1e-12), 0.0, 1.0)
    return np.hypot(a[0] + s * dn - nn, a[1] + s * de - ee)


def _normals_grid(grid: FloatArray, res: float) -> NDArray[np.float64]:
    """Unit upward normals ``[ni, nj, 3]`` (NED) at the nodes, from central differences of down."""
    gn = np.gradient(grid, res, axis=0)
    ge = np.gradient(grid, res, axis=1)
    # surface down = h(n, e): F = d - h = 0, grad F = (-h_n, -h_e, 1); upward normal = -(grad F)
    nrm = np.stack([gn, ge, -np.ones_like(grid)], axis=-1)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    return np.ascontiguousarray(nrm)


@dataclass(eq=False)
class World:
    """A scene: terrain, solids, soft patches, start/goal and truth queries.

    Build with :func:`sitl.world.generate_world` or :func:`sitl.world.load_scenario`, or directly
    ``World(spec)``. Attributes after construction:

    - ``start_ne_m``, ``goal_ne_m``: ``[2]`` [m]; ``start_yaw_rad``; ``vehicle_radius_m``;
      ``bounds_ne_m``: ``[[north_min, east_min], [north_max, east_max]]`` [m] (drivable area).
    - obstacle lists from the spec: ``trees``, ``rocks``, ``logs``, ``holes``, ``ditches``, ``grass``.
    - packed geometry (see :mod:`sitl.world.geometry`): ``cyl``, ``sph``, ``cap``, ``hole_arr``,
      ``ditch_arr``, ``grass_arr``; terrain ``grid_down_m`` with ``grid_n0_m``, ``grid_e0_m``,
      ``grid_res_m`` and node normals ``grid_normals``.
    """

    spec: ScenarioSpec
    _path_cache: dict[tuple[float, float], tuple[float, FloatArray]] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        s = self.spec
        self.start_ne_m = np.array([s.start.north_m, s.start.east_m])
        self.goal_ne_m = np.array([s.goal.north_m, s.goal.east_m])
        self.start_yaw_rad = math.radians(s.start.yaw_deg)
        self.vehicle_radius_m = float(s.vehicle_radius_m)
        self.bounds_ne_m = np.array(s.bounds_ne_m, dtype=np.float64)
        self.trees, self.rocks, self.logs = s.trees, s.rocks, s.logs
        self.holes, self.ditches, self.grass = s.holes, s.ditches, s.grass
        self.seed = int(s.seed)

        self.grid_down_m, self.grid_n0_m, self.grid_e0_m, self.grid_res_m = build_terrain_grid(s)
        self.grid_normals = _normals_grid(self.grid_down_m, self.grid_res_m)

        cyl, sph, cap = [], [], []
        for t in s.trees:
            gd = float(self.terrain_down_m(t.north_m, t.east_m))
            cyl.append([t.north_m, t.east_m, t.radius_m, gd - t.height_m, gd + TRUNK_BURY_M])
            if t.canopy_radius_m > 0:
                sph.append([t.north_m, t.east_m, gd - t.height_m, t.canopy_radius_m, t.canopy_half_height_m,
                            g.LABEL_CANOPY])
        for r in s.rocks:
            gd = float(self.terrain_down_m(r.north_m, r.east_m))
            rv = r.height_m / ROCK_VISIBLE_FRACTION
            sph.append([r.north_m, r.east_m, gd - r.height_m + rv, r.radius_m, rv, g.LABEL_ROCK])
        for lg in s.logs:
            d0 = float(self.terrain_down_m(*lg.from_ne_m)) - 0.8 * lg.radius_m
            d1 = float(self.terrain_down_m(*lg.to_ne_m)) - 0.8 * lg.radius_m
            cap.append([lg.from_ne_m[0], lg.from_ne_m[1], d0, lg.to_ne_m[0], lg.to_ne_m[1], d1, lg.radius_m])
        self.cyl = np.array(cyl, dtype=np.float64).reshape(-1, 5)
        self.sph = np.array(sph, dtype=np.float64).reshape(-1, 6)
        self.cap = np.array(cap, dtype=np.float64).reshape(-1, 7)
        self.hole_arr = np.array([[h.north_m, h.east_m, h.radius_m, h.depth_m] for h in s.holes],
                                 dtype=np.float64).reshape(-1, 4)
        self.ditch_arr = np.array(
            [[*d.from_ne_m, *d.to_ne_m, d.half_width_m, d.depth_m] for d in s.ditches], dtype=np.float64
        ).reshape(-1, 6)
        self.grass_arr = np.array([[p.north_m, p.east_m, p.radius_m, p.height_m] for p in s.grass],
                                  dtype=np.float64).reshape(-1, 4)

    # ------------------------------------------------------------------ terrain
    def terrain_down_m(self, north: Any, east: Any) -> Any:
        """Terrain down [m] (NED: ground height is ``-down``) at north/east [m], vectorised (same shapes)."""
        n = np.asarray(north, dtype=np.float64)
        e = np.asarray(east, dtype=np.float64)
        out = g.terrain_down_numpy(n, e, self.grid_down_m, self.grid_n0_m, self.grid_e0_m, self.grid_res_m)
        return float(out) if out.ndim == 0 else out

    def terrain_normal(self, north: Any, east: Any) -> FloatArray:
        """Unit upward terrain normals (NED, down component < 0): ``[..., 3]`` for north/east ``[...]``."""
        n = np.asarray(north, dtype=np.float64)
        e = np.asarray(east, dtype=np.float64)
        comps = [
            g.terrain_down_numpy(n, e, np.ascontiguousarray(self.grid_normals[..., k]), self.grid_n0_m,
                                 self.grid_e0_m, self.grid_res_m)
            for k in range(3)
        ]
        out = np.stack(comps, axis=-1)
        return out / np.linalg.norm(out, axis=-1, keepdims=True)

    def soft_mask(self, north: Any, east: Any) -> Any:
        """True where (north, east) lies in a tall-grass patch (soft: marked, not an obstacle)."""
        n = np.asarray(north, dtype=np.float64)
        e = np.asarray(east, dtype=np.float64)
        out = np.zeros(np.broadcast(n, e).shape, dtype=bool)
        for p in self.grass_arr:
            out |= np.hypot(n - p[0], e - p[1]) <= p[2]
        return bool(out) if out.ndim == 0 else out

    def in_hole(self, north: Any, east: Any) -> Any:
        """True where (north, east) lies inside a hole's or ditch's rim."""
        n = np.asarray(north, dtype=np.float64)
        e = np.asarray(east, dtype=np.float64)
        out = np.zeros(np.broadcast(n, e).shape, dtype=bool)
        for h in self.hole_arr:
            out |= np.hypot(n - h[0], e - h[1]) < h[2]
        for d in self.ditch_arr:
            out |= _seg_dist_grid(n, e, (d[0], d[1]), (d[2], d[3])) < d[4]
        return bool(out) if out.ndim == 0 else out

    # ------------------------------------------------------------------ obstacles
    def clearance_m(self, north: Any, east: Any, down: Any = None) -> Any:
        """Signed distance [m] to the nearest obstacle surface (negative inside); same shape as north.

        ``down is None`` (ground vehicle): horizontal distance from the vertical axis through
        (north, east) to the footprints of trunks, rocks, logs, holes and ditches (canopies overhead
        do not count; negative obstacles do). With ``down`` (a point, e.g. a copter): 3-D distance to
        trunks, canopies, rocks, logs and the terrain (holes are part of the terrain).
        """
        n, scalar = _as_1d(north, "north")
        e, _ = _as_1d(east, "east")
        if n.shape != e.shape:
            raise ContractError(f"north and east must have the same shape, got {n.shape} and {e.shape}")
        if down is None:
            out = g.ground_clearance_kernel(
                np.ascontiguousarray(n), np.ascontiguousarray(e), self.cyl, self.sph, self.cap,
                self.hole_arr, self.ditch_arr, g.LABEL_ROCK,
            )
        else:
            d, _ = _as_1d(down, "down")
            d = np.broadcast_to(d, n.shape)
            p = np.ascontiguousarray(np.stack([n, e, d], axis=1))
            out = self._sdf(p, unsigned=False)
        if scalar:
            return float(out[0])
        return out.reshape(np.shape(north))

    def collides(self, north: Any, east: Any, radius_m: float, down: Any = None) -> Any:
        """True where a footprint of ``radius_m`` [m] (or a ball, with ``down``) touches an obstacle."""
        c = self.clearance_m(north, east, down)
        return bool(c < radius_m) if np.ndim(c) == 0 else c < radius_m

    def _sdf(self, p: FloatArray, unsigned: bool) -> FloatArray:
        return g.sdf_kernel(p, self.cyl, self.sph, self.cap, self.grid_down_m, self.grid_n0_m, self.grid_e0_m,
                            self.grid_res_m, True, unsigned)

    def distance_to_surface_m(self, points_ned: Any) -> FloatArray:
        """Unsigned distance [m] from points ``[N, 3]`` NED to the nearest surface (solids and terrain)."""
        return self._sdf(_points3(points_ned), unsigned=True)

    def is_free(self, points_ned: Any) -> NDArray[np.bool_]:
        """``[N]`` bool: True where a point is outside every solid and above the terrain."""
        p = _points3(points_ned)
        return self._sdf(p, unsigned=False) > 0.0

    # ------------------------------------------------------------------ planning truth
    def shortest_path(self, radius_m: float | None = None, resolution_m: float = 0.1) -> tuple[float, FloatArray]:
        """(length [m], waypoints ``[K, 2]`` north/east) of the shortest collision-free path start -> goal.

        16-connected Dijkstra on an occupancy grid of ``resolution_m`` over the bounds, where a cell
        is free when its ground clearance is >= ``radius_m`` (default: the vehicle radius). Length
        is ``inf`` with empty waypoints when the goal cannot be reached. The 16-neighbourhood keeps
        the length within ~3 % of the true Euclidean shortest path.
        """
        from sitl.world.paths import grid_shortest_path

        r = self.vehicle_radius_m if radius_m is None else float(radius_m)
        key = (r, float(resolution_m))
        if key not in self._path_cache:
            self._path_cache[key] = grid_shortest_path(self, r, resolution_m)
        return self._path_cache[key]

    def shortest_path_length_m(self, radius_m: float | None = None) -> float:
        """Length [m] of the shortest collision-free path for a footprint of ``radius_m`` (inf if none)."""
        return self.shortest_path(radius_m)[0]

    # ------------------------------------------------------------------ export
    def to_dict(self) -> dict[str, Any]:
        """Plain-data scenario (the YAML schema of :mod:`sitl.world.spec`); ``load_scenario`` reads it back."""
        return _plain(self.spec)

    def summary(self) -> dict[str, Any]:
        return {
            "name": self.spec.name,
            "trees": len(self.trees), "rocks": len(self.rocks), "logs": len(self.logs),
            "holes": len(self.holes), "ditches": len(self.ditches), "grass": len(self.grass),
            "straight_m": float(np.linalg.norm(self.goal_ne_m - self.start_ne_m)),
        }
