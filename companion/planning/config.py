"""Configuration of the planner and the setpoint stream."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class PlanningConfig:
    replan_hz: float = 5.0  # replanning rate [Hz]
    setpoint_hz: float = 10.0  # setpoint streaming rate [Hz]
    clearance_m: float = 0.3  # clearance margin beyond the footprint [m]
