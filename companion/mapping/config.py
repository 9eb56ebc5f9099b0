"""Configuration of the elevation map, traversability and costmap."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class MappingConfig:
    resolution_m: float = 0.2  # cell size [m]
    size_m: float = 40.0  # side of the rolling square map [m]
