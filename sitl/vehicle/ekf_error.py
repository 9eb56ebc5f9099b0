"""How the simulated EKF's estimate errs from the truth, sized on ArduPilot SITL (rover and copter,
4.7-dev, measured with pymavlink on a standing vehicle; see docs/ekf-realism.md):

- height: the barometer. A first-order Gauss-Markov wander (``baro_wander_m`` 1 sigma, correlation
  time ``baro_tau_s``), low-passed (``smooth_tau_s``: the EKF's output is smooth), plus a little
  white noise per estimate; at rest LOCAL_POSITION_NED.z wanders by about
  +-0.1 m (a fifth of a rover camera's 0.5 m height);
- yaw: ``initial_yaw_error_deg`` (about 13 deg in ArduPilot's first ATTITUDE messages) until the
  initial yaw alignment (``yaw_align_s`` after boot, with the STATUSTEXT ArduPilot sends), then a
  low-passed Gauss-Markov wander of ``yaw_wander_deg`` whose clock runs faster while the vehicle moves or turns
  (ArduPilot's yaw error is 1-2 deg at rest and moves as the vehicle moves);
- horizontal position: a slow Gauss-Markov drift of ``horizontal_drift_m`` per axis;
- before the EKF origin is set, LOCAL_POSITION_NED.z reads the altitude above sea level (ArduPilot
  SITL: 583.7 m at its default location), falling to about 0 when the origin is set.

ArduPilot's LOCAL_POSITION_NED, ATTITUDE and EKF_STATUS_REPORT carry no reset counters; the
alignment is announced by STATUSTEXT only, and a yaw jump shows in ATTITUDE alone. The errors are
truth: :meth:`EkfError.snapshot` is for the harness, never sent to the daemon.

One own ``numpy`` Generator (seeded from the simulator's seed) draws them, so the rest of the
simulator's noise is the same with or without them; ``ideal`` (``--ideal-ekf``) turns every error
off (the estimate is the truth plus the fault offsets, as before).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.errors import ContractError

EKF_ERROR_STREAM = 0xEF  # mixed into the seed: the EKF errors' own random stream


@dataclass
class EkfErrorConfig:
    ideal: bool = False  # no estimate error at all (the estimate is the truth)
    baro_wander_m: float = 0.05  # Gauss-Markov height wander, 1 sigma [m]
    baro_tau_s: float = 8.0  # its correlation time [s]
    baro_noise_m: float = 0.003  # white height noise per estimate, 1 sigma [m]
    initial_yaw_error_deg: float = 13.0  # yaw error before the initial yaw alignment [deg] (sign drawn)
    yaw_align_s: float = 1.0  # boot to the initial yaw alignment [s]
    yaw_wander_deg: float = 1.5  # Gauss-Markov yaw wander after it, 1 sigma [deg]
    yaw_tau_s: float = 30.0  # its correlation time at rest [s]
    yaw_motion_factor: float = 4.0  # its clock runs (1 + this x (speed / 1 m/s + |yaw rate| / 1 rad/s)) times faster
    horizontal_drift_m: float = 0.05  # Gauss-Markov horizontal drift per axis, 1 sigma [m]
    horizontal_tau_s: float = 30.0  # its correlation time [s]
    # the EKF's output is smooth (gyro-propagated, corrected a little at a time): the height and yaw
    # wanders are low-passed with this time constant, so frame to frame they change by millimetres
    # and hundredths of a degree, not by a random walk's steps [s]
    smooth_tau_s: float = 2.0
    amsl_z_before_origin: bool = True  # LOCAL_POSITION_NED.z reads the altitude above sea level before the origin

    def validate(self) -> None:
        for name in ("baro_wander_m", "baro_noise_m", "initial_yaw_error_deg", "yaw_align_s", "yaw_wander_deg",
                     "yaw_motion_factor", "horizontal_drift_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ContractError(f"ekf error {name} must be finite and >= 0, got {v}")
        for name in ("baro_tau_s", "yaw_tau_s", "horizontal_tau_s", "smooth_tau_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ContractError(f"ekf error {name} must be > 0 s, got {v}")
        if abs(self.initial_yaw_error_deg) > 180:
            raise ContractError(f"ekf error initial_yaw_error_deg must be within 180 deg, got {self.initial_yaw_error_deg}")


def _gm_step(x: float, sigma: float, tau_s: float, dt_s: float, w: float) -> float:
    """One exact step of a first-order Gauss-Markov process (stationary 1-sigma ``sigma``) with the
    unit normal draw ``w``."""
    a = math.exp(-dt_s / tau_s)
    return a * x + sigma * math.sqrt(max(1.0 - a * a, 0.0)) * w


class EkfError:
    """The estimate's error state, stepped every ``update_s`` of boot time by :meth:`step`."""

    update_s = 0.02  # 50 Hz: finer than any stream the EKF's estimate goes out in

    def __init__(self, config: EkfErrorConfig, seed: int) -> None:
        config.validate()
        self.config = config
        self.rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, EKF_ERROR_STREAM])
        self.reset_state()

    def reset_state(self) -> None:
        """A power-cycle: the EKF starts unaligned again."""
        c = self.config
        self.aligned = c.ideal or c.initial_yaw_error_deg == 0.0
        sign = 1.0 if self.rng.random() < 0.5 else -1.0
        self._initial_yaw_rad = sign * math.radians(c.initial_yaw_error_deg)
        self._yaw_gm_rad = float(self.rng.normal(0.0, math.radians(c.yaw_wander_deg)))
        self._height_gm_m = float(self.rng.normal(0.0, c.baro_wander_m))
        self.yaw_wander_rad, self.height_wander_m = self._yaw_gm_rad, self._height_gm_m
        self.horizontal_m = self.rng.normal(0.0, c.horizontal_drift_m, 2)
        self.height_noise_m = 0.0
        self._last_s = 0.0

    @property
    def ideal(self) -> bool:
        return self.config.ideal

    def step(self, boot_s: float, speed_m_s: float, yaw_rate_rad_s: float) -> bool:
        """Advance to ``boot_s``; True when the initial yaw alignment happened in this step."""
        c = self.config
        if c.ideal or boot_s - self._last_s < self.update_s - 1e-9:
            return False
        dt = boot_s - self._last_s
        self._last_s = boot_s
        w = self.rng.normal(0.0, 1.0, 5)
        self._height_gm_m = _gm_step(self._height_gm_m, c.baro_wander_m, c.baro_tau_s, dt, float(w[0]))
        self.height_noise_m = c.baro_noise_m * float(w[1])
        motion = 1.0 + c.yaw_motion_factor * (abs(speed_m_s) + abs(yaw_rate_rad_s))
        self._yaw_gm_rad = _gm_step(self._yaw_gm_rad, math.radians(c.yaw_wander_deg), c.yaw_tau_s, dt * motion, float(w[2]))
        k = 1.0 - math.exp(-dt / c.smooth_tau_s)
        self.height_wander_m += k * (self._height_gm_m - self.height_wander_m)
        self.yaw_wander_rad += k * (self._yaw_gm_rad - self.yaw_wander_rad)
        for i in range(2):
            self.horizontal_m[i] = _gm_step(float(self.horizontal_m[i]), c.horizontal_drift_m, c.horizontal_tau_s, dt, float(w[3 + i]))
        if not self.aligned and boot_s >= c.yaw_align_s:
            self.aligned = True
            return True
        return False

    def position_error_ned_m(self) -> tuple[float, float, float]:
        """Estimate minus truth of the position now [m] (NED)."""
        if self.config.ideal:
            return 0.0, 0.0, 0.0
        return float(self.horizontal_m[0]), float(self.horizontal_m[1]), self.height_wander_m + self.height_noise_m

    def yaw_error_rad(self) -> float:
        """Estimate minus truth of the heading now [rad]."""
        if self.config.ideal:
            return 0.0
        return self.yaw_wander_rad if self.aligned else self._initial_yaw_rad

    def snapshot(self) -> dict[str, float | bool]:
        """The errors now, for the truth side (harness, control socket)."""
        n, e, d = self.position_error_ned_m()
        return {"ideal": self.config.ideal, "yaw_aligned": self.aligned, "north_error_m": round(n, 4),
                "east_error_m": round(e, 4), "down_error_m": round(d, 4),
                "yaw_error_deg": round(math.degrees(self.yaw_error_rad()), 3)}
