"""The link against a scripted ArduPilot-like peer over a real loopback TCP socket."""

from __future__ import annotations

import threading
import time

import pytest
from mavpeer import ScriptedAutopilot, m2

from companion.errors import CommandError, ContractError, LinkError
from companion.io.config import MavlinkConfig
from companion.io.mavlink_link import MavlinkLink


def _cfg(port: int, **kw) -> MavlinkConfig:
    base = dict(connection=f"tcp:127.0.0.1:{port}", command_timeout_s=0.3, command_retries=3,
                imu_rate_hz=200.0, telemetry_rate_hz=20.0, status_rate_hz=2.0,
                telemetry_streams=("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"),
                status_streams=("SYSTEM_TIME", "EKF_STATUS_REPORT"))
    base.update(kw)
    return MavlinkConfig(**base)


@pytest.fixture
def peer():
    p = ScriptedAutopilot("rover", loop_rate_hz=50.0)
    yield p
    p.close()


@pytest.fixture
def link(peer):
    lk = MavlinkLink.open(_cfg(peer.port), "rover")
    lk.wait_connected(5.0)
    yield lk
    lk.close()


def test_identifies_as_onboard_computer_with_vehicle_sysid(peer, link):
    hb = peer.wait_received(lambda m: m.get_type() == "HEARTBEAT")
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 191)
    assert hb.type == m2.MAV_TYPE_ONBOARD_CONTROLLER and hb.autopilot == m2.MAV_AUTOPILOT_INVALID
    link.wait_streams(10.0)
    assert peer.received and all(m.get_srcSystem() == 1 and m.get_srcComponent() == 191 for m in peer.received)
    st = link.state
    assert st.vehicle_type == "rover" and st.autopilot == "ardupilot" and st.system_id == 1 and st.link_ok
    assert hb.system_status == m2.MAV_STATE_STANDBY
    link.set_system_status(m2.MAV_STATE_CRITICAL)
    peer.wait_received(lambda m: m.get_type() == "HEARTBEAT" and m.system_status == m2.MAV_STATE_CRITICAL, 3.0)


def test_imu_rate_denied_falls_back_to_40hz_and_is_verified(peer, link):
    rep = link.wait_streams(10.0)
    imu = rep.requests["HIGHRES_IMU"]
    assert rep.imu_message == "HIGHRES_IMU"
    assert imu.result == "fallback" and imu.accepted_hz == pytest.approx(40.0)
    assert imu.tries[0] == (200.0, "DENIED") and imu.tries[1] == (1.0, "ACCEPTED")
    assert imu.tries[-1] == (40.0, "ACCEPTED") and all(r == "DENIED" for _, r in imu.tries[2:-1])
    assert rep.requests["ATTITUDE_QUATERNION"].result == "accepted"
    rep = link.verify_rates(1.0)
    assert rep.requests["HIGHRES_IMU"].verified, rep.requests["HIGHRES_IMU"]
    assert 30.0 <= rep.requests["HIGHRES_IMU"].achieved_hz <= 45.0
    assert any("too fast" in s.text for s in link.state.statustexts)


def test_unavailable_stream_is_reported_not_fatal(peer):
    with MavlinkLink.open(_cfg(peer.port, telemetry_streams=("DISTANCE_SENSOR",)), "rover") as lk:
        lk.wait_connected(5.0)
        rep = lk.wait_streams(10.0)
        assert rep.requests["DISTANCE_SENSOR"].result == "failed"
        assert rep.requests["DISTANCE_SENSOR"].accepted_hz is None
        assert rep.imu_message == "HIGHRES_IMU"


