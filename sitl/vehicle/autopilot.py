"""The simulated flight controller: modes, arming, EKF start-up, GUIDED targets, takeoff, landing,
RTL and AUTO missions, with ArduPilot's mode numbers and behaviour, over the vehicle dynamics.

The autopilot works on its *estimate* (truth plus an estimate offset that GPS faults and EKF
resets change), as a real one does; the truth stays in the dynamics model. It knows nothing about
MAVLink framing: commands are methods returning a MAV_RESULT, and what it has to say goes into
``events`` for the MAVLink layer to send.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from companion.geometry import euler_from_R
from sitl.vehicle import guidance as gd
from sitl.vehicle import mission as ms
from sitl.vehicle.dynamics import CopterModel, RigidState, RoverModel, TerrainFn
from sitl.vehicle.ekf_error import EkfError, EkfErrorConfig
from sitl.vehicle.geo import GeoOrigin, wrap_pi
from sitl.vehicle.params import ParamStore

log = logging.getLogger(__name__)

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4

COPTER_MODES = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "CIRCLE": 7,
    "LAND": 9, "DRIFT": 11, "SPORT": 13, "POSHOLD": 16, "BRAKE": 17, "GUIDED_NOGPS": 20, "SMART_RTL": 21,
}
ROVER_MODES = {
    "MANUAL": 0, "ACRO": 1, "STEERING": 3, "HOLD": 4, "LOITER": 5, "FOLLOW": 6, "SIMPLE": 7,
    "AUTO": 10, "RTL": 11, "SMART_RTL": 12, "GUIDED": 15,
}
COPTER_NOT_ARMABLE = {"RTL", "LAND", "SMART_RTL", "CIRCLE"}
COPTER_NEEDS_POSITION = {"AUTO", "GUIDED", "LOITER", "RTL", "CIRCLE", "POSHOLD", "BRAKE", "SMART_RTL"}
ROVER_NEEDS_POSITION = {"AUTO", "GUIDED", "LOITER", "RTL", "SMART_RTL", "FOLLOW"}
# MAV_MODE_FLAG_GUIDED_ENABLED is set in these (ArduPilot's heartbeat)
COPTER_GUIDED_FLAG = {"AUTO", "RTL", "LOITER", "GUIDED", "CIRCLE", "POSHOLD", "BRAKE", "SMART_RTL"}
ROVER_GUIDED_FLAG = {"AUTO", "RTL", "LOITER", "GUIDED", "SMART_RTL", "FOLLOW"}

# EKF_STATUS_REPORT flags
EKF_ATTITUDE, EKF_VEL_HORIZ, EKF_VEL_VERT, EKF_POS_HORIZ_REL, EKF_POS_HORIZ_ABS = 1, 2, 4, 8, 16
EKF_POS_VERT_ABS, EKF_CONST_POS_MODE, EKF_PRED_HORIZ_REL, EKF_PRED_HORIZ_ABS = 32, 128, 256, 512
EKF_UNINITIALIZED, EKF_GPS_GLITCHING = 1024, 32768
EKF_READY_FLAGS = 0x33F

# MAV_LANDED_STATE
LANDED_UNDEFINED, LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 0, 1, 2, 3, 4

ROVER_TARGET_TIMEOUT_S = 3.0  # ArduPilot Rover's fixed GUIDED velocity-target timeout [s]
ARM_FORCE_MAGIC = 21196.0


@dataclass
class EkfTiming:
    """Start-up phases after boot, as fractions of ``ready_s`` (ArduPilot SITL: about 10 s to a
    GPS fix, 20 s to the origin, 40 s to EKF_STATUS_REPORT flags 0x33F)."""

    ready_s: float = 3.0

    @property
    def attitude_s(self) -> float:
        return 0.05 * self.ready_s

    @property
    def gps_s(self) -> float:
        return 0.25 * self.ready_s

    @property
    def origin_s(self) -> float:
        return 0.5 * self.ready_s


@dataclass
class Nav:
    """What the non-GUIDED modes (and takeoff) are doing: 'idle', 'hold', 'goto', 'takeoff',
    'land', 'rtl'. ``pos`` is an estimate-frame NED target."""

    kind: str = "idle"
    pos: tuple[float, float, float] | None = None
    phase: str = ""
    hold_until_s: float = -1.0
    item_seq: int = -1
    yaw_rad: float | None = None


class Autopilot:
    """One simulated autopilot over one vehicle model.

    ``step(dt_s)`` advances boot time, runs the mode's controller and the dynamics, and returns the
    true rigid state. Commands return MAV_RESULT values; STATUSTEXTs and protocol events go into
    ``events`` as ``(kind, payload)``: ``("statustext", (severity, text))``, ``("home", None)``,
    ``("mission_current", seq)``, ``("item_reached", seq)``.
    """

    def __init__(
        self,
        vehicle: str,
        params: ParamStore,
        origin: GeoOrigin,
        ekf: EkfTiming,
        terrain: TerrainFn | None,
        mission: Callable[[], list[ms.MissionItem]],
        ekf_error: EkfError | None = None,
    ) -> None:
        self.vehicle = vehicle
        # how the estimate errs from the truth (none: ideal)
        self.ekf_error = ekf_error if ekf_error is not None else EkfError(EkfErrorConfig(ideal=True), 0)
        self.params = params
        self.origin = origin
        self.ekf = ekf
        self.terrain = terrain
        self._mission = mission
        self.modes = COPTER_MODES if vehicle == "copter" else ROVER_MODES
        self.mode_names = {v: k for k, v in self.modes.items()}
        self.model: CopterModel | RoverModel = CopterModel(terrain) if vehicle == "copter" else RoverModel(terrain)
        self.events: list[tuple[str, object]] = []
        # the same events, kept (bounded) for inspection after the MAVLink layer consumed them
        self.history: deque[tuple[float, str, object]] = deque(maxlen=1000)
        self.est_offset = np.zeros(3)  # estimate minus truth [m], changed by EKF resets
        self.gps_offset = np.zeros(3)  # GPS glitch offset [m]
        self.gps_glitch = False
        self.boot_s = 0.0
        self.clock_offset_s = 0.0  # the boot clock as reported (MAVLink stamps, TIMESYNC) minus boot_s [s]
        self.reboot()

    # ------------------------------------------------------------------ state
    def reboot(self) -> None:
        """Power-cycle the flight controller: clocks, EKF, arming, mode and targets restart."""
        self.boot_s = 0.0
        self._boot_steps = 0
        self.clock_offset_s = 0.0
        self.armed = False
        self.mode = "STABILIZE" if self.vehicle == "copter" else "MANUAL"
        self.home: tuple[float, float, float] | None = None
        self.origin_set = False
        self.gps_ok = False
        self.ekf_ready = False
        self.ekf_block_until_s = -1.0
        self.est_offset = np.zeros(3)
        self.ekf_error.reset_state()
        self.target: gd.GuidedTarget | None = None
        self.target_timed_out = False
        self.nav = Nav()
        self.speed_override_m_s: float | None = None
        self.mission_seq = 1
        self.landed_since_s = 0.0
        self.landed = True
        self.landed_state = LANDED_ON_GROUND
        self.accel_cmd = (0.0, 0.0, 0.0)

    def say(self, severity: int, text: str) -> None:
        log.info("statustext[%d]: %s", severity, text)
        self._event("statustext", (severity, text))

    def _event(self, kind: str, payload: object) -> None:
        self.events.append((kind, payload))
        self.history.append((self.boot_s, kind, payload))

    @property
    def stamp_boot_s(self) -> float:
        """The boot clock as the autopilot reports it (time_boot_ms, time_usec, TIMESYNC tc1): its own
        ``boot_s`` unless a clock_jump fault stepped it (a time source's correction; never below 0)."""
        return max(self.boot_s + self.clock_offset_s, 0.0)

    @property
    def mode_name(self) -> str:
        """The mode as the autopilot names it (a PX4 flavour names its own modes)."""
        return self.mode

    @property
    def custom_mode(self) -> int:
        return self.modes[self.mode]

    @property
    def truth(self) -> RigidState:
        return self.model.state

    def est_pos(self) -> tuple[float, float, float]:
        p = self.model.state.position_ned_m + self.est_offset + np.asarray(self.ekf_error.position_error_ned_m())
        return float(p[0]), float(p[1]), float(p[2])

    def est_vel(self) -> tuple[float, float, float]:
        v = self.model.state.velocity_ned_m_s
        return float(v[0]), float(v[1]), float(v[2])

    def yaw(self) -> float:
        """The estimated heading [rad] (what the autopilot steers by and reports)."""
        return wrap_pi(euler_from_R(self.model.state.R_world_body)[2] + self.ekf_error.yaw_error_rad())

    def est_R_world_body(self) -> np.ndarray:
        """The estimated attitude: the truth turned about the vertical by the yaw error."""
        e = self.ekf_error.yaw_error_rad()
        c, s = math.cos(e), math.sin(e)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return Rz @ self.model.state.R_world_body

    def position_ok(self) -> bool:
        return self.ekf_ready and self.boot_s >= self.ekf_block_until_s

    def ekf_flags(self) -> int:
        t = self.boot_s
        if t < self.ekf.attitude_s:
            return EKF_UNINITIALIZED
        if self.ekf_block_until_s > t:
            return EKF_ATTITUDE | EKF_VEL_VERT | EKF_POS_VERT_ABS | EKF_CONST_POS_MODE
        if not self.ekf_ready:
            flags = EKF_ATTITUDE | EKF_VEL_VERT | EKF_POS_VERT_ABS | EKF_CONST_POS_MODE
            if self.origin_set:
                flags |= EKF_VEL_HORIZ | EKF_PRED_HORIZ_REL
            return flags
        flags = EKF_READY_FLAGS
        if self.gps_glitch:
            flags = (flags & ~EKF_POS_HORIZ_ABS) | EKF_GPS_GLITCHING
        return flags

    def gps_fix_type(self) -> int:
        return 3 if self.gps_ok else 1

    def home_global(self) -> tuple[float, float, float] | None:
        if self.home is None:
            return None
        return self.origin.to_global(*self.home)

    def height_above_ground(self) -> float:
        p = self.model.state.position_ned_m
        ground = 0.0 if self.terrain is None else float(self.terrain(float(p[0]), float(p[1])))
        return ground - float(p[2])

    # ------------------------------------------------------------------ faults
    def ekf_reset(self, offset_ned_m: tuple[float, float, float]) -> None:
        """The EKF re-initialises with its position shifted by ``offset_ned_m`` (it is then that far
        off the truth); absolute horizontal position is lost for a second meanwhile."""
        self.est_offset = self.est_offset + np.asarray(offset_ned_m, dtype=float)
        self.ekf_block_until_s = self.boot_s + 1.0
        self.say(4, "EKF3 IMU0 reset")

    # ------------------------------------------------------------------ commands
    def set_mode(self, custom_mode: int) -> int:
        name = self.mode_names.get(int(custom_mode)) if math.isfinite(custom_mode) else None
        if name is None:
            log.info("mode %s: no such mode", custom_mode)
            return FAILED
        needs = COPTER_NEEDS_POSITION if self.vehicle == "copter" else ROVER_NEEDS_POSITION
        if self.armed and name in needs and not self.position_ok():
            self.say(4, f"Mode change to {name} failed: requires position")
            return FAILED
        if name == "AUTO" and self.armed and len(self._mission()) <= 1:
            self.say(4, "Mode change to AUTO failed: no mission")
            return FAILED
        if self.vehicle == "rover" and name not in self.modes:
            return FAILED
        self.mode = name
        self._enter_mode(name)
        return ACCEPTED

    def _enter_mode(self, name: str) -> None:
        self.target = None
        self.target_timed_out = False
        p = self.est_pos()
        airborne = self.vehicle == "copter" and not self.landed
        if name == "GUIDED":
            self.nav = Nav("hold", p) if airborne else Nav("idle")
        elif name == "LAND":
            self.nav = Nav("land", p) if airborne else Nav("idle")
        elif name in ("RTL", "SMART_RTL"):
            self.nav = Nav("rtl", p, phase="climb") if (airborne or self.vehicle == "rover") else Nav("idle")
        elif name == "AUTO":
            self.mission_seq = max(1, self.mission_seq)
            self.nav = Nav("idle")
            self._start_item()
        else:
            self.nav = Nav("hold", p) if airborne else Nav("idle")

    def arm(self, arm: bool, force: bool = False) -> int:
        if arm:
            if self.armed:
                return ACCEPTED
            if not force:
                reason = self._arm_blocker()
                if reason:
                    self.say(3, f"Arm: {reason}")
                    return FAILED
            self.armed = True
            self.landed_since_s = self.boot_s
            if self.origin_set:
                self.home = self.est_pos()
                self._event("home", None)
            if self.mode == "AUTO":
                self._start_item()
            log.info("armed in %s", self.mode)
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if self.vehicle == "copter" and not self.landed and not force:
            self.say(3, "Disarm: vehicle is flying")
            return FAILED
        self._disarm("command")
        return ACCEPTED

    def _arm_blocker(self) -> str | None:
        if self.params.get("ARMING_CHECK") == 0:
            return None
        if not self.gps_ok:
            return "GPS 1: Bad fix"
        if not self.origin_set:
            return "AHRS: waiting for home"
        if not self.ekf_ready:
            return "EKF3 waiting for GPS (not ready)"
        if self.boot_s < self.ekf_block_until_s:
            return "EKF3 not healthy"
        if self.vehicle == "copter" and self.mode in COPTER_NOT_ARMABLE:
            return "Mode not armable"
        if self.mode == "AUTO" and len(self._mission()) <= 1:
            return "Mode requires mission"
        return None

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.target = None
        self.nav = Nav("idle")
        self.say(6, "Disarming motors" if why == "command" else f"Disarming: {why}")

    def takeoff(self, alt_m: float) -> int:
        if self.vehicle != "copter":
            return UNSUPPORTED
        if not math.isfinite(alt_m) or not 0.0 < alt_m <= 1000.0:
            return DENIED
        if self.mode != "GUIDED" or not self.armed or not self.landed:
            return FAILED
        self._begin_takeoff(alt_m)
        return ACCEPTED

    def _begin_takeoff(self, alt_rel_home_m: float, item_seq: int = -1) -> None:
        n, e, d = self.est_pos()
        home_d = self.home[2] if self.home else d
        self.nav = Nav("takeoff", (n, e, min(home_d - alt_rel_home_m, d - 0.5)), item_seq=item_seq)
        self.landed = False
        self.landed_state = LANDED_TAKEOFF

    def reposition(self, lat_deg: float, lon_deg: float, alt_amsl_m: float | None, yaw_rad: float | None, change_mode: bool) -> int:
        if self.mode != "GUIDED":
            if not change_mode:
                return DENIED
            if self.set_mode(self.modes["GUIDED"]) != ACCEPTED:
                return FAILED
        if not self.armed or (self.vehicle == "copter" and self.landed):
            return FAILED
        p = self.est_pos()
        if lat_deg == 0 and lon_deg == 0:
            n, e = p[0], p[1]
        else:
            n, e, _ = self.origin.to_ned(lat_deg, lon_deg, self.origin.alt_m)
        d = p[2] if alt_amsl_m is None else self.origin.alt_m - alt_amsl_m
        self.goto(n, e, d, yaw_rad)
        return ACCEPTED

    def goto(self, north_m: float, east_m: float, down_m: float, yaw_rad: float | None = None) -> bool:
        """A GUIDED position destination (a ground station's "fly to here"); False outside GUIDED or
        while a copter is on the ground."""
        if self.mode != "GUIDED" or not self.armed or (self.vehicle == "copter" and self.landed):
            return False
        pos = (north_m, east_m, down_m if self.vehicle == "copter" else 0.0)
        self.target = gd.GuidedTarget("pos", pos=pos, yaw_rad=yaw_rad, stamp_s=self.boot_s)
        self.target_timed_out = False
        return True

    def set_target(self, target: gd.GuidedTarget) -> bool:
        """Apply a resolved GUIDED target; False (logged) when the vehicle cannot take it now."""
        if self.mode != "GUIDED":
            log.info("position target ignored: mode is %s, not GUIDED", self.mode)
            return False
        if self.vehicle == "copter" and (not self.armed or self.landed):
            log.info("position target ignored: copter is %s", "landed" if self.armed else "disarmed")
            return False
        if target.kind == "yaw_only":
            held = self.target.pos if (self.target and self.target.pos) else self.est_pos()
            target.pos = held
        self.target = target
        self.target_timed_out = False
        return True

    def change_speed(self, speed_m_s: float) -> int:
        if not math.isfinite(speed_m_s) or speed_m_s > 100.0:
            return DENIED
        self.speed_override_m_s = speed_m_s if speed_m_s > 0 else None
        return ACCEPTED

    def condition_yaw(self, yaw_deg: float, relative: bool, direction: float) -> int:
        if self.vehicle != "copter" or self.mode != "GUIDED":
            return FAILED
        if not math.isfinite(yaw_deg):
            return DENIED
        yaw = math.radians(yaw_deg)
        if relative:
            yaw = wrap_pi(self.yaw() + (yaw if direction >= 0 else -yaw))
        if self.target is not None:
            self.target.yaw_rad, self.target.yaw_rate_rad_s = yaw, None
        else:
            self.nav.yaw_rad = yaw
        return ACCEPTED

    def mission_start(self) -> int:
        if len(self._mission()) <= 1:
            return FAILED
        self.mission_seq = 1
        return self.set_mode(self.modes["AUTO"])

    def set_mission_current(self, seq: int) -> bool:
        items = self._mission()
        if not 0 <= seq < max(len(items), 1):
            return False
        self.mission_seq = max(1, seq)
        self._event("mission_current", self.mission_seq)
        if self.mode == "AUTO" and self.armed:
            self._start_item()
        return True

    def guided_destination(self) -> tuple[float, float, float] | None:
        """The GUIDED position destination, as POSITION_TARGET_GLOBAL_INT reports it (copter and rover;
        none for a velocity target)."""
        if self.mode != "GUIDED":
            return None
        if self.vehicle == "copter":
            t = self.position_target()
            return t.pos if t is not None else None
        return self.target.pos if self.target is not None and self.target.kind == "pos" else None

    def position_target(self) -> gd.GuidedTarget | None:
        """The GUIDED target as POSITION_TARGET_LOCAL_NED would report it (copter, GUIDED only)."""
        if self.vehicle != "copter" or self.mode != "GUIDED":
            return None
        if self.target is not None:
            return self.target
        if self.nav.pos is not None and self.nav.kind in ("hold", "takeoff"):
            return gd.GuidedTarget("pos", pos=self.nav.pos, yaw_rad=self.nav.yaw_rad)
        return None

    # ------------------------------------------------------------------ step
    def step(self, dt_s: float) -> RigidState:
        # boot time from a step count: no drift from summing floats
        self._boot_steps += 1
        self.boot_s = self._boot_steps * dt_s
        self._ekf_phases()
        if self.vehicle == "copter":
            accel, yaw_rate, motors = self._copter_control(dt_s)
            self.accel_cmd = accel
            st = self.model.step(dt_s, accel, yaw_rate, motors)  # type: ignore[call-arg, arg-type]
            self._copter_after(st)
        else:
            speed, yaw_rate = self._rover_control()
            self._rover_limits()
            st = self.model.step(dt_s, speed, yaw_rate)  # type: ignore[call-arg, arg-type]
        if self.ekf_error.step(self.boot_s, float(np.linalg.norm(st.velocity_ned_m_s[:2])), float(st.gyro_rad_s[2])):
            self.say(6, "EKF3 IMU0 MAG0 initial yaw alignment complete")
        return st

    def _ekf_phases(self) -> None:
        t = self.boot_s
        if not self.gps_ok and t >= self.ekf.gps_s:
            self.gps_ok = True
            self.say(6, "GPS 1: detected u-blox at 230400 baud")
        if not self.origin_set and t >= self.ekf.origin_s:
            self.origin_set = True
            self.home = self.est_pos()
            self.say(6, "EKF3 IMU0 origin set")
            self._event("home", None)
        if not self.ekf_ready and t >= self.ekf.ready_s:
            self.ekf_ready = True
            self.say(6, "EKF3 IMU0 is using GPS")

    # ---- copter
    def _speeds(self) -> tuple[float, float, float, float, float]:
        P = self.params.get
        speed_h = self.speed_override_m_s or P("WPNAV_SPEED") / 100.0
        return speed_h, P("WPNAV_SPEED_UP") / 100.0, P("WPNAV_SPEED_DN") / 100.0, P("WPNAV_ACCEL") / 100.0, P("PILOT_ACCEL_Z") / 100.0

    def _max_yaw_rate(self) -> float:
        r = self.params.get("ATC_RATE_Y_MAX")
        return math.radians(r if r > 0 else 90.0)

    def _copter_control(self, dt_s: float) -> tuple[tuple[float, float, float], float, bool]:
        self.model.limits.max_tilt_rad = math.radians(self.params.get("ANGLE_MAX") / 100.0)  # type: ignore[union-attr]
        if not self.armed:
            return (0.0, 0.0, 0.0), 0.0, False
        p, v, yaw = self.est_pos(), self.est_vel(), self.yaw()
        sh, su, sd, ah, az = self._speeds()
        idle = ((0.0, 0.0, 2.0), 0.0, True)  # spinning on the ground, pushing into it
        if self.mode == "GUIDED" and self.target is not None:
            return self._copter_guided(dt_s, p, v, yaw)
        nav = self.nav
        if self.mode == "AUTO":
            self._auto_progress(p)
            nav = self.nav
        if nav.kind == "idle" or (self.landed and nav.kind not in ("takeoff",)):
            return idle
        yaw_rate = 0.0 if nav.yaw_rad is None else gd.yaw_rate_towards(yaw, nav.yaw_rad, self._max_yaw_rate())
        if nav.kind == "takeoff":
            assert nav.pos is not None
            a = gd.copter_accel_command(p, v, nav.pos, None, None, sh, su, sd, ah, az)
            if abs(p[2] - nav.pos[2]) < 0.15:
                self.landed_state = LANDED_IN_AIR
                done_seq = nav.item_seq
                self.nav = Nav("hold", nav.pos)
                if done_seq >= 0:
                    self._item_done(done_seq)
            return a, yaw_rate, True
        if nav.kind in ("hold", "goto"):
            assert nav.pos is not None
            if nav.kind == "goto" and nav.yaw_rad is None and self.params.get("WP_YAW_BEHAVIOR") != 0:
                dn, de = nav.pos[0] - p[0], nav.pos[1] - p[1]
                if math.hypot(dn, de) > 2.0:
                    yaw_rate = gd.yaw_rate_towards(yaw, math.atan2(de, dn), self._max_yaw_rate())
            return gd.copter_accel_command(p, v, nav.pos, None, None, sh, su, sd, ah, az), yaw_rate, True
        if nav.kind == "land":
            return self._copter_land(p, v, nav), yaw_rate, True
        if nav.kind == "rtl":
            return self._copter_rtl(p, v, nav), yaw_rate, True
        return idle

    def _copter_land(self, p: tuple[float, float, float], v: tuple[float, float, float], nav: Nav) -> tuple[float, float, float]:
        sh, su, sd, ah, az = self._speeds()
        assert nav.pos is not None
        hag = self.height_above_ground()
        speed = self.params.get("LAND_SPEED") / 100.0 if hag < self.params.get("LAND_ALT_LOW") / 100.0 else sd
        self.landed_state = LANDED_LANDING
        hold = (nav.pos[0], nav.pos[1], p[2])
        a = gd.copter_accel_command(p, v, hold, None, None, sh, su, sd, ah, az)
        return a[0], a[1], max(-az, min(az, 3.0 * (speed - v[2])))

    def _copter_rtl(self, p: tuple[float, float, float], v: tuple[float, float, float], nav: Nav) -> tuple[float, float, float]:
        sh, su, sd, ah, az = self._speeds()
        home = self.home or p
        rtl_speed = self.params.get("RTL_SPEED") / 100.0
        sh = rtl_speed if rtl_speed > 0 else sh
        ret_d = min(p[2], home[2] - self.params.get("RTL_ALT") / 100.0)
        if nav.phase == "climb":
            tgt = (p[0], p[1], ret_d) if nav.pos is None else (nav.pos[0], nav.pos[1], ret_d)
            nav.pos = tgt
            if abs(p[2] - ret_d) < 0.3:
                nav.phase = "return"
            return gd.copter_accel_command(p, v, tgt, None, None, sh, su, sd, ah, az)
        if nav.phase == "return":
            assert nav.pos is not None
            tgt = (home[0], home[1], nav.pos[2])
            nav.pos = tgt
            if math.hypot(p[0] - home[0], p[1] - home[1]) < 1.0 and math.hypot(v[0], v[1]) < 0.5:
                final = self.params.get("RTL_ALT_FINAL") / 100.0
                if final > 0:
                    nav.kind, nav.pos = "hold", (home[0], home[1], home[2] - final)
                else:
                    nav.kind, nav.pos = "land", tgt
            return gd.copter_accel_command(p, v, tgt, None, None, sh, su, sd, ah, az)
        return 0.0, 0.0, 0.0

    def _copter_guided(self, dt_s: float, p: tuple[float, float, float], v: tuple[float, float, float], yaw: float) -> tuple[tuple[float, float, float], float, bool]:
        t = self.target
        assert t is not None
        sh, su, sd, ah, az = self._speeds()
        max_rate = self._max_yaw_rate()
        if t.times_out and not self.target_timed_out and self.boot_s - t.stamp_s > self.params.get("GUID_TIMEOUT"):
            self.target_timed_out = True
            log.info("GUIDED %s target timed out after %.1f s: stopping", t.kind, self.params.get("GUID_TIMEOUT"))
        if self.target_timed_out:
            if t.kind == "posvel":
                t.vel, t.acc = (0.0, 0.0, 0.0), None
            else:
                # velocity and acceleration demands go to zero; the copter brakes to a stop
                t.kind, t.vel, t.acc = "vel", (0.0, 0.0, 0.0), None
            t.yaw_rate_rad_s = 0.0 if t.yaw_rate_rad_s is not None else None
        if t.kind == "posvel":
            assert t.pos is not None and t.vel is not None
            # the position target moves with the velocity target (ArduPilot input_pos_vel_accel)
            t.pos = (t.pos[0] + t.vel[0] * dt_s, t.pos[1] + t.vel[1] * dt_s, t.pos[2] + t.vel[2] * dt_s)
            a = gd.copter_accel_command(p, v, t.pos, t.vel, t.acc, sh, su, sd, ah, az)
        elif t.kind in ("pos", "yaw_only"):
            a = gd.copter_accel_command(p, v, t.pos, None, None, sh, su, sd, ah, az)
        elif t.kind == "vel":
            a = gd.copter_accel_command(p, v, None, t.vel, t.acc, sh, su, sd, ah, az)
        else:  # accel
            assert t.acc is not None
            a = gd.copter_accel_command(p, v, None, v, t.acc, 1e3, 1e3, 1e3, ah, az)
        if t.yaw_rate_rad_s is not None:
            yaw_rate = t.yaw_rate_rad_s
        elif t.yaw_rad is not None:
            yaw_rate = gd.yaw_rate_towards(yaw, t.yaw_rad, max_rate)
        elif t.kind in ("pos", "posvel") and t.pos is not None and self.params.get("WP_YAW_BEHAVIOR") != 0:
            dn, de = t.pos[0] - p[0], t.pos[1] - p[1]
            yaw_rate = gd.yaw_rate_towards(yaw, math.atan2(de, dn), max_rate) if math.hypot(dn, de) > 2.0 else 0.0
        else:
            yaw_rate = 0.0
        return a, yaw_rate, True

    def _copter_after(self, st: RigidState) -> None:
        if st.on_ground and self.nav.kind != "takeoff":
            if not self.landed:
                self.landed = True
                self.landed_since_s = self.boot_s
                log.info("landed at %.2f s", self.boot_s)
            self.landed_state = LANDED_ON_GROUND
            if self.armed and self.nav.kind == "land":
                seq = self.nav.item_seq
                self._disarm("landed")
                if seq >= 0:
                    self._item_done(seq)
                return
            delay = self.params.get("DISARM_DELAY")
            if self.armed and delay > 0 and self.boot_s - self.landed_since_s > delay:
                self._disarm("auto disarm (landed)")
        elif not st.on_ground:
            self.landed = False
            if self.nav.kind not in ("takeoff", "land"):
                self.landed_state = LANDED_IN_AIR
        if st.on_ground and self.nav.kind == "takeoff":
            self.landed_since_s = self.boot_s

    # ---- rover
    def _rover_limits(self) -> None:
        P = self.params.get
        lim = self.model.limits  # type: ignore[union-attr]
        lim.accel_m_s2 = max(P("ATC_ACCEL_MAX"), 0.1)
        lim.decel_m_s2 = P("ATC_DECEL_MAX") if P("ATC_DECEL_MAX") > 0 else lim.accel_m_s2
        lim.turn_rate_rad_s = math.radians(P("ATC_STR_RAT_MAX")) if P("ATC_STR_RAT_MAX") > 0 else math.radians(360)
        lim.turn_radius_m = P("TURN_RADIUS")

    def _rover_cruise(self) -> float:
        if self.speed_override_m_s:
            return self.speed_override_m_s
        wp = self.params.get("WP_SPEED")
        return wp if wp > 0 else self.params.get("CRUISE_SPEED")

    def _rover_control(self) -> tuple[float, float]:
        if not self.armed:
            return 0.0, 0.0
        p, yaw = self.est_pos(), self.yaw()
        lim = self.model.limits  # type: ignore[union-attr]
        max_rate = lim.turn_rate_rad_s
        if self.mode == "GUIDED" and self.target is not None:
            t = self.target
            if t.times_out and not self.target_timed_out and self.boot_s - t.stamp_s > ROVER_TARGET_TIMEOUT_S:
                self.target_timed_out = True
                self.say(6, "target not received last 3secs, stopping")
            if self.target_timed_out:
                return 0.0, 0.0
            if t.kind == "pos":
                assert t.pos is not None
                if math.hypot(t.pos[0] - p[0], t.pos[1] - p[1]) <= self.params.get("WP_RADIUS"):
                    if t.kind == "pos" and not getattr(t, "_reached", False):
                        setattr(t, "_reached", True)
                        self.say(6, "Reached destination")
                    return 0.0, 0.0
                if getattr(t, "_reached", False):
                    return 0.0, 0.0
                return gd.rover_drive_command(p[:2], yaw, t.pos[:2], self._rover_cruise(), lim.decel_m_s2, max_rate)
            if t.kind == "heading_speed":
                assert t.yaw_rad is not None
                return t.speed_m_s, gd.yaw_rate_towards(yaw, t.yaw_rad, max_rate)
            if t.kind == "turnrate_speed":
                return t.speed_m_s, t.yaw_rate_rad_s or 0.0
            return 0.0, 0.0
        if self.mode == "AUTO":
            self._auto_progress(p)
        nav = self.nav
        if nav.kind == "goto" and nav.pos is not None:
            return gd.rover_drive_command(p[:2], yaw, nav.pos[:2], self._rover_cruise(), lim.decel_m_s2, max_rate)
        if nav.kind == "rtl" and self.home is not None:
            if math.hypot(self.home[0] - p[0], self.home[1] - p[1]) <= self.params.get("WP_RADIUS"):
                if nav.phase != "done":
                    nav.phase = "done"
                    self.say(6, "Reached destination")
                return 0.0, 0.0
            speed = self.params.get("RTL_SPEED") or self._rover_cruise()
            return gd.rover_drive_command(p[:2], yaw, self.home[:2], speed, lim.decel_m_s2, max_rate)
        return 0.0, 0.0

    # ---- AUTO
    def _item_ned(self, it: ms.MissionItem) -> tuple[float, float, float]:
        p = self.est_pos()
        if it.x == 0 and it.y == 0:
            n, e = p[0], p[1]
        else:
            n, e, _ = self.origin.to_ned(it.lat_deg, it.lon_deg, self.origin.alt_m)
        home_d = self.home[2] if self.home else 0.0
        if it.frame in (0, 5):  # AMSL
            d = self.origin.alt_m - it.z
        elif it.frame in (10, 11):  # above terrain
            ground = 0.0 if self.terrain is None else float(self.terrain(n, e))
            d = ground - it.z
        else:  # relative to home
            d = home_d - it.z
        if it.z == 0 and it.command == ms.NAV_WAYPOINT:
            d = p[2]
        return n, e, d

    def _start_item(self) -> None:
        items = self._mission()
        while self.mission_seq < len(items):
            it = items[self.mission_seq]
            self._event("mission_current", self.mission_seq)
            if it.command == ms.DO_CHANGE_SPEED:
                if it.param2 > 0:
                    self.speed_override_m_s = it.param2
                self.mission_seq += 1
                continue
            if not self.armed:
                self.nav = Nav("idle")
                return
            if it.command == ms.NAV_TAKEOFF:
                if self.vehicle == "copter" and self.landed:
                    home_d = self.home[2] if self.home else self.est_pos()[2]
                    self._begin_takeoff(home_d - self._item_ned(it)[2], item_seq=self.mission_seq)
                    return
                self._item_done(self.mission_seq, advance=False)
                self.mission_seq += 1
                continue
            if self.vehicle == "copter" and self.landed:
                self.say(4, "Auto: Missing Takeoff Cmd")
                self.nav = Nav("idle")
                return
            if it.command in (ms.NAV_WAYPOINT, ms.NAV_LOITER_TIME):
                pos = self._item_ned(it)
                if self.vehicle == "rover":
                    pos = (pos[0], pos[1], 0.0)
                self.nav = Nav("goto", pos, item_seq=self.mission_seq)
                return
            if it.command == ms.NAV_LAND:
                p = self.est_pos()
                pos = self._item_ned(it) if (it.x or it.y) else p
                self.nav = Nav("goto", (pos[0], pos[1], p[2]), phase="to_land", item_seq=self.mission_seq)
                if self.vehicle == "rover":
                    self.nav.phase = ""
                return
            if it.command == ms.NAV_RETURN_TO_LAUNCH:
                self.nav = Nav("rtl", self.est_pos(), phase="climb", item_seq=self.mission_seq)
                return
            log.info("mission item %d: command %d not simulated, skipped", self.mission_seq, it.command)
            self.mission_seq += 1
        self._mission_complete()

    def _mission_complete(self) -> None:
        self.say(6, "Mission Complete" if self.vehicle == "rover" else "Mission: complete")
        if self.vehicle == "rover":
            self.mode = "HOLD"
            self._enter_mode("HOLD")
        else:
            p = self.est_pos()
            self.nav = Nav("hold", p) if not self.landed else Nav("idle")

    def _item_done(self, seq: int, advance: bool = True) -> None:
        self._event("item_reached", seq)
        if advance and self.mode == "AUTO":
            self.mission_seq = seq + 1
            self._start_item()

    def _auto_progress(self, p: tuple[float, float, float]) -> None:
        nav = self.nav
        if nav.kind != "goto" or nav.pos is None:
            return
        items = self._mission()
        if not 0 < nav.item_seq < len(items):
            return
        it = items[nav.item_seq]
        if self.vehicle == "copter":
            radius = self.params.get("WPNAV_RADIUS") / 100.0
            dist = math.dist(p, nav.pos)
        else:
            radius = self.params.get("WP_RADIUS")
            dist = math.hypot(p[0] - nav.pos[0], p[1] - nav.pos[1])
        if dist > radius:
            return
        if nav.phase == "to_land":
            self.nav = Nav("land", nav.pos, item_seq=nav.item_seq)
            return
        hold_s = it.param1 if it.command in (ms.NAV_WAYPOINT, ms.NAV_LOITER_TIME) and it.param1 > 0 else 0.0
        if hold_s > 0 and self.vehicle == "copter":
            if nav.hold_until_s < 0:
                nav.hold_until_s = self.boot_s + hold_s
                nav.kind = "goto"
            if self.boot_s < nav.hold_until_s:
                return
        self._item_done(nav.item_seq)
