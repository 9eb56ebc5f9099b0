"""Bad input over a real socket: garbage, bad CRCs, truncated frames, unknown systems, NaN and
out-of-range fields. Each is ignored (and counted); the state keeps its last good values and the
link keeps working."""

from __future__ import annotations

import math

import pytest
from mavpeer import ScriptedAutopilot, m2

from companion.io.config import MavlinkConfig
from companion.io.mavlink_link import MavlinkLink

GOOD_POS = (1.0, 2.0, -0.5)


def _foreign_mav(sysid: int, compid: int = 1) -> m2.MAVLink:
    return m2.MAVLink(None, srcSystem=sysid, srcComponent=compid)


@pytest.fixture
def setup():
    peer = ScriptedAutopilot("rover", loop_rate_hz=50.0)
    cfg = MavlinkConfig(connection=f"tcp:127.0.0.1:{peer.port}", command_timeout_s=0.3,
                        telemetry_streams=("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"),
                        status_streams=("SYSTEM_TIME", "EKF_STATUS_REPORT"))
    link = MavlinkLink.open(cfg, "rover")
    link.wait_connected(5.0)
    link.wait_streams(10.0)
    link.wait_for(lambda s: s.position_ned_m == GOOD_POS and s.attitude_q_wxyz is not None, 5.0)
    yield peer, link
    link.close()
    peer.close()


def _marker(peer: ScriptedAutopilot, link: MavlinkLink, text: str) -> None:
    """Send a STATUSTEXT after the bad input and wait until the link has processed it (ordering)."""
    peer.send(m2.MAVLink_statustext_message(6, text.encode()))
    link.wait_for(lambda s: any(t.text == text for t in s.statustexts), 5.0)


