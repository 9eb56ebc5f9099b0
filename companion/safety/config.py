"""Configuration of the safety gate."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SafetyConfig:
    depth_max_age_s: float = 0.5  # depth older than this (from its capture stamp) is stale: hold [s]
    depth_slow_age_s: float = 0.3  # depth older than this slows the vehicle [s]
    map_max_age_s: float = 0.7  # costmap built from depth older than this is stale: hold [s]
    pose_max_age_s: float = 0.3  # pose older than this is stale: hold [s]
    scale_max_age_s: float = 0.7  # a scale-check consensus older than this is stale: hold [s]
    vio_max_age_s: float = 0.5  # an initialised VIO's health report older than this is stale: hold [s]
    vio_attempt_max_age_s: float = 2.0  # an uninitialised VIO's report may be this old (an initialisation attempt runs) [s]
    imu_min_rate_hz: float = 30.0  # IMU slower than this: hold [Hz]
    link_max_silence_s: float = 1.5  # no autopilot heartbeat for this long: hold [s]
    vio_min_features: int = 20  # fewer tracked features than this: slow [-]
    slow_speed_m_s: float = 0.5  # speed limit while SLOW [m/s]
    ekf_required_flags: int = 0x002F  # EKF_STATUS_REPORT bits that must be set (att, vel h/v, pos rel, pos v)
    ekf_bad_flags: int = 0x8480  # bits that must be clear (const-pos mode, uninitialised, GPS glitch)
    good_ticks_to_release: int = 10  # consecutive good evaluations before leaving HOLD or SLOW (1 s at 10 Hz) [-]
    min_hold_s: float = 2.0  # the gate stays in HOLD at least this long: long enough to come to a stop from cruise speed [s]
    descent_good_ticks: int = 5  # consecutive good evaluations before descent is allowed again [-]
    descent_max_slope_deg: float = 8.0  # ground below steeper than this refuses descent [deg]
    descent_max_roughness_m: float = 0.05  # ground below rougher than this refuses descent [m]
    geofence_radius_m: float = 0.0  # horizontal distance from the EKF origin allowed; 0 = no fence [m]
    geofence_max_height_m: float = 0.0  # height above the EKF origin allowed; 0 = no ceiling [m]
    guided_mode_names: tuple[str, ...] = ("GUIDED",)  # modes in which the companion may command motion
    hold_with_mode_change: bool = False  # HOLD by switching to BRAKE/HOLD mode too (else a hold target in GUIDED)
    position_horizon_s: float = 1.0  # a position target may lead by (speed limit - feed-forward) x this (1 / PSC_POSXY_P) [s]
    descent_max_obstacle_m: float = 0.15  # anything taller than this under the vehicle refuses descent [m]
    descent_min_known_fraction: float = 0.8  # share of the landing disc that must be mapped [-]
    descent_max_ground_sigma_m: float = 0.15  # ground below less certain than this refuses descent [m]
    descent_radius_m: float = 1.0  # radius of the disc below the vehicle judged for descent [m]
    # a copter whose landing the gate has refused this long at the goal stops waiting: it says what it
    # needs and hands over in land_refused_mode; 0 = wait for ever [s]
    land_refused_timeout_s: float = 60.0
    land_refused_mode: str = "LOITER"  # LOITER (hold there for the operator) or RTL

    def validate(self) -> None:
        for name in ("depth_max_age_s", "map_max_age_s", "pose_max_age_s", "link_max_silence_s", "scale_max_age_s",
                     "vio_max_age_s", "vio_attempt_max_age_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.depth_slow_age_s > self.depth_max_age_s:
            raise ValueError("depth_slow_age_s must not exceed depth_max_age_s")
        if self.good_ticks_to_release < 1 or self.descent_good_ticks < 1:
            raise ValueError("good_ticks_to_release and descent_good_ticks must be >= 1")
        if self.land_refused_timeout_s < 0:
            raise ValueError(f"land_refused_timeout_s must be >= 0, got {self.land_refused_timeout_s}")
        if self.land_refused_mode not in ("LOITER", "RTL"):
            raise ValueError(f"land_refused_mode must be LOITER or RTL, got {self.land_refused_mode!r}")
        if self.slow_speed_m_s < 0:
            raise ValueError(f"slow_speed_m_s must be >= 0, got {self.slow_speed_m_s}")
