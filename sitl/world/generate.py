"""Procedural scenes from (scenario, difficulty, seed), in the spirit of staged forest benchmarks.

- ``easy``: sparse trees, a few rocks, gentle relief.
- ``medium``: denser trees, rocks, fallen logs, holes, a ditch, tall-grass patches, rolling relief.
- ``hard``: dense trees, many rocks and small clutter, more logs, holes and ditches, steeper relief.

Families: ``forest`` (trees with canopies) and ``meadow`` (no trees, the rest as in ``forest``).
Start at the origin, goal 40-60 m away roughly north; both kept clear. Every scene is checked for a
path for a 0.35 m footprint (see :meth:`World.shortest_path_length_m`); if there is none, the scene is
redrawn a few times and finally a corridor along the straight line is cleared.
"""

from __future__ import annotations

import logging
import math
import zlib
from dataclasses import dataclass, replace

import numpy as np

from companion.errors import ConfigError
from sitl.world.model import World
from sitl.world.spec import Ditch, Grass, Hole, Log, Pose2D, Rock, ScenarioSpec, TerrainSpec, Tree, Wave


MIN_SOLID_HEIGHT_M = 0.2  # no generated obstacle is lower than this [m]
log = logging.getLogger(__name__)

SCENARIOS = ("forest", "meadow")
DIFFICULTIES = ("easy", "medium", "hard")
FEASIBLE_RADIUS_M = 0.35  # every generated scene has a path for this footprint radius [m]
KEEP_CLEAR_M = 2.5  # no obstacle within this distance of the start or the goal [m]


@dataclass(frozen=True)
class _Level:
    tree_density_m2: float  # trees per square metre
    tree_spacing_m: float  # minimum trunk spacing [m]
    rock_density_m2: float
    clutter_density_m2: float  # small rocks
    log_density_m2: float
    holes: int
    ditches: int
    grass: int
    relief_m: float  # amplitude of the largest wave [m]
    clearings: int


_LEVELS = {
    "easy": _Level(0.025, 3.0, 0.004, 0.0, 0.0, 0, 0, 0, 0.25, 2),
    "medium": _Level(0.05, 2.0, 0.008, 0.004, 0.003, 2, 1, 3, 0.45, 1),
    "hard": _Level(0.085, 1.6, 0.012, 0.02, 0.006, 4, 2, 5, 0.7, 1),
}


def _far_from(n: float, e: float, pts: list[tuple[float, float]], d: float) -> bool:
    return all((n - a) ** 2 + (e - b) ** 2 >= d * d for a, b in pts)


