"""Connection strings other than TCP: UDP (udpin) and a serial device (a pseudo-terminal)."""

from __future__ import annotations

import os
import select
import socket
import threading
import time
import tty

from mavpeer import m2

from companion.io.config import MavlinkConfig
from companion.io.mavlink_link import MavlinkLink


def _autopilot_heartbeat(mav: m2.MAVLink) -> bytes:
    return m2.MAVLink_heartbeat_message(m2.MAV_TYPE_GROUND_ROVER, m2.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 4, 3, 3).pack(mav)


def _read_companion_heartbeat(recv, parser: m2.MAVLink, timeout_s: float = 5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        data = recv()
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == "HEARTBEAT":
                return m
    raise TimeoutError("no HEARTBEAT from the companion")


def test_udpin_link_answers_the_sender():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    cfg = MavlinkConfig(connection=f"udpin:127.0.0.1:{port}", request_streams=False)
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.bind(("127.0.0.1", 0))
    ap.settimeout(0.2)
    mav = m2.MAVLink(None, srcSystem=7, srcComponent=1)
    stop = threading.Event()

    def beat() -> None:
        while not stop.wait(0.2):
            ap.sendto(_autopilot_heartbeat(mav), ("127.0.0.1", port))

    threading.Thread(target=beat, daemon=True).start()
    try:
        with MavlinkLink.open(cfg, "rover") as link:
            st = link.wait_connected(5.0)
            assert st.system_id == 7 and st.mode == "HOLD"

            def recv() -> bytes:
                try:
                    return ap.recvfrom(4096)[0]
                except socket.timeout:
                    return b""

            hb = _read_companion_heartbeat(recv, m2.MAVLink(None))
            assert (hb.get_srcSystem(), hb.get_srcComponent(), hb.type) == (7, 191, 18)
    finally:
        stop.set()
        ap.close()


def test_serial_device_with_baud_in_the_connection_string():
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    dev = os.ttyname(slave)
    mav = m2.MAVLink(None, srcSystem=3, srcComponent=1)
    stop = threading.Event()

    def beat() -> None:
        while not stop.wait(0.2):
            os.write(master, _autopilot_heartbeat(mav))

    threading.Thread(target=beat, daemon=True).start()
    cfg = MavlinkConfig(connection=f"{dev},57600", request_streams=False)
    try:
        with MavlinkLink.open(cfg, "rover") as link:
            assert link.wait_connected(5.0).system_id == 3
            os.set_blocking(master, False)

            def recv() -> bytes:
                select.select([master], [], [], 0.2)
                try:
                    return os.read(master, 4096)
                except BlockingIOError:
                    return b""

            hb = _read_companion_heartbeat(recv, m2.MAVLink(None))
            assert (hb.get_srcSystem(), hb.get_srcComponent(), hb.autopilot) == (3, 191, 8)
            assert link._conn.baud == 57600
    finally:
        stop.set()
        os.close(slave)
        os.close(master)
