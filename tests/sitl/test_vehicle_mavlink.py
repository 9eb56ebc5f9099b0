"""The simulated vehicle over real loopback sockets with pymavlink: identity, streams and rate
caps, IMU units, commands and acks, parameters, missions, TIMESYNC, several clients."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.vehicle.testing import MavClient, running_simulator, tcp_port
from netutil import free_port

FAST = dict(speedup=8.0, ekf_delay_s=1.0)


@pytest.fixture
def copter():
    with running_simulator(vehicle="copter", **FAST) as sim:
        c = MavClient(f"tcp:127.0.0.1:{tcp_port(sim)}")
        yield sim, c
        c.close()


@pytest.fixture
def rover():
    with running_simulator(vehicle="rover", **FAST) as sim:
        c = MavClient(f"tcp:127.0.0.1:{tcp_port(sim)}")
        yield sim, c
        c.close()


def test_heartbeat_identity_and_modes(copter):
    sim, c = copter
    hb = c.wait("HEARTBEAT", lambda m: m.get_srcSystem() == 1)
    assert (hb.type, hb.autopilot, hb.custom_mode) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0)
    assert hb.get_srcComponent() == 1 and hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.system_status == mavlink.MAV_STATE_STANDBY and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert c.set_mode(4) == 0  # GUIDED accepted before the EKF is ready
    hb = c.wait("HEARTBEAT", lambda m: m.custom_mode == 4)
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    assert c.set_mode(42) == 4  # no such mode: FAILED
    # SET_MODE message is acknowledged with command = 11
    c.mav.set_mode_send(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 17)
    ack = c.wait("COMMAND_ACK", lambda m: m.command == 11)
    assert ack.result == 0 and ack.target_system == 255 and ack.target_component == 190
    c.wait("HEARTBEAT", lambda m: m.custom_mode == 17)
    assert c.command(31337) == 3  # unknown command: UNSUPPORTED


def test_arm_refused_before_ekf_then_accepted(copter):
    sim, c = copter
    c.set_interval(mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 20)
    assert c.command(400, 1) == 4
    st = c.wait("STATUSTEXT", lambda m: m.text.startswith("Arm: "))
    assert st.severity <= 4
    c.wait_ekf_ready()
    assert c.command(400, 1) == 0
    hb = c.wait("HEARTBEAT", lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    assert hb.system_status == mavlink.MAV_STATE_ACTIVE


def test_rover_imu_rate_cap_is_denied_with_statustext(rover):
    sim, c = rover
    assert c.set_interval(mavlink.MAVLINK_MSG_ID_RAW_IMU, 40) == 0  # 0.8 x 50 Hz
    assert c.set_interval(mavlink.MAVLINK_MSG_ID_RAW_IMU, 50) == 2  # DENIED
    st = c.wait("STATUSTEXT", lambda m: "too fast" in m.text)
    assert "Increase SCHED_LOOP_RATE" in st.text
    # the previous rate stays, delivered exactly on the boot clock
    first = c.wait("RAW_IMU")
    t0 = first.time_usec
    ms = c.collect("RAW_IMU", lambda m: m.time_usec >= t0 + 2_000_000)
    assert len(ms) == 80  # 40 Hz x 2 s (boot time), none lost
    stamps = [m.time_usec for m in ms]
    assert all(b - a == 25_000 for a, b in zip([t0] + stamps, stamps))


def test_copter_rate_cap_rounds_to_whole_ms(copter):
    sim, c = copter
    assert c.set_interval(mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 321) == 2  # above 0.8 x 400 Hz
    assert c.command(511, mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 3125) == 0  # exactly 320 Hz: allowed, kept as 3 ms
    first = c.wait("HIGHRES_IMU")
    ms = c.collect("HIGHRES_IMU", lambda m: m.time_usec >= first.time_usec + 1_000_000)
    rate = (len(ms)) / ((ms[-1].time_usec - first.time_usec) * 1e-6)
    assert rate == pytest.approx(1000.0 / 3.0, rel=0.01)
    assert c.set_interval(mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, -1) == 0  # -1 stops it


def test_imu_units_at_rest(copter):
    sim, c = copter
    for mid in (26, 27, 105):
        assert c.set_interval(mid, 20) == 0
    raw = c.wait("RAW_IMU")
    scaled = c.wait("SCALED_IMU")
    hr = c.wait("HIGHRES_IMU")
    assert raw.zacc == pytest.approx(-1000, abs=15)  # mG
    assert scaled.zacc == pytest.approx(-1000, abs=15)
    assert abs(raw.xgyro) < 15 and abs(raw.ygyro) < 15  # mrad/s: bias + noise only
    assert hr.zacc == pytest.approx(-9.80665, abs=0.15)  # m/s^2
    assert hr.fields_updated & 0x3F == 0x3F
    # timestamps on the boot clock: SYSTEM_TIME and the IMU agree
    c.set_interval(2, 10)
    st = c.wait("SYSTEM_TIME")
    # the first IMU sample stamped at or after it follows within one 20 Hz period
    raw2 = c.wait("RAW_IMU", lambda m: m.time_usec / 1000 >= st.time_boot_ms)
    assert raw2.time_usec / 1000 - st.time_boot_ms <= 50


def test_no_local_position_before_origin(copter):
    sim, c = copter
    assert sim.boot_s < 0.5  # origin comes at 0.5 s
    assert c.set_interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50) == 0
    lp = c.wait("LOCAL_POSITION_NED")
    assert lp.time_boot_ms >= 500
    # at the origin, within the simulated EKF's own error (sitl.vehicle.ekf_error: centimetres)
    assert (lp.x, lp.y, lp.z) == pytest.approx((0.0, 0.0, 0.0), abs=0.3)


def test_requests_autopilot_version_home_and_landed_state(copter):
    sim, c = copter
    assert c.command(512, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    v = c.wait("AUTOPILOT_VERSION")
    for cap in (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2, mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT, mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED):
        assert v.capabilities & cap
    c.set_interval(mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 20)
    c.wait("EKF_STATUS_REPORT", lambda m: m.flags & 8 or m.flags & 2)  # origin set
    assert c.command(512, mavlink.MAVLINK_MSG_ID_HOME_POSITION) == 0
    h = c.wait("HOME_POSITION")
    # home is where the EKF puts the vehicle when the origin is set: the start, within its error (< 0.3 m)
    assert (h.latitude, h.longitude) == pytest.approx((-353632620, 1491652370), abs=30)
    assert h.altitude == pytest.approx(584000, abs=300)
    assert c.command(512, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE) == 0
    assert c.wait("EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    assert c.command(512, 9999) == 2


def test_guided_flight_position_target_feedback_and_velocity_timeout(copter):
    sim, c = copter
    c.wait_ekf_ready()
    assert c.set_mode(4) == 0 and c.command(400, 1) == 0
    assert c.command(22, 0, 0, 0, 0, 0, 0, 4.0) == 0
    c.set_interval(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 10)
    c.set_interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20)
    c.set_interval(mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, 10)
    c.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR, 20)
    c.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3576, 6.0, 3.0, -4.0, 0, 0, 0, 0, 0, 0, 0, 0)
    fb = c.wait("POSITION_TARGET_LOCAL_NED", lambda m: abs(m.x - 6.0) < 1e-3)
    assert (fb.y, fb.z, fb.coordinate_frame) == pytest.approx((3.0, -4.0, 1))
    c.wait("LOCAL_POSITION_NED", lambda m: math.hypot(m.x - 6, m.y - 3) < 0.1, 20)
    # velocity sent once: it moves, then stops after GUID_TIMEOUT
    c.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3527, 0, 0, 0, 0.0, 2.0, 0.0, 0, 0, 0, 0, 0)
    moving = c.wait("LOCAL_POSITION_NED", lambda m: m.vy > 1.9, 10)
    stopped = c.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms > moving.time_boot_ms + 3500 and abs(m.vy) < 0.02, 20)
    assert 4.0 < stopped.y - 3.0 < 9.0


def test_rover_velocity_timeout_statustext_and_no_target_feedback(rover):
    sim, c = rover
    c.wait_ekf_ready()
    assert c.set_mode(15) == 0 and c.command(400, 1) == 0
    assert c.set_interval(mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, 10) == 0  # accepted, never sent
    c.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3559, 0, 0, 0, 1.0, 0.0, 0.0, 0, 0, 0, 0, 0)
    st = c.wait("STATUSTEXT", lambda m: "target not received" in m.text, 15)
    assert st.text == "target not received last 3secs, stopping"
    assert "POSITION_TARGET_LOCAL_NED" not in c.conn.messages


def test_parameters_list_read_set(copter):
    sim, c = copter
    c.mav.param_request_list_send(1, 1)
    first = c.wait("PARAM_VALUE")
    n = first.param_count
    seen = {first.param_index: first.param_id}
    while len(seen) < n:
        m = c.wait("PARAM_VALUE")
        seen[m.param_index] = m.param_id
    assert sorted(seen) == list(range(n)) and "SCHED_LOOP_RATE" in seen.values() and "GUID_TIMEOUT" in seen.values()
    # read by name: index 65535; an unknown name gets no answer at all (the next answer is the known one)
    c.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
    c.mav.param_request_read_send(1, 1, b"WPNAV_SPEED", -1)
    m = c.wait("PARAM_VALUE")
    assert m.param_id == "WPNAV_SPEED" and m.param_index == 65535 and m.param_value == 500.0
    c.mav.param_set_send(1, 1, b"WPNAV_SPEED", 750.0, mavlink.MAV_PARAM_TYPE_REAL32)
    m = c.wait("PARAM_VALUE", lambda m: m.param_id == "WPNAV_SPEED")
    assert m.param_value == 750.0 and sim.params.get("WPNAV_SPEED") == 750.0
    c.mav.param_set_send(1, 1, b"WPNAV_SPEED", float("nan"), mavlink.MAV_PARAM_TYPE_REAL32)
    m = c.wait("PARAM_VALUE", lambda m: m.param_id == "WPNAV_SPEED")
    assert m.param_value == 750.0  # rejected, unchanged


def test_mission_upload_download_roundtrip(rover):
    sim, c = rover
    wps = [(0, 0), (-353630000, 1491650000), (-353631000, 1491655000)]
    c.mav.mission_count_send(1, 1, len(wps), 0)
    for seq in range(len(wps)):
        # a slow answer gets the request repeated, so wait for the one for this seq
        req = c.wait("MISSION_REQUEST_INT", lambda m, s=seq: m.seq == s)
        assert req.target_system == 255 and req.target_component == 190
        c.mav.mission_item_int_send(1, 1, seq, 3, 16, 0, 1, 0, 0, 0, 0, wps[seq][0], wps[seq][1], 5.0 * seq, 0)
    assert c.wait("MISSION_ACK").type == 0
    c.mav.mission_request_list_send(1, 1, 0)
    cnt = c.wait("MISSION_COUNT")
    assert cnt.count == 3
    items = []
    for seq in range(cnt.count):
        c.mav.mission_request_int_send(1, 1, seq, 0)
        items.append(c.wait("MISSION_ITEM_INT", lambda m, s=seq: m.seq == s))
    c.mav.mission_ack_send(1, 1, 0, 0)
    assert (items[0].x, items[0].y) == (-353632620, 1491652370)  # seq 0 is home
    assert [(m.x, m.y, m.z) for m in items[1:]] == [(wps[1][0], wps[1][1], 5.0), (wps[2][0], wps[2][1], 10.0)]
    # AUTO drives it and reports progress
    c.wait_ekf_ready()
    assert c.set_mode(10) == 0 and c.command(400, 1) == 0
    assert c.wait("MISSION_ITEM_REACHED", timeout_s=30).seq == 1
    assert c.wait("MISSION_CURRENT", lambda m: m.seq == 2).total == 3


def test_timesync_reply(copter):
    sim, c = copter
    c.mav.timesync_send(0, 123456789)
    r = c.wait("TIMESYNC", lambda m: m.ts1 == 123456789)
    assert r.tc1 > 0 and abs(r.tc1 * 1e-9 - sim.boot_s) < 1.0


def test_several_clients_get_their_own_streams():
    udp_port = free_port(__import__("socket").SOCK_DGRAM)
    with running_simulator(vehicle="copter", endpoints=["tcpin:127.0.0.1:0", f"udpout:127.0.0.1:{udp_port}"], **FAST) as sim:
        port = tcp_port(sim)
        a = MavClient(f"tcp:127.0.0.1:{port}", source_component=190)
        b = MavClient(f"tcp:127.0.0.1:{port}", source_system=1, source_component=191)
        u = MavClient(f"udpin:127.0.0.1:{udp_port}", source_component=158)
        try:
            assert a.set_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE, 20) == 0
            assert b.set_interval(mavlink.MAVLINK_MSG_ID_RAW_IMU, 20) == 0
            assert u.set_interval(mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5) == 0
            a.wait("ATTITUDE")
            b.wait("RAW_IMU")
            u.wait("GLOBAL_POSITION_INT")
            # a's ATTITUDE request did not change b's channel, nor b's RAW_IMU a's
            b.wait("RAW_IMU")
            assert "ATTITUDE" not in b.conn.messages and "RAW_IMU" not in a.conn.messages
        finally:
            for cl in (a, b, u):
                cl.close()
