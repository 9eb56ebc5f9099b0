"""Fault injection over the control socket, observed through MAVLink as a client would."""

from __future__ import annotations

import json
import socket

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from conftest import free_port
from sitl.vehicle.testing import MavClient, running_simulator, tcp_port


def control(port: int, request: dict) -> dict:
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall((json.dumps(request) + "\n").encode())
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(4096)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf)


@pytest.fixture
def sim_and_client():
    with running_simulator(vehicle="copter", speedup=8.0, ekf_delay_s=1.0, control=("127.0.0.1", 0)) as sim:
        c = MavClient(f"tcp:127.0.0.1:{tcp_port(sim)}")
        yield sim, c, sim.control_port
        c.close()


def test_control_socket_rejects_bad_requests(sim_and_client):
    sim, c, port = sim_and_client
    assert control(port, {"fault": "melt"})["ok"] is False
    assert "duration_s" in control(port, {"fault": "link_loss", "duration_s": -1})["error"]
    assert control(port, {"fault": "imu_rate", "factor": 3, "duration_s": 1})["ok"] is False
    st = control(port, {"query": "status"})
    assert st["ok"] and st["status"]["vehicle"] == "copter" and st["status"]["armed"] is False
    # not JSON at all
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(b"\xff\xfe not json\n")
        assert json.loads(s.recv(4096))["ok"] is False


def test_link_loss_silences_the_link_for_its_duration(sim_and_client):
    sim, c, port = sim_and_client
    c.set_interval(mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 20)
    before = c.wait("SYSTEM_TIME")
    assert control(port, {"fault": "link_loss", "duration_s": 2.0})["ok"]
    # commands during the loss are lost too: no ack
    c.drain("SYSTEM_TIME")
    msgs = c.collect("SYSTEM_TIME", lambda m: True, timeout_s=10)
    gaps = []
    last = before.time_boot_ms
    for m in msgs:
        gaps.append(m.time_boot_ms - last)
        last = m.time_boot_ms
    after = c.wait("SYSTEM_TIME")
    gaps.append(after.time_boot_ms - last)
    assert max(gaps) >= 1900  # about 2 s of boot time with nothing


def test_reboot_restarts_the_boot_clock_and_forgets_rates(sim_and_client):
    sim, c, port = sim_and_client
    c.set_interval(mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 10)
    before = c.wait("SYSTEM_TIME", lambda m: m.time_boot_ms > 5000)
    assert control(port, {"fault": "reboot"})["ok"]
    # commands are lost while it restarts: retry until it answers (as a client must)
    assert c.command(511, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 100000, timeout_s=0.1, retries=50) == 0
    # intervals are per boot: SYSTEM_TIME stopped; requested again, it starts near 0
    c.drain("SYSTEM_TIME")
    assert c.set_interval(mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 10) == 0
    st = c.wait("SYSTEM_TIME")
    assert st.time_boot_ms < before.time_boot_ms - 1000  # the boot clock restarted
    hb = c.wait("HEARTBEAT", lambda m: True)
    assert hb.custom_mode == 0 and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_reboot_command_reboots(sim_and_client):
    sim, c, port = sim_and_client
    c.set_interval(mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 10)
    before = c.wait("SYSTEM_TIME", lambda m: m.time_boot_ms > 5000)
    assert c.command(246, 1) == 0
    assert c.command(511, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 100000, timeout_s=0.1, retries=50) == 0
    c.drain("SYSTEM_TIME")
    assert c.wait("SYSTEM_TIME").time_boot_ms < before.time_boot_ms - 1000


def test_imu_dropout_and_rate_drop(sim_and_client):
    sim, c, port = sim_and_client
    assert c.set_interval(mavlink.MAVLINK_MSG_ID_RAW_IMU, 100) == 0
    c.wait("RAW_IMU")
    assert control(port, {"fault": "imu_dropout", "duration_s": 1.0})["ok"]
    c.drain("RAW_IMU")
    first = c.wait("RAW_IMU")
    seq = c.collect("RAW_IMU", lambda m: m.time_usec > first.time_usec + 2_000_000)
    t = [first.time_usec] + [m.time_usec for m in seq]
    gap = max(b - a for a, b in zip(t, t[1:]))
    assert gap >= 900_000  # the dropout shows as a hole of about 1 s
    assert control(port, {"fault": "imu_rate", "factor": 0.25, "duration_s": 2.0})["ok"]
    c.drain("RAW_IMU")
    a = c.wait("RAW_IMU")
    b = c.wait("RAW_IMU")
    assert b.time_usec - a.time_usec == 40_000  # 100 Hz / 4


def test_gps_glitch_and_ekf_reset_show_in_messages(sim_and_client):
    sim, c, port = sim_and_client
    c.wait_ekf_ready()
    c.set_interval(mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, 10)
    c.set_interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10)
    assert control(port, {"fault": "gps_glitch", "offset_m": [30.0, 0.0, 0.0], "duration_s": 2.0})["ok"]
    rep = c.wait("EKF_STATUS_REPORT", lambda m: m.flags & 32768)
    assert not rep.flags & 16  # no absolute horizontal position while glitching
    gps = c.wait("GPS_RAW_INT", lambda m: m.lat > -353632620 + 2000)  # ~30 m north = 2700e-7 deg
    assert (gps.lat + 353632620) * 1e-7 * 111319.5 == pytest.approx(30.0, abs=2.0)
    c.wait("EKF_STATUS_REPORT", lambda m: m.flags == 0x33F, timeout_s=10)
    assert control(port, {"fault": "ekf_reset", "offset_m": [0.0, 5.0, 0.0]})["ok"]
    c.wait("STATUSTEXT", lambda m: "reset" in m.text)
    lp = c.wait("LOCAL_POSITION_NED", lambda m: m.y > 4.0)
    assert lp.y == pytest.approx(5.0, abs=0.01)
    # the truth did not move: the estimate is now 5 m off
    assert abs(sim.truth().position_ned_m[1]) < 1e-6


def test_udpin_endpoint_and_fixed_control_port():
    udp = free_port(socket.SOCK_DGRAM)
    ctl = free_port()
    with running_simulator(vehicle="rover", speedup=8.0, ekf_delay_s=1.0, endpoints=[f"udpin:127.0.0.1:{udp}"], control=("127.0.0.1", ctl)) as sim:
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{udp}", source_system=255, source_component=190)
        conn.mav.heartbeat_send(6, 8, 0, 0, 0)  # udpin learns its peer from what it receives
        hb = conn.wait_heartbeat(timeout=10)
        assert hb is not None and hb.type == mavlink.MAV_TYPE_GROUND_ROVER
        assert control(ctl, {"query": "status"})["status"]["vehicle"] == "rover"
        conn.close()
        assert sim.links is not None and any(lk.name.startswith("udpin-peer") for lk in sim.links.active_links())
