"""The mapping stage as one object: depth in, costmap out (what the daemon loop calls per frame).

``Mapper.update(depth, vehicle_ned_m)`` re-centres the rolling map on the vehicle, lifts the depth
into a cloud, splits ground from obstacles, fuses the frame, assesses traversability and builds the
inflated costmap. It keeps per-stage CPU milliseconds of the last update in ``timings_ms``.
"""

from __future__ import annotations

import logging
import time

from companion.mapping.config import MappingConfig
from companion.mapping.costmap import Costmap, build_costmap
from companion.mapping.elevation_map import ElevationMap, GroundBelow
from companion.mapping.traversability import Traversability, assess
from companion.types import DepthMap
from companion.vehicle import VehicleConfig

log = logging.getLogger(__name__)


class Mapper:
    """Rolling elevation map + costmap for one vehicle. One writer thread; readers take ``costmap``."""

    def __init__(self, config: MappingConfig, vehicle: VehicleConfig, clearance_m: float,
                 north_m: float = 0.0, east_m: float = 0.0):
        config.validate()
        vehicle.validate()
        self.config = config
        self.vehicle = vehicle
        self.clearance_m = float(clearance_m)
        self.map = ElevationMap(config, north_m, east_m, vehicle)
        self.costmap: Costmap | None = None
        self.traversability: Traversability | None = None
        self.timings_ms: dict[str, float] = {}

    def update(self, depth: DepthMap, vehicle_ned_m: tuple[float, float, float]) -> Costmap:
        """Fuse ``depth`` (metric, world frame via its ``T_world_cam``) and rebuild the costmap.

        The costmap's ``stamp_s`` is the depth's capture time (the gate judges map freshness by it).
        """
        cfg = self.config
        t0 = time.thread_time()
        self.map.recenter(float(vehicle_ned_m[0]), float(vehicle_ned_m[1]))
        cloud = self.map.cloud(depth)
        t1 = time.thread_time()
        seg = self.map.segment_cloud(cloud)
        t2 = time.thread_time()
        self.map.fuse(seg, depth.stamp_s)
        t3 = time.thread_time()
        ne = (float(vehicle_ned_m[0]), float(vehicle_ned_m[1]))
        self.traversability = assess(self.map, self.vehicle, ne)
        self.costmap = build_costmap(self.traversability, self.map.stamp_s, self.vehicle.footprint_radius_m,
                                     self.clearance_m, cfg.sigma_inflation_k, cfg.inflation_decay_m,
                                     cfg.inflation_weight, stop_before_hidden=self.vehicle.kind == "rover",
                                     ground_seen_from=self.map.ground_seen_from.copy())
        t4 = time.thread_time()
        self.timings_ms = {"cloud": (t1 - t0) * 1e3, "ground": (t2 - t1) * 1e3, "map": (t3 - t2) * 1e3,
                           "costmap": (t4 - t3) * 1e3, "points": float(len(cloud))}
        return self.costmap

    def ground_below(self, north_m: float, east_m: float, radius_m: float) -> GroundBelow:
        """Mapped ground under a point (for the gate's descent check)."""
        return self.map.ground_below(north_m, east_m, radius_m)
