"""Helpers for tests and harnesses that drive the simulated vehicle over real MAVLink sockets.

``MavClient`` is a small pymavlink client (a ground station by default: system 255, component
190) with waits on conditions and commands matched to their COMMAND_ACK; ``running_simulator``
starts a :class:`Simulator` on a free loopback port in a background thread.
"""

from __future__ import annotations

import collections
import contextlib
import time
from typing import Any, Callable, Iterator

from pymavlink import mavutil

from companion.errors import CommandError, LinkError
from sitl.vehicle.simulator import Simulator, SimulatorConfig


class MavClient:
    """pymavlink client on ``tcp:HOST:PORT`` (or any mavutil string)."""

    def __init__(self, address: str, source_system: int = 255, source_component: int = 190, timeout_s: float = 10.0) -> None:
        self.conn = mavutil.mavlink_connection(address, source_system=source_system, source_component=source_component, autoreconnect=False)
        self._kept: dict[str, collections.deque[Any]] = {}
        self.sysid = source_system
        self.compid = source_component
        if self.conn.wait_heartbeat(timeout=timeout_s) is None:
            raise LinkError(f"no HEARTBEAT on {address} within {timeout_s} s")

    @property
    def mav(self) -> Any:
        return self.conn.mav

    def _next(self, types: set[str], timeout_s: float) -> Any | None:
        """Next message of one of ``types``: unconsumed ones received earlier first, then new ones.
        Messages of other types read meanwhile are kept (up to 500 per type) for later waits."""
        for t in types:
            q = self._kept.get(t)
            if q:
                return q.popleft()
        end = time.monotonic() + timeout_s
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return None
            m = self.conn.recv_match(blocking=True, timeout=min(left, 0.5))
            if m is None:
                continue
            t = m.get_type()
            if t in types:
                return m
            self._kept.setdefault(t, collections.deque(maxlen=500)).append(m)

    def wait(self, mtype: str | list[str], cond: Callable[[Any], bool] | None = None, timeout_s: float = 10.0) -> Any:
        """First message of ``mtype`` satisfying ``cond`` (including ones received earlier and not
        yet consumed); raises TimeoutError naming what was awaited."""
        types = {mtype} if isinstance(mtype, str) else set(mtype)
        end = time.monotonic() + timeout_s
        while True:
            left = end - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no {mtype} matching the condition within {timeout_s} s")
            m = self._next(types, left)
            if m is not None and (cond is None or cond(m)):
                return m

    def drain(self, mtype: str) -> None:
        """Forget the unconsumed messages of a type (e.g. after changing its rate)."""
        self._kept.pop(mtype, None)

    def collect(self, mtype: str, until: Callable[[Any], bool], timeout_s: float = 10.0) -> list[Any]:
        """Every ``mtype`` message, in order, up to and including the first that satisfies ``until``."""
        out: list[Any] = []
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = self._next({mtype}, end - time.monotonic())
            if m is None:
                continue
            out.append(m)
            if until(m):
                return out
        raise TimeoutError(f"{mtype} collection did not finish within {timeout_s} s ({len(out)} messages)")

    def command(self, command: int, *params: float, timeout_s: float = 5.0, retries: int = 0) -> int:
        """COMMAND_LONG to (1, 1); returns the MAV_RESULT of the matching COMMAND_ACK. With
        ``retries`` the command is re-sent (confirmation counting up) each ``timeout_s``."""
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(retries + 1):
            self.mav.command_long_send(1, 1, command, attempt, *p)
            try:
                ack = self.wait("COMMAND_ACK", lambda m: m.command == command and m.target_system == self.sysid
                                and m.target_component == self.compid, timeout_s)
                return int(ack.result)
            except TimeoutError:
                if attempt == retries:
                    raise
        raise AssertionError("unreachable")

    def command_int(self, command: int, frame: int, p1: float, p2: float, p3: float, p4: float, x: int, y: int, z: float, timeout_s: float = 5.0) -> int:
        self.mav.command_int_send(1, 1, frame, command, 0, 0, p1, p2, p3, p4, x, y, z)
        ack = self.wait("COMMAND_ACK", lambda m: m.command == command and m.target_system == self.sysid, timeout_s)
        return int(ack.result)

    def set_interval(self, msg_id: int, rate_hz: float) -> int:
        return self.command(511, msg_id, 1e6 / rate_hz if rate_hz > 0 else rate_hz)

    def set_mode(self, custom_mode: int) -> int:
        return self.command(176, 1, custom_mode)

    def wait_ekf_ready(self, timeout_s: float = 20.0) -> None:
        self.set_interval(193, 10)
        self.wait("EKF_STATUS_REPORT", lambda m: (m.flags & 0x33F) == 0x33F, timeout_s)

    def arm(self, timeout_s: float = 10.0) -> None:
        result = self.command(400, 1)
        if result != 0:
            raise CommandError(f"arming refused with result {result}", 400, result)

    def upload(self, items: list[tuple[int, int, float, float, float, float, float, float, float]], mission_type: int = 0,
               finish: bool = True, timeout_s: float = 5.0) -> int:
        """Upload a list as a ground station does (MISSION_COUNT, then MISSION_ITEM_INT for each
        MISSION_REQUEST_INT): items are (command, frame, p1, p2, p3, p4, lat_deg | x_m, lon_deg | y_m, z).
        Returns the MISSION_ACK result; with ``finish`` False it stops after the count (an upload
        left in progress) and returns -1."""
        self.mav.mission_count_send(1, 1, len(items), mission_type)
        if not finish:
            return -1
        while True:
            m = self.wait(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"],
                          lambda m: m.target_system == self.sysid and m.target_component == self.compid
                          and getattr(m, "mission_type", 0) == mission_type, timeout_s)
            if m.get_type() == "MISSION_ACK":
                return int(m.type)
            cmd, frame, p1, p2, p3, p4, x, y, z = items[m.seq]
            scale = 1e4 if frame in (1, 7, 8, 9) else 1e7
            self.mav.mission_item_int_send(1, 1, m.seq, frame, cmd, 0, 1, p1, p2, p3, p4, int(round(x * scale)),
                                           int(round(y * scale)), z, mission_type)

    def close(self) -> None:
        self.conn.close()


@contextlib.contextmanager
def running_simulator(**config: Any) -> Iterator[Simulator]:
    """A started Simulator on ``tcpin:127.0.0.1:0`` (unless endpoints are given); stopped on exit."""
    config.setdefault("endpoints", ["tcpin:127.0.0.1:0"])
    sim = Simulator(SimulatorConfig(**config))
    sim.start()
    try:
        yield sim
    finally:
        sim.stop()


def tcp_port(sim: Simulator, index: int = 0) -> int:
    """Port of the ``index``-th bound tcpin endpoint."""
    tcp = [e for e in sim.endpoints if e.startswith("tcpin:")]
    return int(tcp[index].rsplit(":", 1)[1])
