"""The PX4 flavour of the simulated copter over real loopback sockets with pymavlink: identity and
custom_mode, PX4's default streams, parameters (bytewise integers), arming, takeoff, land, hold,
return, missions numbered from 0, OFFBOARD engage and loss rules, type_mask semantics."""

from __future__ import annotations

import math
import struct
import subprocess
import sys

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from netutil import free_port
from sitl.vehicle import px4
from sitl.vehicle.testing import MavClient, running_simulator, tcp_port

ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
HOME_AMSL_M = 584.0


def px4_mode(name: str) -> int:
    return px4.encode_custom_mode(*px4.PX4_MODES[name])


def set_mode(c: MavClient, name: str) -> int:
    main, sub = px4.PX4_MODES[name]
    return c.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)


def wait_heartbeat(c: MavClient, cond, timeout_s: float = 20.0):
    """The next new HEARTBEAT that satisfies ``cond`` (earlier unconsumed ones are dropped)."""
    c.drain("HEARTBEAT")
    return c.wait("HEARTBEAT", cond, timeout_s)


def wait_mode(c: MavClient, name: str, timeout_s: float = 20.0):
    return wait_heartbeat(c, lambda m: m.custom_mode == px4_mode(name), timeout_s)


def arm_when_ready(c: MavClient, timeout_s: float = 20.0) -> None:
    c.wait("ESTIMATOR_STATUS", lambda m: (m.flags & 0x33F) == 0x33F, timeout_s)
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0


def param_read(c: MavClient, name: str):
    c.drain("PARAM_VALUE")
    c.mav.param_request_read_send(1, 1, name.encode(), -1)
    return c.wait("PARAM_VALUE", lambda m: m.param_id == name, 5)


def param_set_int(c: MavClient, name: str, value: int):
    c.drain("PARAM_VALUE")
    c.mav.param_set_send(1, 1, name.encode(), struct.unpack("<f", struct.pack("<i", value))[0], mavlink.MAV_PARAM_TYPE_INT32)
    return c.wait("PARAM_VALUE", lambda m: m.param_id == name, 5)


def as_int(pv) -> int:
    return struct.unpack("<i", struct.pack("<f", pv.param_value))[0]


def stream_setpoints(c: MavClient, sim, seconds: float, north: float, east: float, down: float, rate_hz: float = 20.0) -> None:
    """Position setpoints in LOCAL_NED at ``rate_hz`` of simulated time for ``seconds``."""
    end = sim.boot_s + seconds
    while sim.boot_s < end:
        c.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0DF8, north, east, down, 0, 0, 0, 0, 0, 0, 0, 0)
        t = sim.boot_s + 1.0 / rate_hz
        while sim.boot_s < t:
            c.conn.recv_match(blocking=True, timeout=0.005)


@pytest.fixture
def px4_copter():
    with running_simulator(autopilot="px4", vehicle="copter", speedup=1.0, ekf_delay_s=1.0) as sim:
        c = MavClient(f"tcp:127.0.0.1:{tcp_port(sim)}")
        yield sim, c
        c.close()
        assert sim.error is None


def test_custom_mode_encoding_matches_px4_main_and_sub_modes():
    assert px4.encode_custom_mode(4, 3) == 0x03040000  # AUTO.LOITER
    assert px4.encode_custom_mode(6, 0) == 0x00060000  # OFFBOARD
    assert px4.decode_custom_mode(0x04040000) == "AUTO.MISSION"
    assert px4.decode_custom_mode(0x00030000) == "POSCTL"
    assert px4.decode_custom_mode(0x09040000) is None  # AUTO with an unknown sub mode
    assert px4.mode_from_command(4, 6) == "AUTO.LAND" and px4.mode_from_command(math.nan, 0) is None


