"""The link on PX4: the profile from the HEARTBEAT, PX4's streams, takeoff with an AMSL altitude,
OFFBOARD behind a live setpoint stream, and the hold that leaves PX4 out of OFFBOARD. Against the
PX4 flavour of the simulator over loopback TCP."""

from __future__ import annotations

import threading
import time

import pytest

from companion.io.config import MavlinkConfig
from companion.io.mavlink_link import MavlinkLink
from companion.types import Setpoint
from sitl.vehicle.testing import running_simulator, tcp_port

POS_VEL_YAW = 0x09C0  # position + velocity (feed-forward) + yaw


def stream(link: MavlinkLink, sim, seconds: float, pos: tuple[float, float, float], rate_hz: float = 10.0) -> None:
    end = sim.boot_s + seconds
    while sim.boot_s < end:
        link.send_setpoint(Setpoint(0.0, pos, (0.0, 0.0, 0.0), 0.0, POS_VEL_YAW))
        t = sim.boot_s + 1.0 / rate_hz
        while sim.boot_s < t:
            time.sleep(0.005)


def test_link_flies_px4_takeoff_offboard_and_hold():
    with running_simulator(autopilot="px4", vehicle="copter", speedup=1.0, ekf_delay_s=1.0) as sim:
        with MavlinkLink.open(MavlinkConfig(connection=f"tcp:127.0.0.1:{tcp_port(sim)}"), "copter") as link:
            st = link.wait_connected(10.0)
            assert st.autopilot == "px4" and st.mode == "AUTO.LOITER"
            assert link.profile.guided_mode == "OFFBOARD"
            report = link.wait_streams(20.0)
            assert report.requests["ESTIMATOR_STATUS"].accepted_hz == pytest.approx(2.0)
            assert "EKF_STATUS_REPORT" not in report.requests
            # the onboard instance's unread default streams are stopped (ATTITUDE was 100 Hz)
            streams = sim.server.links.active_links()[0].streams
            assert streams[30][0] == 0.0 and streams[331][0] == 0.0
            link.wait_for(lambda s: s.ekf_ok and s.home is not None and s.position_ned_m is not None, 20.0)
            link.arm()
            link.takeoff(3.0)  # param7 = home AMSL + 3 m for PX4
            link.wait_for(lambda s: s.mode == "AUTO.LOITER" and s.position_ned_m[2] < -2.8, 30.0)
            assert -sim.truth().position_ned_m[2] == pytest.approx(3.0, abs=0.3)
            stream(link, sim, 1.0, (0.0, 0.0, -3.0))
            # the stream goes on while set_mode waits for the HEARTBEAT to show OFFBOARD (as the
            # daemon's control loop streams while its mission stage switches modes)
            t = threading.Thread(target=stream, args=(link, sim, 7.0, (3.0, 0.0, -3.0)))
            t.start()
            link.set_mode("OFFBOARD")
            t.join()
            assert sim.autopilot.px4_mode == "OFFBOARD"
            assert sim.truth().position_ned_m == pytest.approx([3.0, 0.0, -3.0], abs=0.3)
            link.hold()  # out of OFFBOARD before the stream stops: no failsafe
            assert link.state.mode == "AUTO.LOITER"
            t_stop = sim.boot_s
            link.wait_for(lambda s: sim.boot_s > t_stop + 2.0, 10.0)
            assert sim.autopilot.px4_mode == "AUTO.LOITER"
            assert not any("offboard setpoints lost" in str(p) for _, kind, p in sim.autopilot.history)
        assert sim.error is None
