"""What the ground station sees of the companion besides STATUSTEXT: health values to graph
(NAMED_VALUE_FLOAT) and the obstacles around the vehicle (OBSTACLE_DISTANCE).

OBSTACLE_DISTANCE conventions (MAVLink common.xml; ArduPilot's proximity backend PRXn_TYPE 2):
``distances[72]`` in cm, sector ``k`` at ``angle_offset + k * increment_f`` degrees clockwise from
the vehicle's front (``frame`` MAV_FRAME_BODY_FRD; ArduPilot ignores the frame and always reads
body angles), ``min_distance`` / ``max_distance`` in cm; a sector with no obstacle within range is
``max_distance + 1`` ("no obstacle"), one the companion has no knowledge of is UINT16_MAX
("unknown"): ArduPilot skips both (and 0, and anything outside min/max), and counts the message
stale after 0.5 s, so it is sent at about 10 Hz.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError

MAV_DISTANCE_SENSOR_UNKNOWN = 4
MAV_FRAME_BODY_FRD = 12
UINT16_MAX = 65535
NAMED_VALUE_MAX_CHARS = 10


def obstacle_distance_fields(distances_m: NDArray[np.float64], min_range_m: float, max_range_m: float,
                             time_usec: int) -> dict[str, Any]:
    """OBSTACLE_DISTANCE fields from per-sector distances [m] (``inf`` free, ``nan`` unknown; 72 sectors)."""
    d = np.asarray(distances_m, dtype=np.float64)
    if d.shape != (72,):
        raise ContractError(f"OBSTACLE_DISTANCE needs 72 sectors, got {d.shape}")
    if not 0 <= min_range_m < max_range_m <= 650.0:
        raise ContractError(f"ranges must be 0 <= min < max <= 650 m, got {min_range_m}, {max_range_m}")
    min_cm, max_cm = int(round(min_range_m * 100)), int(round(max_range_m * 100))
    cm = np.full(72, UINT16_MAX, dtype=np.int64)
    free = np.isinf(d)
    cm[free] = max_cm + 1
    hit = np.isfinite(d)
    cm[hit] = np.clip(np.round(d[hit] * 100), min_cm, max_cm)
    return dict(time_usec=int(time_usec), sensor_type=MAV_DISTANCE_SENSOR_UNKNOWN, distances=[int(v) for v in cm],
                increment=5, min_distance=min_cm, max_distance=max_cm, increment_f=5.0, angle_offset=0.0,
                frame=MAV_FRAME_BODY_FRD)


def send_obstacle_distance(link: Any, distances_m: NDArray[np.float64], min_range_m: float, max_range_m: float,
                           time_usec: int) -> None:
    link.send_message("obstacle_distance", **obstacle_distance_fields(distances_m, min_range_m, max_range_m, time_usec))


def send_named_value(link: Any, name: str, value: float, time_boot_ms: int) -> None:
    """NAMED_VALUE_FLOAT ``name`` (at most 10 ASCII characters) = ``value`` (NaN is sent as NaN)."""
    raw = name.encode("ascii")
    if not 0 < len(raw) <= NAMED_VALUE_MAX_CHARS:
        raise ContractError(f"NAMED_VALUE_FLOAT name must be 1-{NAMED_VALUE_MAX_CHARS} ASCII characters, got {name!r}")
    link.send_message("named_value_float", time_boot_ms=int(time_boot_ms) & 0xFFFFFFFF, name=raw,
                      value=float(value) if value is not None else math.nan)
