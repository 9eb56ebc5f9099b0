"""Configuration of the safety gate."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SafetyConfig:
    depth_max_age_s: float = 0.5  # depth older than this is stale [s]
    pose_max_age_s: float = 0.3  # pose older than this is stale [s]
