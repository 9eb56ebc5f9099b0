"""Configuration of the planner and the setpoint stream."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class PlanningConfig:
    replan_hz: float = 5.0  # replanning rate [Hz]
    setpoint_hz: float = 10.0  # setpoint streaming rate [Hz]
    clearance_m: float = 0.3  # clearance margin beyond the footprint [m]
    goal_tolerance_m: float = 0.5  # the goal counts as reached within this distance [m]
    escape_radius_m: float = 2.0  # start/goal inside an obstacle: search this far for a free cell [m]
    smoothing: bool = True  # shortcut the grid path with line-of-sight checks on the costmap
    path_hysteresis: float = 0.3  # extra cost per metre off the previous path: a new route must be this much cheaper to replace it [-]
    lookahead_m: float = 1.5  # carrot distance along the path (pure pursuit) [m]
    min_lookahead_m: float = 0.4  # shortest carrot distance, used where a longer chord would cut through an inflated obstacle [m]
    trusted_sigma_m: float = 0.3  # depth counts as trusted while its 1-sigma stays below this [m]
    stop_margin_m: float = 0.5  # distance kept in reserve beyond latency + braking [m]
    latency_s: float = 0.25  # camera-to-actuation latency assumed by the speed limit [s]
    min_trusted_range_m: float = 0.0  # below this trusted range the speed limit is zero [m]
    max_lateral_accel_m_s2: float = 1.0  # speed at a corner <= sqrt(a_lat x radius) [m/s^2]
    max_climb_m_s: float = 1.0  # copter vertical speed limit [m/s]
    # rover: a heading error beyond this is a turn the car sweeps at its turning radius, checked against the costmap [deg]
    sharp_turn_deg: float = 45.0
    sharp_turn_speed_m_s: float = 0.5  # speed limit through such a turn [m/s]
    stuck_relax_after_s: float = 3.0  # boxed in on a sharp turn this long, a car tries its footprint + recovery_clearance_m [s]
    recovery_clearance_m: float = 0.1  # the margin a boxed-in car's recoveries keep beyond its bare footprint (the map is a few cm off) [m]
    no_route_back_up_after_s: float = 3.0  # rover: the planner finding no route this long, back up along the track [s]
    no_route_back_up_m: float = 2.0  # ... at most this far since the last route (and per blocked sharp turn) [m]
    no_progress_report_s: float = 10.0  # free to move but not 0.5 m further this long: the ground station is told why [s]

    def validate(self) -> None:
        for name in ("replan_hz", "setpoint_hz", "lookahead_m", "trusted_sigma_m", "max_lateral_accel_m_s2",
                     "no_progress_report_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("clearance_m", "stop_margin_m", "latency_s", "escape_radius_m", "path_hysteresis",
                     "sharp_turn_deg", "sharp_turn_speed_m_s", "stuck_relax_after_s", "no_route_back_up_after_s",
                     "no_route_back_up_m", "recovery_clearance_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.recovery_clearance_m > self.clearance_m:
            raise ValueError(f"recovery_clearance_m ({self.recovery_clearance_m}) must not exceed clearance_m "
                             f"({self.clearance_m}): the recoveries relax the margin, never tighten it")
