"""What differs between autopilots for the daemon, chosen from the HEARTBEAT (no configuration).

One frozen :class:`AutopilotProfile` per autopilot and vehicle class: the mode the companion flies
in, the hold mode, the modes that are the companion's own (leaving them means the
operator or a failsafe took over), the order of the start-up (ArduPilot: GUIDED, arm, take off;
PX4: arm, take off in Hold, then pre-stream setpoints and switch to OFFBOARD), how often a held
setpoint must be resent, and which status message carries the estimator flags. Facts and sources:
``docs/px4.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12


@dataclass(frozen=True)
class AutopilotProfile:
    name: str  # "ardupilot" or "px4"
    guided_mode: str  # the mode in which the companion streams setpoints
    hold_mode: str  # the safe stop (left at shutdown and on a fault)
    own_modes: tuple[str, ...]  # the companion's modes once it took control; any other = taken over
    safe_modes: tuple[str, ...]  # modes the vehicle may be left in at shutdown as they are
    takeoff_before_guided: bool  # PX4: arm and take off first, switch to OFFBOARD in the air
    prestream_s: float  # stream setpoints this long before asking for the guided mode [s]
    hold_resend_s: float  # resend an unchanged held setpoint at least this often [s]
    estimator_status: str  # the message with the estimator flags (EKF_STATUS_REPORT / ESTIMATOR_STATUS)
    takeoff_altitude_amsl: bool  # NAV_TAKEOFF param7 is AMSL (PX4) rather than above home
    # default streams the daemon does not read, stopped on connect (PX4's onboard instance sends
    # ATTITUDE at 100 Hz, ODOMETRY at 30 Hz, ... unrequested: load on the link and the receive thread)
    stop_streams: tuple[str, ...] = ()
    # > 0: the autopilot leaves the guided mode when setpoints stop (PX4's COM_OF_LOSS_T): while the
    # control loop is late, hold setpoints keep the stream alive for at most this long [s]
    # (companion.safety.keepalive)
    stream_keepalive_s: float = 0.0


# LOITER is where a copter whose landing was refused is handed to the operator (safety.land_refused_mode)
ARDUCOPTER = AutopilotProfile("ardupilot", "GUIDED", "BRAKE", ("GUIDED", "LAND"),
                              ("HOLD", "BRAKE", "LAND", "RTL", "LOITER"), False, 0.0, 1.0, "EKF_STATUS_REPORT", False)
ARDUROVER = AutopilotProfile("ardupilot", "GUIDED", "HOLD", ("GUIDED", "LAND"),
                             ("HOLD", "BRAKE", "LAND", "RTL", "LOITER"), False, 0.0, 1.0, "EKF_STATUS_REPORT", False)
# PX4 leaves OFFBOARD when setpoints stop for COM_OF_LOSS_T (default 1 s): a held setpoint is resent
# at 10 Hz like any other, and setpoints stream for 1 s (> 2 Hz, PX4's documented rule) first.
PX4_COPTER = AutopilotProfile("px4", "OFFBOARD", "AUTO.LOITER", ("OFFBOARD", "AUTO.LAND"),
                              ("AUTO.LOITER", "AUTO.LAND", "AUTO.RTL"), True, 1.0, 0.1, "ESTIMATOR_STATUS", True,
                              ("ATTITUDE", "ODOMETRY", "ALTITUDE", "VFR_HUD", "POSITION_TARGET_LOCAL_NED",
                               "POSITION_TARGET_GLOBAL_INT"), 3.0)


def profile_for(autopilot_id: int | None, vehicle_kind: str) -> AutopilotProfile:
    """The profile for a HEARTBEAT's autopilot id; ArduPilot's when unknown (no HEARTBEAT yet)."""
    if autopilot_id == MAV_AUTOPILOT_PX4:
        if vehicle_kind != "copter":
            raise ValueError(f"PX4 is supported on a copter only, this daemon drives a {vehicle_kind}")
        return PX4_COPTER
    return ARDUCOPTER if vehicle_kind == "copter" else ARDUROVER
