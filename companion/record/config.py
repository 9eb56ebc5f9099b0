"""Configuration of the recorder (the ``record`` section)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class RecordConfig:
    enabled: bool = False  # write an MCAP recording of what the daemon consumed and decided
    directory: str = "recordings"  # where the numbered files go (relative: to the working directory)
    max_file_mb: float = 256.0  # a file is closed and the next one started past this size [MB]
    max_file_s: float = 600.0  # ... or past this long [s]
    max_files: int = 20  # the oldest files of this directory are deleted beyond this many [-]
    min_free_mb: float = 1024.0  # recording stops (with a warning) when the disk has less free [MB]
    flush_period_s: float = 1.0  # chunks are closed and written at least this often: what a SIGKILL can lose [s]
    queue_mb: float = 64.0  # messages waiting for the writer thread beyond this are dropped (counted) [MB]
    camera: bool = True  # every camera frame, compressed, with its capture stamp
    image_format: Literal["jpeg", "png"] = "jpeg"  # camera frame compression
    jpeg_quality: int = 80  # JPEG quality 1-100 [-]
    input_depth: Literal["float32", "float16", "off"] = "float32"  # the network's relative depth of every
    # processed frame (float32: replay is exact; float16: half the size, replay approximate; off: no replay)
    depth_map_hz: float = 1.0  # the metric depth computed, at most this often (0 = never) [Hz]
    costmap_hz: float = 1.0  # the costmap as a grid, at most this often (0 = never) [Hz]
    mavlink: bool = True  # every MAVLink frame received, raw

    def validate(self) -> None:
        for name in ("max_file_mb", "max_file_s", "flush_period_s", "queue_mb"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.max_files < 1:
            raise ValueError(f"max_files must be >= 1, got {self.max_files}")
        if self.min_free_mb < 0:
            raise ValueError(f"min_free_mb must be >= 0, got {self.min_free_mb}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be 1..100, got {self.jpeg_quality}")
        for name in ("depth_map_hz", "costmap_hz"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.directory:
            raise ValueError("directory must not be empty")
