"""Configuration of the metric-odometry source (VIO or EKF-pose triangulation)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class VioConfig:
    source: Literal["vio", "ekf"] = "vio"  # vio: visual-inertial estimator; ekf: triangulate from EKF poses
    max_features: int = 200  # tracked corners per frame
