"""Configuration of the transport edge: the MAVLink link and the camera source."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class MavlinkConfig:
    connection: str = "tcp:127.0.0.1:5760"  # pymavlink connection string (serial dev,baud / udp / tcp / .tlog)
    baud: int = 921600  # serial baud rate (serial connections only)
    source_component: int = 191  # our component id: MAV_COMP_ID_ONBOARD_COMPUTER
    target_system: int = 0  # autopilot system id; 0 = take it from the first autopilot HEARTBEAT
    imu_rate_hz: float = 200.0  # requested IMU stream rate [Hz] (capped by the autopilot)
    telemetry_rate_hz: float = 20.0  # requested attitude/position rate [Hz]
    heartbeat_timeout_s: float = 3.0  # link declared lost after this long without a HEARTBEAT [s]


@dataclass
class CameraConfig:
    source: Literal["sim", "opencv", "folder", "oak"] = "sim"  # which camera source to open
    uri: str = "tcp:127.0.0.1:5600"  # sim: frame server; opencv: device/pipeline/URL/file; folder: path
    calibration: str = ""  # calibration YAML written by `companion calibrate` ("" = from the source)
    # camera-to-body mounting: position of the optical centre in body FRD [m], tilt down [deg]
    position_body_m: tuple[float, float, float] = (0.2, 0.0, -0.5)
    pitch_down_deg: float = 10.0
    stall_timeout_s: float = 1.0  # a source with no frame for this long is reported stalled [s]
