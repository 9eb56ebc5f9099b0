"""The PX4 flavour of the simulated autopilot (copter): what PX4 SITL shows on the link.

Selected with ``SimulatorConfig(autopilot="px4")`` / ``python -m sitl vehicle --autopilot px4``.
It reuses the vehicle dynamics and the flight behaviours of :mod:`sitl.vehicle.autopilot` (hold,
goto, takeoff, land, return, missions) and puts PX4's protocol on top (facts and their sources:
``docs/px4.md``):

- HEARTBEAT autopilot MAV_AUTOPILOT_PX4 (12), ``custom_mode = (main << 16) | (sub << 24)``;
  modes by PX4 name (``"OFFBOARD"``, ``"AUTO.LOITER"``, ...); MAV_CMD_DO_SET_MODE takes the main
  mode in param2 and the AUTO sub mode in param3; boots in Hold (AUTO.LOITER).
- PX4's default streams of a MAVLink instance in ``onboard`` mode (the companion port of PX4
  SITL) or ``normal`` mode (the ground-station port), at their configured rates: HIGHRES_IMU,
  ATTITUDE(_QUATERNION), LOCAL_POSITION_NED, ODOMETRY, ESTIMATOR_STATUS, EXTENDED_SYS_STATE, ...
- parameters with PX4 names, integers encoded bytewise in PARAM_VALUE/PARAM_SET's float field.
- missions numbered from 0 (no home item), an implicit takeoff when a landed copter starts one.
- OFFBOARD: refused unless a setpoint arrived within COM_OF_LOSS_T (PX4's offboardCheck: the
  proof of life must be recent); in OFFBOARD the last setpoint is held; when setpoints stop for
  COM_OF_LOSS_T the COM_OBL_RC_ACT failsafe runs.
- SET_POSITION_TARGET_LOCAL_NED with PX4's type_mask combinations (position, velocity,
  acceleration, position+velocity(+acceleration), yaw or yaw rate) in LOCAL_NED or BODY_NED.

The simulator has no RC: PX4's offboard-loss actions that hand control to the sticks (Position,
Altitude, Stabilized) fall back to Hold here.
"""

from __future__ import annotations

import logging
import math
import struct
from typing import Any, Callable

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.errors import ContractError
from companion.geometry import quat_from_R
from sitl.vehicle import autopilot as ap
from sitl.vehicle import guidance as gd
from sitl.vehicle import mission as ms
from sitl.vehicle import mavlink_server as srv
from sitl.vehicle.params import INT32, REAL32, Param, ParamStore

log = logging.getLogger(__name__)

MAV_AUTOPILOT_PX4 = 12

# PX4_CUSTOM_MAIN_MODE and PX4_CUSTOM_SUB_MODE_AUTO (px4_custom_mode.h)
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
SUB_READY, SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 1, 2, 3, 4, 5, 6

PX4_MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (MAIN_MANUAL, 0), "ALTCTL": (MAIN_ALTCTL, 0), "POSCTL": (MAIN_POSCTL, 0), "ACRO": (MAIN_ACRO, 0),
    "OFFBOARD": (MAIN_OFFBOARD, 0), "STABILIZED": (MAIN_STABILIZED, 0),
    "AUTO.TAKEOFF": (MAIN_AUTO, SUB_TAKEOFF), "AUTO.LOITER": (MAIN_AUTO, SUB_LOITER), "AUTO.MISSION": (MAIN_AUTO, SUB_MISSION),
    "AUTO.RTL": (MAIN_AUTO, SUB_RTL), "AUTO.LAND": (MAIN_AUTO, SUB_LAND),
}
# the flight behaviour of the shared autopilot that each PX4 mode runs (no sticks: manual modes hold)
_BEHAVIOUR = {
    "MANUAL": "STABILIZE", "STABILIZED": "STABILIZE", "ACRO": "STABILIZE", "ALTCTL": "ALT_HOLD", "POSCTL": "LOITER",
    "OFFBOARD": "GUIDED", "AUTO.TAKEOFF": "LOITER", "AUTO.LOITER": "LOITER", "AUTO.MISSION": "AUTO", "AUTO.RTL": "RTL",
    "AUTO.LAND": "LAND",
}
_NEEDS_POSITION = {"POSCTL", "OFFBOARD", "AUTO.TAKEOFF", "AUTO.LOITER", "AUTO.MISSION", "AUTO.RTL", "AUTO.LAND"}
_NOT_ARMABLE = {"AUTO.RTL", "AUTO.LAND"}
# COM_OBL_RC_ACT -> the mode the offboard-loss failsafe switches to (0-2 need sticks: Hold here)
_OFFBOARD_LOSS_MODE = {0: "AUTO.LOITER", 1: "AUTO.LOITER", 2: "AUTO.LOITER", 3: "AUTO.RTL", 4: "AUTO.LAND", 5: "AUTO.LOITER"}


