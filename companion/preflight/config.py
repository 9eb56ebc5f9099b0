"""Thresholds of ``companion preflight`` (the reasoning behind each default: docs/preflight.md)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class PreflightConfig:
    observe_s: float = 8.0  # rates, TIMESYNC rounds and the clock rate are measured over this long [s]
    camera_min_fps: float = 8.0  # with camera.fps 0 (the device default) the camera must deliver at least this [Hz]
    depth_budget_ms: float = 150.0  # median network latency (onnx backend) at most this: depth must stay well inside safety.depth_slow_age_s [ms]
    depth_runs: int = 3  # timed inferences after one untimed warm-up run
    timesync_max_rtt_ms: float = 20.0  # the best TIMESYNC round trip at most this (its half bounds the IMU stamp error) [ms]
    clock_max_offset_s: float = 2.0  # |system clock - the autopilot's UTC (SYSTEM_TIME)| at most this [s]
    clock_max_step_s: float = 0.5  # the system clock may not step against the monotonic clock by more than this during the check [s]
    extrinsics_max_roll_deg: float = 5.0  # the ground's direction in the image within this of what the mounting predicts [deg]
    extrinsics_min_ground_fraction: float = 0.5  # at least this share of the lower image must fit one ground plane [-]
    recording_dir: str = ""  # where recordings go ("" = the directory of mavlink.record_tlog, else $STATE_DIRECTORY, else /var/lib/companion)
    min_free_disk_mb: float = 1024.0  # free space there at least this [MB]

    def validate(self) -> None:
        for name in ("observe_s", "camera_min_fps", "depth_budget_ms", "timesync_max_rtt_ms", "clock_max_offset_s",
                     "clock_max_step_s", "extrinsics_max_roll_deg"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.depth_runs < 1:
            raise ValueError(f"depth_runs must be >= 1, got {self.depth_runs}")
        if not 0 < self.extrinsics_min_ground_fraction <= 1:
            raise ValueError(f"extrinsics_min_ground_fraction must be in (0, 1], got {self.extrinsics_min_ground_fraction}")
        if self.min_free_disk_mb < 0:
            raise ValueError(f"min_free_disk_mb must be >= 0, got {self.min_free_disk_mb}")
