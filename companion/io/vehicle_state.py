"""Typed vehicle state derived from the autopilot's MAVLink messages.

:class:`VehicleStateTracker` is fed every received message with ``handle(msg, now_s)``, where
``now_s`` is the companion's monotonic clock for a live link or the log's timestamp for a replay;
:meth:`VehicleStateTracker.snapshot` returns an immutable :class:`VehicleState`. The tracker is not
thread-safe by itself: :class:`companion.io.mavlink_link.MavlinkLink` serialises access.

What it derives, all in SI units (MAVLink's scaled integers never leave this module):

- identity: the autopilot's system/component id (locked on the first autopilot HEARTBEAT, or the
  configured system id), vehicle type (``"rover"``, ``"copter"``, ...), autopilot
  (``"ardupilot"``, ``"px4"``); messages from any other system/component are counted and ignored;
- mode by name per vehicle type (ArduPilot copter and rover tables, PX4 main/sub custom mode),
  armed, system status, landed state (EXTENDED_SYS_STATE);
- EKF health from EKF_STATUS_REPORT flags (PX4: ESTIMATOR_STATUS, the same flag bits),
  home (HOME_POSITION), EKF origin (GPS_GLOBAL_ORIGIN),
  local position and velocity NED (LOCAL_POSITION_NED), attitude quaternion (ATTITUDE_QUATERNION,
  or ATTITUDE converted), global position, GPS fix, battery, downward rangefinder
  (DISTANCE_SENSOR with orientation PITCH_270);
- IMU samples (HIGHRES_IMU, SCALED_IMU, RAW_IMU) as :class:`companion.types.ImuSample` in body FRD,
  rad/s and m/s^2, stamped on the companion clock through :class:`companion.io.timesync.TimeSync`;
  only one IMU message type (``imu_source``) is turned into samples, so none is counted twice;
- link health (heartbeat age), autopilot reboot detection (the boot clock, seen in SYSTEM_TIME,
  TIMESYNC answers and the stamps of IMU, position and attitude messages, falls behind its
  prediction by over 1 s and stays there: a message that alone strays from the clock, replayed or
  duplicated, is rejected instead),
  joined STATUSTEXT chunks, message rates per type (sliding window and whole-session).

Bad input (non-finite fields, out-of-range enums, non-unit quaternions, unknown senders) is
logged at debug level, counted in ``VehicleState.rejected`` and ignored: the last good value stays.
"""

from __future__ import annotations

import collections
import logging
import math
from dataclasses import dataclass, field
from typing import Any, Callable

from companion.geometry.geodetic import GeoOrigin
from companion.io.timesync import FAST_ROUNDS, MAX_STAMP_SKEW_S, TimeSync, TimeSyncStatus
from companion.types import ImuSample

log = logging.getLogger(__name__)

GRAVITY_M_S2 = 9.80665  # ArduPilot's GRAVITY_MSS; RAW_IMU/SCALED_IMU accel unit is mG

# --- MAVLink enums used here (numbers, so this module needs no dialect import) ---------------
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_AUTOPILOT_INVALID = 8
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_SENSOR_ROTATION_PITCH_270 = 25  # DISTANCE_SENSOR orientation: pointing down

_AUTOPILOT_NAMES = {MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot", MAV_AUTOPILOT_PX4: "px4", 0: "generic"}
# MAV_TYPE -> vehicle class
_TYPE_CLASS = {
    1: "plane", 2: "copter", 3: "copter", 4: "copter", 13: "copter", 14: "copter", 15: "copter",
    10: "rover", 11: "boat", 12: "submarine", 19: "plane", 20: "plane", 21: "plane", 22: "plane",
    23: "plane", 24: "plane", 25: "plane", 29: "copter",
}
# MAV_TYPEs that are never the vehicle: GCS, onboard controller, gimbal, ADSB, camera, ...
_NON_VEHICLE_TYPES = {6, 18, 26, 27, 30, 31, 32, 33, 34, 35, 36}

ARDUCOPTER_MODES: dict[int, str] = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
    7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD",
    17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL", 22: "FLOWHOLD",
    23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL", 28: "TURTLE",
}
ARDUROVER_MODES: dict[int, str] = {
    0: "MANUAL", 1: "ACRO", 3: "STEERING", 4: "HOLD", 5: "LOITER", 6: "FOLLOW", 7: "SIMPLE",
    8: "DOCK", 9: "CIRCLE", 10: "AUTO", 11: "RTL", 12: "SMART_RTL", 15: "GUIDED", 16: "INITIALISING",
}
PX4_MAIN_MODES: dict[int, str] = {
    1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED",
    8: "RATTITUDE",
}
PX4_AUTO_SUB_MODES: dict[int, str] = {
    1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 7: "RTGS",
    8: "FOLLOW_TARGET", 9: "PRECLAND",
}
LANDED_STATES = {0: "undefined", 1: "on_ground", 2: "in_air", 3: "takeoff", 4: "landing"}

# EKF_STATUS_REPORT flags (ESTIMATOR_STATUS_FLAGS)
EKF_FLAGS: dict[int, str] = {
    1: "attitude", 2: "velocity_horiz", 4: "velocity_vert", 8: "pos_horiz_rel", 16: "pos_horiz_abs",
    32: "pos_vert_abs", 64: "pos_vert_agl", 128: "const_pos_mode", 256: "pred_pos_horiz_rel",
    512: "pred_pos_horiz_abs", 1024: "gps_glitch", 2048: "accel_error",
}
_EKF_NEEDED_FOR_GUIDED = 1 | 2 | 8 | 32  # attitude, horizontal velocity, relative horiz pos, vert pos
_EKF_BAD = 128 | 2048  # constant-position mode (no aiding), accelerometer error

