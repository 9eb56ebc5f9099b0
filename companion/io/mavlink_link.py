"""The companion's MAVLink link: connection, identity, receive thread, commands, streams, setpoints.

Public API (what the daemon loop uses)::

    link = MavlinkLink.open(cfg.mavlink, vehicle_kind="rover")   # any pymavlink connection string
    state = link.wait_connected(timeout_s=10)      # VehicleState once the autopilot's HEARTBEAT arrived
                                                   # (LinkError if it says copter and we are a rover)
    report = link.wait_streams(timeout_s=10)       # StreamReport: requested / accepted / DENIED fallbacks
    report = link.verify_rates(window_s=2)         # measured rates against the accepted ones
    link.state                                     # thread-safe VehicleState snapshot (vehicle_state.py)
    link.wait_for(lambda s: s.ekf_ok, timeout_s=30)   # block on a state condition (LinkError on timeout)
    sample = link.imu_queue.get(timeout=1)         # companion.types.ImuSample, companion clock
    link.add_imu_listener(fn)                      # or a callback per ImuSample (receive thread)
    link.add_statustext_listener(fn)               # joined STATUSTEXTs from the autopilot
    link.add_message_listener("MISSION_ITEM_INT", fn)  # fn(fields: dict, stamp_s) for any message type
    link.set_mode("GUIDED"); link.arm(); link.takeoff(3.0); link.hold(); link.land(); link.disarm()
    link.command(MAV_CMD, params)                  # COMMAND_LONG with ack, timeout and retry
    link.send_setpoint(setpoint)                   # companion.types.Setpoint -> SET_POSITION_TARGET_LOCAL_NED
    streamer = link.setpoint_streamer(); streamer.update_setpoint(setpoint)  # steady resend, own thread
    link.statustext("scale check failed: holding", severity=4)
    link.alive()                                   # each loop cycle, with cfg.heartbeat_watchdog_s > 0
    link.close()

Identity: the autopilot's system id (``cfg.target_system``, or the first autopilot HEARTBEAT's) and
component id ``cfg.source_component`` (191, MAV_COMP_ID_ONBOARD_COMPUTER); HEARTBEAT type 18
(ONBOARD_CONTROLLER), autopilot 8 (INVALID) at 1 Hz. Nothing is sent before the system id is known,
and system 255 is never adopted nor used (ArduPilot would take us for the ground station). With
``cfg.heartbeat_watchdog_s`` > 0 the HEARTBEAT stops when the daemon loop stops calling
:meth:`MavlinkLink.alive`, so a hung daemon does not look alive.

Callbacks must not call blocking methods (commands, ``set_mode``, ``wait_*``): they run on the
receive thread that delivers the answers; doing so raises :class:`ContractError`.

Threads: a receive thread parses every frame (garbage, bad CRCs and truncated frames come out of
pymavlink as BAD_DATA and are counted), records it (``cfg.record_tlog``), updates the
:class:`~companion.io.vehicle_state.VehicleStateTracker`, matches COMMAND_ACKs and answers
TIMESYNC; a housekeeping thread sends HEARTBEAT and TIMESYNC requests and re-requests the streams
after an autopilot reboot. Every send goes through one lock (pymavlink's sequence numbers and
signing state are not thread-safe). Callbacks run on the receive thread: keep them short.

Commands (:meth:`MavlinkLink.command`) are serialised; each try waits ``cfg.command_timeout_s``
for a COMMAND_ACK whose ``command`` matches and whose target is our own system/component (or 0/0
from autopilots that do not fill the target), from the autopilot; IN_PROGRESS extends the wait;
``cfg.command_retries`` tries with ``confirmation`` counting up. :class:`CommandError` carries the
command and the result on rejection or silence.

Stream requests use MAV_CMD_SET_MESSAGE_INTERVAL. ArduPilot answers DENIED both above 0.8 x
SCHED_LOOP_RATE and for a message it cannot send; after a DENIED the link probes 1 Hz (DENIED
again: the message is unavailable) and then walks a ladder of common rates down to the highest
accepted one; the report says which ("fallback"). IMU message types are tried in
``cfg.imu_messages`` order until one is accepted, and only that type becomes ImuSamples. The
streams are requested again after an autopilot reboot (which forgets requested rates).

Clocks: IMU samples, positions and attitudes carry the autopilot's sample time converted to the
companion's monotonic clock through TIMESYNC (min-RTT filtered, :mod:`companion.io.timesync`).
On a live link no IMU sample is emitted before the first TIMESYNC answer (unless none comes for
``cfg.timesync_grace_s``; then arrival times are used, and logged); IMU stamps strictly increase.
A reboot is detected when the boot clock (SYSTEM_TIME, TIMESYNC answers, IMU stamps) falls behind
its prediction; ``VehicleState.reboot_count`` counts them.

A ``.tlog`` connection string replays the log (paced by ``cfg.replay_speed``) through the same
tracker, with the log's timestamps as the clock; such a link is read-only (sending raises
:class:`LinkError`).

Before exiting or on an internal fault the daemon should call :meth:`hold` (BRAKE on a copter,
HOLD on a rover): ArduPilot has no companion-loss failsafe.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from companion import clock
from companion.errors import CommandError, ConfigError, ContractError, LinkError
from companion.io.autopilot_profile import AutopilotProfile, profile_for
from companion.io.config import MavlinkConfig
from companion.io.recorder import TlogRecorder
from companion.io.timesync import FAST_PERIOD_S, FAST_ROUNDS, TimeSync
from companion.io.vehicle_state import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    StatusText,
    VehicleState,
    VehicleStateTracker,
    encode_mode,
)
from companion.types import ImuSample, OdometryMessage, Setpoint

log = logging.getLogger(__name__)

MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_STANDBY = 3
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_OFFSET_NED = 7
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_OFFSET_NED = 9
ARM_FORCE_MAGIC = 21196

MAV_RESULT = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
              5: "IN_PROGRESS", 6: "CANCELLED"}
MAV_RESULT_ACCEPTED, MAV_RESULT_TEMPORARILY_REJECTED, MAV_RESULT_DENIED = 0, 1, 2
MAV_RESULT_UNSUPPORTED, MAV_RESULT_FAILED, MAV_RESULT_IN_PROGRESS = 3, 4, 5

# SET_POSITION_TARGET_LOCAL_NED type_mask (set bit = ignore), ArduPilot's documented combinations,
# keyed by (has position, has velocity, has yaw).
COPTER_TYPE_MASKS: dict[tuple[bool, bool, bool], int] = {
    (True, False, False): 3576, (False, True, False): 3527, (True, True, False): 3520,
    (True, False, True): 2552, (True, True, True): 2496, (False, True, True): 2503,
    (False, False, True): 2559,
}
# A rover with a position target ignores velocity and yaw; it has no yaw-only target.
ROVER_TYPE_MASKS: dict[tuple[bool, bool, bool], int] = {
    (True, False, False): 3580, (True, True, False): 3580, (True, False, True): 3580,
    (True, True, True): 3580, (False, True, False): 3559, (False, True, True): 2535,
}

# Rates (Hz) tried, highest first, after a DENIED; ArduPilot accepts up to 0.8 x its loop rate
# (loop rates 50/100/200/300/400 Hz -> 40/80/160/240/320 Hz).
FALLBACK_RATES_HZ = (333.0, 320.0, 250.0, 240.0, 200.0, 160.0, 100.0, 80.0, 50.0, 40.0, 25.0, 20.0,
                     10.0, 5.0, 2.0, 1.0)


def type_mask_for(vehicle_kind: str, has_position: bool, has_velocity: bool, has_yaw: bool) -> int:
    """ArduPilot type_mask for a SET_POSITION_TARGET_LOCAL_NED (see MAVLink and ArduPilot docs)."""
    table = COPTER_TYPE_MASKS if vehicle_kind == "copter" else ROVER_TYPE_MASKS
    key = (has_position, has_velocity, has_yaw)
    if key not in table:
        raise ContractError(
            f"a {vehicle_kind} setpoint needs a position or a velocity (got position={has_position}, "
            f"velocity={has_velocity}, yaw={has_yaw})")
    return table[key]


def fallback_rates_hz(requested_hz: float) -> list[float]:
    """The rates tried after ``requested_hz`` was DENIED, highest first."""
    return [r for r in FALLBACK_RATES_HZ if r < requested_hz - 1e-9]


def statustext_chunks(text: str) -> list[str]:
    """Split ``text`` into 50-character STATUSTEXT chunks; a text that fills its last chunk
    exactly gets an empty terminating chunk (receivers end a text on a short chunk)."""
    data = text.encode("utf-8", "replace")[:50 * 255]
    chunks = [data[i:i + 50] for i in range(0, len(data), 50)] or [b""]
    if len(chunks) > 1 and len(chunks[-1]) == 50:
        chunks.append(b"")
    return [c.decode("utf-8", "ignore") for c in chunks]


def mission_current_ids(msg: Any) -> dict[str, int]:
    """MISSION_CURRENT's MAVLink 2 extensions (``mission_id``, ``fence_id``, ``rally_points_id``:
    uint32 each at payload bytes 6-17, after seq, total, mission_state, mission_mode), read from the
    frame itself: pymavlink's bundled dialect predates them. Absent (a MAVLink 1 frame, an older
    autopilot; trailing zeros are truncated on the wire) means 0."""
    import struct

    buf = bytes(msg.get_msgbuf() or b"")
    if len(buf) < 10 or buf[0] != 0xFD:
        return {"mission_id": 0, "fence_id": 0, "rally_points_id": 0}
    payload = buf[10:10 + buf[1]].ljust(18, b"\0")
    mission_id, fence_id, rally_id = struct.unpack_from("<III", payload, 6)
    return {"mission_id": mission_id, "fence_id": fence_id, "rally_points_id": rally_id}


def _pymavlink() -> tuple[Any, Any]:
    """mavutil and the MAVLink 2 ardupilotmega dialect (imported on first use, not at import)."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    mavutil.set_dialect("ardupilotmega")
    return mavutil, mavutil.mavlink


