"""Configuration of the transport edge: the MAVLink link and the camera source."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from companion.geometry import R_body_cam_forward, make_T


@dataclass
class MavlinkConfig:
    connection: str = "tcp:127.0.0.1:5760"  # pymavlink connection string (serial dev,baud / udp / tcp / .tlog)
    baud: int = 921600  # serial baud rate (serial connections only)
    source_component: int = 191  # our component id: MAV_COMP_ID_ONBOARD_COMPUTER
    target_system: int = 0  # autopilot system id; 0 = take it from the first autopilot HEARTBEAT
    imu_rate_hz: float = 200.0  # requested IMU stream rate [Hz] (capped by the autopilot)
    telemetry_rate_hz: float = 20.0  # requested attitude/position rate [Hz]
    heartbeat_timeout_s: float = 3.0  # link declared lost after this long without a HEARTBEAT [s]
    target_component: int = 1  # autopilot component id: MAV_COMP_ID_AUTOPILOT1
    request_streams: bool = True  # request the streams below on connect (and again after a reboot)
    imu_messages: tuple[str, ...] = ("HIGHRES_IMU", "RAW_IMU")  # IMU message types by preference
    # at telemetry_rate_hz; POSITION_TARGET_GLOBAL_INT for a ground station's GUIDED "fly here"
    telemetry_streams: tuple[str, ...] = ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "DISTANCE_SENSOR",
                                          "POSITION_TARGET_GLOBAL_INT")
    # the autopilot's HEARTBEAT: an operator's mode change is seen within 1 / this (the default 1 Hz
    # would leave the companion commanding for up to a second after an override) [Hz]
    heartbeat_rate_hz: float = 10.0
    status_rate_hz: float = 2.0  # requested rate of the status streams [Hz]
    status_streams: tuple[str, ...] = (
        "SYSTEM_TIME", "EKF_STATUS_REPORT", "EXTENDED_SYS_STATE", "SYS_STATUS", "GLOBAL_POSITION_INT",
        "GPS_RAW_INT", "HOME_POSITION", "GPS_GLOBAL_ORIGIN", "MISSION_CURRENT",
    )  # at status_rate_hz (MISSION_CURRENT: its plan ids say when the mission or fence changed)
    rate_ok_fraction: float = 0.8  # a stream is verified when achieved >= this x accepted rate
    command_timeout_s: float = 1.0  # wait for a COMMAND_ACK this long per try [s]
    command_retries: int = 3  # tries per command (COMMAND_LONG confirmation counts them)
    mode_confirm_timeout_s: float = 3.0  # wait for HEARTBEAT to show a commanded mode/arm state [s]
    timesync_period_s: float = 1.0  # TIMESYNC request period once synchronised [s]
    timesync_grace_s: float = 3.0  # without a TIMESYNC answer this long, stamp IMU by arrival time [s]
    setpoint_rate_hz: float = 10.0  # SetpointStreamer resend rate [Hz]
    setpoint_max_age_s: float = 1.0  # the streamer stops resending a setpoint older than this [s]
    imu_queue_size: int = 4000  # ImuSample queue length; the oldest sample is dropped when full
    replay_speed: float = 1.0  # .tlog replay pacing: 1 = as recorded, 0 = as fast as possible
    record_tlog: str = ""  # write everything received to this .tlog ("" = no recording)
    signing_key_hex: str = ""  # MAVLink 2 signing secret, 64 hex digits ("" = unsigned)
    heartbeat_watchdog_s: float = 0.0  # stop HEARTBEAT when the daemon loop has not called link.alive() this long [s] (0 = off)
    speedup: float = 1.0  # the autopilot's clock rate / the wall clock's: 1 on a vehicle, a simulator's speedup (the daemon's clock runs at it)
    clock_rate_tol: float = 0.02  # the gate holds while the autopilot's clock runs this fraction faster or slower than the daemon's

    def validate(self) -> None:
        if not 0 < self.source_component < 256:
            raise ValueError(f"source_component must be 1..255, got {self.source_component}")
        if not 0 <= self.target_system < 255:
            raise ValueError(f"target_system must be 0..254 (255 is a ground station), got {self.target_system}")
        for name in ("imu_rate_hz", "telemetry_rate_hz", "heartbeat_rate_hz", "status_rate_hz", "heartbeat_timeout_s",
                     "command_timeout_s", "setpoint_rate_hz", "setpoint_max_age_s", "timesync_period_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.clock_rate_tol < 1:
            raise ValueError(f"clock_rate_tol must be in (0, 1), got {self.clock_rate_tol}")
        if not 0 < self.speedup <= 100:
            raise ValueError(f"speedup must be in (0, 100] (1 on a vehicle), got {self.speedup}")
        if self.command_retries < 1:
            raise ValueError(f"command_retries must be >= 1, got {self.command_retries}")
        if not self.imu_messages:
            raise ValueError("imu_messages must name at least one IMU message type")
        if self.signing_key_hex and len(self.signing_key_hex) != 64:
            raise ValueError(f"signing_key_hex must be 64 hex digits, got {len(self.signing_key_hex)}")


@dataclass
class CameraConfig:
    source: Literal["sim", "opencv", "folder", "oak"] = "sim"  # which camera source to open
    # sim: frame server "tcp:HOST:PORT"; opencv: device index ("0"), device path ("/dev/video0"),
    # GStreamer pipeline (contains " ! "), URL (rtsp://, http://) or video file; folder: a directory;
    # oak: "" for the first device, or a device MX id / IP address
    uri: str = "tcp:127.0.0.1:5600"
    calibration: str = ""  # calibration YAML written by `companion calibrate` ("" = from the source)
    # camera-to-body mounting: position of the optical centre in body FRD [m], tilt down [deg]
    position_body_m: tuple[float, float, float] = (0.2, 0.0, -0.5)
    pitch_down_deg: float = 10.0
    stall_timeout_s: float = 1.0  # a source with no frame for this long is reported stalled [s]
    reconnect_after_stall_s: float = 5.0  # drop and reopen a connection silent this long [s] (0 = never)
    reconnect_initial_s: float = 0.5  # first delay before reopening a lost source [s]
    reconnect_max_s: float = 5.0  # longest delay between reopening attempts (doubling backoff) [s]
    frozen_after_frames: int = 5  # this many identical consecutive images are reported frozen
    lockstep: bool = False  # sim: acknowledge every frame so the simulator waits for the daemon
    realtime: bool = True  # video file / folder: pace frames at their recorded rate (False: as fast as read)
    width: int = 0  # opencv / oak: requested capture width [px] (0 = the device default)
    height: int = 0  # opencv / oak: requested capture height [px] (0 = the device default)
    fps: float = 0.0  # opencv / oak: requested frame rate [Hz] (0 = the device default)
    oak_stereo_depth: bool = True  # oak: attach stereo depth aligned to RGB ("oak_stereo_depth_m", float32 [m])
    oak_imu: bool = True  # oak: collect the OAK's IMU samples where the device has one

    def validate(self) -> None:
        for name in ("stall_timeout_s", "reconnect_initial_s", "reconnect_max_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.reconnect_max_s < self.reconnect_initial_s:
            raise ValueError(
                f"reconnect_max_s ({self.reconnect_max_s}) must be >= reconnect_initial_s ({self.reconnect_initial_s})"
            )
        if self.reconnect_after_stall_s < 0:
            raise ValueError(f"reconnect_after_stall_s must be >= 0, got {self.reconnect_after_stall_s}")
        if self.frozen_after_frames < 2:
            raise ValueError(f"frozen_after_frames must be >= 2, got {self.frozen_after_frames}")
        if self.width < 0 or self.height < 0 or self.fps < 0:
            raise ValueError(f"width, height, fps must be >= 0, got {self.width}, {self.height}, {self.fps}")
        if not -90.0 <= self.pitch_down_deg <= 90.0:
            raise ValueError(f"pitch_down_deg must be within [-90, 90] deg, got {self.pitch_down_deg}")
        if self.source in ("opencv", "folder") and not self.uri:
            raise ValueError(f"uri must name the {self.source} input")

    def T_body_cam(self) -> NDArray[np.float64]:
        """Mounting transform (camera optical frame -> body FRD) from position and tilt."""
        return make_T(R_body_cam_forward(np.radians(self.pitch_down_deg)), np.asarray(self.position_body_m, dtype=float))
