"""Configuration of where goals come from and how the companion tells the ground station."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class MissionConfig:
    autopilot_mission: bool = True  # fly the autopilot's mission (downloaded; again whenever a GCS uploads one) unless a goal or file is given
    fly_here: bool = True  # adopt a ground station's GUIDED destination ("fly here") as the goal
    fence: bool = True  # download the autopilot's fence and plan inside it
    max_range_m: float = 500.0  # a waypoint farther than this from home is refused [m]
    download_retry_s: float = 1.0  # re-send a mission request after this long without an answer [s]
    download_retries: int = 5  # requests per item before a download counts as failed
    own_target_tol_m: float = 1.0  # a GUIDED target this close to one the companion sent (or to the vehicle) is its own [m]
    blocked_report_s: float = 3.0  # no route this long while navigating: "WP n blocked" to the ground station [s]
    health_hz: float = 2.0  # NAMED_VALUE_FLOAT health values rate (0 = off) [Hz]
    obstacle_distance_hz: float = 10.0  # OBSTACLE_DISTANCE rate (0 = off) [Hz]

    def validate(self) -> None:
        for name in ("max_range_m", "download_retry_s", "own_target_tol_m", "blocked_report_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.download_retries < 1:
            raise ValueError(f"download_retries must be >= 1, got {self.download_retries}")
        for name in ("health_hz", "obstacle_distance_hz"):
            if not 0 <= getattr(self, name) <= 50:
                raise ValueError(f"{name} must be in [0, 50] Hz, got {getattr(self, name)}")