def is_tlog(connection: str) -> bool:
    return connection.lower().endswith((".tlog", ".mavlink")) and os.path.isfile(connection)


@dataclass(frozen=True)
class StreamRequest:
    """Outcome of one SET_MESSAGE_INTERVAL request, with the DENIED fallbacks tried."""

    message: str
    requested_hz: float
    accepted_hz: float | None  # the rate the autopilot accepted (None: none)
    result: str  # "accepted", "fallback" (a lower rate after DENIED), "unsupported", "failed", "no_ack"
    tries: tuple[tuple[float, str], ...] = ()
    achieved_hz: float | None = None  # measured by verify_rates()
    verified: bool | None = None


@dataclass
class StreamReport:
    requests: dict[str, StreamRequest] = field(default_factory=dict)
    imu_message: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"imu_message": self.imu_message, "streams": {
            k: {"requested_hz": r.requested_hz, "accepted_hz": r.accepted_hz, "result": r.result,
                "achieved_hz": r.achieved_hz, "verified": r.verified, "tries": [list(t) for t in r.tries]}
            for k, r in self.requests.items()}}


class MavlinkLink:
    """See the module docstring. Construct with :meth:`open`."""

    def __init__(self, conn: Any, mavlink: Any, cfg: MavlinkConfig, vehicle_kind: str, replay: bool) -> None:
        self.cfg = cfg
        self.vehicle_kind = vehicle_kind
        self.replay = replay
        self._conn = conn
        self._mavlink = mavlink
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._tx_lock = threading.Lock()
        self._cmd_lock = threading.Lock()
        self._stop = threading.Event()
        self.replay_done = threading.Event()
        self.imu_queue: queue.Queue[ImuSample] = queue.Queue(maxsize=cfg.imu_queue_size)
        self.imu_dropped = 0
        self._imu_listeners: list[Callable[[ImuSample], None]] = []
        self._frame_listeners: list[Callable[[bytes, float], None]] = []
        self._msg_listeners: dict[str, list[Callable[[dict[str, Any], float], None]]] = {}
        self._statustext_listeners: list[Callable[[StatusText], None]] = []
        self._pose_listeners: list[Callable[[str, float, tuple[float, ...]], None]] = []
        self.timesync = TimeSync()
        self._tracker = VehicleStateTracker(
            target_system=cfg.target_system, heartbeat_timeout_s=cfg.heartbeat_timeout_s,
            timesync=self.timesync, on_imu=self._on_imu, on_reboot=self._on_reboot,
            on_statustext=self._on_statustext, on_pose=self._on_pose, require_timesync=not replay,
            timesync_grace_s=cfg.timesync_grace_s)
        self._pending_cmd: int | None = None
        self._ack: Any = None
        self._reboot_pending = False
        self._streams_requested = False
        self.stream_report: StreamReport | None = None
        self._streams_done = threading.Event()
        self._statustext_id = 0
        self._boot_mono = clock.now()
        self.sent_heartbeats = 0
        self.system_status = MAV_STATE_STANDBY  # reported in our HEARTBEAT (waiting, until the daemon says otherwise); see set_system_status()
        self._alive_mono = clock.now()
        self._watchdog_tripped = False
        self._recorder: TlogRecorder | None = None
        if cfg.record_tlog and not replay:
            self._recorder = TlogRecorder(cfg.record_tlog)
        self._rx = threading.Thread(target=self._rx_loop, name="mavlink-rx", daemon=True)
        self._hk = threading.Thread(target=self._housekeeping_loop, name="mavlink-hk", daemon=True)

    # ---------------------------------------------------------------- opening and closing

    @classmethod
    def open(cls, cfg: MavlinkConfig, vehicle_kind: str = "rover") -> "MavlinkLink":
        """Open ``cfg.connection`` and start the threads. Raises :class:`LinkError` if it cannot.

        Connection strings: ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, ``udpin:HOST:PORT``,
        ``udpout:HOST:PORT``, a serial device (``/dev/ttyTHS1`` with ``cfg.baud``, or
        ``/dev/ttyTHS1,921600``), or a ``.tlog`` file (replay, read-only).
        """
        if vehicle_kind not in ("rover", "copter"):
            raise ContractError(f"vehicle_kind must be 'rover' or 'copter', got {vehicle_kind!r}")
        try:
            cfg.validate()
        except ValueError as e:
            raise ConfigError(f"mavlink: {e}") from e
        mavutil, mavlink = _pymavlink()
        conn_str, baud = cfg.connection, cfg.baud
        replay = is_tlog(conn_str)
        if not replay and "," in conn_str and not conn_str.startswith(("tcp", "udp")):
            dev, _, b = conn_str.rpartition(",")
            if b.isdigit():
                conn_str, baud = dev, int(b)
        source_system = cfg.target_system if cfg.target_system else 1  # replaced before the first send
        try:
            if replay:
                conn = mavutil.mavlink_connection(conn_str, dialect="ardupilotmega", notimestamps=False)
            else:
                conn = mavutil.mavlink_connection(
                    conn_str, baud=baud, source_system=source_system,
                    source_component=cfg.source_component, dialect="ardupilotmega",
                    autoreconnect=conn_str.startswith("tcp:"), retries=3)
        except (OSError, ValueError) as e:
            raise LinkError(f"cannot open MAVLink connection {cfg.connection!r}: {e}") from e
        except ImportError as e:  # pymavlink imports pyserial only when it opens a serial device
            raise LinkError(f"cannot open MAVLink connection {cfg.connection!r}: {e} (a runtime dependency of "
                            "companion-nav: reinstall it with `pip install .`)") from e
        if not replay:
            conn.mav.robust_parsing = True
            if cfg.signing_key_hex:
                try:
                    conn.setup_signing(bytes.fromhex(cfg.signing_key_hex), sign_outgoing=True)
                except ValueError as e:
                    raise LinkError(f"signing_key_hex is not hex: {e}") from e
        link = cls(conn, mavlink, cfg, vehicle_kind, replay)
        link._rx.start()
        if not replay:
            link._hk.start()
        log.info("MAVLink link open on %s (%s, component %d)", cfg.connection,
                 "replay" if replay else "live", cfg.source_component)
        return link

    def close(self) -> None:
        """Stop the threads and close the connection and the recorder. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        for t in (self._rx, self._hk):
            if t.is_alive() and t is not threading.current_thread():
                t.join(timeout=5.0)
        try:
            self._conn.close()
        except (OSError, AttributeError) as e:
            log.debug("closing the connection: %s", e)
        if self._recorder is not None:
            self._recorder.close()
        log.info("MAVLink link on %s closed", self.cfg.connection)

    def __enter__(self) -> "MavlinkLink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- state

    def now_s(self) -> float:
        """The link's clock: companion monotonic time, or the log's time when replaying."""
        if self.replay:
            return self._tracker.last_stamp_s or 0.0
        return clock.now()

    def clock_rate_ratio(self) -> float | None:
        """The autopilot's clock seconds per daemon clock second (TIMESYNC rounds); None until known."""
        with self._lock:
            return self.timesync.rate_ratio()

    @property
    def state(self) -> VehicleState:
        """A consistent snapshot of the vehicle state (thread-safe)."""
        with self._lock:
            return self._tracker.snapshot(self.now_s())

    def session_state(self) -> VehicleState:
        """Snapshot with message rates averaged over the whole session (for inspection)."""
        with self._lock:
            return self._tracker.snapshot(self.now_s(), window_rates=False)

    def history(self) -> dict[str, Any]:
        """Modes seen, mode changes and armed intervals (tracker clock) for reports."""
        with self._lock:
            t = self._tracker
            return {"modes_seen": list(t.modes_seen), "mode_changes": list(t.mode_changes),
                    "armed_intervals": [list(iv) for iv in t.armed_intervals],
                    "first_stamp_s": t.first_stamp_s, "last_stamp_s": t.last_stamp_s,
                    "message_counts": t.rates.counts()}

    def wait_for(self, predicate: Callable[[VehicleState], bool], timeout_s: float) -> VehicleState:
        """Block until ``predicate(state)`` holds; raises :class:`LinkError` after ``timeout_s``."""
        deadline = clock.now() + timeout_s
        with self._cond:
            while True:
                st = self._tracker.snapshot(self.now_s())
                if predicate(st):
                    return st
                left = deadline - clock.now()
                if left <= 0 or self._stop.is_set() or self.replay_done.is_set():
                    raise LinkError(f"vehicle state condition not reached within {timeout_s:.1f} s "
                                    f"(mode {st.mode}, armed {st.armed}, link_ok {st.link_ok})")
                self._cond.wait(clock.wall_s(min(left, 0.2)))

    def wait_connected(self, timeout_s: float = 10.0, check_kind: bool = True) -> VehicleState:
        """Wait for the autopilot's HEARTBEAT. With ``check_kind`` a vehicle type that contradicts
        ``vehicle_kind`` (a rover config on a copter: wrong modes and type masks) raises
        :class:`LinkError`."""
        try:
            st = self.wait_for(lambda s: s.mav_type is not None, timeout_s)
        except LinkError:
            raise LinkError(f"no autopilot HEARTBEAT on {self.cfg.connection} within {timeout_s:.1f} s") from None
        if check_kind and st.vehicle_type not in (self.vehicle_kind, "boat" if self.vehicle_kind == "rover" else "-"):
            raise LinkError(f"configured vehicle kind is {self.vehicle_kind} but the autopilot reports a "
                            f"{st.vehicle_type} (MAV_TYPE {st.mav_type})")
        return st

    def add_imu_listener(self, fn: Callable[[ImuSample], None]) -> None:
        """Call ``fn(sample)`` for every ImuSample (on the receive thread)."""
        self._imu_listeners.append(fn)

    def add_pose_listener(self, fn: Callable[[str, float, tuple[float, ...]], None]) -> None:
        """Call ``fn(kind, stamp_s, value)`` for every position ("position", NED m) and attitude
        ("attitude", quaternion wxyz) sample, stamped on the autopilot's clock mapped to ours (receive thread)."""
        self._pose_listeners.append(fn)

    def add_frame_listener(self, fn: Callable[[bytes, float], None]) -> None:
        """Call ``fn(frame_bytes, stamp_s)`` for every MAVLink frame received, raw, stamped on our clock
        (receive thread): what a recording keeps of the link."""
        self._frame_listeners.append(fn)

    def add_statustext_listener(self, fn: Callable[[StatusText], None]) -> None:
        self._statustext_listeners.append(fn)

    def add_message_listener(self, msg_type: str, fn: Callable[[dict[str, Any], float], None],
                             any_source: bool = False) -> None:
        """Call ``fn(fields, stamp_s)`` for every message of ``msg_type`` from the autopilot (with
        ``any_source``: from anyone, e.g. a ground station's traffic on a routed link; ``fields``
        then carries ``_src_system`` / ``_src_component``). MISSION_CURRENT's fields include its
        MAVLink 2 extensions ``mission_id``, ``fence_id``, ``rally_points_id`` (0 when absent)."""
        key = ("*" if any_source else "") + msg_type
        self._msg_listeners.setdefault(key, []).append(fn)

    @property
    def own_ids(self) -> tuple[int, int]:
        """Our (system, component) as sent in every message."""
        return int(self._conn.mav.srcSystem), int(self._conn.mav.srcComponent)

    def send_message(self, name: str, /, **fields: Any) -> None:
        """Send any message by its lower-case name (``"mission_request_list"``) and fields; target
        fields left out are filled with the autopilot's ids. Raises :class:`ContractError` for an
        unknown name or fields, :class:`LinkError` when the link cannot send."""
        cls = getattr(self._mavlink, f"MAVLink_{name}_message", None)
        if cls is None:
            raise ContractError(f"unknown MAVLink message {name!r}")
        if "target_system" in cls.fieldnames and "target_system" not in fields:
            fields["target_system"], fields["target_component"] = self._target()
        try:
            msg = cls(**fields)
        except TypeError as e:
            raise ContractError(f"{name}: {e}") from e
        self._send(msg)

    # ---------------------------------------------------------------- receive side

    def _rx_loop(self) -> None:
        last_replay_t: float | None = None
        replay_wall0 = clock.now()
        replay_t0: float | None = None
        last_error: str | None = None
        while not self._stop.is_set():
            t_call = clock.now()
            try:
                msg = self._conn.recv_match(blocking=not self.replay, timeout=0.05)
            except Exception as e:  # noqa: BLE001 - a transport fault must not kill the link
                if str(e) != last_error:
                    log.warning("MAVLink receive failed on %s: %s (retrying)", self.cfg.connection, e)
                    last_error = str(e)
                clock.wait(self._stop, 0.2)
                continue
            if last_error is not None and msg is not None:
                log.warning("MAVLink receive on %s works again", self.cfg.connection)
                last_error = None
            if msg is None:
                if self.replay:
                    self.replay_done.set()
                    with self._cond:
                        self._cond.notify_all()
                    return
                if clock.now() - t_call < 0.01:
                    clock.wait(self._stop, 0.005)  # closed peer: pymavlink returns at once, do not spin
                continue
            if self.replay and self.cfg.replay_speed > 0:
                ts = float(getattr(msg, "_timestamp", 0.0))
                if replay_t0 is None:
                    replay_t0, replay_wall0 = ts, clock.now()
                elif last_replay_t is not None and ts >= last_replay_t:
                    delay = replay_wall0 + (ts - replay_t0) / self.cfg.replay_speed - clock.now()
                    if delay > 0:
                        clock.wait(self._stop, delay)
                last_replay_t = ts
            try:
                self._on_message(msg)
            except Exception:  # noqa: BLE001 - one bad message must not kill the link
                log.exception("MAVLink message %s could not be handled; ignored", msg.get_type())

    def _on_message(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            with self._lock:
                self._tracker.handle(msg, self.now_s())
            log.debug("bad MAVLink data ignored: %s", getattr(msg, "reason", "?"))
            return
        if self._recorder is not None:
            self._recorder.write(msg.get_msgbuf(), float(getattr(msg, "_timestamp", time.time())))
        now = float(msg._timestamp) if self.replay else clock.now()
        for frame_fn in self._frame_listeners:
            frame_fn(bytes(msg.get_msgbuf()), now)
        reply: Any = None
        with self._cond:
            tr = self._tracker
            tr.handle(msg, now)
            from_vehicle = (tr.m.system_id is not None and
                            (msg.get_srcSystem(), msg.get_srcComponent()) == (tr.m.system_id, tr.m.component_id))
            if from_vehicle and mtype == "COMMAND_ACK":
                self._match_ack(msg)
            elif from_vehicle and mtype == "TIMESYNC" and not self.replay:
                reply = self._handle_timesync(msg)
            elif mtype == "COMMAND_LONG" and not self.replay:
                reply = self._foreign_command(msg)
            self._cond.notify_all()
        if reply is not None:
            try:
                self._send(reply)
            except LinkError as e:
                log.debug("reply not sent: %s", e)
        listeners = (self._msg_listeners.get(mtype, []) if from_vehicle else []) + self._msg_listeners.get("*" + mtype, [])
        if listeners:
            fields = msg.to_dict()
            fields["_src_system"], fields["_src_component"] = msg.get_srcSystem(), msg.get_srcComponent()
            if mtype == "MISSION_CURRENT":
                fields.update(mission_current_ids(msg))
            for fn in listeners:
                try:
                    fn(fields, now)
                except Exception:  # noqa: BLE001
                    log.exception("message listener for %s failed", mtype)

    def _match_ack(self, ack: Any) -> None:
        if self._pending_cmd is None or ack.command != self._pending_cmd:
            log.debug("COMMAND_ACK for command %s not awaited; ignored", ack.command)
            return
        tgt = (getattr(ack, "target_system", 0), getattr(ack, "target_component", 0))
        ours = (self._conn.mav.srcSystem, self._conn.mav.srcComponent)
        if tgt not in (ours, (0, 0)):
            log.debug("COMMAND_ACK for command %d addressed to %s, not to us %s; ignored", ack.command, tgt, ours)
            return
        if ack.result not in MAV_RESULT:
            log.warning("COMMAND_ACK for command %d with unknown result %d; ignored", ack.command, ack.result)
            return
        self._ack = ack

    def _handle_timesync(self, msg: Any) -> Any:
        now_ns = clock.now_ns()
        if msg.tc1 == 0:  # a request from the autopilot: answer with our clock
            return self._mavlink.MAVLink_timesync_message(now_ns, msg.ts1)
        if self.timesync.is_ours(int(msg.ts1)):  # our round: tc1 is the autopilot's boot clock now
            if not self._tracker.observe_boot_clock(msg.tc1 * 1e-9, now_ns * 1e-9, "TIMESYNC"):
                return None  # off the clock (a step not yet confirmed): its offset would mix two clocks
        self.timesync.handle_reply(int(msg.tc1), int(msg.ts1), now_ns)
        return None

    def _foreign_command(self, msg: Any) -> Any:
        """A COMMAND_LONG addressed to us: we implement none, so answer UNSUPPORTED."""
        ours = (self._conn.mav.srcSystem, self._conn.mav.srcComponent)
        if (msg.target_system, msg.target_component) != ours:
            return None
        log.info("command %d from %d/%d addressed to the companion: UNSUPPORTED",
                 msg.command, msg.get_srcSystem(), msg.get_srcComponent())
        return self._mavlink.MAVLink_command_ack_message(
            msg.command, MAV_RESULT_UNSUPPORTED, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _on_pose(self, kind: str, stamp_s: float, value: tuple[float, ...]) -> None:
        for fn in self._pose_listeners:
            try:
                fn(kind, stamp_s, value)
            except Exception:  # a listener must not kill the receive thread
                log.exception("pose listener failed")

    def _on_imu(self, sample: ImuSample) -> None:
        try:
            self.imu_queue.put_nowait(sample)
        except queue.Full:
            try:
                self.imu_queue.get_nowait()
            except queue.Empty:
                pass
            self.imu_dropped += 1
            self.imu_queue.put_nowait(sample)
        for fn in self._imu_listeners:
            try:
                fn(sample)
            except Exception:  # noqa: BLE001
                log.exception("IMU listener failed")

    def _on_statustext(self, st: StatusText) -> None:
        for fn in self._statustext_listeners:
            try:
                fn(st)
            except Exception:  # noqa: BLE001
                log.exception("STATUSTEXT listener failed")

    def _on_reboot(self, count: int) -> None:
        self._reboot_pending = True

    # ---------------------------------------------------------------- housekeeping

    def _housekeeping_loop(self) -> None:
        self._next_hb = self._next_ts = self._ts_sent_s = clock.now()
        while not clock.wait(self._stop, 0.02):
            try:
                self._housekeeping_step()
            except Exception:  # noqa: BLE001 - the heartbeat must outlive any single failure
                log.exception("MAVLink housekeeping step failed; continuing")

    def _housekeeping_step(self) -> None:
        now = clock.now()
        with self._lock:
            sysid = self._tracker.m.system_id
            reboot, self._reboot_pending = self._reboot_pending, False
            rounds = self.timesync.status().rounds
        if sysid is None:
            return
        if self._conn.mav.srcSystem != sysid:
            self._conn.mav.srcSystem = sysid
            log.info("identifying as system %d component %d (onboard controller)", sysid, self.cfg.source_component)
        wd = self.cfg.heartbeat_watchdog_s
        if wd > 0 and now - self._alive_mono > wd:
            if not self._watchdog_tripped:
                log.error("daemon loop silent for %.1f s: HEARTBEAT stopped so the vehicle sees the companion lost", wd)
            self._watchdog_tripped = True
        elif self._watchdog_tripped:
            self._watchdog_tripped = False
            log.warning("daemon loop alive again: HEARTBEAT resumed")
        if now >= self._next_hb and not self._watchdog_tripped:
            self._next_hb = now + 1.0
            self._send(self._mavlink.MAVLink_heartbeat_message(
                MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, self.system_status, 3))
            self.sent_heartbeats += 1
        fast = rounds < FAST_ROUNDS
        if now >= self._next_ts or (fast and now >= self._ts_sent_s + FAST_PERIOD_S):
            # fast rounds until the window has a few answers (again after a reset: a reboot, a clock
            # step), then the configured period
            self._ts_sent_s = now
            self._next_ts = now + (FAST_PERIOD_S if fast else self.cfg.timesync_period_s)
            with self._lock:
                ts1 = self.timesync.make_request(clock.now_ns())
            self._send(self._mavlink.MAVLink_timesync_message(0, ts1))
        if self.cfg.request_streams and (not self._streams_requested or reboot):
            self._streams_requested = True
            if reboot:
                log.warning("autopilot rebooted: requesting the streams again")
            threading.Thread(target=self._request_streams_bg, name="mavlink-streams", daemon=True).start()

    def set_system_status(self, mav_state: int) -> None:
        """MAV_STATE for our HEARTBEAT: 3 STANDBY, 4 ACTIVE, 5 CRITICAL (e.g. holding on a failed
        check), 6 EMERGENCY, 7 POWEROFF (shutting down)."""
        if not 0 <= mav_state <= 8:
            raise ContractError(f"MAV_STATE must be 0..8, got {mav_state}")
        self.system_status = mav_state

    def alive(self) -> None:
        """Called by the daemon loop each cycle; with ``cfg.heartbeat_watchdog_s`` > 0 the HEARTBEAT
        stops when these calls stop, as if the companion's main loop sent it."""
        self._alive_mono = clock.now()

    def _request_streams_bg(self) -> None:
        try:
            self.request_streams()
        except (LinkError, CommandError) as e:
            log.error("stream requests failed: %s", e)
        finally:
            self._streams_done.set()

    # ---------------------------------------------------------------- sending

    def _send(self, msg: Any) -> None:
        if self.replay:
            raise LinkError(f"the link on {self.cfg.connection} replays a log and cannot send")
        if self._tracker.m.system_id is None and self.cfg.target_system == 0:
            raise LinkError("no autopilot heard yet: the system id to send as is unknown")
        if self._conn.mav.srcSystem == 255:
            raise LinkError("refusing to send as system 255 (a ground station's id)")
        with self._tx_lock:
            try:
                self._conn.mav.send(msg)
            except OSError as e:
                raise LinkError(f"MAVLink send failed on {self.cfg.connection}: {e}") from e

    def _target(self) -> tuple[int, int]:
        sysid = self._tracker.m.system_id or self.cfg.target_system
        if not sysid:
            raise LinkError("no autopilot heard yet: cannot address a command")
        return sysid, self._tracker.m.component_id or self.cfg.target_component

    def command(self, command: int, params: Sequence[float] = (), timeout_s: float | None = None,
                retries: int | None = None, check: bool = True) -> int:
        """Send COMMAND_LONG ``command`` with up to 7 ``params``; return the MAV_RESULT. A NaN param
        is MAVLink's "no value" (e.g. PX4's NAV_TAKEOFF yaw/lat/lon: keep the current ones).

        With ``check`` a result other than ACCEPTED raises :class:`CommandError`; silence after
        all tries always raises it.
        """
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if len(p) != 7 or any(math.isinf(x) for x in p):
            raise ContractError(f"command {command} needs at most 7 params, finite or NaN, got {list(params)}")
        if threading.current_thread() in (self._rx, self._hk):
            raise ContractError("blocking commands cannot be sent from a link callback (receive thread)")
        timeout_s = self.cfg.command_timeout_s if timeout_s is None else timeout_s
        retries = self.cfg.command_retries if retries is None else retries
        tsys, tcomp = self._target()
        with self._cmd_lock:
            for attempt in range(retries):
                with self._lock:
                    self._pending_cmd, self._ack = command, None
                self._send(self._mavlink.MAVLink_command_long_message(tsys, tcomp, command, attempt, *p))
                deadline = clock.now() + timeout_s
                ack = None
                with self._cond:
                    while not self._stop.is_set():
                        if self._ack is not None:
                            if self._ack.result == MAV_RESULT_IN_PROGRESS:
                                self._ack = None
                                deadline = clock.now() + timeout_s  # still working on it
                                continue
                            ack = self._ack
                            break
                        left = deadline - clock.now()
                        if left <= 0:
                            break
                        self._cond.wait(clock.wall_s(left))
                    self._pending_cmd = None
                if ack is None:
                    log.info("no COMMAND_ACK for command %d (try %d/%d)", command, attempt + 1, retries)
                    continue
                result = int(ack.result)
                if check and result != MAV_RESULT_ACCEPTED:
                    raise CommandError(f"command {command} {MAV_RESULT.get(result, result)} by the autopilot",
                                       command=command, result=result)
                return result
        raise CommandError(f"no COMMAND_ACK for command {command} after {retries} tries of {timeout_s:.1f} s",
                           command=command, result=None)

    # -- typed helpers

    def _mode_ids(self) -> tuple[int, str]:
        st = self._tracker
        ap = st.m.autopilot_id if st.m.autopilot_id is not None else MAV_AUTOPILOT_ARDUPILOTMEGA
        vclass = st.vehicle_type if st.vehicle_type != "unknown" else self.vehicle_kind
        return ap, vclass

    @property
    def profile(self) -> AutopilotProfile:
        """The autopilot's profile (modes, start-up order, setpoint rules) from its HEARTBEAT."""
        with self._lock:
            ap = self._tracker.m.autopilot_id
        return profile_for(ap, self.vehicle_kind)

    def set_mode(self, name: str, confirm: bool = True) -> None:
        """Command mode ``name`` (e.g. "GUIDED", "BRAKE", "HOLD", PX4 "OFFBOARD" / "AUTO.LOITER")
        and wait until the HEARTBEAT shows it. Raises :class:`CommandError` (rejected, not
        confirmed) or :class:`ContractError` (a name the vehicle does not have)."""
        ap, vclass = self._mode_ids()
        try:
            main, sub = encode_mode(ap, vclass, name)
        except KeyError as e:
            raise ContractError(str(e.args[0])) from None
        self.command(MAV_CMD_DO_SET_MODE, (1, main, sub))
        if confirm:
            want = name.upper()
            try:
                self.wait_for(lambda s: s.mode == want, self.cfg.mode_confirm_timeout_s)
            except LinkError:
                raise CommandError(f"mode {want} accepted but not shown by HEARTBEAT within "
                                   f"{self.cfg.mode_confirm_timeout_s:.1f} s (mode is {self.state.mode})",
                                   command=MAV_CMD_DO_SET_MODE, result=0) from None

    def arm(self, force: bool = False, confirm: bool = True) -> None:
        self.command(MAV_CMD_COMPONENT_ARM_DISARM, (1, ARM_FORCE_MAGIC if force else 0))
        if confirm:
            self._confirm(lambda s: s.armed, "armed", MAV_CMD_COMPONENT_ARM_DISARM)

    def disarm(self, force: bool = False, confirm: bool = True) -> None:
        self.command(MAV_CMD_COMPONENT_ARM_DISARM, (0, ARM_FORCE_MAGIC if force else 0))
        if confirm:
            self._confirm(lambda s: not s.armed, "disarmed", MAV_CMD_COMPONENT_ARM_DISARM)

    def _confirm(self, pred: Callable[[VehicleState], bool], what: str, cmd: int) -> None:
        try:
            self.wait_for(pred, self.cfg.mode_confirm_timeout_s)
        except LinkError:
            raise CommandError(f"command accepted but the vehicle is not {what} after "
                               f"{self.cfg.mode_confirm_timeout_s:.1f} s", command=cmd, result=0) from None

    def takeoff(self, altitude_m: float) -> None:
        """NAV_TAKEOFF to ``altitude_m`` above home (copter, armed; ArduPilot in GUIDED). PX4 takes
        param7 as an altitude above sea level: home's altitude is added (no home yet: CommandError)."""
        if self.vehicle_kind != "copter":
            raise ContractError(f"takeoff needs a copter, this link drives a {self.vehicle_kind}")
        if not (math.isfinite(altitude_m) and altitude_m > 0):
            raise ContractError(f"takeoff altitude must be > 0 m, got {altitude_m}")
        alt = altitude_m
        if self.profile.takeoff_altitude_amsl:
            home = self.state.home
            if home is None:
                raise CommandError("takeoff needs the home position (AMSL altitude) first", command=MAV_CMD_NAV_TAKEOFF, result=None)
            alt = home.alt_m + altitude_m
        nan = math.nan if self.profile.takeoff_altitude_amsl else 0.0  # PX4: NaN yaw/lat/lon = keep
        self.command(MAV_CMD_NAV_TAKEOFF, (0, 0, 0, nan, nan, nan, alt))

    def land(self) -> None:
        """NAV_LAND at the current position (copter)."""
        if self.vehicle_kind != "copter":
            raise ContractError(f"land needs a copter, this link drives a {self.vehicle_kind}")
        self.command(MAV_CMD_NAV_LAND, ())

    def hold(self) -> None:
        """The safe stop: BRAKE (ArduCopter), HOLD (ArduRover), AUTO.LOITER (PX4)."""
        self.set_mode(self.profile.hold_mode)

    def request_message(self, name: str) -> int:
        """MAV_CMD_REQUEST_MESSAGE for one message by name (e.g. "AUTOPILOT_VERSION")."""
        return self.command(MAV_CMD_REQUEST_MESSAGE, (self._msg_id(name),), check=False)

    def statustext(self, text: str, severity: int = 6) -> None:
        """Send STATUSTEXT (MAV_SEVERITY 0-7); texts over 50 characters go as MAVLink 2 chunks."""
        if not 0 <= severity <= 7:
            raise ContractError(f"STATUSTEXT severity must be 0..7, got {severity}")
        chunks = statustext_chunks(text)
        if len(chunks) == 1:
            msg_id = 0
        else:
            self._statustext_id = self._statustext_id % 65535 + 1
            msg_id = self._statustext_id
        for seq, chunk in enumerate(chunks):
            self._send(self._mavlink.MAVLink_statustext_message(severity, chunk.encode("utf-8"), msg_id, seq))

    send_statustext = statustext

    def send_position_target_local_ned(
        self,
        position_ned_m: Sequence[float] | None = None,
        velocity_ned_m_s: Sequence[float] | None = None,
        yaw_rad: float | None = None,
        frame: int = MAV_FRAME_LOCAL_NED,
    ) -> int:
        """SET_POSITION_TARGET_LOCAL_NED with the vehicle's type_mask; returns the mask used.

        Positions are metres from the EKF origin (frame 1) or from the vehicle (7, 9); velocities
        m/s; yaw rad from north. Non-finite values raise :class:`ContractError`.
        """
        if frame not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_OFFSET_NED, MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED):
            raise ContractError(f"frame must be 1, 7, 8 or 9 (MAV_FRAME_*NED), got {frame}")
        pos = (0.0, 0.0, 0.0) if position_ned_m is None else tuple(float(v) for v in position_ned_m)
        vel = (0.0, 0.0, 0.0) if velocity_ned_m_s is None else tuple(float(v) for v in velocity_ned_m_s)
        yaw = 0.0 if yaw_rad is None else float(yaw_rad)
        if len(pos) != 3 or len(vel) != 3 or not all(math.isfinite(v) for v in (*pos, *vel, yaw)):
            raise ContractError(f"setpoint needs finite 3-vectors and yaw, got position {position_ned_m}, "
                                f"velocity {velocity_ned_m_s}, yaw {yaw_rad}")
        mask = type_mask_for(self.vehicle_kind, position_ned_m is not None, velocity_ned_m_s is not None,
                             yaw_rad is not None)
        tsys, tcomp = self._target()
        t_ms = int((clock.now() - self._boot_mono) * 1000) & 0xFFFFFFFF
        self._send(self._mavlink.MAVLink_set_position_target_local_ned_message(
            t_ms, tsys, tcomp, frame, mask, *pos, *vel, 0.0, 0.0, 0.0, yaw, 0.0))
        return mask

    def send_setpoint(self, sp: Setpoint, use_velocity: bool = True, use_yaw: bool = True) -> int:
        """A :class:`companion.types.Setpoint` (local NED) as a position(+velocity)(+yaw) target.

        A setpoint that carries a ``type_mask`` sends only the fields that mask uses (set bit =
        ignore: bits 0-2 position, 3-5 velocity, 10 yaw), e.g. velocity + yaw for a rover, whose
        GUIDED mode would treat a near position target as already reached.
        """
        m = sp.type_mask
        use_pos = m is None or (m & 0b111) != 0b111
        use_velocity = use_velocity and (m is None or (m & 0b111000) != 0b111000)
        use_yaw = use_yaw and (m is None or not m & 1024)
        return self.send_position_target_local_ned(
            sp.position_ned_m if use_pos else None, sp.velocity_ned_m_s if use_velocity else None,
            sp.yaw_rad if use_yaw else None)

    def send_odometry(self, m: OdometryMessage) -> None:
        """ODOMETRY (331) from :class:`companion.types.OdometryMessage` (:mod:`companion.vio.odometry`
        says what each field holds and what ArduPilot accepts). Non-finite position, attitude or
        velocity raise :class:`ContractError` (NaN is only for the fields MAVLink lets say unknown)."""
        vals = (*m.position_frd_m, *m.q_wxyz, *m.velocity_body_frd_m_s)
        if len(vals) != 10 or not all(math.isfinite(v) for v in vals):
            raise ContractError(f"odometry needs a finite position, quaternion and velocity, got {vals}")
        if len(m.pose_covariance) != 21 or len(m.velocity_covariance) != 21:
            raise ContractError("odometry covariances must have 21 entries (upper triangles of 6x6)")
        if not -1 <= m.quality <= 100:
            raise ContractError(f"odometry quality must be in [-1, 100], got {m.quality}")
        nan = float("nan")
        self._send(self._mavlink.MAVLink_odometry_message(
            int(m.time_usec), int(m.frame_id), int(m.child_frame_id), *m.position_frd_m, list(m.q_wxyz),
            *m.velocity_body_frd_m_s, nan, nan, nan, list(m.pose_covariance), list(m.velocity_covariance),
            int(m.reset_counter) % 256, int(m.estimator_type), int(m.quality)))

    def setpoint_streamer(self, rate_hz: float | None = None, max_age_s: float | None = None) -> "SetpointStreamer":
        s = SetpointStreamer(self, self.cfg.setpoint_rate_hz if rate_hz is None else rate_hz,
                             self.cfg.setpoint_max_age_s if max_age_s is None else max_age_s)
        s.start()
        return s

    # ---------------------------------------------------------------- streams

    def _msg_id(self, name: str) -> int:
        mid = getattr(self._mavlink, f"MAVLINK_MSG_ID_{name.upper()}", None)
        if mid is None:
            raise ContractError(f"unknown MAVLink message name {name!r}")
        return int(mid)

    def _set_interval(self, mid: int, rate_hz: float, tries: list[tuple[float, str]]) -> int | None:
        """One SET_MESSAGE_INTERVAL at ``rate_hz`` (TEMPORARILY_REJECTED retried once); None = no ack."""
        interval_us = round(1e6 / rate_hz)
        for _ in range(2):
            try:
                result = self.command(MAV_CMD_SET_MESSAGE_INTERVAL, (mid, interval_us), check=False)
            except CommandError:
                tries.append((rate_hz, "no_ack"))
                return None
            tries.append((rate_hz, MAV_RESULT.get(result, str(result))))
            if result != MAV_RESULT_TEMPORARILY_REJECTED:
                return result
            clock.wait(self._stop, 0.2)
        return result

    def request_message_interval(self, name: str, rate_hz: float) -> StreamRequest:
        """Ask for ``name`` at ``rate_hz``; if DENIED, find the highest rate the autopilot accepts.

        ArduPilot answers DENIED both for a rate above its cap and for a message it cannot send,
        so a DENIED is followed by a probe at the lowest ladder rate (1 Hz): DENIED there too means
        the message is not available ("denied", 2 requests); otherwise the ladder of common rates
        below ``rate_hz`` is walked down to the first accepted one ("fallback").
        """
        if not rate_hz > 0:
            raise ContractError(f"rate must be > 0 Hz, got {rate_hz}")
        mid = self._msg_id(name)
        tries: list[tuple[float, str]] = []

        def outcome(result: int | None) -> StreamRequest | None:
            if result is None:
                return StreamRequest(name, rate_hz, None, "no_ack", tuple(tries))
            if result in (MAV_RESULT_UNSUPPORTED, MAV_RESULT_FAILED):
                return StreamRequest(name, rate_hz, None,
                                     "unsupported" if result == MAV_RESULT_UNSUPPORTED else "failed", tuple(tries))
            return None

        result = self._set_interval(mid, rate_hz, tries)
        if result == MAV_RESULT_ACCEPTED:
            return StreamRequest(name, rate_hz, 1e6 / round(1e6 / rate_hz), "accepted", tuple(tries))
        if (r := outcome(result)) is not None:
            return r
        ladder = fallback_rates_hz(rate_hz)
        if not ladder:
            return StreamRequest(name, rate_hz, None, "denied", tuple(tries))
        lowest = ladder[-1]
        result = self._set_interval(mid, lowest, tries)
        if result != MAV_RESULT_ACCEPTED:
            if (r := outcome(result)) is not None:
                return r
            log.warning("%s DENIED even at %.0f Hz: the autopilot does not provide it", name, lowest)
            return StreamRequest(name, rate_hz, None, "denied", tuple(tries))
        accepted = lowest
        for rate in ladder[:-1]:
            result = self._set_interval(mid, rate, tries)
            if result == MAV_RESULT_ACCEPTED:
                accepted = rate
                break
            if result != MAV_RESULT_DENIED:
                # lost or refused for another reason: restore the 1 Hz that was accepted
                self._set_interval(mid, lowest, tries)
                break
        accepted_hz = 1e6 / round(1e6 / accepted)
        log.warning("%s at %.0f Hz DENIED by the autopilot; %.1f Hz accepted", name, rate_hz, accepted_hz)
        return StreamRequest(name, rate_hz, accepted_hz, "fallback", tuple(tries))

    def request_streams(self) -> StreamReport:
        """Request the IMU, telemetry and status streams of the config; returns the report."""
        cfg = self.cfg
        report = StreamReport()
        for name in cfg.imu_messages:
            r = self.request_message_interval(name, cfg.imu_rate_hz)
            report.requests[name] = r
            if r.accepted_hz is not None:
                report.imu_message = name
                with self._lock:
                    self._tracker.imu_source = name
                break
        for name in cfg.telemetry_streams:
            report.requests[name] = self.request_message_interval(name, cfg.telemetry_rate_hz)
        report.requests["HEARTBEAT"] = self.request_message_interval("HEARTBEAT", cfg.heartbeat_rate_hz)
        estimator = self.profile.estimator_status
        for name in cfg.status_streams:
            name = estimator if name == "EKF_STATUS_REPORT" else name  # PX4 sends ESTIMATOR_STATUS
            report.requests[name] = self.request_message_interval(name, cfg.status_rate_hz)
        for name in self.profile.stop_streams:
            try:
                result = self.command(MAV_CMD_SET_MESSAGE_INTERVAL, (self._msg_id(name), -1), check=False)
            except CommandError:
                result = None
            log.info("default stream %s stopped: %s", name, MAV_RESULT.get(result, result) if result is not None else "no ack")
        self.stream_report = report
        log.info("streams requested: %s", {k: (r.result, r.accepted_hz) for k, r in report.requests.items()})
        return report

    def wait_streams(self, timeout_s: float = 15.0) -> StreamReport:
        """Wait for the automatic stream requests made after connecting; the report."""
        if not clock.wait(self._streams_done, timeout_s) or self.stream_report is None:
            raise LinkError(f"stream requests not completed within {timeout_s:.1f} s")
        return self.stream_report

    def verify_rates(self, window_s: float = 2.0) -> StreamReport:
        """Measure each accepted stream for ``window_s`` and mark it verified when achieved >=
        ``cfg.rate_ok_fraction`` x accepted. Returns the updated report."""
        if self.stream_report is None:
            raise LinkError("no streams requested yet")
        if not 0 < window_s <= self._tracker.rates.keep_s:
            raise ContractError(f"window_s must be in (0, {self._tracker.rates.keep_s}] s, got {window_s}")
        clock.wait(self._stop, window_s)
        with self._lock:
            rates = self._tracker.rates.window_rates_hz(self.now_s(), window_s)
        new = {}
        for name, r in self.stream_report.requests.items():
            if r.accepted_hz is None:
                new[name] = r
                continue
            achieved = rates.get(name, 0.0)
            ok = achieved >= self.cfg.rate_ok_fraction * r.accepted_hz
            if not ok:
                log.warning("%s accepted at %.1f Hz but arrives at %.1f Hz", name, r.accepted_hz, achieved)
            new[name] = StreamRequest(r.message, r.requested_hz, r.accepted_hz, r.result, r.tries, achieved, ok)
        self.stream_report = StreamReport(new, self.stream_report.imu_message)
        return self.stream_report


class SetpointStreamer:
    """Keeps the latest setpoint alive: resent from its own thread whenever nothing was sent for a
    period (``1 / rate_hz``).

    A target the control loop replaces every period is sent once per update, not again on top: the
    autopilot hears no duplicates, and a ground station's "fly here" stands at the autopilot as long
    as possible before the companion's next setpoint replaces it (the companion learns of it only
    from a POSITION_TARGET_GLOBAL_INT sample inside that window).

    A setpoint older than ``max_age_s`` (the producer stalled) is no longer resent, so the
    autopilot's own guided timeout stops a velocity target instead of the companion keeping a
    stale one alive. Send errors are logged, never raised into the thread.
    """

    def __init__(self, link: MavlinkLink, rate_hz: float, max_age_s: float) -> None:
        if not (rate_hz > 0 and max_age_s > 0):
            raise ContractError(f"SetpointStreamer needs rate_hz > 0 and max_age_s > 0, got {rate_hz}, {max_age_s}")
        self.link = link
        self.period_s = 1.0 / rate_hz
        self.max_age_s = max_age_s
        self._lock = threading.Lock()
        self._latest: tuple[float, dict[str, Any]] | None = None
        self._last_send_s = -math.inf
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="setpoint-streamer", daemon=True)
        self.sent = 0

    def start(self) -> None:
        self._thread.start()

    def update(self, position_ned_m: Sequence[float] | None = None, velocity_ned_m_s: Sequence[float] | None = None,
               yaw_rad: float | None = None, frame: int = MAV_FRAME_LOCAL_NED) -> None:
        """Replace the target (sent at once, then resent every period)."""
        kw = {"position_ned_m": None if position_ned_m is None else tuple(position_ned_m),
              "velocity_ned_m_s": None if velocity_ned_m_s is None else tuple(velocity_ned_m_s),
              "yaw_rad": yaw_rad, "frame": frame}
        type_mask_for(self.link.vehicle_kind, position_ned_m is not None, velocity_ned_m_s is not None,
                      yaw_rad is not None)  # reject impossible targets in the caller's thread
        with self._lock:
            self._latest = (clock.now(), kw)
        self._send(kw)

    def update_setpoint(self, sp: Setpoint, use_velocity: bool = True) -> None:
        self.update(sp.position_ned_m, sp.velocity_ned_m_s if use_velocity else None, sp.yaw_rad)

    def clear(self) -> None:
        """Stop resending (the autopilot keeps the last position target; velocity targets time out)."""
        with self._lock:
            self._latest = None

    def _send(self, kw: dict[str, Any]) -> None:
        self._last_send_s = clock.now()
        try:
            self.link.send_position_target_local_ned(**kw)
            self.sent += 1
        except (LinkError, ContractError) as e:
            log.warning("setpoint not sent: %s", e)

    def _loop(self) -> None:
        wait_s = self.period_s
        while not clock.wait(self._stop, wait_s):
            wait_s = self.period_s
            with self._lock:
                latest = self._latest
            if latest is None:
                continue
            t, kw = latest
            now = clock.now()
            if now - t > self.max_age_s:
                continue
            quiet_s = now - self._last_send_s
            if quiet_s < self.period_s:
                wait_s = max(self.period_s - quiet_s, 1e-3)  # the control loop sent lately: wait out the rest
                continue
            self._send(kw)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
