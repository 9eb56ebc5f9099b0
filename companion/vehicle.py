"""What the daemon knows about the vehicle it rides on (from config, never from the simulator)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class VehicleConfig:
    kind: Literal["rover", "copter"] = "rover"  # vehicle class; picks modes, limits and the hold action
    footprint_radius_m: float = 0.35  # radius of a circle enclosing the vehicle [m]
    max_speed_m_s: float = 2.0  # cruise speed limit [m/s]
    max_accel_m_s2: float = 1.5  # braking deceleration the autopilot achieves [m/s^2]
    max_step_m: float = 0.15  # highest step the vehicle drives over (rover) [m]
    max_slope_deg: float = 20.0  # steepest traversable slope (rover) [deg]
    turning_radius_m: float = 0.8  # minimum turning radius (rover) [m]
    cruise_height_m: float = 3.0  # flight height above mapped ground (copter) [m]
    height_m: float = 0.8  # top of the vehicle above the ground (rover: what it can pass under) [m]

    def validate(self) -> None:
        for name in ("footprint_radius_m", "max_speed_m_s", "max_accel_m_s2", "cruise_height_m"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
