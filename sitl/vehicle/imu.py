"""IMU error model: white noise plus a bias random walk, per axis, for gyro and accelerometer.

All randomness comes from the caller's ``numpy.random.Generator`` and the model draws the same
numbers every physics step whatever is requested over MAVLink, so runs are deterministic per seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass
class ImuNoiseConfig:
    gyro_noise_density: float = 2.0e-4  # gyro white noise [rad/s/sqrt(Hz)]
    accel_noise_density: float = 2.0e-3  # accelerometer white noise [m/s^2/sqrt(Hz)]
    gyro_bias_walk: float = 2.0e-5  # gyro bias random walk [rad/s^2/sqrt(Hz)]
    accel_bias_walk: float = 3.0e-4  # accelerometer bias random walk [m/s^3/sqrt(Hz)]
    gyro_bias_init_sigma: float = 2.0e-3  # initial gyro bias, 1 sigma per axis [rad/s]
    accel_bias_init_sigma: float = 3.0e-2  # initial accelerometer bias, 1 sigma per axis [m/s^2]
    bandwidth_hz: float = 20.0  # sensor low-pass bandwidth (INS_*_FILTER) [Hz]


class ImuModel:
    """Adds noise and bias to true body-frame rates and specific force.

    ``step(dt_s, gyro_true, accel_true)`` advances the bias random walk by ``dt_s`` and returns the
    measured ``(gyro_rad_s[3], accel_m_s2[3])``; white noise has the standard deviation of a sample
    filtered to ``bandwidth_hz`` (sigma = density * sqrt(bandwidth)).
    """

    def __init__(self, rng: np.random.Generator, config: ImuNoiseConfig | None = None) -> None:
        self.config = config or ImuNoiseConfig()
        self._rng = rng
        c = self.config
        self.gyro_bias = rng.normal(0.0, c.gyro_bias_init_sigma, 3)
        self.accel_bias = rng.normal(0.0, c.accel_bias_init_sigma, 3)
        self.gyro = np.zeros(3)
        self.accel = np.array([0.0, 0.0, -9.80665])
        self.fault_bias: tuple[NDArray | tuple[float, ...], NDArray | tuple[float, ...]] | None = None  # (gyro, accel) step of a fault

    def step(self, dt_s: float, gyro_true: NDArray, accel_true: NDArray) -> tuple[NDArray, NDArray]:
        c = self.config
        z = self._rng.standard_normal(12)
        sq = math.sqrt(dt_s)
        # b_k+1 = b_k + sigma_walk * sqrt(dt) * n
        self.gyro_bias = self.gyro_bias + c.gyro_bias_walk * sq * z[0:3]
        self.accel_bias = self.accel_bias + c.accel_bias_walk * sq * z[3:6]
        sb = math.sqrt(c.bandwidth_hz)
        self.gyro = np.asarray(gyro_true) + self.gyro_bias + c.gyro_noise_density * sb * z[6:9]
        self.accel = np.asarray(accel_true) + self.accel_bias + c.accel_noise_density * sb * z[9:12]
        if self.fault_bias is not None:
            self.gyro = self.gyro + np.asarray(self.fault_bias[0])
            self.accel = self.accel + np.asarray(self.fault_bias[1])
        return self.gyro, self.accel