IMU_GAP_FACTOR = 3.0  # an IMU step longer than this many periods is a gap
REBOOT_DROP_S = 1.0  # a boot clock this far off its prediction is a reboot, or a stray message [s]
# a boot clock off its prediction is a reboot only when nothing on the old clock follows for this
# long and a second message agrees with the first on the new one: a replayed or duplicated frame
# (a router's retransmission, a fuzzer) is a single message against a stream that goes on [s]
REBOOT_CONFIRM_S = 0.3
# a restarted boot clock reads at most the time since the last message on the old one, plus the
# transport's latency: a clock confirmed further behind than that stepped back without a reboot [s]
REBOOT_CLOCK_SLACK_S = 2.0

IMU_MESSAGES = ("HIGHRES_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "RAW_IMU")


def vehicle_class(mav_type: int) -> str:
    """MAV_TYPE -> ``"rover"``, ``"copter"``, ``"plane"``, ``"boat"``, ... or ``"unknown"``."""
    return _TYPE_CLASS.get(mav_type, "unknown")


def autopilot_name(autopilot: int) -> str:
    return _AUTOPILOT_NAMES.get(autopilot, f"unknown({autopilot})")


def mode_table(autopilot: int, vclass: str) -> dict[int, str] | None:
    """ArduPilot custom_mode table for a vehicle class (None for PX4 or unknown)."""
    if autopilot != MAV_AUTOPILOT_ARDUPILOTMEGA:
        return None
    if vclass == "copter":
        return ARDUCOPTER_MODES
    if vclass in ("rover", "boat"):
        return ARDUROVER_MODES
    return None


def decode_mode(autopilot: int, mav_type: int, base_mode: int, custom_mode: int) -> str:
    """Mode name from a HEARTBEAT; ``"UNKNOWN(<n>)"`` when the number is not in the table.

    PX4: ``custom_mode = (main << 16) | (sub << 24)``; AUTO modes are named ``"AUTO.<SUB>"``.
    """
    if autopilot == MAV_AUTOPILOT_PX4:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        name = PX4_MAIN_MODES.get(main)
        if name is None:
            return f"UNKNOWN({custom_mode})"
        if name == "AUTO":
            return "AUTO." + PX4_AUTO_SUB_MODES.get(sub, f"UNKNOWN({sub})")
        return name
    table = mode_table(autopilot, vehicle_class(mav_type))
    if table is None:
        return f"UNKNOWN({custom_mode})"
    return table.get(custom_mode, f"UNKNOWN({custom_mode})")


def encode_mode(autopilot: int, vclass: str, name: str) -> tuple[int, int]:
    """Mode name -> ``(custom_mode_main, custom_sub_mode)`` for MAV_CMD_DO_SET_MODE param2/param3.

    ArduPilot: ``(number, 0)``. PX4: ``(main, sub)`` with names like ``"OFFBOARD"`` or
    ``"AUTO.LOITER"``. Raises ``KeyError`` naming the known modes when ``name`` is unknown.
    """
    key = name.upper()
    if autopilot == MAV_AUTOPILOT_PX4:
        main_s, _, sub_s = key.partition(".")
        mains = {v: k for k, v in PX4_MAIN_MODES.items()}
        subs = {v: k for k, v in PX4_AUTO_SUB_MODES.items()}
        if main_s not in mains or (sub_s and (main_s != "AUTO" or sub_s not in subs)):
            raise KeyError(f"unknown PX4 mode {name!r}; known: {sorted(mains)} and AUTO.{sorted(subs)}")
        return mains[main_s], subs.get(sub_s, 0)
    table = mode_table(autopilot, vclass)
    if table is None:
        raise KeyError(f"no mode table for autopilot {autopilot_name(autopilot)} on a {vclass}")
    inv = {v: k for k, v in table.items()}
    if key not in inv:
        raise KeyError(f"unknown {vclass} mode {name!r}; known: {sorted(inv)}")
    return inv[key], 0


def ekf_flag_names(flags: int) -> tuple[str, ...]:
    return tuple(n for bit, n in EKF_FLAGS.items() if flags & bit)


def ekf_ok_for_guided(flags: int) -> bool:
    """True when the EKF flags allow position control (attitude, velocity, position, no fault)."""
    return (flags & _EKF_NEEDED_FOR_GUIDED) == _EKF_NEEDED_FOR_GUIDED and not flags & _EKF_BAD


def _finite(*vals: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals)


def quat_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """ZYX Euler [rad] -> quaternion (w, x, y, z) rotating body FRD into NED."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def imu_to_si(msg_type: str, m: Any) -> tuple[tuple[float, float, float], tuple[float, float, float], float] | None:
    """(gyro [rad/s], accel [m/s^2], boot stamp [s]) from an IMU message, or None if not finite.

    HIGHRES_IMU is SI already (time_usec); RAW_IMU (time_usec) and SCALED_IMU* (time_boot_ms)
    carry accel in mG and gyro in mrad/s.
    """
    if msg_type == "HIGHRES_IMU":
        gyro = (float(m.xgyro), float(m.ygyro), float(m.zgyro))
        acc = (float(m.xacc), float(m.yacc), float(m.zacc))
        boot_s = m.time_usec * 1e-6
    else:
        k_a = GRAVITY_M_S2 * 1e-3
        gyro = (m.xgyro * 1e-3, m.ygyro * 1e-3, m.zgyro * 1e-3)
        acc = (m.xacc * k_a, m.yacc * k_a, m.zacc * k_a)
        boot_s = m.time_usec * 1e-6 if msg_type == "RAW_IMU" else m.time_boot_ms * 1e-3
    if not _finite(*gyro, *acc, boot_s):
        return None
    return gyro, acc, boot_s


# --- small stateful helpers ------------------------------------------------------------------


class RateMeter:
    """Message rates per type: over a sliding window [Hz] and the whole-session mean [Hz].

    Arrival times of the last ``keep_s`` seconds are kept; ``window_s`` is the default window.
    """

    def __init__(self, window_s: float = 2.0, keep_s: float = 5.0) -> None:
        self.window_s = window_s
        self.keep_s = max(keep_s, window_s)
        self._recent: dict[str, collections.deque[float]] = {}
        self._first: dict[str, float] = {}
        self._last: dict[str, float] = {}
        self._count: collections.Counter[str] = collections.Counter()

    def add(self, msg_type: str, now_s: float) -> None:
        dq = self._recent.setdefault(msg_type, collections.deque())
        dq.append(now_s)
        while dq and dq[0] < now_s - self.keep_s:
            dq.popleft()
        self._first.setdefault(msg_type, now_s)
        self._last[msg_type] = now_s
        self._count[msg_type] += 1

    def window_rates_hz(self, now_s: float, window_s: float | None = None) -> dict[str, float]:
        """Messages per second over the last ``window_s`` (0 for types gone quiet)."""
        w = self.window_s if window_s is None else min(window_s, self.keep_s)
        return {t: sum(1 for x in dq if now_s - w < x <= now_s) / w for t, dq in self._recent.items()}

    def session_rates_hz(self) -> dict[str, float]:
        """(count - 1) / (last - first) per type; types seen once or over ~0 s give 0."""
        out = {}
        for t, n in self._count.items():
            span = self._last[t] - self._first[t]
            out[t] = (n - 1) / span if n > 1 and span > 1e-6 else 0.0
        return out

    def counts(self) -> dict[str, int]:
        return dict(self._count)


@dataclass(frozen=True)
class StatusText:
    stamp_s: float
    severity: int  # MAV_SEVERITY 0 (emergency) .. 7 (debug)
    text: str


class StatusTextJoiner:
    """Joins MAVLink 2 STATUSTEXT chunks (same ``id``, ``chunk_seq`` 0, 1, ...) into one text.

    A chunk shorter than 50 characters ends its text; an incomplete text is flushed after
    ``timeout_s`` with what arrived (missing chunks marked ``...``).
    """

    def __init__(self, timeout_s: float = 1.0) -> None:
        self.timeout_s = timeout_s
        self._parts: dict[int, tuple[float, int, dict[int, str]]] = {}

    def add(self, severity: int, text: str, msg_id: int, chunk_seq: int, now_s: float) -> list[StatusText]:
        done = self.flush_stale(now_s)
        if msg_id == 0:
            done.append(StatusText(now_s, severity, text))
            return done
        start, sev, parts = self._parts.setdefault(msg_id, (now_s, severity, {}))
        parts[chunk_seq] = text
        if len(text) < 50:
            done.append(StatusText(now_s, sev, self._join(parts)))
            del self._parts[msg_id]
        return done

    def flush_stale(self, now_s: float) -> list[StatusText]:
        out = []
        for mid in [k for k, (t0, _, _) in self._parts.items() if now_s - t0 > self.timeout_s]:
            t0, sev, parts = self._parts.pop(mid)
            out.append(StatusText(now_s, sev, self._join(parts)))
        return out

    @staticmethod
    def _join(parts: dict[int, str]) -> str:
        out = []
        for i in range(max(parts) + 1):
            out.append(parts.get(i, "..."))
        return "".join(out)


# --- the snapshot ----------------------------------------------------------------------------


@dataclass(frozen=True)
class GeoPoint:
    """A geodetic point: latitude/longitude [deg], altitude AMSL [m]."""

    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True)
class EkfStatus:
    stamp_s: float
    flags: int
    flag_names: tuple[str, ...]
    ok_for_guided: bool
    has_absolute_position: bool
    velocity_variance: float
    pos_horiz_variance: float
    pos_vert_variance: float


@dataclass(frozen=True)
class RangeReading:
    """Downward rangefinder (DISTANCE_SENSOR, orientation PITCH_270): distance and limits [m]."""

    stamp_s: float
    distance_m: float
    min_m: float
    max_m: float
    in_range: bool


@dataclass(frozen=True)
class VehicleState:
    """Immutable snapshot of everything the link derived. ``None`` = not received (yet)."""

    stamp_s: float  # when the snapshot was taken (companion clock or log clock) [s]
    system_id: int | None
    component_id: int | None
    vehicle_type: str  # "rover", "copter", ... "unknown" before the first HEARTBEAT
    mav_type: int | None
    autopilot: str  # "ardupilot", "px4", ... "unknown"
    autopilot_id: int | None
    mode: str  # e.g. "GUIDED"; "UNKNOWN" before the first HEARTBEAT
    custom_mode: int | None
    armed: bool
    system_status: int | None
    landed_state: str | None  # "on_ground", "in_air", "takeoff", "landing", "undefined"
    ekf: EkfStatus | None
    home: GeoPoint | None
    home_ned_m: tuple[float, float, float] | None  # home in the local NED frame of the origin
    origin: GeoPoint | None  # EKF origin: the geodetic point of local NED (0, 0, 0)
    origin_source: str | None  # "GPS_GLOBAL_ORIGIN", or "HOME_POSITION" (derived from home and its local position)
    position_ned_m: tuple[float, float, float] | None
    velocity_ned_m_s: tuple[float, float, float] | None
    position_stamp_s: float | None  # autopilot sample time on our clock (TIMESYNC), else arrival [s]
    attitude_q_wxyz: tuple[float, float, float, float] | None  # body FRD -> NED
    attitude_stamp_s: float | None
    global_position: GeoPoint | None
    relative_alt_m: float | None
    gps_fix_type: int | None
    gps_satellites: int | None
    battery_v: float | None
    battery_pct: float | None
    rangefinder: RangeReading | None
    heartbeat_age_s: float | None
    link_ok: bool
    boot_s: float | None  # autopilot time since boot from SYSTEM_TIME [s]
    reboot_count: int
    timesync: TimeSyncStatus
    clock_jumps: int  # steps of the autopilot's boot clock without a reboot (a time source's correction)
    # while the daemon re-synchronises after the newest step: e.g. "autopilot clock jumped +5.0 s"
    # (None once FAST_ROUNDS TIMESYNC rounds on the new clock are in)
    clock_jump_fault: str | None
    imu_source: str | None
    imu_count: int
    imu_rate_hz: float
    imu_gaps: int  # steps of the IMU boot stamps longer than 3 typical periods
    imu_max_gap_s: float  # the longest such step [s]
    message_rates_hz: dict[str, float] = field(default_factory=dict)
    statustexts: tuple[StatusText, ...] = ()
    rejected: dict[str, int] = field(default_factory=dict)
    foreign_messages: int = 0  # from systems/components other than the autopilot
    bad_data: int = 0  # bytes that did not parse (garbage, bad CRC, truncated)

    @property
    def ekf_ok(self) -> bool:
        return self.ekf is not None and self.ekf.ok_for_guided


@dataclass
class _Mut:
    """Mutable working copy of the derived fields (see VehicleState for meaning)."""

    system_id: int | None = None
    component_id: int | None = None
    mav_type: int | None = None
    autopilot_id: int | None = None
    base_mode: int = 0
    custom_mode: int | None = None
    system_status: int | None = None
    landed_state: str | None = None
    ekf: EkfStatus | None = None
    home: GeoPoint | None = None
    home_ned_m: tuple[float, float, float] | None = None
    origin: GeoPoint | None = None
    origin_source: str | None = None
    position_ned_m: tuple[float, float, float] | None = None
    velocity_ned_m_s: tuple[float, float, float] | None = None
    position_stamp_s: float | None = None
    attitude_q: tuple[float, float, float, float] | None = None
    attitude_stamp_s: float | None = None
    quat_seen: bool = False
    global_position: GeoPoint | None = None
    relative_alt_m: float | None = None
    gps_fix_type: int | None = None
    gps_satellites: int | None = None
    battery_v: float | None = None
    battery_pct: float | None = None
    rangefinder: RangeReading | None = None
    last_heartbeat_s: float | None = None
    boot_ms: int | None = None
    reboot_count: int = 0
    clock_jumps: int = 0
    clock_jump_s: float | None = None  # the newest step of the boot clock [s], until a reboot
    imu_count: int = 0
    imu_last_boot_s: float | None = None
    imu_gaps: int = 0
    imu_max_gap_s: float = 0.0


class VehicleStateTracker:
    """Derives :class:`VehicleState` from messages. See the module docstring.

    ``target_system``: lock onto this system id (0 = the first autopilot HEARTBEAT).
    ``heartbeat_timeout_s``: the link is reported lost after this long without a HEARTBEAT.
    ``imu_source``: the IMU message type turned into samples (None = the first one seen).
    ``on_imu``, ``on_reboot``, ``on_statustext``: callbacks (called with the tracker's caller's lock held);
    ``on_pose``: ``fn(kind, stamp_s, value)`` for every accepted pose sample, ``kind`` "position" (NED
    metres, then the velocity NED in m/s: six values) or "attitude" (quaternion w, x, y, z), so a trajectory can keep every sample, not only the latest.
    ``require_timesync``: emit IMU samples only once a TIMESYNC round gives the clock offset (live
    links), so the switch from the arrival-time fallback cannot make stamps jump; replays use the
    fallback, and so does a live link whose autopilot leaves TIMESYNC unanswered for
    ``timesync_grace_s`` (logged). Emitted stamps are strictly increasing: a sample that would go back is dropped.
    """

    def __init__(
        self,
        target_system: int = 0,
        heartbeat_timeout_s: float = 3.0,
        imu_source: str | None = None,
        timesync: TimeSync | None = None,
        on_imu: Callable[[ImuSample], None] | None = None,
        on_reboot: Callable[[int], None] | None = None,
        on_statustext: Callable[[StatusText], None] | None = None,
        on_pose: Callable[[str, float, tuple[float, ...]], None] | None = None,
        statustext_keep: int = 50,
        require_timesync: bool = False,
        timesync_grace_s: float = 3.0,
    ) -> None:
        self.target_system = target_system
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.imu_source = imu_source
        self.timesync = timesync if timesync is not None else TimeSync()
        self.on_imu = on_imu
        self.on_reboot = on_reboot
        self.on_statustext = on_statustext
        self.on_pose = on_pose
        self.require_timesync = require_timesync
        self.imu_waiting_sync = 0  # samples dropped before the first TIMESYNC round (live links)
        self.timesync_grace_s = timesync_grace_s
        self._sync_wait_since_s: float | None = None
        self._imu_last_stamp_s: float | None = None
        self._imu_dt_ema: float | None = None
        self._boot_ref: tuple[float, float] | None = None  # (now_s, boot_s) of the last boot-clock evidence
        # evidence off the clock's prediction: (first now_s, latest (now_s, boot_s), agreeing count)
        self._boot_candidate: tuple[float, tuple[float, float], int] | None = None
        self.rates = RateMeter()
        self.joiner = StatusTextJoiner()
        self.statustexts: collections.deque[StatusText] = collections.deque(maxlen=statustext_keep)
        self.rejected: collections.Counter[str] = collections.Counter()
        self.foreign = 0
        self.bad_data = 0
        self.m = _Mut()
        # history for `inspect`
        self.modes_seen: list[str] = []
        self.mode_changes: list[tuple[float, str]] = []
        self.armed_intervals: list[list[float]] = []  # [start_s, end_s] ; end nan while armed
        self.first_stamp_s: float | None = None
        self.last_stamp_s: float | None = None

    # -- identity -----------------------------------------------------------------------------

    @property
    def vehicle_type(self) -> str:
        return "unknown" if self.m.mav_type is None else vehicle_class(self.m.mav_type)

    @property
    def armed(self) -> bool:
        return bool(self.m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> str:
        if self.m.custom_mode is None or self.m.autopilot_id is None or self.m.mav_type is None:
            return "UNKNOWN"
        return decode_mode(self.m.autopilot_id, self.m.mav_type, self.m.base_mode, self.m.custom_mode)

    def _reject(self, what: str, detail: str) -> None:
        self.rejected[what] += 1
        log.debug("ignored %s: %s", what, detail)

    def _is_vehicle_heartbeat(self, msg: Any) -> bool:
        if msg.autopilot == MAV_AUTOPILOT_INVALID or msg.type in _NON_VEHICLE_TYPES:
            return False
        if msg.get_srcSystem() in (0, 255):
            return False  # 255 is a ground station's id: we would then speak as one
        if self.target_system and msg.get_srcSystem() != self.target_system:
            return False
        return True

    # -- entry point ----------------------------------------------------------------------------

    def handle(self, msg: Any, now_s: float) -> None:
        """Feed one received pymavlink message at time ``now_s`` [s]. Never raises on bad content."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.bad_data += 1
            return
        if self.first_stamp_s is None:
            self.first_stamp_s = now_s
        self.last_stamp_s = now_s
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.m.system_id is None:
            if mtype == "HEARTBEAT" and self._is_vehicle_heartbeat(msg):
                self.m.system_id, self.m.component_id = src
                log.info("autopilot found: system %d component %d (type %d, autopilot %d)",
                         src[0], src[1], msg.type, msg.autopilot)
            else:
                self.foreign += 1
                return
        if src != (self.m.system_id, self.m.component_id):
            self.foreign += 1
            return
        self.rates.add(mtype, now_s)
        handler = _HANDLERS.get(mtype)
        if handler is None:
            return
        try:
            handler(self, msg, now_s)
        except (AttributeError, TypeError, ValueError, OverflowError) as e:
            self._reject(mtype, f"malformed: {e}")

    # -- handlers ----------------------------------------------------------------------------------

    def _heartbeat(self, msg: Any, now_s: float) -> None:
        if msg.autopilot == MAV_AUTOPILOT_INVALID or msg.type in _NON_VEHICLE_TYPES:
            self._reject("HEARTBEAT", f"non-vehicle heartbeat type {msg.type} from the autopilot id")
            return
        was_armed = self.armed
        old_mode = self.mode if self.m.custom_mode is not None else None
        self.m.mav_type = msg.type
        self.m.autopilot_id = msg.autopilot
        self.m.base_mode = msg.base_mode
        self.m.custom_mode = msg.custom_mode
        self.m.system_status = msg.system_status
        self.m.last_heartbeat_s = now_s
        mode = self.mode
        if mode != old_mode:
            self.mode_changes.append((now_s, mode))
            if mode not in self.modes_seen:
                self.modes_seen.append(mode)
        if self.armed and not was_armed:
            self.armed_intervals.append([now_s, float("nan")])
        elif was_armed and not self.armed and self.armed_intervals:
            self.armed_intervals[-1][1] = now_s

    def _system_time(self, msg: Any, now_s: float) -> None:
        boot_ms = int(msg.time_boot_ms)
        if self.observe_boot_clock(boot_ms * 1e-3, now_s, "SYSTEM_TIME"):
            self.m.boot_ms = boot_ms

    def observe_boot_clock(self, boot_s: float, now_s: float, what: str | None = None) -> bool:
        """Evidence of the autopilot's boot clock (SYSTEM_TIME, TIMESYNC answers, the stamps of IMU,
        position and attitude messages); False when the message strays from the clock: its sender
        should not use it (counted in ``rejected[what]`` when ``what`` names it).

        The boot clock advances with ours. One that reads more than ``REBOOT_DROP_S`` off where the
        last evidence predicts is either a reboot (behind) or a stray message (a replayed or
        duplicated frame). It is a reboot when, for ``REBOOT_CONFIRM_S``, no evidence on the old
        clock follows and a later message agrees with it on the new one; until then (and for good
        when the old clock goes on) the stray messages are rejected. A step confirmed the same way
        that is ahead, or behind but further than a restarted clock could read (its time since the
        last message on the old clock, ``REBOOT_CLOCK_SLACK_S`` allowed), is the autopilot's clock
        stepping without a reboot (a time source's correction): :meth:`_clock_stepped`. This catches
        a reboot even when the restarted autopilot streams nothing (ArduPilot forgets requested
        rates), as long as TIMESYNC is answered.
        """
        ref = self._boot_ref
        if ref is None:
            self._boot_ref = (now_s, boot_s)
            return True
        dev = boot_s - (ref[1] + (now_s - ref[0]))
        if abs(dev) <= REBOOT_DROP_S:
            self._boot_ref = (now_s, boot_s)
            self._boot_candidate = None
            return True
        cand = self._boot_candidate
        if cand is not None and abs(boot_s - (cand[1][1] + (now_s - cand[1][0]))) <= REBOOT_DROP_S:
            first_s, n = cand[0], cand[2] + 1
            if now_s - first_s >= REBOOT_CONFIRM_S and n >= 2:
                self._boot_ref, self._boot_candidate = (now_s, boot_s), None
                if dev < 0 and boot_s <= now_s - ref[0] + REBOOT_CLOCK_SLACK_S:
                    self._rebooted(int((boot_s - dev) * 1e3), int(boot_s * 1e3))
                else:
                    self._clock_stepped(dev)
                return True
            self._boot_candidate = (first_s, (now_s, boot_s), n)
        elif cand is None or now_s - cand[1][0] > REBOOT_CONFIRM_S:
            self._boot_candidate = (now_s, (now_s, boot_s), 1)
        if what is not None:
            self._reject(what, f"boot time {boot_s:.3f} s is {dev:+.1f} s off the autopilot's clock: "
                               "a replayed or stray message (or a reboot, if the clock stays there)")
        return False

    def _clock_stepped(self, step_s: float) -> None:
        """The autopilot's boot clock stepped by ``step_s`` without a reboot: the TIMESYNC offset is
        wrong by the step, so it starts afresh; until its rounds are in again, IMU samples wait (as at
        the start), positions and frames are stamped on arrival, and ``clock_jump_fault`` names it."""
        self.m.clock_jumps += 1
        self.m.clock_jump_s = step_s
        log.warning("autopilot boot clock jumped %+.1f s without a reboot: re-synchronising", step_s)
        self.timesync.reset()
        self._sync_wait_since_s = None
        self.m.imu_last_boot_s = None  # the next IMU step is not a gap (nor, after a step back, a reorder)

    def _rebooted(self, prev_ms: int, boot_ms: int) -> None:
        self.m.reboot_count += 1
        self.m.clock_jump_s = None
        log.warning("autopilot reboot detected: boot time %.1f s expected, %.1f s seen (reboot #%d)",
                    prev_ms * 1e-3, boot_ms * 1e-3, self.m.reboot_count)
        self.timesync.reset()
        self.m.home = self.m.home_ned_m = self.m.origin = self.m.origin_source = None
        self.m.ekf = None
        self.m.position_ned_m = self.m.velocity_ned_m_s = self.m.position_stamp_s = None
        self.m.imu_last_boot_s = None
        self._imu_last_stamp_s = None  # a consumer sees the reboot through reboot_count
        if self.on_reboot is not None:
            self.on_reboot(self.m.reboot_count)

    def _extended_sys_state(self, msg: Any, now_s: float) -> None:
        if msg.landed_state not in LANDED_STATES:
            self._reject("EXTENDED_SYS_STATE", f"landed_state {msg.landed_state} not in 0..4")
            return
        self.m.landed_state = LANDED_STATES[msg.landed_state]

    def _ekf_status(self, msg: Any, now_s: float) -> None:
        flags = int(msg.flags)
        if flags < 0 or flags >= 1 << 16:
            self._reject(msg.get_type(), f"flags {flags} out of uint16")
            return
        if msg.get_type() == "ESTIMATOR_STATUS":  # PX4: innovation test ratios in place of variances
            variances = (float(msg.vel_ratio), float(msg.pos_horiz_ratio), float(msg.pos_vert_ratio))
        else:
            variances = (float(msg.velocity_variance), float(msg.pos_horiz_variance), float(msg.pos_vert_variance))
        self.m.ekf = EkfStatus(now_s, flags, ekf_flag_names(flags), ekf_ok_for_guided(flags), bool(flags & 16), *variances)

    @staticmethod
    def _geo(lat_e7: int, lon_e7: int, alt_mm: int) -> GeoPoint | None:
        lat, lon = lat_e7 * 1e-7, lon_e7 * 1e-7
        if not (-90 <= lat <= 90 and -180 <= lon <= 180) or (lat_e7 == 0 and lon_e7 == 0):
            return None
        return GeoPoint(lat, lon, alt_mm * 1e-3)

    def _home(self, msg: Any, now_s: float) -> None:
        g = self._geo(msg.latitude, msg.longitude, msg.altitude)
        if g is None:
            self._reject("HOME_POSITION", f"lat/lon {msg.latitude}, {msg.longitude} out of range")
            return
        self.m.home = g
        if _finite(msg.x, msg.y, msg.z):
            self.m.home_ned_m = (float(msg.x), float(msg.y), float(msg.z))
            if self.m.origin_source != "GPS_GLOBAL_ORIGIN":
                # HOME_POSITION carries home both geodetic and in the local frame: the origin is
                # home moved back by its local position (for autopilots that do not send the origin)
                lat, lon, alt = GeoOrigin(g.lat_deg, g.lon_deg, g.alt_m).to_geodetic(
                    -self.m.home_ned_m[0], -self.m.home_ned_m[1], -self.m.home_ned_m[2])
                self.m.origin = GeoPoint(lat, lon, alt)
                self.m.origin_source = "HOME_POSITION"

    def _origin(self, msg: Any, now_s: float) -> None:
        g = self._geo(msg.latitude, msg.longitude, msg.altitude)
        if g is None:
            self._reject("GPS_GLOBAL_ORIGIN", f"lat/lon {msg.latitude}, {msg.longitude} out of range")
            return
        self.m.origin = g
        self.m.origin_source = "GPS_GLOBAL_ORIGIN"

    def _local_position(self, msg: Any, now_s: float) -> None:
        vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
        if not _finite(*vals) or max(abs(v) for v in vals) > 1e7:
            self._reject("LOCAL_POSITION_NED", f"non-finite or absurd values {vals}")
            return
        if not self._on_boot_clock(msg.time_boot_ms, now_s, "LOCAL_POSITION_NED"):
            return
        self.m.position_ned_m = (float(msg.x), float(msg.y), float(msg.z))
        self.m.velocity_ned_m_s = (float(msg.vx), float(msg.vy), float(msg.vz))
        self.m.position_stamp_s = self._stamp_boot_ms(msg.time_boot_ms, now_s)
        if self.on_pose is not None:
            self.on_pose("position", self.m.position_stamp_s, self.m.position_ned_m + self.m.velocity_ned_m_s)

    def _imu_period(self, dt_s: float) -> None:
        """Track the IMU period (EMA over normal steps) and count gaps (> 3 periods)."""
        ema = self._imu_dt_ema
        if ema is not None and dt_s > IMU_GAP_FACTOR * ema:
            self.m.imu_gaps += 1
            self.m.imu_max_gap_s = max(self.m.imu_max_gap_s, dt_s)
            log.debug("IMU gap of %.3f s (period %.4f s)", dt_s, ema)
            return
        self._imu_dt_ema = dt_s if ema is None else 0.95 * ema + 0.05 * dt_s

    def _on_boot_clock(self, time_boot_ms: int, now_s: float, what: str) -> bool:
        """A message stamped ``time_boot_ms`` is on the autopilot's clock (0: unstamped, accepted)."""
        return time_boot_ms <= 0 or self.observe_boot_clock(time_boot_ms * 1e-3, now_s, what)

    def _stamp_boot_ms(self, time_boot_ms: int, now_s: float) -> float:
        """The autopilot's sample time on our clock once TIMESYNC is good, else the arrival time."""
        if time_boot_ms > 0 and self.timesync.status().ok:
            local = self.timesync.boot_to_local_s(time_boot_ms * 1e-3)
            if local is not None and abs(local - now_s) < MAX_STAMP_SKEW_S:
                return local
        return now_s

    def _attitude_quaternion(self, msg: Any, now_s: float) -> None:
        q = (msg.q1, msg.q2, msg.q3, msg.q4)
        if not _finite(*q):
            self._reject("ATTITUDE_QUATERNION", f"non-finite quaternion {q}")
            return
        n = math.sqrt(sum(c * c for c in q))
        if abs(n - 1.0) > 0.05:
            self._reject("ATTITUDE_QUATERNION", f"quaternion norm {n:.3f} is not 1")
            return
        if not self._on_boot_clock(msg.time_boot_ms, now_s, "ATTITUDE_QUATERNION"):
            return
        self.m.attitude_q = tuple(float(c) / n for c in q)  # type: ignore[assignment]
        self.m.attitude_stamp_s = self._stamp_boot_ms(msg.time_boot_ms, now_s)
        self.m.quat_seen = True
        if self.on_pose is not None:
            self.on_pose("attitude", self.m.attitude_stamp_s, self.m.attitude_q)

    def _attitude(self, msg: Any, now_s: float) -> None:
        if not self._on_boot_clock(msg.time_boot_ms, now_s, "ATTITUDE") or self.m.quat_seen:
            return  # ATTITUDE_QUATERNION is the primary source
        rpy = (msg.roll, msg.pitch, msg.yaw)
        if not _finite(*rpy) or max(abs(v) for v in rpy) > 2 * math.pi + 0.1:
            self._reject("ATTITUDE", f"non-finite or out-of-range angles {rpy}")
            return
        self.m.attitude_q = quat_from_euler(*rpy)
        self.m.attitude_stamp_s = self._stamp_boot_ms(msg.time_boot_ms, now_s)
        if self.on_pose is not None:
            self.on_pose("attitude", self.m.attitude_stamp_s, self.m.attitude_q)

    def _global_position(self, msg: Any, now_s: float) -> None:
        if not self._on_boot_clock(msg.time_boot_ms, now_s, "GLOBAL_POSITION_INT"):
            return
        g = self._geo(msg.lat, msg.lon, msg.alt)
        if g is None:
            return  # no fix yet (0, 0): not an error
        self.m.global_position = g
        self.m.relative_alt_m = msg.relative_alt * 1e-3

    def _gps_raw(self, msg: Any, now_s: float) -> None:
        if not 0 <= msg.fix_type <= 8:
            self._reject("GPS_RAW_INT", f"fix_type {msg.fix_type} not in 0..8")
            return
        self.m.gps_fix_type = int(msg.fix_type)
        self.m.gps_satellites = None if msg.satellites_visible == 255 else int(msg.satellites_visible)

    def _sys_status(self, msg: Any, now_s: float) -> None:
        if msg.voltage_battery not in (0, 65535):
            self.m.battery_v = msg.voltage_battery * 1e-3
        if 0 <= msg.battery_remaining <= 100:
            self.m.battery_pct = float(msg.battery_remaining)

    def _distance_sensor(self, msg: Any, now_s: float) -> None:
        if msg.orientation != MAV_SENSOR_ROTATION_PITCH_270:
            return  # only the downward rangefinder is used
        d, lo, hi = msg.current_distance * 1e-2, msg.min_distance * 1e-2, msg.max_distance * 1e-2
        if hi <= 0 or lo > hi:
            self._reject("DISTANCE_SENSOR", f"limits min {lo} m > max {hi} m")
            return
        self.m.rangefinder = RangeReading(now_s, d, lo, hi, lo <= d <= hi)

    def _statustext(self, msg: Any, now_s: float) -> None:
        text = msg.text
        if isinstance(text, bytes):
            text = text.decode("utf-8", "replace")
        text = text.split("\x00", 1)[0]
        sev = int(msg.severity) if 0 <= msg.severity <= 7 else 6
        msg_id = int(getattr(msg, "id", 0) or 0)
        seq = int(getattr(msg, "chunk_seq", 0) or 0)
        for st in self.joiner.add(sev, text, msg_id, seq, now_s):
            self.statustexts.append(st)
            log.info("autopilot says [%d]: %s", st.severity, st.text)
            if self.on_statustext is not None:
                self.on_statustext(st)

    def _timesync(self, msg: Any, now_s: float) -> None:
        pass  # the link handles TIMESYNC (it needs its own clock in ns and may have to answer)

    def _imu(self, msg: Any, now_s: float) -> None:
        mtype = msg.get_type()
        if self.imu_source is None:
            self.imu_source = mtype
        if mtype != self.imu_source:
            return
        conv = imu_to_si(mtype, msg)
        if conv is None:
            self._reject(mtype, "non-finite IMU fields")
            return
        gyro, acc, boot_s = conv
        if max(abs(g) for g in gyro) > 70.0 or max(abs(a) for a in acc) > 1600.0:
            self._reject(mtype, f"IMU values out of range gyro {gyro} rad/s accel {acc} m/s^2")
            return
        if not self.observe_boot_clock(boot_s, now_s, mtype):
            return
        last = self.m.imu_last_boot_s
        if last is not None and boot_s <= last:
            self._reject(mtype, f"IMU stamp {boot_s:.6f} s not after previous {last:.6f} s")
            return
        if last is not None:
            self._imu_period(boot_s - last)
        self.m.imu_last_boot_s = boot_s
        self.timesync.observe_arrival(int(boot_s * 1e9), int(now_s * 1e9))
        if self.require_timesync and not self.timesync.status().ok:
            if self._sync_wait_since_s is None:
                self._sync_wait_since_s = now_s
            if now_s - self._sync_wait_since_s < self.timesync_grace_s:
                self.imu_waiting_sync += 1
                return
            self.require_timesync = False
            log.warning("no TIMESYNC answer within %.1f s: IMU stamped from arrival times "
                        "(biased by the smallest transport latency)", self.timesync_grace_s)
        local = self.timesync.boot_to_local_s(boot_s)
        stamp = now_s if local is None else local
        if self._imu_last_stamp_s is not None and stamp <= self._imu_last_stamp_s:
            self._reject(mtype, f"IMU stamp {stamp:.6f} s would go back (offset re-estimated)")
            return
        self._imu_last_stamp_s = stamp
        self.m.imu_count += 1
        if self.on_imu is not None:
            self.on_imu(ImuSample(stamp, gyro, acc))

    # -- snapshot -------------------------------------------------------------------------------------

    def snapshot(self, now_s: float, window_rates: bool = True) -> VehicleState:
        """Immutable state at ``now_s``; rates over the sliding window or the whole session."""
        m = self.m
        for st in self.joiner.flush_stale(now_s):
            self.statustexts.append(st)
        age = None if m.last_heartbeat_s is None else max(0.0, now_s - m.last_heartbeat_s)
        rates = self.rates.window_rates_hz(now_s) if window_rates else self.rates.session_rates_hz()
        imu_rate = rates.get(self.imu_source, 0.0) if self.imu_source else 0.0
        ts = self.timesync.status()
        return VehicleState(
            stamp_s=now_s,
            system_id=m.system_id,
            component_id=m.component_id,
            vehicle_type=self.vehicle_type,
            mav_type=m.mav_type,
            autopilot="unknown" if m.autopilot_id is None else autopilot_name(m.autopilot_id),
            autopilot_id=m.autopilot_id,
            mode=self.mode,
            custom_mode=m.custom_mode,
            armed=self.armed,
            system_status=m.system_status,
            landed_state=m.landed_state,
            ekf=m.ekf,
            home=m.home,
            home_ned_m=m.home_ned_m,
            origin=m.origin,
            origin_source=m.origin_source,
            position_ned_m=m.position_ned_m,
            velocity_ned_m_s=m.velocity_ned_m_s,
            position_stamp_s=m.position_stamp_s,
            attitude_q_wxyz=m.attitude_q,
            attitude_stamp_s=m.attitude_stamp_s,
            global_position=m.global_position,
            relative_alt_m=m.relative_alt_m,
            gps_fix_type=m.gps_fix_type,
            gps_satellites=m.gps_satellites,
            battery_v=m.battery_v,
            battery_pct=m.battery_pct,
            rangefinder=m.rangefinder,
            heartbeat_age_s=age,
            link_ok=age is not None and age < self.heartbeat_timeout_s,
            boot_s=None if m.boot_ms is None else m.boot_ms * 1e-3,
            reboot_count=m.reboot_count,
            timesync=ts,
            clock_jumps=m.clock_jumps,
            clock_jump_fault=(None if m.clock_jump_s is None or ts.rounds >= FAST_ROUNDS
                              else f"autopilot clock jumped {m.clock_jump_s:+.1f} s"),
            imu_source=self.imu_source,
            imu_count=m.imu_count,
            imu_rate_hz=imu_rate,
            imu_gaps=m.imu_gaps,
            imu_max_gap_s=m.imu_max_gap_s,
            message_rates_hz=rates,
            statustexts=tuple(self.statustexts),
            rejected=dict(self.rejected),
            foreign_messages=self.foreign,
            bad_data=self.bad_data,
        )


_HANDLERS: dict[str, Callable[[VehicleStateTracker, Any, float], None]] = {
    "HEARTBEAT": VehicleStateTracker._heartbeat,
    "SYSTEM_TIME": VehicleStateTracker._system_time,
    "EXTENDED_SYS_STATE": VehicleStateTracker._extended_sys_state,
    "EKF_STATUS_REPORT": VehicleStateTracker._ekf_status,
    "ESTIMATOR_STATUS": VehicleStateTracker._ekf_status,
    "HOME_POSITION": VehicleStateTracker._home,
    "GPS_GLOBAL_ORIGIN": VehicleStateTracker._origin,
    "LOCAL_POSITION_NED": VehicleStateTracker._local_position,
    "ATTITUDE_QUATERNION": VehicleStateTracker._attitude_quaternion,
    "ATTITUDE": VehicleStateTracker._attitude,
    "GLOBAL_POSITION_INT": VehicleStateTracker._global_position,
    "GPS_RAW_INT": VehicleStateTracker._gps_raw,
    "SYS_STATUS": VehicleStateTracker._sys_status,
    "DISTANCE_SENSOR": VehicleStateTracker._distance_sensor,
    "STATUSTEXT": VehicleStateTracker._statustext,
    "TIMESYNC": VehicleStateTracker._timesync,
    **{t: VehicleStateTracker._imu for t in IMU_MESSAGES},
}