def _draw(scenario: str, difficulty: str, seed: int, attempt: int) -> ScenarioSpec:
    lv = _LEVELS[difficulty]
    rng = np.random.default_rng([seed, zlib.crc32(scenario.encode()), DIFFICULTIES.index(difficulty), attempt])
    length = rng.uniform(40.0, 60.0)
    goal = (length, rng.uniform(-5.0, 5.0))
    start = (0.0, 0.0)
    bounds = ((-5.0, -15.0), (length + 5.0, 15.0))
    margin = 15.0
    waves = tuple(
        Wave(amplitude_m=float(lv.relief_m * f), wavelength_m=float(wl), direction_deg=float(rng.uniform(0, 360)),
             phase_deg=float(rng.uniform(0, 360)))
        for f, wl in ((1.0, rng.uniform(25, 45)), (0.5, rng.uniform(12, 20)), (0.25, rng.uniform(6, 10)))
    )
    (nmin, emin), (nmax, emax) = bounds
    # scenery covers the margin too, so the camera sees a forest up to the horizon
    sn0, se0, sn1, se1 = nmin - margin, emin - margin, nmax + margin, emax + margin
    area = (sn1 - sn0) * (se1 - se0)
    keep = [start, goal]
    clearings = [(float(rng.uniform(nmin + 5, nmax - 5)), float(rng.uniform(emin + 3, emax - 3)),
                  float(rng.uniform(3.0, 5.0))) for _ in range(lv.clearings)]

    def ok_ground(n: float, e: float, r: float) -> bool:
        return _far_from(n, e, keep, KEEP_CLEAR_M + r)

    trunk_pts: list[tuple[float, float]] = []
    reserved: list[tuple[float, float, float]] = []  # footprint points (n, e, r) trees avoid

    def scatter(count: int, make) -> list:  # type: ignore[no-untyped-def]
        """Up to ``count`` objects from ``make(n, e) -> (object, footprint points, footprint radius [m])``.

        An object is kept when every footprint point is clear of the start, the goal and the trunks.
        """
        out = []
        for _ in range(count * 6):
            if len(out) >= count:
                break
            n, e = float(rng.uniform(nmin, nmax)), float(rng.uniform(emin, emax))
            obj, pts, r = make(n, e)
            if all(ok_ground(a, b, r) and _far_from(a, b, trunk_pts, r + 0.6)
                   and all((a - x) ** 2 + (b - y) ** 2 >= (c + r + 0.3) ** 2 for x, y, c in reserved)
                   for a, b in pts):
                out.append(obj)
        return out

    def seg_points(a: tuple[float, float], b: tuple[float, float]) -> list[tuple[float, float]]:
        k = max(2, int(math.hypot(b[0] - a[0], b[1] - a[1]) / 0.5) + 1)
        return [(a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1])) for s in np.linspace(0.0, 1.0, k)]

    def make_hole(n: float, e: float) -> tuple[Hole, list[tuple[float, float]], float]:
        r = float(rng.uniform(0.5, 1.2))
        return Hole(n, e, r, float(rng.uniform(0.3, 0.8))), [(n, e)], r

    holes = scatter(lv.holes, make_hole)

    def make_ditch(n: float, e: float) -> tuple[Ditch, list[tuple[float, float]], float]:
        half = 0.5 * float(rng.uniform(4.0, 10.0))
        a = math.pi / 2 + float(rng.uniform(-0.5, 0.5))  # roughly across the start-goal line
        dn, de = half * math.cos(a), half * math.sin(a)
        d = Ditch((n - dn, e - de), (n + dn, e + de), float(rng.uniform(0.4, 0.8)), float(rng.uniform(0.3, 0.7)))
        return d, seg_points(d.from_ne_m, d.to_ne_m), d.half_width_m

    ditches = scatter(lv.ditches, make_ditch)
    for obj in list(holes) + list(ditches):
        if isinstance(obj, Hole):
            reserved.append((obj.north_m, obj.east_m, obj.radius_m))
        else:
            reserved.extend((a, b, obj.half_width_m) for a, b in seg_points(obj.from_ne_m, obj.to_ne_m))

    trees: list[Tree] = []
    if scenario == "forest":
        for _ in range(int(lv.tree_density_m2 * area * 1.6)):
            if len(trees) >= int(lv.tree_density_m2 * area):
                break
            n, e = float(rng.uniform(sn0, sn1)), float(rng.uniform(se0, se1))
            r = float(rng.uniform(0.12, 0.35))
            if not ok_ground(n, e, r) or not _far_from(n, e, trunk_pts, lv.tree_spacing_m):
                continue
            if any((n - a) ** 2 + (e - b) ** 2 < c * c for a, b, c in clearings):
                continue
            if any((n - a) ** 2 + (e - b) ** 2 < (c + r + 0.6) ** 2 for a, b, c in reserved):
                continue
            h = float(rng.uniform(6.0, 14.0))
            ch = float(rng.uniform(1.5, min(3.5, h - 3.0)))
            trees.append(Tree(n, e, r, h, float(rng.uniform(1.5, 3.0)), ch))
            trunk_pts.append((n, e))

    def rock_maker(r_min: float, r_max: float, h_min: float, h_max: float):  # type: ignore[no-untyped-def]
        def make(n: float, e: float) -> tuple[Rock, list[tuple[float, float]], float]:
            r = float(rng.uniform(r_min, r_max))
            # every rock stands at least MIN_SOLID_HEIGHT_M tall: lower ones would be driven over
            # (the rover's step limit is 0.15 m) yet still count as collisions in the truth
            h = max(MIN_SOLID_HEIGHT_M, float(rng.uniform(h_min, h_max) * r))
            return Rock(n, e, r, h), [(n, e)], r
        return make

    drive_area = (nmax - nmin) * (emax - emin)
    rocks = scatter(int(round(lv.rock_density_m2 * drive_area)), rock_maker(0.3, 0.9, 0.4, 0.9))
    rocks += scatter(int(round(lv.clutter_density_m2 * drive_area)), rock_maker(0.12, 0.28, 0.5, 0.9))

    def make_log(n: float, e: float) -> tuple[Log, list[tuple[float, float]], float]:
        half = 0.5 * float(rng.uniform(2.0, 5.0))
        a = float(rng.uniform(0, math.pi))
        dn, de = half * math.cos(a), half * math.sin(a)
        lg = Log((n - dn, e - de), (n + dn, e + de), float(rng.uniform(0.12, 0.3)))
        return lg, seg_points(lg.from_ne_m, lg.to_ne_m), lg.radius_m

    logs = scatter(int(round(lv.log_density_m2 * drive_area)), make_log)

    grass = [Grass(float(rng.uniform(nmin, nmax)), float(rng.uniform(emin, emax)), float(rng.uniform(1.5, 4.0)),
                   float(rng.uniform(0.3, 0.9))) for _ in range(lv.grass)]
    yaw = math.degrees(math.atan2(goal[1] - start[1], goal[0] - start[0]))
    return ScenarioSpec(
        name=f"{scenario}-{difficulty}-{seed}", scenario=scenario, difficulty=difficulty, seed=seed,
        vehicle_radius_m=FEASIBLE_RADIUS_M, bounds_ne_m=bounds, start=Pose2D(start[0], start[1], yaw),
        goal=Pose2D(goal[0], goal[1], 0.0), terrain=TerrainSpec(resolution_m=0.25, margin_m=margin, waves=waves),
        trees=tuple(trees), rocks=tuple(rocks), logs=tuple(logs), holes=tuple(holes), ditches=tuple(ditches),
        grass=tuple(grass),
    )