def test_process_heartbeat_streams_and_bad_input():
    """``python -m sitl vehicle --autopilot px4``: PX4's identity and its onboard-mode streams."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "sitl", "vehicle", "--autopilot", "px4", "--mavlink", f"tcpin:127.0.0.1:{port}",
                             "--ekf-delay-s", "1", "--log-level", "WARNING"], stdout=subprocess.PIPE, text=True)
    try:
        assert f"tcpin:127.0.0.1:{port}" in proc.stdout.readline()
        c = MavClient(f"tcp:127.0.0.1:{port}")
        hb = c.wait("HEARTBEAT", lambda m: m.get_srcSystem() == 1)
        assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4)
        assert hb.custom_mode == px4_mode("AUTO.LOITER")  # boots in Hold
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.base_mode & mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        # onboard-mode rates, judged from the messages' own timestamps over 2 s of autopilot time
        for name, hz, stamp in (("HIGHRES_IMU", 50, "time_usec"), ("ATTITUDE_QUATERNION", 50, "time_boot_ms"),
                                ("LOCAL_POSITION_NED", 30, "time_boot_ms"), ("ODOMETRY", 30, "time_usec"),
                                ("EXTENDED_SYS_STATE", 5, None), ("ESTIMATOR_STATUS", 1, "time_usec")):
            c.drain(name)
            first = c.wait(name, timeout_s=5)
            if stamp is None:
                continue
            scale = 1e-6 if stamp == "time_usec" else 1e-3
            t0 = getattr(first, stamp) * scale
            msgs = c.collect(name, lambda m, t0=t0, s=stamp, k=scale: getattr(m, s) * k - t0 >= 2.0, 10)
            rate = len(msgs) / (getattr(msgs[-1], stamp) * scale - t0)
            assert rate == pytest.approx(hz, rel=0.1), (name, rate)
        odo = c.wait("ODOMETRY")
        assert (odo.frame_id, odo.child_frame_id) == (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD)
        # ArduPilot's own messages are not PX4's
        assert c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT) == 2
        c.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert proc.returncode == 0
    bad = subprocess.run([sys.executable, "-m", "sitl", "vehicle", "--autopilot", "px4", "--vehicle", "rover"],
                         capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "copter only" in bad.stderr and "Traceback" not in bad.stderr


def test_parameters_have_px4_names_and_bytewise_integers(px4_copter):
    sim, c = px4_copter
    pv = param_read(c, "COM_OBL_RC_ACT")
    assert pv.param_type == mavlink.MAV_PARAM_TYPE_INT32 and as_int(pv) == 0
    pv = param_set_int(c, "COM_OBL_RC_ACT", 4)
    assert as_int(pv) == 4 and sim.params.get("COM_OBL_RC_ACT") == 4
    pv = param_read(c, "MIS_TAKEOFF_ALT")
    assert pv.param_type == mavlink.MAV_PARAM_TYPE_REAL32 and pv.param_value == pytest.approx(2.5)
    c.mav.param_request_read_send(1, 1, b"WPNAV_SPEED", -1)  # an ArduPilot name: no answer
    with pytest.raises(TimeoutError):
        c.wait("PARAM_VALUE", lambda m: m.param_id == "WPNAV_SPEED", 1.5)


def test_arming_checks_takeoff_hold_and_land(px4_copter):
    sim, c = px4_copter
    c.drain("STATUSTEXT")
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # no position yet
    assert c.wait("STATUSTEXT", lambda m: m.text.startswith("Arming denied")).severity <= 4
    c.wait("ESTIMATOR_STATUS", lambda m: (m.flags & 0x33F) == 0x33F, 20)
    assert set_mode(c, "AUTO.LAND") == 0
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # Land prevents arming
    assert set_mode(c, "AUTO.LOITER") == 0
    arm_when_ready(c)
    # NaN altitude: MIS_TAKEOFF_ALT (2.5 m); the mode is AUTO.TAKEOFF, then Hold when there
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
    wait_mode(c, "AUTO.TAKEOFF", 5)
    wait_mode(c, "AUTO.LOITER", 20)
    assert -sim.truth().position_ned_m[2] == pytest.approx(2.5, abs=0.3)
    assert c.command(mavlink.MAV_CMD_NAV_LAND) == 0
    wait_mode(c, "AUTO.LAND", 5)
    wait_heartbeat(c, lambda m: not m.base_mode & ARMED and m.custom_mode == px4_mode("AUTO.LAND"), 30)
    assert sim.truth().position_ned_m[2] == pytest.approx(0.0, abs=1e-6)


def test_offboard_needs_a_stream_and_falls_back_when_it_stops(px4_copter):
    sim, c = px4_copter
    param_set_int(c, "COM_OBL_RC_ACT", 4)  # Land on offboard loss
    arm_when_ready(c)
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, HOME_AMSL_M + 5.0) == 0
    wait_mode(c, "AUTO.LOITER", 25)
    assert set_mode(c, "OFFBOARD") == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # no setpoints yet
    stream_setpoints(c, sim, 0.5, 5.0, 0.0, -5.0)
    stale = sim.boot_s + 1.2
    while sim.boot_s < stale:  # the last setpoint older than COM_OF_LOSS_T (1 s): stale
        c.conn.recv_match(blocking=True, timeout=0.01)
    assert set_mode(c, "OFFBOARD") == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    stream_setpoints(c, sim, 0.3, 5.0, 0.0, -5.0)
    assert set_mode(c, "OFFBOARD") == 0
    stream_setpoints(c, sim, 8.0, 5.0, 0.0, -5.0)
    assert sim.autopilot.px4_mode == "OFFBOARD"
    assert sim.truth().position_ned_m == pytest.approx([5.0, 0.0, -5.0], abs=0.3)
    # the stream stops: after COM_OF_LOSS_T (1 s) the COM_OBL_RC_ACT action (Land) runs
    hb = wait_mode(c, "AUTO.LAND", 5)
    # not before COM_OF_LOSS_T after the last setpoint the autopilot received
    assert hb is not None and sim.boot_s - sim.autopilot._sp_last_s >= 1.0
    assert c.wait("STATUSTEXT", lambda m: "offboard setpoints lost" in m.text).severity <= 2


def test_mission_items_count_from_zero_with_an_implicit_takeoff(px4_copter):
    sim, c = px4_copter
    o = sim.origin
    wps = [o.to_global(0.0, 0.0, 0.0), o.to_global(10.0, 0.0, 0.0)]
    c.mav.mission_count_send(1, 1, len(wps), 0)
    for seq, (lat, lon, _) in enumerate(wps):
        c.wait("MISSION_REQUEST_INT", lambda m, s=seq: m.seq == s)
        c.mav.mission_item_int_send(1, 1, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, int(seq == 0), 1, 0, 0, 0, math.nan,
                                    int(lat * 1e7), int(lon * 1e7), 6.0, 0)
    assert c.wait("MISSION_ACK").type == 0
    c.mav.mission_request_list_send(1, 1, 0)
    assert c.wait("MISSION_COUNT").count == 2  # no home item
    c.mav.mission_request_int_send(1, 1, 0, 0)
    first = c.wait("MISSION_ITEM_INT", lambda m: m.seq == 0)
    assert (first.x, first.z) == (int(wps[0][0] * 1e7), 6.0)
    c.mav.mission_ack_send(1, 1, 0, 0)
    arm_when_ready(c)
    assert set_mode(c, "AUTO.MISSION") == 0
    assert c.wait("MISSION_ITEM_REACHED", lambda m: m.seq == 0, 30) is not None
    assert c.wait("MISSION_ITEM_REACHED", lambda m: m.seq == 1, 30) is not None
    assert sim.truth().position_ned_m == pytest.approx([10.0, 0.0, -6.0], abs=2.1)  # NAV_ACC_RAD 2 m
    done = c.wait("MISSION_CURRENT", lambda m: m.mission_state == 5, 5)  # MISSION_STATE_COMPLETE
    assert (done.seq, done.total) == (2, 2)
    # return: climb to RTL_RETURN_ALT (lowered to 8 m to keep the test short), fly home, land
    c.mav.param_set_send(1, 1, b"RTL_RETURN_ALT", 8.0, mavlink.MAV_PARAM_TYPE_REAL32)
    c.wait("PARAM_VALUE", lambda m: m.param_id == "RTL_RETURN_ALT" and m.param_value == 8.0, 5)
    assert set_mode(c, "AUTO.RTL") == 0
    wait_heartbeat(c, lambda m: not m.base_mode & ARMED and m.custom_mode == px4_mode("AUTO.RTL"), 60)
    assert abs(sim.truth().position_ned_m[0]) < 1.0


def test_offboard_type_mask_semantics():
    yaw0 = math.pi / 2  # facing east
    kw = dict(pos=(1.0, 2.0, -3.0), vel=(1.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), yaw_rad=0.0, yaw_rate_rad_s=0.0,
              current_yaw_rad=yaw0, stamp_s=0.0)
    t = px4.resolve_offboard_target(0x09F8, 1, **kw)  # position + yaw (yaw rate ignored)
    assert t.kind == "pos" and t.pos == (1.0, 2.0, -3.0) and t.yaw_rad == 0.0
    assert px4.resolve_offboard_target(0x0DF8, 1, **kw).yaw_rad == yaw0  # yaw and yaw rate ignored: heading kept
    t = px4.resolve_offboard_target(0x0DC7, 1, **kw)  # velocity, yaw and yaw rate ignored: heading kept
    assert t.kind == "vel" and t.vel == (1.0, 0.0, 0.0) and t.yaw_rad == yaw0
    t = px4.resolve_offboard_target(0x0DC7, 8, **kw)  # BODY_NED velocity along the heading
    assert t.vel == pytest.approx((0.0, 1.0, 0.0))
    t = px4.resolve_offboard_target(0x0DC0, 1, **kw)  # position + velocity feed-forward
    assert t.kind == "posvel"
    t = px4.resolve_offboard_target(0x0C3F, 1, **kw)  # acceleration only
    assert t.kind == "accel"
    assert "force" in px4.resolve_offboard_target(0x0DF8 | 0x200, 1, **kw)
    assert "frame" in px4.resolve_offboard_target(0x0DF8, 7, **kw)  # LOCAL_OFFSET_NED: not PX4 offboard
    assert "partly" in px4.resolve_offboard_target(0x0DFC, 1, **kw)  # x ignored, y/z not
    assert "non-finite" in px4.resolve_offboard_target(0x0DF8, 1, **dict(kw, pos=(math.nan, 0.0, 0.0)))
