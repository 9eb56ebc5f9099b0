"""The link against the real simulator process (``python -m sitl vehicle``) over loopback TCP.

A byte relay between the link and the simulator parses what the companion sends, so identity
(system id, component 191, HEARTBEAT type 18 / autopilot 8) is checked on the wire.
"""

from __future__ import annotations

import json
import socket
import threading
import time

import pytest
from mavpeer import m2
from netutil import free_port
from simproc import control, start_vehicle, stop

from companion import clock
from companion.app import clock_rate_faults
from companion.io import inspect
from companion.io.config import MavlinkConfig
from companion.io.mavlink_link import MavlinkLink


class Relay:
    """TCP relay client <-> simulator that parses the client's (the companion's) messages."""

    def __init__(self, upstream_port: int) -> None:
        self.upstream_port = upstream_port
        self.srv = socket.socket()
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(1)
        self.port = self.srv.getsockname()[1]
        self.parser = m2.MAVLink(None)
        self.parser.robust_parsing = True
        self.from_companion: list = []
        self._stop = threading.Event()
        threading.Thread(target=self._run, daemon=True).start()

    def _pump(self, a: socket.socket, b: socket.socket, parse: bool) -> None:
        while not self._stop.is_set():
            try:
                data = a.recv(65536)
            except OSError:
                return
            if not data:
                return
            if parse:
                self.from_companion.extend(m for m in (self.parser.parse_buffer(data) or []) if m.get_type() != "BAD_DATA")
            try:
                b.sendall(data)
            except OSError:
                return

    def _run(self) -> None:
        c, _ = self.srv.accept()
        u = socket.create_connection(("127.0.0.1", self.upstream_port))
        self.socks = (c, u)
        threading.Thread(target=self._pump, args=(u, c, False), daemon=True).start()
        self._pump(c, u, True)

    def close(self) -> None:
        self._stop.set()
        for s in (self.srv, *getattr(self, "socks", ())):
            s.close()


def _sim(vehicle: str, *extra: str):
    port = free_port()
    proc, ctl = start_vehicle(vehicle, [f"tcpin:127.0.0.1:{port}"], *extra)
    yield port, ctl
    stop(proc)


@pytest.fixture
def rover_sim():
    yield from _sim("rover")


@pytest.fixture
def copter_sim():
    yield from _sim("copter")


@pytest.fixture
def rover_sim_3x():
    yield from _sim("rover", "--speedup", "3")


@pytest.fixture
def daemon_clock():
    yield clock
    clock.set_speedup(1.0)


def _wait_clock_rate(link: MavlinkLink) -> None:
    """Until the TIMESYNC rounds span enough time to give the autopilot clock's rate (woken by every message)."""
    link.wait_for(lambda _st: link.clock_rate_ratio() is not None, 15.0)


def test_a_simulator_at_3x_needs_the_daemon_clock_at_3x_and_the_gate_is_told_otherwise(rover_sim_3x, daemon_clock):
    port, _ = rover_sim_3x
    # the daemon not told of the speedup: the TIMESYNC rounds show the autopilot's clock running
    # three times as fast as ours, and that is a fault the gate holds on, with the reason
    with MavlinkLink.open(MavlinkConfig(connection=f"tcp:127.0.0.1:{port}"), "rover") as link:
        link.wait_connected(10.0)
        _wait_clock_rate(link)
        ratio = link.clock_rate_ratio()
        assert ratio == pytest.approx(3.0, rel=0.03)
        (fault,) = clock_rate_faults(ratio, link.cfg)
        assert "autopilot clock runs at 3.0" in fault and "the daemon's at 1x (mavlink.speedup)" in fault

    # told (mavlink.speedup 3): the clocks agree, ages and rates are in simulated seconds
    cfg = MavlinkConfig(connection=f"tcp:127.0.0.1:{port}", speedup=3.0)
    daemon_clock.set_speedup(cfg.speedup)
    with MavlinkLink.open(cfg, "rover") as link:
        link.wait_connected(10.0)
        rep = link.wait_streams(20.0)
        accepted = rep.requests[rep.imu_message].accepted_hz
        _wait_clock_rate(link)
        assert link.clock_rate_ratio() == pytest.approx(1.0, abs=0.02)
        assert clock_rate_faults(link.clock_rate_ratio(), cfg) == ()
        while not link.imu_queue.empty():
            link.imu_queue.get_nowait()
        sample = link.imu_queue.get(timeout=2.0)
        assert abs(sample.stamp_s - daemon_clock.now()) < 0.5
        # the IMU's rate on the daemon's clock is the rate the autopilot sends at (not 3x it)
        assert link.state.imu_rate_hz == pytest.approx(accepted, rel=0.2)