def test_garbage_bad_crc_and_truncated_frames(setup, rng):
    peer, link = setup
    bad0 = link.state.bad_data
    peer.send_raw(bytes(rng.integers(0, 256, 4096, dtype=int).astype("uint8")))
    frame = bytearray(peer.packed(m2.MAVLink_local_position_ned_message(1, 99.0, 99.0, 99.0, 0, 0, 0)))
    frame[-1] ^= 0xFF  # break the CRC
    peer.send_raw(bytes(frame))
    good = peer.packed(m2.MAVLink_local_position_ned_message(1, 55.0, 55.0, 55.0, 0, 0, 0))
    peer.send_raw(good[: len(good) // 2])  # truncated frame, then the stream resumes
    peer.send_raw(b"\xfd\xff" + bytes(20))  # a header claiming 255 bytes of payload, cut short
    _marker(peer, link, "after garbage")
    st = link.state
    assert st.bad_data > bad0
    # the corrupted position (99) never reached the state; a whole valid frame later still parses
    assert st.position_ned_m is not None and st.position_ned_m[0] != 99.0
    link.wait_for(lambda s: s.position_ned_m == GOOD_POS, 3.0)
    link.set_mode("GUIDED")  # the link still works
    assert link.state.mode == "GUIDED"


def test_messages_from_unknown_systems_are_ignored(setup):
    peer, link = setup
    f0 = link.state.foreign_messages
    other = _foreign_mav(42)
    peer.send_raw(m2.MAVLink_heartbeat_message(m2.MAV_TYPE_QUADROTOR, m2.MAV_AUTOPILOT_ARDUPILOTMEGA, 129, 9, 4, 3).pack(other))
    peer.send_raw(m2.MAVLink_local_position_ned_message(1, -7.0, -7.0, -7.0, 0, 0, 0).pack(other))
    gcs = _foreign_mav(255, 190)
    peer.send_raw(m2.MAVLink_heartbeat_message(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3).pack(gcs))
    # another component of the vehicle's own system (a gimbal) is not the autopilot either
    peer.send_raw(m2.MAVLink_local_position_ned_message(1, -8.0, 0, 0, 0, 0, 0).pack(_foreign_mav(1, 154)))
    _marker(peer, link, "after foreign")
    st = link.state
    assert st.foreign_messages >= f0 + 4
    assert st.system_id == 1 and st.vehicle_type == "rover" and not st.armed and st.mode == "MANUAL"
    assert st.position_ned_m == GOOD_POS


def test_nan_and_out_of_range_fields_keep_last_good_values(setup):
    peer, link = setup
    nan = math.nan
    link.wait_for(lambda s: s.imu_count > 3, 5.0)
    q_good = link.state.attitude_q_wxyz
    peer.intervals.pop(m2.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
    peer.intervals.pop(m2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)
    for msg in (
        m2.MAVLink_local_position_ned_message(1, nan, 0.0, 0.0, 0, 0, 0),
        m2.MAVLink_local_position_ned_message(1, 1e30, 0.0, 0.0, 0, 0, 0),
        m2.MAVLink_attitude_quaternion_message(1, nan, 0, 0, 0, 0, 0, 0),
        m2.MAVLink_attitude_quaternion_message(1, 3.0, 0, 0, 0, 0, 0, 0),  # not a unit quaternion
        m2.MAVLink_highres_imu_message(int(peer.boot_s() * 1e6), nan, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 20.0, 0x3F),
        m2.MAVLink_highres_imu_message(int(peer.boot_s() * 1e6) + 1, 1e6, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 20.0, 0x3F),
        m2.MAVLink_extended_sys_state_message(0, 200),
        m2.MAVLink_home_position_message(1_000_000_000, 0, 0, nan, 0, 0, (1, 0, 0, 0), 0, 0, 0),
        m2.MAVLink_ekf_status_report_message(0x33F, nan, 0, 0, 0, 0),
        m2.MAVLink_command_ack_message(m2.MAV_CMD_DO_SET_MODE, 200, 0, 0, 1, 191),  # unknown result, unasked
        m2.MAVLink_distance_sensor_message(1, 500, 100, 200, 0, 0, 25, 0),  # min > max
        m2.MAVLink_statustext_message(99, b"severity out of range"),
    ):
        peer.send(msg)
    _marker(peer, link, "after nan")
    st = link.state
    assert st.position_ned_m == GOOD_POS
    assert st.attitude_q_wxyz == q_good
    assert st.landed_state is None and st.home is None and st.rangefinder is None
    for key in ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "EXTENDED_SYS_STATE",
                "HOME_POSITION", "DISTANCE_SENSOR"):
        assert st.rejected.get(key, 0) >= 1, key
    assert [t.severity for t in st.statustexts if t.text == "severity out of range"] == [6]
    # no NaN sample reached the queue
    while not link.imu_queue.empty():
        s = link.imu_queue.get_nowait()
        assert all(math.isfinite(v) for v in (*s.gyro_rad_s, *s.accel_m_s2, s.stamp_s))
        assert abs(s.accel_m_s2[0]) < 100
    link.arm()  # the link still works
    assert link.state.armed


def test_unknown_mode_number_is_named_not_fatal(setup):
    peer, link = setup
    peer.custom_mode = 99
    peer.next_hb = 0.0
    st = link.wait_for(lambda s: s.custom_mode == 99, 3.0)
    assert st.mode == "UNKNOWN(99)"
    link.set_mode("HOLD")
    assert link.state.mode == "HOLD"


def test_never_locks_onto_a_ground_station_id():
    from companion.io.vehicle_state import VehicleStateTracker

    tr = VehicleStateTracker()
    gcs_like = m2.MAVLink(None, srcSystem=255, srcComponent=1)
    hb = m2.MAVLink_heartbeat_message(m2.MAV_TYPE_QUADROTOR, m2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3, 3)
    parsed = m2.MAVLink(None).parse_buffer(hb.pack(gcs_like))[0]
    tr.handle(parsed, 1.0)
    assert tr.m.system_id is None and tr.foreign == 1
