"""Scenario files: YAML in the schema of :mod:`sitl.world.spec`, validated into a :class:`World`."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import yaml

from companion.config import from_dict
from companion.errors import ConfigError
from sitl.world.model import World
from sitl.world.spec import ScenarioSpec

log = logging.getLogger(__name__)


def world_from_dict(data: Any, where: str = "scenario", check_path: bool = True) -> World:
    """Validate a plain mapping (the :meth:`World.to_dict` form) and build the world.

    Raises :class:`ConfigError` naming the offending key for unknown keys, wrong types and bad values,
    and for impossible geometry: a start or goal inside an obstacle, or (``check_path``) no
    collision-free path from start to goal for the vehicle radius.
    """
    spec = from_dict(ScenarioSpec, data, path=where)
    world = World(spec)
    r = spec.vehicle_radius_m
    for what, p in (("start", world.start_ne_m), ("goal", world.goal_ne_m)):
        c = float(world.clearance_m(p[0], p[1]))
        if c < r:
            raise ConfigError(
                f"{where}: {what} ({p[0]:.2f}, {p[1]:.2f}) is {c:.2f} m from an obstacle, closer than "
                f"vehicle_radius_m {r}"
            )
    if check_path and not math.isfinite(world.shortest_path_length_m(r)):
        raise ConfigError(f"{where}: no collision-free path from start to goal for vehicle_radius_m {r}")
    return world


def load_scenario(path: str | Path) -> World:
    """Load a scenario YAML file into a :class:`World` (see :mod:`sitl.world.spec` for the schema)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"cannot read scenario file {p}: {e}") from e
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"scenario file {p} is not valid YAML: {e}") from e
    return world_from_dict(data, where=str(p))


def dump_scenario(world: World) -> str:
    """YAML text of a world, readable by :func:`load_scenario`."""
    return yaml.safe_dump(world.to_dict(), sort_keys=False)
