"""Scenario schema: the plain description of a world, loaded from YAML or produced by the generator.

A scenario file is one YAML mapping with the keys of :class:`ScenarioSpec` (every key optional
except where noted; unknown keys are rejected with the dotted path of the offender). Lengths in
metres, angles in degrees, positions in the world frame (local NED: north, east). Heights are above
the local terrain, so objects follow the ground. Example: ``sitl/world/scenarios/example.yaml``.

.. code-block:: yaml

    name: example                       # free text
    seed: 0                             # texture seed of the renderer
    vehicle_radius_m: 0.35              # footprint radius used for the feasibility check
    bounds_ne_m: [[-5, -15], [55, 15]]  # drivable area [[north_min, east_min], [north_max, east_max]]
    start: {north_m: 0, east_m: 0, yaw_deg: 0}
    goal: {north_m: 50, east_m: 0}
    terrain:
      resolution_m: 0.25                # heightfield cell [m]
      margin_m: 15                      # terrain (and scenery) beyond the bounds [m]
      waves:                            # height = sum of amplitude * sin(2 pi x / wavelength + phase)
        - {amplitude_m: 0.4, wavelength_m: 25, direction_deg: 30, phase_deg: 0}
    trees:   [{north_m: 10, east_m: 2, radius_m: 0.2, height_m: 8,
               canopy_radius_m: 2.0, canopy_half_height_m: 2.5}]   # canopy_radius_m 0 = no canopy
    rocks:   [{north_m: 20, east_m: -1, radius_m: 0.6, height_m: 0.5}]
    logs:    [{from_ne_m: [30, -3], to_ne_m: [31, 1], radius_m: 0.25}]
    holes:   [{north_m: 25, east_m: 3, radius_m: 0.8, depth_m: 0.6}]
    ditches: [{from_ne_m: [40, -8], to_ne_m: [40, -2], half_width_m: 0.6, depth_m: 0.5}]
    grass:   [{north_m: 15, east_m: -4, radius_m: 2.5, height_m: 0.6}]   # soft: marked, not solid

Impossible geometry (non-positive sizes, canopies reaching down to a rover's height, a start or goal
outside the bounds or inside an obstacle, no path from start to goal) is rejected by
:func:`sitl.world.load_scenario` with a :class:`companion.errors.ConfigError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

CANOPY_MIN_CLEARANCE_M = 1.5  # canopies must stay this far above the ground [m] (overhead, not ground obstacles)


def _positive(**kw: float) -> None:
    for k, v in kw.items():
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{k} must be > 0, got {v}")


def _finite(**kw: float) -> None:
    for k, v in kw.items():
        if not math.isfinite(v):
            raise ValueError(f"{k} must be finite, got {v}")


@dataclass(frozen=True)
class Wave:
    amplitude_m: float = 0.0  # half peak-to-peak height [m]
    wavelength_m: float = 20.0  # spatial period [m]
    direction_deg: float = 0.0  # direction of the wave vector, from north towards east [deg]
    phase_deg: float = 0.0  # phase offset [deg]

    def validate(self) -> None:
        _finite(amplitude_m=self.amplitude_m, direction_deg=self.direction_deg, phase_deg=self.phase_deg)
        if self.amplitude_m < 0:
            raise ValueError(f"amplitude_m must be >= 0, got {self.amplitude_m}")
        _positive(wavelength_m=self.wavelength_m)
        if self.amplitude_m * 2 * math.pi / self.wavelength_m > 0.6:
            raise ValueError(
                f"wave too steep: slope {self.amplitude_m * 2 * math.pi / self.wavelength_m:.2f} > 0.6 "
                f"(amplitude_m={self.amplitude_m}, wavelength_m={self.wavelength_m})"
            )


@dataclass(frozen=True)
class TerrainSpec:
    resolution_m: float = 0.25  # heightfield cell [m]
    margin_m: float = 15.0  # terrain and scenery beyond the drivable bounds [m]
    waves: tuple[Wave, ...] = ()  # smooth relief, summed

    def validate(self) -> None:
        if not (0.05 <= self.resolution_m <= 2.0):
            raise ValueError(f"resolution_m must be in [0.05, 2] m, got {self.resolution_m}")
        if not (0.0 <= self.margin_m <= 100.0):
            raise ValueError(f"margin_m must be in [0, 100] m, got {self.margin_m}")


@dataclass(frozen=True)
class Pose2D:
    north_m: float = 0.0
    east_m: float = 0.0
    yaw_deg: float = 0.0  # heading, from north towards east [deg] (ignored for the goal)

    def validate(self) -> None:
        _finite(north_m=self.north_m, east_m=self.east_m, yaw_deg=self.yaw_deg)


@dataclass(frozen=True)
class Tree:
    north_m: float
    east_m: float
    radius_m: float = 0.2  # trunk radius [m]
    height_m: float = 8.0  # trunk top above ground [m] (also the canopy centre)
    canopy_radius_m: float = 0.0  # horizontal semi-axis of the canopy spheroid [m]; 0 = no canopy
    canopy_half_height_m: float = 0.0  # vertical semi-axis of the canopy [m]

    def validate(self) -> None:
        _finite(north_m=self.north_m, east_m=self.east_m)
        _positive(radius_m=self.radius_m, height_m=self.height_m)
        if self.canopy_radius_m < 0 or self.canopy_half_height_m < 0:
            raise ValueError("canopy_radius_m and canopy_half_height_m must be >= 0")
        if self.canopy_radius_m > 0:
            _positive(canopy_half_height_m=self.canopy_half_height_m)
            if self.canopy_radius_m <= self.radius_m:
                raise ValueError(
                    f"canopy_radius_m {self.canopy_radius_m} must exceed the trunk radius_m {self.radius_m}"
                )
            low = self.height_m - self.canopy_half_height_m
            if low < CANOPY_MIN_CLEARANCE_M:
                raise ValueError(
                    f"canopy reaches down to {low:.2f} m above ground; it must stay above "
                    f"{CANOPY_MIN_CLEARANCE_M} m (height_m - canopy_half_height_m)"
                )


@dataclass(frozen=True)
class Rock:
    north_m: float
    east_m: float
    radius_m: float = 0.5  # horizontal semi-axis [m]
    height_m: float = 0.4  # top above ground [m]

    def validate(self) -> None:
        _finite(north_m=self.north_m, east_m=self.east_m)
        _positive(radius_m=self.radius_m, height_m=self.height_m)


@dataclass(frozen=True)
class Log:
    from_ne_m: tuple[float, float]
    to_ne_m: tuple[float, float]
    radius_m: float = 0.2  # [m]

    def validate(self) -> None:
        _finite(n0=self.from_ne_m[0], e0=self.from_ne_m[1], n1=self.to_ne_m[0], e1=self.to_ne_m[1])
        _positive(radius_m=self.radius_m)
        if math.hypot(self.to_ne_m[0] - self.from_ne_m[0], self.to_ne_m[1] - self.from_ne_m[1]) < 0.1:
            raise ValueError(f"log from {self.from_ne_m} to {self.to_ne_m} is shorter than 0.1 m")


@dataclass(frozen=True)
class Hole:
    north_m: float
    east_m: float
    radius_m: float = 0.8  # rim radius [m]
    depth_m: float = 0.5  # below the surrounding ground [m]

    def validate(self) -> None:
        _finite(north_m=self.north_m, east_m=self.east_m)
        _positive(radius_m=self.radius_m, depth_m=self.depth_m)


@dataclass(frozen=True)
class Ditch:
    from_ne_m: tuple[float, float]
    to_ne_m: tuple[float, float]
    half_width_m: float = 0.6  # rim half width [m]
    depth_m: float = 0.5  # [m]

    def validate(self) -> None:
        _finite(n0=self.from_ne_m[0], e0=self.from_ne_m[1], n1=self.to_ne_m[0], e1=self.to_ne_m[1])
        _positive(half_width_m=self.half_width_m, depth_m=self.depth_m)


@dataclass(frozen=True)
class Grass:
    north_m: float
    east_m: float
    radius_m: float = 2.0  # patch radius [m]
    height_m: float = 0.5  # stalk height [m] (for traversability; not solid)

    def validate(self) -> None:
        _finite(north_m=self.north_m, east_m=self.east_m)
        _positive(radius_m=self.radius_m, height_m=self.height_m)


@dataclass(frozen=True)
class ScenarioSpec:
    name: str = "scenario"  # free text
    scenario: str = "custom"  # family it came from (forest, ...)
    difficulty: str = "custom"  # easy / medium / hard / custom
    seed: int = 0  # texture seed of the renderer (and the generator's seed when generated)
    vehicle_radius_m: float = 0.35  # footprint radius [m]
    bounds_ne_m: tuple[tuple[float, float], tuple[float, float]] = ((-5.0, -15.0), (55.0, 15.0))
    start: Pose2D = field(default_factory=Pose2D)
    goal: Pose2D = field(default_factory=lambda: Pose2D(50.0, 0.0))
    terrain: TerrainSpec = field(default_factory=TerrainSpec)
    trees: tuple[Tree, ...] = ()
    rocks: tuple[Rock, ...] = ()
    logs: tuple[Log, ...] = ()
    holes: tuple[Hole, ...] = ()
    ditches: tuple[Ditch, ...] = ()
    grass: tuple[Grass, ...] = ()

    def validate(self) -> None:
        _positive(vehicle_radius_m=self.vehicle_radius_m)
        (nmin, emin), (nmax, emax) = self.bounds_ne_m
        _finite(nmin=nmin, emin=emin, nmax=nmax, emax=emax)
        if not (nmax - nmin >= 2 and emax - emin >= 2):
            raise ValueError(
                f"bounds_ne_m must be [[north_min, east_min], [north_max, east_max]] at least 2 m wide, "
                f"got {self.bounds_ne_m}"
            )
        if (nmax - nmin) * (emax - emin) > 400.0 * 400.0:
            raise ValueError(f"bounds_ne_m larger than 400 m x 400 m: {self.bounds_ne_m}")
        for what, p in (("start", self.start), ("goal", self.goal)):
            if not (nmin <= p.north_m <= nmax and emin <= p.east_m <= emax):
                raise ValueError(f"{what} ({p.north_m}, {p.east_m}) lies outside bounds_ne_m {self.bounds_ne_m}")
        if math.hypot(self.goal.north_m - self.start.north_m, self.goal.east_m - self.start.east_m) < 1.0:
            raise ValueError("goal must be at least 1 m from the start")