def encode_custom_mode(main: int, sub: int) -> int:
    return (int(main) << 16) | (int(sub) << 24)


def decode_custom_mode(custom_mode: int) -> str | None:
    main, sub = (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF
    for name, (m, s) in PX4_MODES.items():
        if m == main and (m != MAIN_AUTO or s == sub):
            return name
    return None


def mode_from_command(main: float, sub: float) -> str | None:
    """PX4 mode name from MAV_CMD_DO_SET_MODE's param2 (main) and param3 (sub); None if unknown."""
    if not (math.isfinite(main) and math.isfinite(sub)):
        return None
    return decode_custom_mode(encode_custom_mode(int(main) & 0xFF, int(sub) & 0xFF))


# ---------------------------------------------------------------------------------- parameters
# name, default, type, min, max (PX4 names and units; see docs/px4.md for which defaults were checked)
_PX4_COPTER: list[tuple[str, float, int, float, float]] = [
    ("MAV_SYS_ID", 1, INT32, 1, 250),
    ("MAV_COMP_ID", 1, INT32, 1, 250),
    ("MAV_TYPE", 2, INT32, 0, 40),
    ("SYS_AUTOSTART", 4001, INT32, 0, 9999999),
    ("COM_OF_LOSS_T", 1.0, REAL32, 0.0, 60.0),  # offboard setpoint loss timeout [s]
    ("COM_OBL_RC_ACT", 0, INT32, 0, 7),  # offboard loss action: 0 Position 1 Altitude 2 Stabilized 3 Return 4 Land 5 Hold
    ("COM_OBS_AVOID", 0, INT32, 0, 1),  # path-planning interface (not simulated yet)
    ("COM_DISARM_LAND", 2.0, REAL32, -1.0, 20.0),  # auto disarm after landing [s]
    ("COM_DISARM_PRFLT", 10.0, REAL32, -1.0, 60.0),  # auto disarm when not taking off [s]
    ("COM_ARM_WO_GPS", 1, INT32, 0, 2),
    ("COM_RC_IN_MODE", 3, INT32, 0, 8),
    ("NAV_DLL_ACT", 0, INT32, 0, 6),
    ("NAV_RCL_ACT", 2, INT32, 1, 7),
    ("MIS_TAKEOFF_ALT", 2.5, REAL32, 0.0, 80.0),  # takeoff altitude above home [m]
    ("MPC_TKO_SPEED", 1.5, REAL32, 1.0, 5.0),  # takeoff climb rate [m/s]
    ("MPC_XY_CRUISE", 5.0, REAL32, 3.0, 20.0),  # horizontal speed in auto modes [m/s]
    ("MPC_XY_VEL_MAX", 12.0, REAL32, 0.0, 20.0),  # horizontal speed limit [m/s]
    ("MPC_Z_VEL_MAX_UP", 3.0, REAL32, 0.5, 8.0),  # climb rate limit [m/s]
    ("MPC_Z_VEL_MAX_DN", 1.5, REAL32, 0.5, 4.0),  # descent rate limit [m/s]
    ("MPC_ACC_HOR", 3.0, REAL32, 2.0, 15.0),  # horizontal acceleration [m/s/s]
    ("MPC_ACC_UP_MAX", 4.0, REAL32, 2.0, 15.0),  # vertical acceleration [m/s/s]
    ("MPC_TILTMAX_AIR", 45.0, REAL32, 20.0, 89.0),  # tilt limit [deg]
    ("MPC_LAND_SPEED", 0.7, REAL32, 0.6, 4.0),  # final landing descent [m/s]
    ("MPC_LAND_ALT2", 5.0, REAL32, 0.0, 122.0),  # below this height descend at MPC_LAND_SPEED [m]
    ("MPC_YAW_MODE", 0, INT32, 0, 4),  # 0: heading towards the waypoint
    ("MC_YAWRATE_MAX", 200.0, REAL32, 0.0, 1800.0),  # yaw rate limit [deg/s]
    ("NAV_ACC_RAD", 2.0, REAL32, 0.05, 200.0),  # waypoint acceptance radius [m]
    ("RTL_RETURN_ALT", 60.0, REAL32, 0.0, 150.0),  # return altitude above home [m]
    ("RTL_DESCEND_ALT", 30.0, REAL32, 2.0, 100.0),
    ("EKF2_GPS_CTRL", 7, INT32, 0, 15),
    ("EKF2_EV_CTRL", 0, INT32, 0, 15),
    ("EKF2_HGT_REF", 1, INT32, 0, 3),
]


class Px4ParamStore(ParamStore):
    """The PX4 parameter table (same interface as :class:`ParamStore`)."""

    def __init__(self, vehicle: str) -> None:  # noqa: D107 - same contract as the base
        if vehicle != "copter":
            raise ContractError(f"the PX4 flavour of the simulator flies a copter only, got vehicle {vehicle!r}")
        self._params = [Param(n, float(v), t, lo, hi) for n, v, t, lo, hi in _PX4_COPTER]
        self._by_name = {p.name: i for i, p in enumerate(self._params)}


def encode_param_value(value: float, ptype: int) -> float:
    """PX4's bytewise encoding: an integer's bytes carried in the float field."""
    if ptype == REAL32:
        return float(value)
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def decode_param_value(raw: float, ptype: int) -> float:
    if ptype == REAL32:
        return float(raw)
    return float(struct.unpack("<i", struct.pack("<f", raw))[0])


class _SharedParamView:
    """The parameters the shared flight behaviours read (ArduPilot names), from PX4's table."""

    def __init__(self, px4: Px4ParamStore) -> None:
        P = px4.get
        self._map: dict[str, Callable[[], float]] = {
            "ARMING_CHECK": lambda: 1.0,
            "GUID_TIMEOUT": lambda: math.inf,  # an offboard setpoint is held until the loss failsafe
            "WPNAV_SPEED": lambda: 100.0 * P("MPC_XY_CRUISE"),
            "WPNAV_SPEED_UP": lambda: 100.0 * P("MPC_Z_VEL_MAX_UP"),
            "WPNAV_SPEED_DN": lambda: 100.0 * P("MPC_Z_VEL_MAX_DN"),
            "WPNAV_ACCEL": lambda: 100.0 * P("MPC_ACC_HOR"),
            "WPNAV_RADIUS": lambda: 100.0 * P("NAV_ACC_RAD"),
            "PILOT_ACCEL_Z": lambda: 100.0 * P("MPC_ACC_UP_MAX"),
            "ANGLE_MAX": lambda: 100.0 * P("MPC_TILTMAX_AIR"),
            "WP_YAW_BEHAVIOR": lambda: 1.0 if P("MPC_YAW_MODE") == 0 else 0.0,
            "ATC_RATE_Y_MAX": lambda: P("MC_YAWRATE_MAX"),
            "LAND_SPEED": lambda: 100.0 * P("MPC_LAND_SPEED"),
            "LAND_ALT_LOW": lambda: 100.0 * P("MPC_LAND_ALT2"),
            "RTL_ALT": lambda: 100.0 * P("RTL_RETURN_ALT"),
            "RTL_ALT_FINAL": lambda: 0.0,
            "RTL_SPEED": lambda: 0.0,
            "DISARM_DELAY": lambda: P("COM_DISARM_PRFLT"),
            "PILOT_TKOFF_ALT": lambda: 100.0 * P("MIS_TAKEOFF_ALT"),
        }

    def get(self, name: str) -> float:
        return self._map[name]()


# ---------------------------------------------------------------------------------- setpoints
def resolve_offboard_target(
    type_mask: int, frame: int, pos: tuple[float, float, float], vel: tuple[float, float, float],
    acc: tuple[float, float, float], yaw_rad: float, yaw_rate_rad_s: float, current_yaw_rad: float, stamp_s: float,
) -> gd.GuidedTarget | str:
    """SET_POSITION_TARGET_LOCAL_NED as PX4's offboard mode takes it, or why it is ignored.

    Frames: LOCAL_NED (1) and BODY_NED (8, velocity and acceleration along the current heading).
    Combinations: position, velocity, acceleration, position+velocity, position+velocity+
    acceleration, each with yaw or yaw rate (both ignored: the heading is kept). The force bit
    (0x200) is not supported. Ignore bits are honoured per group of three axes here.
    """
    if frame not in (gd.FRAME_LOCAL_NED, gd.FRAME_BODY_NED):
        return f"frame {frame} not supported by PX4 offboard (expected 1 LOCAL_NED or 8 BODY_NED)"
    if type_mask & gd.FORCE_SET:
        return "force setpoints (type_mask bit 0x200) are not supported"
    groups = [(type_mask & g) for g in (gd.POS_IGNORE, gd.VEL_IGNORE, gd.ACC_IGNORE)]
    for bits, full in zip(groups, (gd.POS_IGNORE, gd.VEL_IGNORE, gd.ACC_IGNORE)):
        if bits not in (0, full):
            return f"type_mask {type_mask:#x}: axes of one group partly ignored (not simulated)"
    use_pos, use_vel, use_acc = (bits == 0 for bits in groups)
    if frame == gd.FRAME_BODY_NED and use_pos:
        return "BODY_NED position setpoints are not simulated"
    if not (use_pos or use_vel or use_acc):
        return f"type_mask {type_mask:#x} has no position, velocity or acceleration"
    if use_acc and use_vel is False and use_pos:
        return f"type_mask {type_mask:#x}: position with acceleration needs velocity too"
    yaw = None if type_mask & gd.YAW_IGNORE else yaw_rad
    rate = None if type_mask & gd.YAW_RATE_IGNORE else yaw_rate_rad_s
    used = list(pos if use_pos else ()) + list(vel if use_vel else ()) + list(acc if use_acc else ())
    used += [v for v in (yaw, rate) if v is not None]
    if not all(math.isfinite(v) for v in used):
        return "non-finite value in a field the type_mask uses"
    if frame == gd.FRAME_BODY_NED:
        c, s = math.cos(current_yaw_rad), math.sin(current_yaw_rad)
        vel = (c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2])
        acc = (c * acc[0] - s * acc[1], s * acc[0] + c * acc[1], acc[2])
    if yaw is None and rate is None:
        yaw = current_yaw_rad  # PX4 keeps the heading
    common = dict(yaw_rad=yaw, yaw_rate_rad_s=rate, stamp_s=stamp_s, frame=frame, type_mask=type_mask)
    if use_pos and use_vel:
        return gd.GuidedTarget("posvel", pos=pos, vel=vel, acc=acc if use_acc else None, **common)
    if use_pos:
        return gd.GuidedTarget("pos", pos=pos, **common)
    if use_vel:
        return gd.GuidedTarget("vel", vel=vel, acc=acc if use_acc else None, **common)
    return gd.GuidedTarget("accel", acc=acc, **common)