def _clear_corridor(spec: ScenarioSpec, half_width_m: float) -> ScenarioSpec:
    """Remove every ground obstacle whose footprint comes within ``half_width_m`` of the start-goal line."""
    a = (spec.start.north_m, spec.start.east_m)
    b = (spec.goal.north_m, spec.goal.east_m)

    def dseg(p: tuple[float, float], q: tuple[float, float] | None = None) -> float:
        # distance between the start-goal segment and a point (or a short segment p-q, sampled)
        pts = [p] if q is None else [(p[0] + s * (q[0] - p[0]), p[1] + s * (q[1] - p[1])) for s in np.linspace(0, 1, 21)]
        best = math.inf
        for pn, pe in pts:
            dn, de = b[0] - a[0], b[1] - a[1]
            s = min(max(((pn - a[0]) * dn + (pe - a[1]) * de) / (dn * dn + de * de), 0.0), 1.0)
            best = min(best, math.hypot(a[0] + s * dn - pn, a[1] + s * de - pe))
        return best

    w = half_width_m
    return replace(
        spec,
        trees=tuple(t for t in spec.trees if dseg((t.north_m, t.east_m)) > w + t.radius_m),
        rocks=tuple(r for r in spec.rocks if dseg((r.north_m, r.east_m)) > w + r.radius_m),
        logs=tuple(lg for lg in spec.logs if dseg(lg.from_ne_m, lg.to_ne_m) > w + lg.radius_m),
        holes=tuple(h for h in spec.holes if dseg((h.north_m, h.east_m)) > w + h.radius_m),
        ditches=tuple(d for d in spec.ditches if dseg(d.from_ne_m, d.to_ne_m) > w + d.half_width_m),
    )


def generate_world(scenario: str = "forest", difficulty: str = "medium", seed: int = 0) -> World:
    """A procedural :class:`World`; the same arguments always give the same world.

    Raises :class:`ConfigError` for an unknown scenario or difficulty.
    """
    if scenario not in SCENARIOS:
        raise ConfigError(f"scenario must be one of {list(SCENARIOS)}, got {scenario!r}")
    if difficulty not in DIFFICULTIES:
        raise ConfigError(f"difficulty must be one of {list(DIFFICULTIES)}, got {difficulty!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    for attempt in range(4):
        world = World(_draw(scenario, difficulty, seed, attempt))
        length = world.shortest_path_length_m(FEASIBLE_RADIUS_M)
        if math.isfinite(length):
            log.debug("world %s: path %.1f m (attempt %d)", world.spec.name, length, attempt)
            return world
        log.info("world %s attempt %d has no path for r=%.2f m; redrawing", world.spec.name, attempt,
                 FEASIBLE_RADIUS_M)
    world = World(_clear_corridor(world.spec, FEASIBLE_RADIUS_M + 0.3))
    if not math.isfinite(world.shortest_path_length_m(FEASIBLE_RADIUS_M)):  # pragma: no cover - by construction
        raise ConfigError(f"could not make {world.spec.name} feasible")
    return world
