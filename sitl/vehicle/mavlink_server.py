"""The autopilot's MAVLink side: message handling, per-channel streams, commands and acks.

Runs entirely on the simulator thread: ``process_inbox()`` at each step handles what the reader
thread queued (so inputs take effect at step boundaries), ``tick()`` sends what is due. Every
command is answered with COMMAND_ACK addressed to its sender on the channel it came in on;
malformed, foreign or nonsensical input is logged and ignored.
"""

from __future__ import annotations

import collections

import logging
import math
import queue
import time
import struct
from typing import TYPE_CHECKING, Any, Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.errors import ContractError
from companion.geometry import euler_from_R, quat_from_R
from sitl.vehicle import autopilot as ap
from sitl.vehicle import guidance as gd
from sitl.vehicle.links import Link, LinkSet
from sitl.vehicle.mission import MissionItem, MissionProtocol
from sitl.vehicle.params import ParamStore

if TYPE_CHECKING:
    from sitl.vehicle.simulator import Simulator

log = logging.getLogger(__name__)

ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4

# message ids
HEARTBEAT, SYS_STATUS, SYSTEM_TIME, GPS_RAW_INT = 0, 1, 2, 24
SCALED_IMU, RAW_IMU, ATTITUDE, ATTITUDE_QUATERNION = 26, 27, 30, 31
LOCAL_POSITION_NED, GLOBAL_POSITION_INT, MISSION_CURRENT, VFR_HUD = 32, 33, 42, 74
DISTANCE_SENSOR = 132
POSITION_TARGET_LOCAL_NED, POSITION_TARGET_GLOBAL_INT, HIGHRES_IMU, SIM_STATE = 85, 87, 105, 108
AUTOPILOT_VERSION, SIMSTATE, EKF_STATUS_REPORT, HOME_POSITION, EXTENDED_SYS_STATE = 148, 164, 193, 242, 245
IMU_IDS = (SCALED_IMU, RAW_IMU, HIGHRES_IMU)

# REQUEST_DATA_STREAM groups -> messages (ArduPilot's SRn_ groups, reduced to what is simulated)
DATA_STREAMS = {
    1: (RAW_IMU, SCALED_IMU),  # RAW_SENSORS
    2: (SYS_STATUS, GPS_RAW_INT, MISSION_CURRENT, POSITION_TARGET_GLOBAL_INT),  # EXTENDED_STATUS
    6: (GLOBAL_POSITION_INT, LOCAL_POSITION_NED),  # POSITION
    10: (ATTITUDE, SIMSTATE),  # EXTRA1
    11: (VFR_HUD,),  # EXTRA2
    12: (SYSTEM_TIME, EKF_STATUS_REPORT),  # EXTRA3
}

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)
FLIGHT_SW_VERSION = (4 << 24) | (6 << 16) | (0 << 8) | 255  # 4.6.0 official

# sensor bits for SYS_STATUS: gyro, accel, mag, baro, gps, ahrs, motor outputs, logging, battery, prearm
_SENSORS = 0x1 | 0x2 | 0x4 | 0x8 | 0x20 | 0x200000 | 0x8000 | 0x1000000 | 0x2000000
_PREARM = 0x10000000


def _f(x: float) -> float:
    return float(x)


class MissionCurrentWithIds(mavlink.MAVLink_mission_current_message):
    """MISSION_CURRENT with its MAVLink 2 extensions ``mission_id``, ``fence_id`` and
    ``rally_points_id`` (uint32 each, after ``mission_mode``), which pymavlink's bundled dialect
    predates. The CRC extra covers only the base field (``seq``), so it is unchanged; receivers
    that do not know the extensions ignore the extra bytes."""

    def __init__(self, seq: int, total: int, state: int, mode: int, mission_id: int, fence_id: int, rally_id: int) -> None:
        super().__init__(seq, total, state, mode)
        self.mission_id, self.fence_id, self.rally_points_id = mission_id, fence_id, rally_id

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        payload = struct.pack("<HHBBIII", self.seq, self.total, self.mission_state, self.mission_mode,
                              self.mission_id, self.fence_id, self.rally_points_id)
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