# ---------------------------------------------------------------------------------- autopilot
class Px4Autopilot(ap.Autopilot):
    """PX4's modes, arming, takeoff and offboard rules over the shared flight behaviours."""

    def __init__(self, vehicle: str, params: Px4ParamStore, *args: Any) -> None:
        self.px4_params = params
        self.px4_mode = "AUTO.LOITER"
        self._sp_last_s = -math.inf  # latest setpoint (offboard proof of life) [boot s]
        self._offboard_sp: gd.GuidedTarget | None = None
        self._mission_takeoff = False
        super().__init__(vehicle, _SharedParamView(params), *args)  # type: ignore[arg-type]

    def reboot(self) -> None:
        super().reboot()
        self.px4_mode = "AUTO.LOITER"  # COM_FLTMODE_BOOT default: Hold
        self.mode = _BEHAVIOUR[self.px4_mode]
        self._sp_last_s = -math.inf
        self._offboard_sp = None
        self._mission_takeoff = False

    @property
    def mode_name(self) -> str:
        return self.px4_mode

    @property
    def custom_mode(self) -> int:
        return encode_custom_mode(*PX4_MODES[self.px4_mode])

    # -- offboard proof of life
    def offboard_signal_ok(self) -> bool:
        """The latest setpoint is younger than COM_OF_LOSS_T (what PX4's offboard check asks)."""
        return self.boot_s - self._sp_last_s < self.px4_params.get("COM_OF_LOSS_T")

    def set_target(self, target: gd.GuidedTarget) -> bool:
        """Every setpoint is proof of life; it steers the vehicle only in OFFBOARD."""
        self._sp_last_s = self.boot_s
        self._offboard_sp = target
        if self.px4_mode != "OFFBOARD":
            return False
        return super().set_target(target)

    # -- modes
    def set_mode(self, custom_mode: float) -> int:
        name = decode_custom_mode(int(custom_mode)) if math.isfinite(custom_mode) else None
        return self.set_px4_mode(name)

    def set_px4_mode(self, name: str | None) -> int:
        if name is None or name not in PX4_MODES:
            log.info("PX4 mode %s: not simulated", name)
            return ap.DENIED
        if self.armed and name in _NEEDS_POSITION and not self.position_ok():
            self.say(4, f"Switching to {name} is currently not possible: no valid position estimate")
            return ap.TEMPORARILY_REJECTED
        if name == "OFFBOARD" and not self.offboard_signal_ok():
            self.say(4, "Switching to Offboard is currently not possible: no offboard setpoints")
            return ap.TEMPORARILY_REJECTED
        if name == "AUTO.MISSION" and len(self._mission()) <= 1:
            self.say(4, "Switching to Mission is currently not possible: no valid mission")
            return ap.TEMPORARILY_REJECTED
        self._switch(name)
        return ap.ACCEPTED

    def _switch(self, name: str) -> None:
        was = self.px4_mode
        self.px4_mode = name
        self.mode = _BEHAVIOUR[name]
        self._mission_takeoff = False
        if name == "AUTO.MISSION" and was == "AUTO.MISSION":
            return
        self._enter_mode(self.mode)
        if name == "OFFBOARD" and self._offboard_sp is not None and self.armed and not self.landed:
            ap.Autopilot.set_target(self, self._offboard_sp)
        if name == "AUTO.TAKEOFF" and self.armed and self.landed:
            self._takeoff_to(self.px4_params.get("MIS_TAKEOFF_ALT"))
        log.info("PX4 mode %s -> %s", was, name)

    def _takeoff_to(self, alt_rel_home_m: float) -> None:
        self._begin_takeoff(max(alt_rel_home_m, 0.5))

    def takeoff(self, alt_m: float) -> int:
        """MAV_CMD_NAV_TAKEOFF: ``alt_m`` above home (NaN: MIS_TAKEOFF_ALT); switches to AUTO.TAKEOFF."""
        if math.isfinite(alt_m) and not 0.0 < alt_m <= 1000.0:
            return ap.DENIED
        if not self.landed:
            return ap.TEMPORARILY_REJECTED
        if self.armed and not self.position_ok():
            return ap.TEMPORARILY_REJECTED
        self._switch("AUTO.TAKEOFF")
        if self.armed:
            self._takeoff_to(alt_m if math.isfinite(alt_m) else self.px4_params.get("MIS_TAKEOFF_ALT"))
        return ap.ACCEPTED

    def arm(self, arm: bool, force: bool = False) -> int:
        if not arm:
            if self.armed and not self.landed and not force:
                self.say(3, "Disarming denied: not landed")
                return ap.TEMPORARILY_REJECTED
            return super().arm(False, force=True)
        if self.armed:
            return ap.ACCEPTED
        if not force:
            reason = self._px4_arm_blocker()
            if reason:
                self.say(3, f"Arming denied: {reason}")
                return ap.TEMPORARILY_REJECTED
        result = super().arm(True, force=True)
        if result == ap.ACCEPTED and self.px4_mode == "AUTO.TAKEOFF":
            self._takeoff_to(self.px4_params.get("MIS_TAKEOFF_ALT"))
        return result

    def _px4_arm_blocker(self) -> str | None:
        if not self.gps_ok:
            return "GPS fix too low"
        if not self.ekf_ready or self.boot_s < self.ekf_block_until_s:
            return "horizontal position estimate not valid"
        if self.px4_mode in _NOT_ARMABLE:
            return f"{self.px4_mode} mode prevents arming"
        if self.px4_mode == "OFFBOARD" and not self.offboard_signal_ok():
            return "no offboard setpoints"
        return None

    def mission_start(self) -> int:
        if len(self._mission()) <= 1:
            return ap.TEMPORARILY_REJECTED
        self.mission_seq = 1
        if self.px4_mode == "AUTO.MISSION":
            self._start_item()
            return ap.ACCEPTED
        return self.set_px4_mode("AUTO.MISSION")

    def reposition(self, lat_deg: float, lon_deg: float, alt_amsl_m: float | None, yaw_rad: float | None, change_mode: bool) -> int:
        """MAV_CMD_DO_REPOSITION: PX4 flies there in Hold (AUTO.LOITER)."""
        if not self.armed or self.landed or not self.position_ok():
            return ap.TEMPORARILY_REJECTED
        p = self.est_pos()
        n, e = (p[0], p[1]) if lat_deg == 0 and lon_deg == 0 else self.origin.to_ned(lat_deg, lon_deg, self.origin.alt_m)[:2]
        d = p[2] if alt_amsl_m is None else self.origin.alt_m - alt_amsl_m
        self._switch("AUTO.LOITER")
        self.nav = ap.Nav("goto", (n, e, d), yaw_rad=yaw_rad)
        return ap.ACCEPTED

    # -- missions: a landed copter takes off by itself
    def _start_item(self) -> None:
        items = self._mission()
        if (self.armed and self.landed and 0 < self.mission_seq < len(items)
                and items[self.mission_seq].command != ms.NAV_TAKEOFF and self.px4_mode == "AUTO.MISSION"):
            first_alt = self.home[2] - self._item_ned(items[self.mission_seq])[2] if self.home else 0.0
            self._event("mission_current", self.mission_seq)
            self._takeoff_to(max(self.px4_params.get("MIS_TAKEOFF_ALT"), first_alt))
            self._mission_takeoff = True
            return
        super()._start_item()

    def _mission_complete(self) -> None:
        """PX4 loiters at the last waypoint (not where its acceptance radius was entered)."""
        self.say(6, "Mission finished, loitering")
        last = self.nav.pos if self.nav.kind == "goto" and self.nav.pos is not None else self.est_pos()
        self.nav = ap.Nav("hold", last) if not self.landed else ap.Nav("idle")

    # -- step
    def step(self, dt_s: float) -> Any:
        st = super().step(dt_s)
        mode = self.px4_mode
        if mode == "OFFBOARD" and self.armed:
            if not self.offboard_signal_ok():
                act = int(self.px4_params.get("COM_OBL_RC_ACT"))
                target = _OFFBOARD_LOSS_MODE.get(act, "AUTO.LAND")
                self.say(2, f"Failsafe activated: offboard setpoints lost, switching to {target}")
                if act in (6, 7):
                    self.say(2, "Terminate/disarm failsafe not simulated: landing")
                self._switch(target)
        elif mode == "AUTO.TAKEOFF" and self.nav.kind == "hold" and self.landed_state == ap.LANDED_IN_AIR:
            self._switch("AUTO.LOITER")
        elif mode == "AUTO.MISSION" and self._mission_takeoff and self.nav.kind == "hold":
            self._mission_takeoff = False
            self._start_item()
        return st