def test_imu_samples_in_si_on_companion_clock(peer, link):
    link.wait_streams(10.0)
    link.wait_for(lambda s: s.timesync.ok and s.timesync.rounds >= 3, 5.0)
    # drain, then take fresh samples
    while not link.imu_queue.empty():
        link.imu_queue.get_nowait()
    samples = [link.imu_queue.get(timeout=2.0) for _ in range(5)]
    now = time.monotonic()
    for s in samples:
        assert s.gyro_rad_s == pytest.approx((0.01, 0.02, -0.03))
        assert s.accel_m_s2 == pytest.approx((0.1, -0.2, -9.80665))
        assert now - 0.5 < s.stamp_s <= now + 0.01  # peer's boot clock (100 s ahead) mapped to ours
    assert all(b.stamp_s > a.stamp_s for a, b in zip(samples, samples[1:]))
    ts = link.state.timesync
    assert ts.offset_s == pytest.approx(peer.boot_s() - time.monotonic(), abs=0.02)
    # a position sampled 0.5 s before it was sent is stamped at its sample time, not its arrival
    peer.intervals.pop(m2.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
    t_send = time.monotonic()
    peer.send(m2.MAVLink_local_position_ned_message(int((peer.boot_s() - 0.5) * 1000), 9.0, 0, 0, 0, 0, 0))
    st = link.wait_for(lambda s: s.position_ned_m[0] == 9.0, 3.0)
    assert st.position_stamp_s == pytest.approx(t_send - 0.5, abs=0.03)


def test_mode_arm_and_unsupported_command(peer, link):
    link.set_mode("GUIDED")
    assert peer.custom_mode == 15 and link.state.mode == "GUIDED"
    link.arm()
    assert link.state.armed and peer.armed
    link.hold()
    assert link.state.mode == "HOLD"
    with pytest.raises(CommandError) as e:
        link.command(31010, (1,))  # a command the peer does not know
    assert e.value.result == m2.MAV_RESULT_UNSUPPORTED
    with pytest.raises(ContractError, match="unknown rover mode"):
        link.set_mode("BRAKE")
    with pytest.raises(ContractError, match="takeoff needs a copter"):
        link.takeoff(3.0)


def test_command_retry_and_timeout(peer, link):
    link.wait_streams(10.0)
    peer.drop_first_commands = 1
    n0 = len(peer.commands)
    link.set_mode("GUIDED")
    tries = [c for c in peer.commands[n0:] if c.command == m2.MAV_CMD_DO_SET_MODE]
    assert [c.confirmation for c in tries] == [0, 1]
    peer.ack_commands = False
    n0 = len(peer.commands)
    with pytest.raises(CommandError, match="no COMMAND_ACK for command 400 after 3 tries") as e:
        link.arm()
    assert e.value.result is None and len(peer.commands) - n0 == 3


def test_ack_for_another_component_is_not_taken(peer, link):
    link.wait_streams(10.0)
    peer.ack_commands = False
    result: dict[str, object] = {}

    def run() -> None:
        try:
            result["r"] = link.command(m2.MAV_CMD_DO_SET_MODE, (1, 15), timeout_s=1.0, retries=1)
        except CommandError as e:
            result["e"] = e

    t = threading.Thread(target=run)
    t.start()
    peer.wait_received(lambda m: m.get_type() == "COMMAND_LONG" and m.command == m2.MAV_CMD_DO_SET_MODE)
    # an ACK addressed to a ground station must not satisfy our command
    peer.send(m2.MAVLink_command_ack_message(m2.MAV_CMD_DO_SET_MODE, 0, 0, 0, 255, 190))
    t.join(3.0)
    assert isinstance(result.get("e"), CommandError)


def test_statustext_chunks_arrive_with_one_id(peer, link):
    text = "scale check failed: " + "z" * 100
    link.statustext(text, severity=4)
    last = peer.wait_received(lambda m: m.get_type() == "STATUSTEXT" and m.chunk_seq == 2)
    chunks = [m for m in peer.received if m.get_type() == "STATUSTEXT" and m.id == last.id]
    assert last.id != 0 and [c.chunk_seq for c in chunks] == [0, 1, 2]
    assert "".join(c.text for c in chunks) == text and all(c.severity == 4 for c in chunks)


def test_incoming_statustext_chunks_are_joined(peer, link):
    peer.send(m2.MAVLink_statustext_message(6, b"A" * 50, 9, 0))
    peer.send(m2.MAVLink_statustext_message(6, b"B" * 10, 9, 1))
    st = link.wait_for(lambda s: any(t.text.startswith("A") for t in s.statustexts), 3.0)
    assert [t.text for t in st.statustexts if t.text.startswith("A")] == ["A" * 50 + "B" * 10]


def test_setpoint_mask_and_streamer_stops_when_stale(peer, link):
    mask = link.send_position_target_local_ned((5.0, -2.0, 0.0), (1.0, 0.0, 0.0), 0.5)
    sp = peer.wait_received(lambda m: m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
    assert mask == 3580 and sp.type_mask == 3580 and sp.coordinate_frame == 1
    assert (sp.x, sp.y) == (5.0, -2.0) and (sp.target_system, sp.target_component) == (1, 1)
    with pytest.raises(ContractError, match="finite"):
        link.send_position_target_local_ned((float("nan"), 0, 0))

    def count() -> int:
        return sum(1 for m in peer.received if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")

    s = link.setpoint_streamer(rate_hz=20.0, max_age_s=0.4)
    try:
        n0 = count()
        t_upd = time.monotonic()
        s.update(velocity_ned_m_s=(0.5, 0.0, 0.0))
        peer.wait_received(lambda m: m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.type_mask == 3559)
        threading.Event().wait(max(0.0, t_upd + 0.4 + 0.15 - time.monotonic()))  # past max_age
        n_stale = count()
        assert n_stale - n0 >= 4  # resent while fresh
        threading.Event().wait(0.3)
        assert count() == n_stale  # a stale velocity target is no longer kept alive
    finally:
        s.stop()


def test_streamer_resends_only_into_silence_not_on_top_of_updates(peer, link):
    """A control loop updating faster than the streamer's period gets no resends on top (the old
    streamer doubled the traffic and halved the time a GCS's "fly here" stands at the autopilot);
    once updates stop, the target is kept alive at the period."""
    def count() -> int:
        return sum(1 for m in peer.received if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")

    s = link.setpoint_streamer(rate_hz=10.0, max_age_s=5.0)
    try:
        n0 = count()
        for k in range(20):  # 20 Hz for 1 s
            s.update(position_ned_m=(1.0 + 0.01 * k, 0.0, 0.0))
            threading.Event().wait(0.05)
        peer.wait_received(lambda m: m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and abs(m.x - 1.19) < 1e-4)
        threading.Event().wait(0.05)
        assert count() - n0 <= 22, count() - n0  # the 20 updates, at most a scheduling slip's resend or two
        n1 = count()
        threading.Event().wait(1.0)
        assert 7 <= count() - n1 <= 11, count() - n1  # silence: resent at 10 Hz
    finally:
        s.stop()


def test_reboot_detected_and_streams_requested_again(peer, link):
    link.wait_streams(10.0)
    link.wait_for(lambda s: s.boot_s is not None and s.boot_s > 50, 5.0)
    n_req = sum(1 for c in peer.commands if c.command == m2.MAV_CMD_SET_MESSAGE_INTERVAL)
    peer.boot_offset_s = 0.0  # boot clock restarts near 0
    peer.intervals.pop(m2.MAVLINK_MSG_ID_HIGHRES_IMU)  # a rebooted autopilot forgets requested rates
    st = link.wait_for(lambda s: s.reboot_count == 1, 5.0)
    link.wait_for(lambda s: s.boot_s is not None and s.boot_s < 50, 5.0)
    assert link.state.reboot_count == 1  # one reboot, however many messages showed it
    n_imu = st.imu_count
    link.wait_streams(5.0)
    link.wait_for(lambda s: m2.MAVLINK_MSG_ID_HIGHRES_IMU in peer.intervals, 5.0)
    assert sum(1 for c in peer.commands if c.command == m2.MAV_CMD_SET_MESSAGE_INTERVAL) > n_req
    # samples with the restarted (smaller) boot stamps are accepted again
    link.wait_for(lambda s: s.imu_count > n_imu + 5, 5.0)


def test_command_to_companion_gets_unsupported(peer, link):
    peer.send(m2.MAVLink_command_long_message(1, 191, 31000, 0, 0, 0, 0, 0, 0, 0, 0))
    ack = peer.wait_received(lambda m: m.get_type() == "COMMAND_ACK")
    assert ack.command == 31000 and ack.result == m2.MAV_RESULT_UNSUPPORTED
    assert (ack.target_system, ack.target_component) == (1, 1)


def test_heartbeat_watchdog_stops_heartbeat_when_loop_stalls(peer):
    cfg = _cfg(peer.port, heartbeat_watchdog_s=0.6, request_streams=False)
    with MavlinkLink.open(cfg, "rover") as lk:
        lk.wait_connected(5.0)
        lk.alive()
        peer.wait_received(lambda m: m.get_type() == "HEARTBEAT")
        tick = threading.Event()
        tick.wait(0.9)  # the loop stalls: no alive() for longer than the watchdog
        n = sum(1 for m in peer.received if m.get_type() == "HEARTBEAT")
        tick.wait(1.5)  # more than a heartbeat period while stalled
        assert sum(1 for m in peer.received if m.get_type() == "HEARTBEAT") == n
        lk.alive()
        peer.wait_received(lambda m: m.get_type() == "HEARTBEAT" and
                           sum(1 for x in peer.received if x.get_type() == "HEARTBEAT") > n, 3.0)


def test_imu_falls_back_to_arrival_stamps_without_timesync():
    p = ScriptedAutopilot("rover", loop_rate_hz=50.0, timesync=False)
    try:
        with MavlinkLink.open(_cfg(p.port, timesync_grace_s=0.5), "rover") as lk:
            lk.wait_connected(5.0)
            lk.wait_streams(10.0)
            s = lk.imu_queue.get(timeout=5.0)
            st = lk.state
            assert st.timesync.source == "arrival" and not st.timesync.ok
            assert abs(s.stamp_s - time.monotonic()) < 1.0
            assert lk._tracker.imu_waiting_sync > 0  # samples were held back during the grace period
    finally:
        p.close()


def test_vehicle_kind_mismatch_is_refused(peer):
    with MavlinkLink.open(_cfg(peer.port, request_streams=False), "copter") as lk:
        with pytest.raises(LinkError, match="configured vehicle kind is copter but the autopilot reports a rover"):
            lk.wait_connected(5.0)
        assert lk.wait_connected(5.0, check_kind=False).vehicle_type == "rover"


def test_blocking_command_from_a_callback_is_refused(peer, link):
    errors: list[Exception] = []
    done = threading.Event()

    def cb(sample) -> None:
        if done.is_set():
            return
        try:
            link.arm()
        except ContractError as e:
            errors.append(e)
        done.set()

    link.add_imu_listener(cb)
    link.wait_streams(10.0)
    assert done.wait(5.0) and errors and "callback" in str(errors[0])


def test_tcp_link_reconnects_after_the_peer_drops_it(peer, link):
    link.wait_streams(10.0)
    n_hb = sum(1 for m in peer.received if m.get_type() == "HEARTBEAT")
    peer.drop_client()
    peer.wait_received(lambda m: peer.accepted >= 2 and m.get_type() == "HEARTBEAT" and
                       sum(1 for x in peer.received if x.get_type() == "HEARTBEAT") > n_hb + 1, 10.0)
    link.set_mode("GUIDED")  # commands work over the new connection
    assert peer.custom_mode == 15


def test_bad_config_and_unreachable_connection_are_named():
    from companion.errors import ConfigError

    with pytest.raises(ConfigError, match="target_system must be 0..254"):
        MavlinkLink.open(MavlinkConfig(target_system=255), "rover")
    with pytest.raises(ContractError, match="vehicle_kind must be 'rover' or 'copter'"):
        MavlinkLink.open(MavlinkConfig(), "boat")
    with pytest.raises(LinkError, match="cannot open MAVLink connection '/dev/nonexistent_tty0'"):
        MavlinkLink.open(MavlinkConfig(connection="/dev/nonexistent_tty0"), "rover")


def test_px4_modes_by_name():
    p = ScriptedAutopilot("copter", loop_rate_hz=400.0, px4=True)
    try:
        with MavlinkLink.open(_cfg(p.port, request_streams=False), "copter") as lk:
            st = lk.wait_connected(5.0)
            assert st.autopilot == "px4" and st.mode == "UNKNOWN(0)"  # custom_mode 0 is no PX4 mode
            lk.set_mode("OFFBOARD")
            assert p.custom_mode == 6 << 16 and lk.state.mode == "OFFBOARD"
            lk.hold()
            assert p.custom_mode == (4 << 16) | (3 << 24) and lk.state.mode == "AUTO.LOITER"
    finally:
        p.close()


def test_odometry_reaches_the_autopilot_as_ardupilot_reads_it(peer, link):
    """Real ODOMETRY bytes: the frames ArduPilot accepts (LOCAL_FRD pose, BODY_FRD twist), MAVLink 2
    extension fields (estimator type, quality) intact, NaN for the unknowns; bad values refused."""
    from companion.types import OdometryMessage

    cov = tuple(0.01 * (k + 1) for k in range(21))
    m = OdometryMessage(123_456_789, (1.5, -2.0, -0.5), (0.7071068, 0.0, 0.0, 0.7071068), (2.0, 0.1, 0.0), cov,
                        (float("nan"),) + (0.0,) * 20, reset_counter=3, quality=42)
    link.send_odometry(m)
    od = peer.wait_received(lambda x: x.get_type() == "ODOMETRY")
    assert (od.frame_id, od.child_frame_id) == (m2.MAV_FRAME_LOCAL_FRD, m2.MAV_FRAME_BODY_FRD)
    assert od.time_usec == 123_456_789 and (od.reset_counter, od.quality) == (3, 42)
    assert od.estimator_type == m2.MAV_ESTIMATOR_TYPE_VIO
    assert (od.x, od.y, od.z) == pytest.approx((1.5, -2.0, -0.5))
    assert list(od.q) == pytest.approx([0.7071068, 0.0, 0.0, 0.7071068], abs=1e-6)
    assert (od.vx, od.vy, od.vz) == pytest.approx((2.0, 0.1, 0.0))
    assert list(od.pose_covariance) == pytest.approx(cov)
    assert od.velocity_covariance[0] != od.velocity_covariance[0]  # NaN: unknown
    assert od.rollspeed != od.rollspeed  # the autopilot has its own gyros
    with pytest.raises(ContractError, match="finite"):
        link.send_odometry(OdometryMessage(0, (float("nan"), 0.0, 0.0), (1.0, 0, 0, 0), (0.0, 0, 0), cov, cov, 0, 0))
    with pytest.raises(ContractError, match="quality"):
        link.send_odometry(OdometryMessage(0, (0.0, 0.0, 0.0), (1.0, 0, 0, 0), (0.0, 0, 0), cov, cov, 0, 101))
