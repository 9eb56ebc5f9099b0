"""A small scripted ArduPilot-like peer for protocol tests: real pymavlink MAVLink 2 bytes over a
real loopback TCP socket. It is not the simulator: no dynamics, just the protocol corners.

It listens on 127.0.0.1:<port>, accepts one client, and then
- sends HEARTBEAT (sysid 1, compid 1, ARDUPILOTMEGA, rover or copter) at 1 Hz (10 Hz here to keep
  tests short is not needed: tests wait on conditions),
- answers COMMAND_LONG: SET_MESSAGE_INTERVAL (DENIED above 0.8 x loop rate, else ACCEPTED and the
  message streams at that interval), DO_SET_MODE, COMPONENT_ARM_DISARM, anything else UNSUPPORTED;
  every COMMAND_ACK is addressed to the sender,
- answers TIMESYNC requests with its boot clock (monotonic since start + ``boot_offset_s``),
- records every message it receives (``received``) and lets a test inject raw bytes.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from typing import Any

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as m2  # noqa: E402


class ScriptedAutopilot:
    def __init__(self, vehicle: str = "rover", loop_rate_hz: float = 50.0, sysid: int = 1,
                 ack_commands: bool = True, timesync: bool = True, signing_key: bytes | None = None,
                 px4: bool = False) -> None:
        self.px4 = px4  # PX4: autopilot 12, custom_mode = (main << 16) | (sub << 24)
        self.vehicle = vehicle
        self.max_rate_hz = 0.8 * loop_rate_hz
        self.mav = m2.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.mav.robust_parsing = True
        self.parser = m2.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser.robust_parsing = True
        if signing_key is not None:  # MAVLink 2 signing: sign everything, accept only signed input
            for m in (self.mav, self.parser):
                m.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 100000)
        self.ack_commands = ack_commands
        self.answer_timesync = timesync
        self.custom_mode = 0
        self.armed = False
        self.boot_t0 = time.monotonic()
        self.boot_offset_s = 100.0  # the peer's boot clock runs 100 s ahead of its monotonic clock
        self.intervals: dict[int, float] = {}  # msg id -> interval [s]
        self.next_due: dict[int, float] = {}
        self.received: list[Any] = []
        self.commands: list[Any] = []
        self.ack_delay_s = 0.0
        self.drop_first_commands = 0
        self.heartbeat_type = m2.MAV_TYPE_GROUND_ROVER if vehicle == "rover" else m2.MAV_TYPE_QUADROTOR
        self.next_hb = 0.0  # set to 0 to send a HEARTBEAT at once
        self._lock = threading.Lock()
        self._cond = threading.Condition()
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind(("127.0.0.1", 0))
        self._srv.listen(1)
        self.port = self._srv.getsockname()[1]
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self._drop = threading.Event()
        self.accepted = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    # -- helpers for tests
    def boot_s(self) -> float:
        return time.monotonic() - self.boot_t0 + self.boot_offset_s

    def send(self, msg: Any) -> None:
        self.send_raw(msg.pack(self.mav))

    def send_raw(self, data: bytes) -> None:
        with self._lock:
            if self._sock is not None:
                try:
                    self._sock.sendall(data)
                except OSError:
                    pass  # the client went away; the serve loop notices

    def packed(self, msg: Any) -> bytes:
        return msg.pack(self.mav)

    def wait_received(self, pred: Any, timeout_s: float = 5.0) -> Any:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for m in self.received:
                    if pred(m):
                        return m
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError("peer did not receive the expected message")
                self._cond.wait(left)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=3)
        for s in (self._sock, self._srv):
            if s is not None:
                s.close()

    # -- the loop
    def drop_client(self) -> None:
        """Close the client's connection (as a restarting autopilot would); the peer accepts again."""
        self._drop.set()

    def _run(self) -> None:
        self._srv.settimeout(0.05)
        while not self._stop.is_set():
            try:
                sock, _ = self._srv.accept()
            except socket.timeout:
                continue
            self.accepted += 1
            self._serve(sock)
            with self._lock:
                self._sock = None
            sock.close()
            self._drop.clear()

    def _serve(self, sock: socket.socket) -> None:
        sock.settimeout(0.005)
        with self._lock:
            self._sock = sock
        while not self._stop.is_set() and not self._drop.is_set():
            now = time.monotonic()
            try:
                if now >= self.next_hb:
                    self.next_hb = now + 1.0
                    base = m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (m2.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                    self.send(m2.MAVLink_heartbeat_message(self.heartbeat_type, 12 if self.px4 else 3,
                                                           base, self.custom_mode, m2.MAV_STATE_STANDBY, 3))
                for mid, iv in list(self.intervals.items()):
                    due = self.next_due.get(mid, 0.0)
                    if due < now - 0.5:
                        due = now  # far behind (just requested, or stalled): restart the schedule
                    while due <= now:  # catch up after a late loop, so the mean rate stays exact
                        due += iv
                        msg = self._stream_msg(mid)
                        if msg is not None:
                            self.send(msg)
                    self.next_due[mid] = due
                data = sock.recv(4096)
                if not data:
                    return
            except socket.timeout:
                continue
            except OSError:
                return
            for msg in self.parser.parse_buffer(data) or []:
                self._handle(msg)

    def _stream_msg(self, mid: int) -> Any:
        b = self.boot_s()
        if mid == m2.MAVLINK_MSG_ID_HIGHRES_IMU:
            return m2.MAVLink_highres_imu_message(int(b * 1e6), 0.1, -0.2, -9.80665, 0.01, 0.02, -0.03,
                                                  0, 0, 0, 0, 0, 0, 20.0, 0x3F)
        if mid == m2.MAVLINK_MSG_ID_RAW_IMU:
            return m2.MAVLink_raw_imu_message(int(b * 1e6), 10, -20, -1000, 10, 20, -30, 0, 0, 0)
        if mid == m2.MAVLINK_MSG_ID_SYSTEM_TIME:
            return m2.MAVLink_system_time_message(int(time.time() * 1e6), int(b * 1000))
        if mid == m2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return m2.MAVLink_attitude_quaternion_message(int(b * 1000), 1.0, 0.0, 0.0, 0.0, 0, 0, 0)
        if mid == m2.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return m2.MAVLink_local_position_ned_message(int(b * 1000), 1.0, 2.0, -0.5, 0.1, 0.0, 0.0)
        if mid == m2.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
            return m2.MAVLink_ekf_status_report_message(0x33F, 0.1, 0.1, 0.1, 0.1, 0.0)
        return None

    def _ack(self, cmd: Any, result: int) -> None:
        if self.ack_delay_s:
            time.sleep(self.ack_delay_s)
        self.send(m2.MAVLink_command_ack_message(cmd.command, result, 0, 0, cmd.get_srcSystem(), cmd.get_srcComponent()))

    def _handle(self, msg: Any) -> None:
        t = msg.get_type()
        with self._cond:
            self.received.append(msg)
            self._cond.notify_all()
        if t == "TIMESYNC" and msg.tc1 == 0 and self.answer_timesync:
            self.send(m2.MAVLink_timesync_message(int(self.boot_s() * 1e9), msg.ts1))
        if t != "COMMAND_LONG":
            return
        self.commands.append(msg)
        if self.drop_first_commands > 0:
            self.drop_first_commands -= 1
            return
        if not self.ack_commands:
            return
        if msg.command == m2.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, iv_us = int(msg.param1), msg.param2
            if iv_us > 0 and 1e6 / iv_us > self.max_rate_hz + 1e-6:
                self.send(m2.MAVLink_statustext_message(m2.MAV_SEVERITY_WARNING, b"too fast, Increase SCHED_LOOP_RATE"))
                self._ack(msg, m2.MAV_RESULT_DENIED)
                return
            if mid not in (m2.MAVLINK_MSG_ID_HIGHRES_IMU, m2.MAVLINK_MSG_ID_RAW_IMU, m2.MAVLINK_MSG_ID_SYSTEM_TIME,
                           m2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, m2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                           m2.MAVLINK_MSG_ID_EKF_STATUS_REPORT):
                self._ack(msg, m2.MAV_RESULT_FAILED)
                return
            self.intervals[mid] = round(iv_us / 1000.0) / 1000.0  # whole milliseconds, like ArduPilot
            self.next_due[mid] = 0.0
            self._ack(msg, m2.MAV_RESULT_ACCEPTED)
        elif msg.command == m2.MAV_CMD_DO_SET_MODE:
            self.custom_mode = (int(msg.param2) << 16) | (int(msg.param3) << 24) if self.px4 else int(msg.param2)
            self._ack(msg, m2.MAV_RESULT_ACCEPTED)
            self.next_hb = 0.0
        elif msg.command == m2.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = msg.param1 == 1
            self._ack(msg, m2.MAV_RESULT_ACCEPTED)
            self.next_hb = 0.0
        else:
            self._ack(msg, m2.MAV_RESULT_UNSUPPORTED)