# ---------------------------------------------------------------------------------- mission protocol
class Px4MissionProtocol(ms.MissionProtocol):
    """PX4 numbers mission items from 0 (no home item). The autopilot still sees ``[home] + items``."""

    def mission(self) -> list[ms.MissionItem]:
        items = self.lists[0]
        return [self._home_item()] + list(items) if items else []

    def count(self, mission_type: int = 0) -> int:
        return len(self.lists.get(mission_type, []))

    def _download_item(self, link: Any, msg: Any, mtype: int, as_int: bool) -> None:
        seq = int(msg.seq)
        items = self.lists[mtype]
        if not 0 <= seq < len(items):
            self._ack(link, msg, ms.MAV_MISSION_INVALID_SEQUENCE, mtype)
            return
        it = items[seq]
        fields = dict(target_system=msg.get_srcSystem(), target_component=msg.get_srcComponent(), seq=seq,
                      frame=it.frame, command=it.command, current=it.current, autocontinue=it.autocontinue,
                      param1=it.param1, param2=it.param2, param3=it.param3, param4=it.param4, z=it.z, mission_type=mtype)
        if as_int:
            self._send(link, "mission_item_int", x=it.x, y=it.y, **fields)
        else:
            self._send(link, "mission_item", x=it.x * 1e-7, y=it.y * 1e-7, **fields)


