"""Bad input over real sockets: garbage, bad CRCs, truncated frames, foreign systems, NaN fields,
out-of-range commands. Each is logged and ignored; the vehicle keeps answering and flying."""

from __future__ import annotations

import math
import os
import socket
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.vehicle.testing import MavClient, running_simulator, tcp_port


@pytest.fixture
def sim_client():
    with running_simulator(vehicle="copter", speedup=8.0, ekf_delay_s=1.0) as sim:
        c = MavClient(f"tcp:127.0.0.1:{tcp_port(sim)}")
        yield sim, c
        c.close()


def _frame(msg, src=(255, 190)) -> bytes:
    m = mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    return msg.pack(m)


def test_garbage_bad_crc_and_truncated_frames_are_dropped(sim_client):
    sim, c = sim_client
    port = tcp_port(sim)
    good = _frame(mavlink.MAVLink_command_long_message(1, 1, 31337, 0, 0, 0, 0, 0, 0, 0, 0))
    bad_crc = bytearray(_frame(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)))
    bad_crc[-1] ^= 0xFF
    arm = _frame(mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    with socket.create_connection(("127.0.0.1", port)) as raw:
        raw.sendall(os.urandom(4096))  # random garbage (contains stray 0xFD magic bytes)
        raw.sendall(bytes(bad_crc))
        raw.sendall(arm[: len(arm) // 2])  # truncated: the rest never comes
        raw.sendall(b"\xfd\xff" + b"\x00" * 20)  # a header claiming 255 bytes of payload
        raw.sendall(struct.pack("<B", 0xFE) * 300)  # MAVLink 1 magic storm
        raw.sendall(b"\x00" * 300 + good)  # finally something valid
        buf = b""
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        ack = None
        raw.settimeout(5)
        while ack is None:
            buf = raw.recv(65536)
            assert buf, "connection closed by the vehicle"
            for m in parser.parse_buffer(buf) or []:
                if m.get_type() == "COMMAND_ACK" and m.command == 31337:
                    ack = m
    assert ack.result == 3
    assert sim.error is None and not sim.autopilot.armed  # the corrupted arm command did nothing
    # the well-behaved client on its own connection is unaffected
    assert c.command(512, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0


def test_foreign_targets_and_own_ids_are_ignored(sim_client):
    sim, c = sim_client
    ignored0 = sim.server.ignored
    c.mav.command_long_send(7, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0)  # another system
    c.mav.command_long_send(1, 100, 176, 0, 1, 4, 0, 0, 0, 0, 0)  # a camera component
    c.mav.set_position_target_local_ned_send(0, 42, 1, 1, 3576, 1, 1, -1, 0, 0, 0, 0, 0, 0, 0, 0)
    assert c.command(31337) == 3  # a fence: everything before it was handled
    assert sim.autopilot.mode == "STABILIZE"
    assert sim.server.ignored >= ignored0 + 3
    # a message claiming to come from the vehicle itself (a routing loop) is ignored
    port = tcp_port(sim)
    with socket.create_connection(("127.0.0.1", port)) as raw:
        raw.sendall(_frame(mavlink.MAVLink_command_long_message(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0), src=(1, 1)))
    assert c.command(31337) == 3
    assert sim.autopilot.mode == "STABILIZE"


def test_nan_and_out_of_range_fields(sim_client):
    sim, c = sim_client
    nan = math.nan
    assert c.command(176, nan, nan) == 2  # DO_SET_MODE with NaN
    assert c.command(400, 7) == 2  # arm with param1 neither 0 nor 1
    assert c.command(511, nan, 1000) == 2
    assert c.command(511, 2**25, 1000) == 2
    assert c.command(511, 30, -5) == 2  # negative interval other than -1
    assert c.command(512, -1) == 2
    assert c.command(22, 0, 0, 0, 0, 0, 0, nan) in (2, 4)
    assert c.command_int(192, 6, -1, 1, 0, nan, 2_000_000_000, 0, 10.0) == 2  # latitude beyond 90 degrees
    c.wait_ekf_ready()
    assert c.set_mode(4) == 0 and c.command(400, 1) == 0 and c.command(22, 0, 0, 0, 0, 0, 0, 3.0) == 0
    c.set_interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20)
    c.set_interval(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 10)
    c.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR, 20)
    c.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3576, nan, 0, -3, 0, 0, 0, 0, 0, 0, 0, 0)  # NaN position: ignored
    c.mav.set_position_target_local_ned_send(0, 1, 1, 99, 3576, 5, 0, -3, 0, 0, 0, 0, 0, 0, 0, 0)  # unknown frame
    c.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0x0FFF, 5, 0, -3, 0, 0, 0, 0, 0, 0, 0, 0)  # everything ignored
    c.mav.set_position_target_global_int_send(0, 1, 1, 6, 3576, 2_000_000_000, 0, 5, 0, 0, 0, 0, 0, 0, 0, 0)
    c.mav.param_set_send(1, 1, b"SCHED_LOOP_RATE", 1e9, mavlink.MAV_PARAM_TYPE_INT16)  # out of range
    c.mav.mission_count_send(1, 1, 60000, 0)  # more than it can hold
    assert c.wait("MISSION_ACK").type == 4  # NO_SPACE
    assert c.command(31337) == 3
    assert sim.params.get("SCHED_LOOP_RATE") == 400
    lp = c.wait("LOCAL_POSITION_NED")
    assert abs(lp.x) < 0.2 and abs(lp.y) < 0.2  # still hovering where it took off
    assert sim.error is None


def test_abrupt_disconnects_do_not_hurt(sim_client):
    sim, c = sim_client
    port = tcp_port(sim)
    for _ in range(5):
        s = socket.create_connection(("127.0.0.1", port))
        s.sendall(_frame(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # RST on close
        s.close()
    assert c.command(31337) == 3
    assert sim.error is None