class MavlinkServer:
    """MAVLink behaviour of the simulated autopilot for one :class:`Simulator`."""

    def __init__(self, sim: "Simulator", links: LinkSet | None) -> None:
        self.sim = sim
        self.ap: ap.Autopilot = sim.autopilot
        self.params: ParamStore = sim.params
        self.links = links
        self.sysid = 1
        self.compid = 1
        self.mission = MissionProtocol(self._send_named, self._home_item)
        self.vehicle = sim.config.vehicle
        self.mav_type = mavlink.MAV_TYPE_QUADROTOR if self.vehicle == "copter" else mavlink.MAV_TYPE_GROUND_ROVER
        self.loop_rate_hz = self._loop_rate_hz()
        self.ignored = 0  # messages dropped as foreign, malformed or out of range
        # STATUSTEXTs other systems/components sent us (a companion's reasons), as a ground station
        # routed through the autopilot would see them: (boot_s, severity, text), bounded
        self.received_statustexts: collections.deque[tuple[float, int, str]] = collections.deque(maxlen=500)
        self.statustexts_total = 0  # every one received, also those the bounded list has let go
        # ODOMETRY a companion sent, as ArduPilot's visual-odometry front end takes it (frame_id
        # LOCAL_FRD and child_frame_id BODY_FRD, anything else dropped): (boot_s, x, y, z, quality,
        # reset_counter), bounded; the simulated EKF does not fuse it (its estimate is the truth's)
        self.received_odometry: collections.deque[tuple[float, float, float, float, int, int]] = \
            collections.deque(maxlen=5000)
        # OBSTACLE_DISTANCE a companion sent, as ArduPilot's proximity library would read it, bounded
        self.received_obstacle_distance: collections.deque[tuple[float, float, int, float]] = collections.deque(maxlen=5000)
        # HEARTBEAT system_status of every other component, as changes: (system, component) -> [(boot_s, status)]
        self.received_status: dict[tuple[int, int], list[tuple[float, int]]] = {}
        # every position target received: (boot_s, source system, source component), bounded
        self.received_setpoints: collections.deque[tuple[float, int, int]] = collections.deque(maxlen=20000)
        # NAMED_VALUE_FLOAT a companion sent (a ground station graphs them): name -> (boot_s, value)
        self.received_named_values: dict[str, tuple[float, float]] = {}
        self._statustext_id = 0
        self._chunks: dict[tuple[int, int, int], str] = {}  # STATUSTEXT chunks being joined
        unix_start_s = time.time() if sim.config.unix_start_s is None else sim.config.unix_start_s
        self._unix_start_us = int(unix_start_s * 1e6)

    # ------------------------------------------------------------ links and streams
    def default_streams(self) -> dict[int, list[float]]:
        s = {HEARTBEAT: [1.0, -1.0], SIMSTATE: [2.0, -1.0]}
        if self.vehicle == "rover":
            s[SYS_STATUS] = [1.0, -1.0]
        return s

    def on_new_link(self, link: Link) -> None:
        link.streams = self.default_streams()

    def _loop_rate_hz(self) -> float:
        """The main loop rate that caps stream rates at 0.8x (ArduPilot's SCHED_LOOP_RATE)."""
        return self.params.get("SCHED_LOOP_RATE")

    def reboot(self) -> None:
        self.loop_rate_hz = self._loop_rate_hz()
        for lk in self._links():
            lk.streams = self.default_streams()

    def _links(self) -> list[Link]:
        return self.links.active_links() if self.links else []

    def _send(self, link: Link, msg: Any) -> None:
        if self.sim.faults.link_down(self.sim.sim_s):
            return
        try:
            link.write(msg.pack(link.tx))
        except Exception as exc:  # a packing error is a bug in a builder: log it, keep flying
            log.error("cannot pack %s: %s", msg.get_type(), exc)

    def _send_named(self, link: Link, name: str, **fields: Any) -> None:
        self._send(link, getattr(mavlink, "MAVLink_" + name + "_message")(**fields))

    def broadcast(self, name: str, **fields: Any) -> None:
        for lk in self._links():
            self._send_named(lk, name, **fields)

    def statustext(self, severity: int, text: str, link: Link | None = None) -> None:
        data = text.encode("utf-8")
        chunks = [data[i:i + 50] for i in range(0, len(data), 50)] or [b""]
        if len(chunks) > 1:
            self._statustext_id = self._statustext_id % 65535 + 1
        sid = self._statustext_id if len(chunks) > 1 else 0
        for i, c in enumerate(chunks):
            fields = dict(severity=severity, text=c, id=sid, chunk_seq=i)
            if link is None:
                self.broadcast("statustext", **fields)
            else:
                self._send_named(link, "statustext", **fields)

    def flush_events(self) -> None:
        events, self.ap.events = self.ap.events, []
        for kind, payload in events:
            if kind == "statustext":
                sev, text = payload  # type: ignore[misc]
                self.statustext(sev, text)
            elif kind == "home":
                m = self.build(HOME_POSITION)
                if m is not None:
                    for lk in self._links():
                        self._send(lk, m)
            elif kind == "mission_current":
                m = self.build(MISSION_CURRENT)
                for lk in self._links():
                    self._send(lk, m)
            elif kind == "item_reached":
                self.broadcast("mission_item_reached", seq=int(payload))  # type: ignore[arg-type]

    def tick(self) -> None:
        """Send every stream message that is due on every channel."""
        now = self.sim.boot_s
        faults = self.sim.faults
        sim_s = self.sim.sim_s
        if faults.link_down(sim_s):
            return
        cache: dict[int, Any] = {}
        for lk in self._links():
            lk.flush()
            for mid, slot in lk.streams.items():
                interval, due = slot
                if interval <= 0 or now + 1e-9 < due:
                    continue
                step = interval
                if mid in IMU_IDS:
                    step = interval / faults.imu_factor(sim_s)
                # keep the phase (exact rates); a new stream (due < 0) or one after a stall starts now
                slot[1] = due + step if (due >= 0 and due + step > now + 1e-9) else now + step
                if mid in IMU_IDS and faults.imu_dropped(sim_s):
                    continue
                if mid not in cache:
                    cache[mid] = self.build(mid)
                if cache[mid] is not None:
                    self._send(lk, cache[mid])

    # ------------------------------------------------------------ message builders
    def build(self, mid: int) -> Any | None:
        a = self.ap
        boot_ms = int(a.stamp_boot_s * 1000 + 1e-6) & 0xFFFFFFFF
        boot_us = int(round(a.stamp_boot_s * 1e6))
        st = a.truth
        if mid == HEARTBEAT:
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            guided = ap.COPTER_GUIDED_FLAG if self.vehicle == "copter" else ap.ROVER_GUIDED_FLAG
            if a.mode in guided:
                base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
            if a.armed:
                base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            status = mavlink.MAV_STATE_ACTIVE if a.armed else mavlink.MAV_STATE_STANDBY
            return mavlink.MAVLink_heartbeat_message(self.mav_type, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base, a.custom_mode, status, 3)
        if mid == SYS_STATUS:
            health = _SENSORS if a.gps_ok else _SENSORS & ~0x20
            present = _SENSORS | _PREARM
            if a.position_ok():
                health |= _PREARM
            return mavlink.MAVLink_sys_status_message(present, present, health, 150, 12600, 100 if a.armed else 0, 95, 0, 0, 0, 0, 0, 0)
        if mid == SYSTEM_TIME:
            unix = self._unix_start_us + int(self.sim.sim_s * 1e6) if a.gps_ok else 0
            return mavlink.MAVLink_system_time_message(unix, boot_ms)
        if mid == GPS_RAW_INT:
            lat, lon, alt = self.sim.gps_global()
            v = st.velocity_ned_m_s
            fix = a.gps_fix_type()
            vel = int(math.hypot(v[0], v[1]) * 100)
            cog = int((math.degrees(math.atan2(v[1], v[0])) % 360) * 100) if vel > 10 else 0
            if fix < 3:
                return mavlink.MAVLink_gps_raw_int_message(boot_us, fix, 0, 0, 0, 9999, 9999, 0, 0, 0)
            return mavlink.MAVLink_gps_raw_int_message(boot_us, fix, int(lat * 1e7), int(lon * 1e7), int(alt * 1000), 121, 200, vel, cog, 10,
                                                        int(alt * 1000), 300, 500, 150, 0)
        if mid in IMU_IDS:
            return self._imu_message(mid, boot_ms, boot_us)
        if mid in (ATTITUDE, ATTITUDE_QUATERNION):
            R_est = a.est_R_world_body()
            roll, pitch, yaw = euler_from_R(R_est)
            g = st.gyro_rad_s
            if mid == ATTITUDE:
                return mavlink.MAVLink_attitude_message(boot_ms, roll, pitch, yaw, _f(g[0]), _f(g[1]), _f(g[2]))
            q = quat_from_R(R_est)
            return mavlink.MAVLink_attitude_quaternion_message(boot_ms, _f(q[0]), _f(q[1]), _f(q[2]), _f(q[3]), _f(g[0]), _f(g[1]), _f(g[2]), [0.0] * 4)
        if mid == LOCAL_POSITION_NED:
            # ArduPilot sends nothing before the EKF origin exists (a rover already from its GPS fix)
            if not (a.origin_set or (self.vehicle == "rover" and a.gps_ok)):
                return None
            p, v = a.est_pos(), a.est_vel()
            if not a.origin_set and a.ekf_error.config.amsl_z_before_origin and not a.ekf_error.ideal:
                # as ArduPilot SITL measured: z reads the altitude above sea level until the origin is set
                p = (p[0], p[1], a.origin.alt_m - p[2])
            return mavlink.MAVLink_local_position_ned_message(boot_ms, p[0], p[1], p[2], v[0], v[1], v[2])
        if mid == GLOBAL_POSITION_INT:
            if not a.origin_set:
                return None
            p, v = a.est_pos(), a.est_vel()
            lat, lon, alt = a.origin.to_global(*p)
            rel = (a.home[2] - p[2]) if a.home else 0.0
            hdg = int((math.degrees(a.yaw()) % 360) * 100) % 36000
            return mavlink.MAVLink_global_position_int_message(boot_ms, int(lat * 1e7), int(lon * 1e7), int(alt * 1000), int(rel * 1000),
                                                               int(v[0] * 100), int(v[1] * 100), int(v[2] * 100), hdg)
        if mid == MISSION_CURRENT:
            total = max(self.mission.count(0), 1)
            state = 0 if total <= 1 else (3 if a.mode == "AUTO" else 4)  # NO_MISSION / ACTIVE / PAUSED
            ids = self.mission.plan_ids
            return MissionCurrentWithIds(a.mission_seq if total > 1 else 0, total, state, 1 if a.mode == "AUTO" else 2,
                                         ids[0], ids[1], ids[2])
        if mid == VFR_HUD:
            p, v = a.est_pos(), a.est_vel()
            lat, lon, alt = a.origin.to_global(*p)
            hdg = int(math.degrees(a.yaw()) % 360)
            return mavlink.MAVLink_vfr_hud_message(math.hypot(v[0], v[1]), math.hypot(v[0], v[1]), hdg, 50 if a.armed else 0, alt, -v[2])
        if mid == POSITION_TARGET_LOCAL_NED:
            return self._position_target_local(boot_ms)
        if mid == POSITION_TARGET_GLOBAL_INT:
            pos = a.guided_destination()
            if pos is None:
                return None
            t = a.target
            yaw_t = t.yaw_rad if t is not None and self.vehicle == "copter" else None
            lat, lon, alt = a.origin.to_global(*pos)
            return mavlink.MAVLink_position_target_global_int_message(boot_ms, mavlink.MAV_FRAME_GLOBAL_INT, 0xDF8 if yaw_t is None else 0x9F8,
                                                                      int(round(lat * 1e7)), int(round(lon * 1e7)), alt, 0, 0, 0, 0, 0, 0,
                                                                      yaw_t or 0.0, 0)
        if mid == SIM_STATE:
            R = st.R_world_body
            q = quat_from_R(R)
            roll, pitch, yaw = euler_from_R(R)
            lat, lon, alt = a.origin.to_global(*[float(x) for x in st.position_ned_m])
            f, g, v = st.specific_force_m_s2, st.gyro_rad_s, st.velocity_ned_m_s
            return mavlink.MAVLink_sim_state_message(_f(q[0]), _f(q[1]), _f(q[2]), _f(q[3]), roll, pitch, yaw, _f(f[0]), _f(f[1]), _f(f[2]),
                                                     _f(g[0]), _f(g[1]), _f(g[2]), lat, lon, alt, 0.0, 0.0, _f(v[0]), _f(v[1]), _f(v[2]),
                                                     int(lat * 1e7), int(lon * 1e7))
        if mid == SIMSTATE:
            roll, pitch, yaw = euler_from_R(st.R_world_body)
            lat, lon, _ = a.origin.to_global(*[float(x) for x in st.position_ned_m])
            f, g = st.specific_force_m_s2, st.gyro_rad_s
            return mavlink.MAVLink_simstate_message(roll, pitch, yaw, _f(f[0]), _f(f[1]), _f(f[2]), _f(g[0]), _f(g[1]), _f(g[2]),
                                                    int(lat * 1e7), int(lon * 1e7))
        if mid == EKF_STATUS_REPORT:
            ok = a.position_ok()
            return mavlink.MAVLink_ekf_status_report_message(a.ekf_flags(), 0.02 if ok else 0.5, 0.01 if ok else 0.8, 0.02, 0.03, 0.0, 0.0)
        if mid == HOME_POSITION:
            hg = a.home_global()
            if hg is None or a.home is None:
                return None
            h = a.home
            return mavlink.MAVLink_home_position_message(int(hg[0] * 1e7), int(hg[1] * 1e7), int(hg[2] * 1000), h[0], h[1], h[2],
                                                         [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, boot_us)
        if mid == EXTENDED_SYS_STATE:
            landed = a.landed_state if self.vehicle == "copter" else ap.LANDED_ON_GROUND
            return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)
        if mid == DISTANCE_SENSOR:
            d = self.sim.rangefinder_m()
            if d is None:
                return None
            # laser, id 0, pointing down (MAV_SENSOR_ROTATION_PITCH_270), 20 cm minimum, covariance unknown
            return mavlink.MAVLink_distance_sensor_message(boot_ms, 20, int(round(self.sim.config.rangefinder_max_m * 100)),
                                                           int(round(d * 100)), 0, 0, 25, 255)
        if mid == AUTOPILOT_VERSION:
            return mavlink.MAVLink_autopilot_version_message(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5740,
                                                             0x5349544C00000001, [0] * 18)
        return None

    def _imu_message(self, mid: int, boot_ms: int, boot_us: int) -> Any:
        gyro, acc = self.sim.imu.gyro, self.sim.imu.accel
        temp_cdeg = 4500
        if mid == HIGHRES_IMU:
            # fields_updated: accel, gyro (bits 0-5)
            return mavlink.MAVLink_highres_imu_message(boot_us, _f(acc[0]), _f(acc[1]), _f(acc[2]), _f(gyro[0]), _f(gyro[1]), _f(gyro[2]),
                                                       0.0, 0.0, 0.0, 1013.25, 0.0, 0.0, 45.0, 0x3F, 0)

        def i16(x: float) -> int:
            return int(max(-32768, min(32767, round(x))))

        # mG and mrad/s
        ax, ay, az = (i16(acc[i] / 9.80665 * 1000.0) for i in range(3))
        gx, gy, gz = (i16(gyro[i] * 1000.0) for i in range(3))
        if mid == RAW_IMU:
            return mavlink.MAVLink_raw_imu_message(boot_us, ax, ay, az, gx, gy, gz, 0, 0, 0, 0, temp_cdeg)
        return mavlink.MAVLink_scaled_imu_message(boot_ms, ax, ay, az, gx, gy, gz, 0, 0, 0, temp_cdeg)

    def _position_target_local(self, boot_ms: int) -> Any | None:
        t = self.ap.position_target()
        if t is None:
            return None
        mask = gd.ACC_IGNORE | gd.FORCE_SET
        pos = t.pos or (0.0, 0.0, 0.0)
        vel = t.vel or (0.0, 0.0, 0.0)
        if t.pos is None:
            mask |= gd.POS_IGNORE
        if t.vel is None:
            mask |= gd.VEL_IGNORE
        if t.acc is not None:
            mask &= ~gd.ACC_IGNORE
        mask |= gd.YAW_IGNORE if t.yaw_rad is None else 0
        mask |= gd.YAW_RATE_IGNORE if t.yaw_rate_rad_s is None else 0
        acc = t.acc or (0.0, 0.0, 0.0)
        return mavlink.MAVLink_position_target_local_ned_message(boot_ms, mavlink.MAV_FRAME_LOCAL_NED, mask, pos[0], pos[1], pos[2],
                                                                 vel[0], vel[1], vel[2], acc[0], acc[1], acc[2],
                                                                 t.yaw_rad or 0.0, t.yaw_rate_rad_s or 0.0)

    def _home_item(self) -> MissionItem:
        hg = self.ap.home_global() or (self.ap.origin.lat_deg, self.ap.origin.lon_deg, self.ap.origin.alt_m)
        return MissionItem(0, 0, 16, 0, 1, 0.0, 0.0, 0.0, 0.0, int(hg[0] * 1e7), int(hg[1] * 1e7), float(hg[2]))

    # ------------------------------------------------------------ incoming
    def process_inbox(self) -> None:
        if self.links is None:
            return
        inbox = self.links.inbox
        down = self.sim.faults.link_down(self.sim.sim_s)
        # only what had arrived when this step began: an answer to something sent during this
        # drain waits for the next step, so effects (e.g. a reboot after its ack) keep their order
        for _ in range(inbox.qsize()):
            try:
                link, msg = inbox.get_nowait()
            except queue.Empty:
                break
            if down:
                continue
            try:
                self.handle(link, msg)
            except (ContractError, ValueError, TypeError, OverflowError, AttributeError) as exc:
                self.ignored += 1
                log.warning("%s from %s ignored: %s", msg.get_type(), link.name, exc)
            except Exception:  # a handler bug must not take the vehicle down: log it loudly, go on
                self.ignored += 1
                log.exception("%s from %s: handler failed", msg.get_type(), link.name)
        self.mission.poll(self.sim.boot_s)

    def _for_us(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", None)
        tc = getattr(msg, "target_component", None)
        if ts is not None and ts not in (0, self.sysid):
            return False
        if tc is not None and tc not in (0, self.compid):
            return False
        return True

    def handle(self, link: Link, msg: Any) -> None:
        t = msg.get_type()
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == self.compid:
            log.debug("%s from our own ids on %s (a loop?): ignored", t, link.name)
            self.ignored += 1
            return
        if not self._for_us(msg):
            log.debug("%s for %s/%s: not us, ignored", t, getattr(msg, "target_system", "?"), getattr(msg, "target_component", "?"))
            self.ignored += 1
            return
        if t in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(link, msg, t == "COMMAND_INT")
        elif t == "SET_MODE":
            result = FAILED
            if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = self.ap.set_mode(msg.custom_mode)
            self._ack(link, msg, mavlink.MAVLINK_MSG_ID_SET_MODE, result)
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            self.received_setpoints.append((self.sim.boot_s, msg.get_srcSystem(), msg.get_srcComponent()))
            self._set_target_local(msg)
        elif t == "SET_POSITION_TARGET_GLOBAL_INT":
            self.received_setpoints.append((self.sim.boot_s, msg.get_srcSystem(), msg.get_srcComponent()))
            self._set_target_global(msg)
        elif t == "PARAM_REQUEST_LIST":
            for i in range(len(self.params)):
                self._param_value(link, i, i)
        elif t == "PARAM_REQUEST_READ":
            self._param_read(link, msg)
        elif t == "PARAM_SET":
            self._param_set(msg)
        elif t in ("MISSION_ITEM_INT", "MISSION_ITEM") and msg.current == 2:
            self._guided_item(link, msg)
        elif t.startswith("MISSION_") and t not in ("MISSION_SET_CURRENT",):
            self.mission.handle(link, msg, self.sim.boot_s)
        elif t == "MISSION_SET_CURRENT":
            if self.ap.set_mission_current(int(msg.seq)):
                self.flush_events()
        elif t == "TIMESYNC":
            if msg.tc1 == 0:
                self._send_named(link, "timesync", tc1=int(self.ap.stamp_boot_s * 1e9), ts1=msg.ts1)
        elif t == "REQUEST_DATA_STREAM":
            self._request_data_stream(link, msg)
        elif t == "HEARTBEAT":
            key = (msg.get_srcSystem(), msg.get_srcComponent())
            hist = self.received_status.setdefault(key, [])
            if not hist or hist[-1][1] != msg.system_status:  # a ground station graphs the changes
                hist.append((self.sim.boot_s, int(msg.system_status)))
        elif t == "ODOMETRY":
            if msg.frame_id == mavlink.MAV_FRAME_LOCAL_FRD and msg.child_frame_id == mavlink.MAV_FRAME_BODY_FRD:
                self.received_odometry.append((self.sim.boot_s, float(msg.x), float(msg.y), float(msg.z),
                                               int(msg.quality), int(msg.reset_counter)))
            else:
                self.ignored += 1
                log.warning("ODOMETRY in frames %d/%d dropped (ArduPilot takes LOCAL_FRD/BODY_FRD only)",
                            msg.frame_id, msg.child_frame_id)
        elif t == "NAMED_VALUE_FLOAT":
            name = msg.name if isinstance(msg.name, str) else bytes(msg.name).decode("ascii", "replace")
            self.received_named_values[name.rstrip("\x00")] = (self.sim.boot_s, float(msg.value))
        elif t == "OBSTACLE_DISTANCE":
            self._obstacle_distance(msg)
        elif t == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
            text = text.rstrip("\x00")
            sid = int(getattr(msg, "id", 0) or 0)
            if sid:
                # a MAVLink 2 text in 50-character chunks (id, chunk_seq): joined as a GCS joins them,
                # the last chunk being the first shorter than 50 characters
                key = (msg.get_srcSystem(), msg.get_srcComponent(), sid)
                text = self._chunks.pop(key, "") + text
                if len(msg.text.rstrip("\x00") if isinstance(msg.text, str) else bytes(msg.text).rstrip(b"\x00")) >= 50:
                    self._chunks[key] = text
                    return
            self.received_statustexts.append((self.sim.boot_s, int(msg.severity), text))
            self.statustexts_total += 1
            log.info("statustext from %d/%d [%d]: %s", msg.get_srcSystem(), msg.get_srcComponent(), msg.severity, text)
        else:
            log.debug("%s from %d/%d: not handled", t, msg.get_srcSystem(), msg.get_srcComponent())

    # -- parameters
    def _param_value(self, link: Link | None, index: int, reported_index: int) -> None:
        p = self.params.by_index(index)
        fields = dict(param_id=p.name.encode(), param_value=p.value, param_type=p.ptype, param_count=len(self.params), param_index=reported_index)
        if link is None:
            self.broadcast("param_value", **fields)
        else:
            self._send_named(link, "param_value", **fields)

    def _param_read(self, link: Link, msg: Any) -> None:
        if msg.param_index >= 0:
            if msg.param_index < len(self.params):
                self._param_value(link, msg.param_index, msg.param_index)
            return
        name = _param_name(msg.param_id)
        if name in self.params:
            # ArduPilot answers a read by name with param_index 65535
            self._param_value(link, self.params.index(name), 65535)
        else:
            log.info("PARAM_REQUEST_READ of unknown %r: no answer (as ArduPilot)", name)

    def _param_set(self, msg: Any) -> None:
        name = _param_name(msg.param_id)
        if name not in self.params:
            log.info("PARAM_SET of unknown %r: ignored", name)
            return
        try:
            self.params.set(name, float(msg.param_value))
        except ContractError as exc:
            log.warning("PARAM_SET %s rejected: %s", name, exc)
        self._param_value(None, self.params.index(name), self.params.index(name))

    # -- streams
    def _request_data_stream(self, link: Link, msg: Any) -> None:
        groups = DATA_STREAMS.keys() if msg.req_stream_id == 0 else [msg.req_stream_id]
        rate = msg.req_message_rate
        for gid in groups:
            for mid in DATA_STREAMS.get(gid, ()):
                if msg.start_stop == 0 or rate <= 0:
                    link.streams.pop(mid, None)
                elif rate <= 0.8 * self.loop_rate_hz:
                    link.streams[mid] = [1.0 / rate, -1.0]

    def set_interval(self, link: Link, mid: float, interval_us: float) -> int:
        if not (math.isfinite(mid) and math.isfinite(interval_us)) or not 0 <= mid < 2**24:
            return DENIED
        mid = int(mid)
        if self.build_supported(mid) is False:
            self.statustext(6, f"No ap_message for mavlink id ({mid})", link)
            return DENIED
        if interval_us == -1:
            link.streams[mid] = [0.0, 0.0]
            return ACCEPTED
        if interval_us == 0:
            default = self.default_streams().get(mid)
            if default:
                link.streams[mid] = list(default)
            else:
                link.streams.pop(mid, None)
            return ACCEPTED
        if interval_us < 0:
            return DENIED
        if interval_us < 1e6 / (0.8 * self.loop_rate_hz):
            self.statustext(4, "Message rate too fast, Increase SCHED_LOOP_RATE", link)
            return DENIED
        # ArduPilot keeps intervals in whole milliseconds
        interval_s = (int(interval_us) // 1000) / 1000.0
        link.streams[mid] = [interval_s, -1.0]
        return ACCEPTED

    def build_supported(self, mid: int) -> bool:
        if mid == DISTANCE_SENSOR:  # only with a rangefinder fitted
            return self.sim.config.rangefinder_max_m > 0
        return mid in (HEARTBEAT, SYS_STATUS, SYSTEM_TIME, GPS_RAW_INT, SCALED_IMU, RAW_IMU, ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED,
                       GLOBAL_POSITION_INT, MISSION_CURRENT, VFR_HUD, POSITION_TARGET_LOCAL_NED, POSITION_TARGET_GLOBAL_INT, HIGHRES_IMU,
                       SIM_STATE, AUTOPILOT_VERSION, SIMSTATE, EKF_STATUS_REPORT, HOME_POSITION, EXTENDED_SYS_STATE,
                       DISTANCE_SENSOR)

    # -- commands
    def _ack(self, link: Link, msg: Any, command: int, result: int) -> None:
        self._send_named(link, "command_ack", command=command, result=result, progress=0, result_param2=0,
                         target_system=msg.get_srcSystem(), target_component=msg.get_srcComponent())

    def _command(self, link: Link, msg: Any, is_int: bool) -> None:
        cmd = int(msg.command)
        after: Callable[[], None] | None = None
        result = UNSUPPORTED
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        a = self.ap
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not math.isfinite(p[0]) or not math.isfinite(p[1]):
                result = DENIED
            elif int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = a.set_mode(p[1])
            else:
                result = FAILED
        elif cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                result = a.arm(True, force=p[1] == ap.ARM_FORCE_MAGIC)
            elif p[0] == 0.0:
                result = a.arm(False, force=p[1] == ap.ARM_FORCE_MAGIC)
            else:
                result = DENIED
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            result = a.takeoff(msg.z if is_int else msg.param7)
        elif cmd == mavlink.MAV_CMD_NAV_LAND:
            result = a.set_mode(ap.COPTER_MODES["LAND"]) if self.vehicle == "copter" else UNSUPPORTED
        elif cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = a.set_mode(a.modes["RTL"])
        elif cmd == mavlink.MAV_CMD_DO_REPOSITION:
            result = self._reposition(msg) if is_int else UNSUPPORTED
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self.set_interval(link, p[0], p[1])
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            result, after = self._request_message(link, p[0])
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, after = self._request_message(link, AUTOPILOT_VERSION)
        elif cmd == mavlink.MAV_CMD_GET_HOME_POSITION:
            result, after = self._request_message(link, HOME_POSITION)
        elif cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            result = a.change_speed(p[1])
        elif cmd == mavlink.MAV_CMD_CONDITION_YAW:
            result = a.condition_yaw(p[0], p[3] != 0, p[2])
        elif cmd == mavlink.MAV_CMD_MISSION_START:
            result = a.mission_start()
        elif cmd == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            result = ACCEPTED if math.isfinite(p[0]) and a.set_mission_current(int(p[0])) else DENIED
        elif cmd == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if p[0] == 1.0 and not a.armed:
                result, after = ACCEPTED, self.sim.request_reboot
            else:
                result = DENIED if a.armed else UNSUPPORTED
        elif cmd == mavlink.MAV_CMD_DO_SET_HOME:
            result = self._set_home(msg, is_int)
        if result != ACCEPTED:
            log.info("command %d from %d/%d -> result %d", cmd, msg.get_srcSystem(), msg.get_srcComponent(), result)
        self.flush_events()
        self._ack(link, msg, cmd, result)
        if after is not None:
            after()

    def _request_message(self, link: Link, mid: float) -> tuple[int, Callable[[], None] | None]:
        if not math.isfinite(mid) or not 0 <= mid < 2**24 or not self.build_supported(int(mid)):
            return DENIED, None
        m = self.build(int(mid))
        if m is None:
            return FAILED, None
        return ACCEPTED, lambda: self._send(link, m)

    def _alt_to_down(self, frame: int, alt_m: float, north_m: float, east_m: float) -> float | None:
        a = self.ap
        if frame in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
            return a.origin.alt_m - alt_m
        if frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            return (a.home[2] if a.home else 0.0) - alt_m
        if frame in (mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT):
            ground = 0.0 if a.terrain is None else float(a.terrain(north_m, east_m))
            return ground - alt_m
        return None

    def _reposition(self, msg: Any) -> int:
        a = self.ap
        if not (math.isfinite(msg.x) and math.isfinite(msg.y)) or abs(msg.x) > 900000000 or abs(msg.y) > 1800000000:
            return DENIED
        lat, lon = msg.x * 1e-7, msg.y * 1e-7
        alt_amsl: float | None = None
        if math.isfinite(msg.z):
            n, e, _ = a.origin.to_ned(lat, lon, a.origin.alt_m)
            d = self._alt_to_down(msg.frame, msg.z, n, e)
            if d is None:
                return DENIED
            alt_amsl = a.origin.alt_m - d
        yaw = math.radians(msg.param4) if math.isfinite(msg.param4) else None
        change_mode = math.isfinite(msg.param2) and (int(msg.param2) & 1) != 0
        speed = msg.param1
        result = a.reposition(lat, lon, alt_amsl, yaw, change_mode)
        if result == ACCEPTED and math.isfinite(speed) and speed > 0:
            a.change_speed(speed)
        return result

    def _set_home(self, msg: Any, is_int: bool) -> int:
        a = self.ap
        if msg.param1 == 1.0:
            if not a.origin_set:
                return FAILED
            a.home = a.est_pos()
        else:
            lat = msg.x * 1e-7 if is_int else msg.param5
            lon = msg.y * 1e-7 if is_int else msg.param6
            alt = msg.z if is_int else msg.param7
            if not all(math.isfinite(v) for v in (lat, lon, alt)) or abs(lat) > 90 or abs(lon) > 180:
                return DENIED
            a.home = a.origin.to_ned(lat, lon, alt)
        a._event("home", None)
        return ACCEPTED

    def _guided_item(self, link: Link, msg: Any) -> None:
        """MISSION_ITEM(_INT) with current = 2: a GUIDED destination (Mission Planner's "fly to here",
        MAVProxy's ``guided``), answered with MISSION_ACK (ERROR when not in GUIDED or unusable)."""
        a = self.ap
        result = 1  # MAV_MISSION_ERROR
        if msg.get_type() == "MISSION_ITEM":
            lat, lon = float(msg.x), float(msg.y)
        else:
            lat, lon = msg.x * 1e-7, msg.y * 1e-7
        if (msg.command == mavlink.MAV_CMD_NAV_WAYPOINT and a.mode == "GUIDED" and all(math.isfinite(v) for v in (lat, lon, msg.z))
                and abs(lat) <= 90 and abs(lon) <= 180):
            n, e, _ = a.origin.to_ned(lat, lon, a.origin.alt_m)
            d = self._alt_to_down(msg.frame, float(msg.z), n, e)
            if d is not None and a.goto(n, e, d):
                result = 0
        if result:
            log.info("guided MISSION_ITEM to %.7f %.7f refused (mode %s)", lat, lon, a.mode)
        self._send_named(link, "mission_ack", target_system=msg.get_srcSystem(), target_component=msg.get_srcComponent(),
                         type=result, mission_type=0)

    def _obstacle_distance(self, msg: Any) -> None:
        """OBSTACLE_DISTANCE as ArduPilot's proximity backend (PRXn_TYPE 2) takes it: distances [cm]
        over sectors of ``increment_f`` (or ``increment``) degrees from ``angle_offset``, clockwise from
        the vehicle's front; 0, UINT16_MAX and readings outside min/max_distance are skipped. Kept as
        (boot_s, min distance [m] or inf, number of valid sectors, increment [deg]), bounded."""
        inc = float(msg.increment_f) if msg.increment_f > 0 else float(msg.increment)
        if not inc > 0 or msg.max_distance <= msg.min_distance:
            self.ignored += 1
            log.warning("OBSTACLE_DISTANCE with increment %s, min/max %s/%s cm dropped", inc, msg.min_distance, msg.max_distance)
            return
        valid = [d for d in msg.distances if d not in (0, 65535) and msg.min_distance <= d <= msg.max_distance]
        self.received_obstacle_distance.append((self.sim.boot_s, min(valid) / 100.0 if valid else math.inf, len(valid), inc))

    # -- GUIDED targets (never acknowledged, as ArduPilot)
    def _set_target_local(self, msg: Any) -> None:
        a = self.ap
        res = gd.resolve_local_target(self.vehicle, msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
                                      (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate, a.est_pos(), a.yaw(), a.boot_s)
        if isinstance(res, str):
            self.ignored += 1
            log.info("SET_POSITION_TARGET_LOCAL_NED ignored: %s", res)
            return
        a.set_target(res)

    def _set_target_global(self, msg: Any) -> None:
        a = self.ap
        mask = msg.type_mask
        pos = (0.0, 0.0, 0.0)
        if (mask & gd.POS_IGNORE) != gd.POS_IGNORE:
            if abs(msg.lat_int) > 900000000 or abs(msg.lon_int) > 1800000000:
                self.ignored += 1
                log.info("SET_POSITION_TARGET_GLOBAL_INT ignored: lat/lon out of range (%d, %d)", msg.lat_int, msg.lon_int)
                return
            n, e, _ = a.origin.to_ned(msg.lat_int * 1e-7, msg.lon_int * 1e-7, a.origin.alt_m)
            d = self._alt_to_down(msg.coordinate_frame, msg.alt, n, e) if math.isfinite(msg.alt) else None
            if d is None:
                if self.vehicle == "copter":
                    self.ignored += 1
                    log.info("SET_POSITION_TARGET_GLOBAL_INT ignored: frame %d / alt %s not usable", msg.coordinate_frame, msg.alt)
                    return
                d = 0.0
            pos = (n, e, d)
        res = gd.resolve_local_target(self.vehicle, gd.FRAME_LOCAL_NED, mask, pos, (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz),
                                      msg.yaw, msg.yaw_rate, a.est_pos(), a.yaw(), a.boot_s)
        if isinstance(res, str):
            self.ignored += 1
            log.info("SET_POSITION_TARGET_GLOBAL_INT ignored: %s", res)
            return
        a.set_target(res)


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]