def test_rover_identity_denied_imu_guided_drive_reboot_and_tlog(rover_sim, tmp_path, capsys):
    port, ctl = rover_sim
    relay = Relay(port)
    tlog = tmp_path / "rover.tlog"
    cfg = MavlinkConfig(connection=f"tcp:127.0.0.1:{relay.port}", imu_rate_hz=200.0, record_tlog=str(tlog))
    try:
        with MavlinkLink.open(cfg, "rover") as link:
            st = link.wait_connected(10.0)
            assert st.vehicle_type == "rover" and st.autopilot == "ardupilot" and st.system_id == 1
            rep = link.wait_streams(20.0)
            imu = rep.requests[rep.imu_message]
            assert imu.tries[0] == (200.0, "DENIED") and imu.result == "fallback"
            assert imu.accepted_hz == pytest.approx(40.0)
            rep = link.verify_rates(1.5)
            assert rep.requests[rep.imu_message].verified, rep.requests[rep.imu_message]
            assert rep.requests["LOCAL_POSITION_NED"].verified

            # identity on the wire: everything we sent came from (1, 191); heartbeats are type 18 / autopilot 8
            sent = list(relay.from_companion)
            assert sent and all((m.get_srcSystem(), m.get_srcComponent()) == (1, 191) for m in sent)
            hbs = [m for m in sent if m.get_type() == "HEARTBEAT"]
            assert hbs and all(h.type == 18 and h.autopilot == 8 for h in hbs)

            # IMU in SI on our clock: at rest a rover's accelerometer reads about -g on z
            link.wait_for(lambda s: s.timesync.ok, 5.0)
            while not link.imu_queue.empty():
                link.imu_queue.get_nowait()
            samples = [link.imu_queue.get(timeout=2.0) for _ in range(10)]
            az = sum(s.accel_m_s2[2] for s in samples) / len(samples)
            assert az == pytest.approx(-9.81, abs=0.5)
            assert abs(samples[-1].stamp_s - time.monotonic()) < 0.5

            link.set_mode("GUIDED")
            link.wait_for(lambda s: s.ekf_ok and s.position_ned_m is not None, 15.0)
            link.arm()
            p0 = link.state.position_ned_m
            streamer = link.setpoint_streamer(rate_hz=5.0)
            try:
                streamer.update(position_ned_m=(p0[0] + 6.0, p0[1], p0[2]))
                st = link.wait_for(lambda s: s.position_ned_m[0] > p0[0] + 1.5, 15.0)
            finally:
                streamer.stop()
            link.hold()
            assert link.state.mode == "HOLD"

            # autopilot reboot through the simulator's fault injection
            assert control(ctl, {"fault": "reboot"}).get("ok")
            st = link.wait_for(lambda s: s.reboot_count >= 1, 15.0)
            n = st.imu_count
            # streams requested again: the IMU back at its rate (the rate's window fills after the samples
            # flow again, which is as soon as the first TIMESYNC round on the new clock is in)
            link.wait_for(lambda s: s.imu_count > n + 20 and s.link_ok and s.imu_rate_hz > 20.0, 15.0)
    finally:
        relay.close()

    # the recording replays in inspect, with rates from the log's timestamps
    assert inspect.main(["--mavlink", str(tlog), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["vehicle_type"] == "rover" and "GUIDED" in r["modes_seen"] and "HOLD" in r["modes_seen"]
    assert len(r["armed_s"]) >= 1 and r["reboots"] >= 1
    # 40 Hz streamed, less the reboot's gap (the streams stay off until the link has seen the reboot
    # and asked again: 1.5-2.6 s of the 8 s log); a replay at the wall clock's pace would give
    # thousands of Hz
    assert 20.0 <= r["message_rates_hz"][r["imu_message"]] <= 45.0
    assert r["home"] is not None


def test_inspect_live_on_the_simulator(rover_sim, capsys):
    port, _ = rover_sim
    assert inspect.main(["--mavlink", f"tcp:127.0.0.1:{port}", "--duration", "3", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["vehicle_type"] == "rover" and r["autopilot"] == "ardupilot"
    assert r["streams"]["streams"][r["imu_message"]]["accepted_hz"] == pytest.approx(40.0)
    assert 34.0 <= r["imu_rate_hz"] <= 44.0 and r["imu_ok_for_vio"] == (r["imu_rate_hz"] >= 38.0)
    assert r["home"] is not None and r["ekf_flags"] is not None
    assert r["origin"] is not None and r["origin_source"] in ("GPS_GLOBAL_ORIGIN", "HOME_POSITION")


def test_copter_takeoff_setpoint_brake_land_and_link_loss(copter_sim):
    port, ctl = copter_sim
    cfg = MavlinkConfig(connection=f"tcp:127.0.0.1:{port}", imu_rate_hz=200.0, heartbeat_timeout_s=1.0,
                        telemetry_streams=("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"))
    with MavlinkLink.open(cfg, "copter") as link:
        st = link.wait_connected(10.0)
        assert st.vehicle_type == "copter"
        rep = link.wait_streams(20.0)
        imu = rep.requests[rep.imu_message]
        assert imu.result == "accepted" and imu.accepted_hz == pytest.approx(200.0)  # copter loop 400 Hz
        link.set_mode("GUIDED")
        link.wait_for(lambda s: s.ekf_ok and s.position_ned_m is not None and s.home is not None, 15.0)
        link.arm()
        link.takeoff(3.0)
        home_d = link.state.home_ned_m[2]
        link.wait_for(lambda s: s.position_ned_m[2] < home_d - 2.5 and s.landed_state == "in_air", 20.0)
        p = link.state.position_ned_m
        mask = link.send_position_target_local_ned((p[0] + 3.0, p[1], p[2]), yaw_rad=0.0)
        assert mask == 2552
        link.wait_for(lambda s: s.position_ned_m[0] > p[0] + 1.0, 15.0)
        link.hold()
        assert link.state.mode == "BRAKE"

        # link loss: HEARTBEATs stop, the state says so, and the link recovers by itself
        assert control(ctl, {"fault": "link_loss", "duration_s": 2.0}).get("ok")
        link.wait_for(lambda s: not s.link_ok, 5.0)
        link.wait_for(lambda s: s.link_ok, 10.0)

        link.land()
        link.wait_for(lambda s: s.landed_state == "on_ground" and not s.armed, 30.0)


def _imu_stamps(link: MavlinkLink, n: int) -> list[float]:
    return [link.imu_queue.get(timeout=2.0).stamp_s for _ in range(n)]


def test_an_autopilot_clock_step_is_named_resynchronised_and_not_taken_for_a_reboot(rover_sim):
    """The simulator's boot clock (time_boot_ms, time_usec, TIMESYNC tc1) steps +5 s, then -5 s,
    without a reboot: each step is confirmed, named while TIMESYNC re-synchronises, and the IMU goes
    on on the daemon's clock (no sample 5 s off, none out of order); nothing is taken for a reboot."""
    port, ctl = rover_sim
    with MavlinkLink.open(MavlinkConfig(connection=f"tcp:127.0.0.1:{port}"), "rover") as link:
        link.wait_connected(10.0)
        link.wait_streams(20.0)
        # a step back at a boot time under 5 s plus REBOOT_CLOCK_SLACK_S reads as a restarted clock
        link.wait_for(lambda s: s.timesync.ok and s.timesync.rounds >= 5 and (s.boot_s or 0.0) > 8.0, 15.0)
        for k, step in enumerate((5.0, -5.0), start=1):
            offset0 = link.state.timesync.offset_s
            t_step = time.monotonic()
            assert control(ctl, {"fault": "clock_jump", "offset_s": step}).get("ok")
            st = link.wait_for(lambda s: s.clock_jumps >= k, 5.0)
            seen_s = time.monotonic() - t_step
            assert st.clock_jump_fault == f"autopilot clock jumped {step:+.1f} s", st.clock_jump_fault
            assert seen_s < 1.0, seen_s  # REBOOT_CONFIRM_S (0.3 s) after the first message on the new clock
            st = link.wait_for(lambda s: s.clock_jump_fault is None, 5.0)
            assert st.timesync.ok and st.timesync.offset_s - offset0 == pytest.approx(step, abs=0.05)
            assert st.reboot_count == 0 and st.home is not None  # nothing forgotten
            while not link.imu_queue.empty():
                link.imu_queue.get_nowait()
            stamps = _imu_stamps(link, 20)
            assert all(b > a for a, b in zip(stamps, stamps[1:]))
            assert abs(stamps[-1] - time.monotonic()) < 0.5  # on the daemon's clock, not 5 s off
        assert link.state.rejected.get(link.state.imu_source, 0) > 0  # the samples on the unconfirmed clock
