"""Configuration of depth inference, scale recovery, scale checks and edge masking."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class DepthConfig:
    backend: Literal["onnx", "emulator", "oracle"] = "emulator"  # emulator/oracle exist in simulation only
    model_path: str = ""  # ONNX file of Depth Anything V2 (backend onnx)
    max_range_m: float = 20.0  # depth beyond this is not used [m]
    edge_mask: bool = True  # mask depth discontinuities (Sobel + dilation)
    smoothing: bool = True  # temporal filter on the scale/shift
