"""The simulator's ground truth of a vehicle, shared by the vehicle model, the camera renderer and the
benchmark harness. The companion never sees this type.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True, eq=False)
class VehicleTruth:
    """True state at simulator time ``boot_s`` (seconds since the simulated autopilot booted).

    Position/velocity in local NED of the simulator's origin [m, m/s]; ``R_world_body`` maps body FRD
    into NED; ``gyro_rad_s`` / ``specific_force_m_s2`` are the true (noise-free) body-frame IMU values.
    """

    boot_s: float
    position_ned_m: NDArray[np.float64]
    velocity_ned_m_s: NDArray[np.float64]
    R_world_body: NDArray[np.float64]
    gyro_rad_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    specific_force_m_s2: NDArray[np.float64] = field(default_factory=lambda: np.array([0.0, 0.0, -9.80665]))
    clock_offset_s: float = 0.0  # the autopilot's reported boot clock minus ``boot_s`` (a clock_jump fault) [s]

    @property
    def T_world_body(self) -> NDArray[np.float64]:
        T = np.eye(4)
        T[:3, :3] = self.R_world_body
        T[:3, 3] = self.position_ned_m
        return T


class SimSensor(Protocol):
    """Something that samples the truth as simulator time advances (e.g. the camera).

    ``step`` is called by the simulator's main loop after every physics step. In lockstep mode a
    sensor may block inside ``step`` (e.g. until its consumer acknowledged the last frame); the
    simulator's time does not advance meanwhile.
    """

    def step(self, truth: VehicleTruth) -> None: ...

    def close(self) -> None: ...
