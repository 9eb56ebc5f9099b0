"""Fault injection over the control socket, observed through MAVLink as a client would."""

from __future__ import annotations

import json
import socket

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from netutil import free_port
from simproc import control
from sitl.vehicle.testing import MavClient, running_simulator, tcp_port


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
    last = [c.wait("SYSTEM_TIME").time_boot_ms]
    assert control(port, {"fault": "link_loss", "duration_s": 2.0})["ok"]

    def hole(m) -> bool:
        gap = m.time_boot_ms - last[0]
        last[0] = m.time_boot_ms
        return gap >= 1950  # about 2 s of boot time with nothing at 20 Hz
    c.collect("SYSTEM_TIME", hole, timeout_s=10)
    # and then the stream is back at its rate
    a, b = c.wait("SYSTEM_TIME"), c.wait("SYSTEM_TIME")
    assert b.time_boot_ms - a.time_boot_ms == 50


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
    last = [c.wait("RAW_IMU").time_usec]  # the hole may come right after this one
    assert control(port, {"fault": "imu_dropout", "duration_s": 1.0})["ok"]

    def gap_seen(m) -> bool:
        gap = m.time_usec - last[0]
        last[0] = m.time_usec
        return gap >= 900_000  # a hole of about the dropout's length

    c.collect("RAW_IMU", gap_seen, timeout_s=10)
    # back to 100 Hz after it
    a, b = c.wait("RAW_IMU"), c.wait("RAW_IMU")
    assert b.time_usec - a.time_usec == 10_000
    last = [b.time_usec]
    assert control(port, {"fault": "imu_rate", "factor": 0.25, "duration_s": 5.0})["ok"]

    def slow(m) -> bool:
        gap = m.time_usec - last[0]
        last[0] = m.time_usec
        return gap >= 30_000  # the rate has dropped

    c.collect("RAW_IMU", slow, timeout_s=10)
    a, b = c.wait("RAW_IMU"), c.wait("RAW_IMU")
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
    # the reset's 5 m on top of the EKF's own slow drift (the truth side knows it)
    assert lp.y == pytest.approx(5.0 + sim.status()["ekf_error"]["east_error_m"], abs=0.02)
    # the truth did not move: the estimate is now 5 m off
    assert abs(sim.truth().position_ned_m[1]) < 1e-6


def test_clock_jump_steps_the_reported_boot_clock_only(sim_and_client):
    sim, c, port = sim_and_client
    c.set_interval(mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 20)
    c.wait("SYSTEM_TIME", lambda m: m.time_boot_ms > 2000)
    assert control(port, {"fault": "clock_jump", "offset_s": 0})["ok"] is False
    assert control(port, {"fault": "clock_jump", "offset_s": 5.0})["ok"]
    st = c.wait("SYSTEM_TIME", lambda m: m.time_boot_ms - int(sim.boot_s * 1000) > 4000)
    assert st.time_boot_ms - sim.boot_s * 1000 == pytest.approx(5000, abs=200)  # what it reports, 5 s ahead
    c.mav.timesync_send(0, 123456)  # TIMESYNC answers on the same clock
    ts = c.wait("TIMESYNC", lambda m: m.ts1 == 123456)
    assert ts.tc1 * 1e-9 - sim.boot_s == pytest.approx(5.0, abs=0.3)
    assert sim.status()["clock_offset_s"] == 5.0


def test_imu_bias_steps_the_streamed_imu_for_its_duration(sim_and_client):
    sim, c, port = sim_and_client
    assert c.set_interval(mavlink.MAVLINK_MSG_ID_RAW_IMU, 50) == 0

    def mean_ax_mg(n: int = 25) -> float:
        return sum(c.wait("RAW_IMU").xacc for _ in range(n)) / n

    before = mean_ax_mg()
    assert control(port, {"fault": "imu_bias", "accel_m_s2": [2.0, 0.0, 0.0], "duration_s": 2.0})["ok"]
    c.wait("RAW_IMU", lambda m: m.xacc > before + 150)
    assert mean_ax_mg() - before == pytest.approx(2.0 / 9.80665 * 1000, abs=40)  # 204 mG, to the noise
    c.wait("RAW_IMU", lambda m: abs(m.xacc - before) < 60, timeout_s=10)  # cleared after its duration
    assert not sim.status()["faults"]["imu_bias"]


def test_link_flood_puts_malformed_frames_between_the_genuine_ones(sim_and_client):
    sim, c, port = sim_and_client
    c.set_interval(mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 20)
    c.wait("SYSTEM_TIME")
    assert control(port, {"fault": "link_flood", "rate_hz": 1e6, "duration_s": 1.0})["ok"] is False
    assert control(port, {"fault": "link_flood", "rate_hz": 400.0, "duration_s": 1.5})["ok"]
    c.wait("SYSTEM_TIME", lambda m: sim.status()["faults"]["link_flood"])
    stamps = [m.time_boot_ms for m in c.collect("SYSTEM_TIME", lambda m: not sim.status()["faults"]["link_flood"])]
    sent = sim.status()["flood_sent"]
    # 400 frames a simulated second (the simulator runs at 8x here), of the fuzzer's categories
    assert sum(sent.values()) == pytest.approx(400 * 1.5, rel=0.05)
    assert set(sent) <= {"garbage", "bit_flip", "truncated", "bad_crc", "bad_length", "unknown_id", "absurd", "wrong_system"}
    assert len(sent) >= 6
    # the genuine stream came through the noise whole: SYSTEM_TIME at 20 Hz without a hole
    assert len(stamps) >= 20 and max(b - a for a, b in zip(stamps, stamps[1:])) == 50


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