# ---------------------------------------------------------------------------------- MAVLink side
ESTIMATOR_STATUS, ALTITUDE, ODOMETRY = 230, 141, 331

# PX4 mavlink_main.cpp configure_streams_to_default(): rate [Hz] per message for the modes we serve.
# "unlimited" streams (GPS_RAW_INT in onboard mode) go at the simulated GPS rate (10 Hz) here.
STREAM_RATES_HZ: dict[str, dict[int, float]] = {
    "normal": {
        srv.ATTITUDE: 15.0, srv.ATTITUDE_QUATERNION: 10.0, ESTIMATOR_STATUS: 0.5, srv.EXTENDED_SYS_STATE: 1.0,
        srv.GLOBAL_POSITION_INT: 5.0, srv.GPS_RAW_INT: 1.0, srv.HOME_POSITION: 0.5, srv.LOCAL_POSITION_NED: 1.0,
        srv.POSITION_TARGET_GLOBAL_INT: 1.0, srv.POSITION_TARGET_LOCAL_NED: 1.5, srv.SYS_STATUS: 1.0, srv.VFR_HUD: 4.0,
        ALTITUDE: 1.0,
    },
    "onboard": {
        srv.HIGHRES_IMU: 50.0, srv.LOCAL_POSITION_NED: 30.0, srv.ATTITUDE: 100.0, ALTITUDE: 10.0, ODOMETRY: 30.0,
        srv.ATTITUDE_QUATERNION: 50.0, ESTIMATOR_STATUS: 1.0, srv.EXTENDED_SYS_STATE: 5.0, srv.GLOBAL_POSITION_INT: 50.0,
        srv.GPS_RAW_INT: 10.0, srv.HOME_POSITION: 0.5, srv.POSITION_TARGET_GLOBAL_INT: 10.0,
        srv.POSITION_TARGET_LOCAL_NED: 10.0, srv.SYS_STATUS: 5.0, srv.SYSTEM_TIME: 1.0, srv.VFR_HUD: 10.0,
    },
}
MAX_STREAM_RATE_HZ = 400.0  # the simulated PX4 accepts message intervals down to 2.5 ms
MISSION_CURRENT_HZ = 1.0  # PX4's mission manager repeats MISSION_CURRENT
FLIGHT_SW_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255  # v1.14.0 release
CAPABILITIES = (srv.CAPABILITIES & ~mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT & ~mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
_MISSION_NO_MISSION, _MISSION_NOT_STARTED, _MISSION_ACTIVE, _MISSION_PAUSED, _MISSION_COMPLETE = 1, 2, 3, 4, 5


class Px4MavlinkServer(srv.MavlinkServer):
    """The MAVLink behaviour of a PX4 autopilot: heartbeat, streams, params, commands, offboard."""

    def __init__(self, sim: Any, links: Any) -> None:
        super().__init__(sim, links)
        self.ap: Px4Autopilot = sim.autopilot
        self.mission = Px4MissionProtocol(self._send_named, self._home_item)
        self.stream_mode = sim.config.px4_streams

    def _loop_rate_hz(self) -> float:
        return MAX_STREAM_RATE_HZ / 0.8

    def default_streams(self) -> dict[int, list[float]]:
        s = {mid: [1.0 / hz, -1.0] for mid, hz in STREAM_RATES_HZ[self.stream_mode].items()}
        s[srv.HEARTBEAT] = [1.0, -1.0]
        s[srv.MISSION_CURRENT] = [1.0 / MISSION_CURRENT_HZ, -1.0]
        return s

    def build_supported(self, mid: int) -> bool:
        if mid in (srv.EKF_STATUS_REPORT, srv.SIMSTATE):  # ArduPilot's own messages
            return False
        return mid in (ESTIMATOR_STATUS, ALTITUDE, ODOMETRY) or super().build_supported(mid)

    def flush_events(self) -> None:
        # PX4 numbers items from 0: the shared autopilot's seq 1 is PX4's 0
        self.ap.events = [(k, int(p) - 1) if k == "item_reached" else (k, p) for k, p in self.ap.events]  # type: ignore[arg-type]
        super().flush_events()

    def build(self, mid: int) -> Any | None:
        a = self.ap
        boot_ms = int(a.stamp_boot_s * 1000 + 1e-6) & 0xFFFFFFFF
        boot_us = int(round(a.stamp_boot_s * 1e6))
        if mid == srv.HEARTBEAT:
            main, sub = PX4_MODES[a.px4_mode]
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if main in (MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_ACRO, MAIN_STABILIZED):
                base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            if main != MAIN_MANUAL:
                base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
            if main in (MAIN_POSCTL, MAIN_AUTO, MAIN_OFFBOARD):
                base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
            if main in (MAIN_AUTO, MAIN_OFFBOARD):
                base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
            if a.armed:
                base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            status = mavlink.MAV_STATE_ACTIVE if a.armed else mavlink.MAV_STATE_STANDBY
            return mavlink.MAVLink_heartbeat_message(self.mav_type, MAV_AUTOPILOT_PX4, base, a.custom_mode, status, 3)
        if mid == srv.MISSION_CURRENT:
            total = self.mission.count(0)
            seq = max(a.mission_seq - 1, 0)
            if total == 0:
                state = _MISSION_NO_MISSION
            elif seq >= total:
                state = _MISSION_COMPLETE
            elif a.px4_mode == "AUTO.MISSION":
                state = _MISSION_ACTIVE
            else:
                state = _MISSION_PAUSED if seq > 0 else _MISSION_NOT_STARTED
            return mavlink.MAVLink_mission_current_message(min(seq, total), total, state, 0)
        if mid == ESTIMATOR_STATUS:
            ok = a.position_ok()
            return mavlink.MAVLink_estimator_status_message(boot_us, a.ekf_flags(), 0.1, 0.1, 0.1, 0.1, 0.1, 0.1,
                                                            0.2 if ok else 5.0, 0.3 if ok else 5.0)
        if mid == ALTITUDE:
            if not a.origin_set:
                return None
            p = a.est_pos()
            amsl = a.origin.alt_m - p[2]
            rel = (a.home[2] - p[2]) if a.home else -p[2]
            return mavlink.MAVLink_altitude_message(boot_us, amsl, amsl, -p[2], rel, float("nan"), float("nan"))
        if mid == ODOMETRY:
            if not a.origin_set:
                return None
            st = a.truth
            p, v = a.est_pos(), np.asarray(a.est_vel())
            R = st.R_world_body
            v_body = R.T @ v  # PX4 sends the velocity in the body frame (child_frame_id BODY_FRD)
            q = quat_from_R(R)
            g = st.gyro_rad_s
            nan21 = [float("nan")] * 21
            return mavlink.MAVLink_odometry_message(boot_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, p[0], p[1], p[2],
                                                    [float(x) for x in q], float(v_body[0]), float(v_body[1]), float(v_body[2]),
                                                    float(g[0]), float(g[1]), float(g[2]), nan21, nan21, 0, mavlink.MAV_ESTIMATOR_TYPE_NAIVE, 100)
        if mid == srv.AUTOPILOT_VERSION:
            return mavlink.MAVLink_autopilot_version_message(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x0011,
                                                             0x5349544C00000001, [0] * 18)
        return super().build(mid)

    # -- parameters: integers bytewise
    def _param_value(self, link: Any, index: int, reported_index: int) -> None:
        p = self.params.by_index(index)
        fields = dict(param_id=p.name.encode(), param_value=encode_param_value(p.value, p.ptype), param_type=p.ptype,
                      param_count=len(self.params), param_index=reported_index)
        if link is None:
            self.broadcast("param_value", **fields)
        else:
            self._send_named(link, "param_value", **fields)

    def _param_set(self, msg: Any) -> None:
        name = srv._param_name(msg.param_id)
        if name in self.params:
            p = self.params.by_index(self.params.index(name))
            msg.param_value = decode_param_value(float(msg.param_value), p.ptype)
        super()._param_set(msg)

    # -- setpoints
    def _set_target_local(self, msg: Any) -> None:
        a = self.ap
        res = resolve_offboard_target(msg.type_mask, msg.coordinate_frame, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
                                      (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate, a.yaw(), a.boot_s)
        if isinstance(res, str):
            self.ignored += 1
            log.info("SET_POSITION_TARGET_LOCAL_NED ignored: %s", res)
            return
        a.set_target(res)

    # -- commands
    def _command(self, link: Any, msg: Any, is_int: bool) -> None:
        cmd = int(msg.command)
        a = self.ap
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not (math.isfinite(p[0]) and int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                result = srv.DENIED
            else:
                result = a.set_px4_mode(mode_from_command(p[1], p[2]))
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            alt = msg.z if is_int else msg.param7  # AMSL in PX4
            home_amsl = a.home_global()[2] if a.home_global() else a.origin.alt_m
            result = a.takeoff(alt - home_amsl if math.isfinite(alt) else math.nan)
        elif cmd == mavlink.MAV_CMD_NAV_LAND:
            result = a.set_px4_mode("AUTO.LAND")
        elif cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = a.set_px4_mode("AUTO.RTL")
        elif cmd == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            result = srv.ACCEPTED if math.isfinite(p[0]) and a.set_mission_current(int(p[0]) + 1) else srv.DENIED
        else:
            super()._command(link, msg, is_int)
            return
        if result != srv.ACCEPTED:
            log.info("command %d from %d/%d -> result %d", cmd, msg.get_srcSystem(), msg.get_srcComponent(), result)
        self.flush_events()
        self._ack(link, msg, cmd, result)

    def handle(self, link: Any, msg: Any) -> None:
        if msg.get_type() == "MISSION_SET_CURRENT" and self._for_us(msg):
            if self.ap.set_mission_current(int(msg.seq) + 1):
                self.flush_events()
            return
        if msg.get_type() == "SET_MODE" and self._for_us(msg):
            result = self.ap.set_mode(msg.custom_mode) if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED else srv.DENIED
            self._ack(link, msg, mavlink.MAVLINK_MSG_ID_SET_MODE, result)
            return
        super().handle(link, msg)


