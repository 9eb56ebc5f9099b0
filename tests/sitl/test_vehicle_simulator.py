"""The Simulator API: sensors, lockstep determinism, the truth channel, STATUSTEXT chunking,
geodesy, configuration checks."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.errors import ContractError
from companion.geometry import quat_from_R
from sitl.truth import VehicleTruth
from sitl.vehicle.geo import GeoOrigin
from sitl.vehicle.simulator import Simulator, SimulatorConfig
from sitl.vehicle.testing import MavClient, running_simulator, tcp_port


class Recorder:
    """Records the truth each step; after ``n`` steps blocks (time stops) until released."""

    def __init__(self, n: int, wobble: bool = False) -> None:
        self.n = n
        self.rows: list[np.ndarray] = []
        self.full = threading.Event()
        self.release = threading.Event()
        self.closed = False
        self.wobble = wobble

    def step(self, truth: VehicleTruth) -> None:
        if len(self.rows) < self.n:
            self.rows.append(np.concatenate([[truth.boot_s], truth.position_ned_m, truth.specific_force_m_s2]))
            if self.wobble and len(self.rows) % 97 == 0:
                threading.Event().wait(0.002)  # an uneven consumer; lockstep must not care
            return
        self.full.set()
        self.release.wait(30)

    def close(self) -> None:
        self.closed = True
        self.release.set()


def _lockstep_run(seed: int, wobble: bool) -> tuple[np.ndarray, np.ndarray]:
    sim = Simulator(SimulatorConfig(vehicle="copter", endpoints=["tcpin:127.0.0.1:0"], lockstep=True, seed=seed, ekf_delay_s=1.0))
    sim.run_for(1.1)
    assert sim.autopilot.set_mode(4) == 0 and sim.autopilot.arm(True) == 0 and sim.autopilot.takeoff(4.0) == 0
    rec = Recorder(1600, wobble)
    sim.add_sensor(rec)
    sim.start()
    try:
        assert rec.full.wait(60)
        frozen = sim.sim_s
        assert sim.sim_s == frozen  # blocked in the sensor: time does not move
        imu = sim.imu.accel.copy()
    finally:
        sim.stop()
    assert rec.closed
    return np.array(rec.rows), imu


def test_lockstep_is_deterministic_per_seed_and_waits_for_sensors():
    a, ia = _lockstep_run(11, wobble=False)
    b, ib = _lockstep_run(11, wobble=True)
    c, ic = _lockstep_run(12, wobble=False)
    assert a.shape == (1600, 7)
    np.testing.assert_allclose(np.diff(a[:, 0]), 1.0 / 400.0, atol=1e-12)  # every step seen, none skipped
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ia, ib)
    assert not np.array_equal(ia, ic)
    assert a[-1, 3] < -3.0  # it did take off while recording


def test_sensor_sees_the_same_truth_as_the_api():
    sim = Simulator(SimulatorConfig(vehicle="rover", endpoints=[], ekf_delay_s=1.0))
    seen: list[VehicleTruth] = []

    class S:
        def step(self, truth: VehicleTruth) -> None:
            seen.append(truth)

        def close(self) -> None:
            pass

    sim.add_sensor(S())
    sim.run_for(0.5)
    assert len(seen) == 200
    t = sim.truth()
    assert t.boot_s == seen[-1].boot_s
    np.testing.assert_array_equal(t.T_world_body, seen[-1].T_world_body)


def test_truth_channel_sim_state_and_simstate():
    with running_simulator(vehicle="copter", speedup=8.0, ekf_delay_s=1.0, home=(47.0, 8.0, 400.0)) as sim:
        c = MavClient(f"tcp:127.0.0.1:{tcp_port(sim)}")
        ss = c.wait("SIMSTATE", timeout_s=20)  # unrequested, about 0.5 Hz
        assert (ss.lat, ss.lng) == (470000000, 80000000)
        assert c.set_interval(mavlink.MAVLINK_MSG_ID_SIM_STATE, 10) == 0
        m = c.wait("SIM_STATE")
        assert m.alt == pytest.approx(400.0) and (m.lat_int, m.lon_int) == (470000000, 80000000)
        assert m.zacc == pytest.approx(-9.80665, abs=1e-6)  # truth: noise-free
        q = quat_from_R(sim.truth().R_world_body)
        assert [m.q1, m.q2, m.q3, m.q4] == pytest.approx(list(q), abs=1e-6)
        c.close()


def test_long_statustext_is_chunked():
    with running_simulator(vehicle="rover", speedup=8.0, ekf_delay_s=1.0) as sim:
        c = MavClient(f"tcp:127.0.0.1:{tcp_port(sim)}")
        text = "PreArm: " + "x" * 60 + " end of a long reason"
        sim.autopilot.say(4, text)
        first = c.wait("STATUSTEXT", lambda m: m.text.startswith("PreArm: x"))
        assert first.id != 0 and first.chunk_seq == 0
        parts = [first.text]
        while len("".join(parts)) < len(text):
            parts.append(c.wait("STATUSTEXT", lambda m: m.id == first.id).text)
        assert "".join(parts) == text
        c.close()


def test_geo_roundtrip_and_scale():
    o = GeoOrigin(-35.363262, 149.165237, 584.0)
    lat, lon, alt = o.to_global(100.0, -50.0, -10.0)
    assert alt == 594.0
    n, e, d = o.to_ned(lat, lon, alt)
    assert (n, e, d) == pytest.approx((100.0, -50.0, -10.0), abs=1e-9)
    assert (lat - o.lat_deg) * math.radians(1) * 6378137.0 == pytest.approx(100.0, rel=1e-9)


def test_config_is_checked():
    with pytest.raises(ContractError, match="vehicle"):
        Simulator(SimulatorConfig(vehicle="boat"))
    with pytest.raises(ContractError, match="speedup"):
        Simulator(SimulatorConfig(speedup=0))
    with pytest.raises(ContractError, match="home"):
        Simulator(SimulatorConfig(home=(95.0, 0.0, 0.0)))
    from sitl.vehicle.links import parse_endpoint

    with pytest.raises(ContractError, match="tcpin:HOST:PORT"):
        parse_endpoint("serial:/dev/ttyUSB0")
    assert parse_endpoint("udpout:127.0.0.1:14550") == ("udpout", "127.0.0.1", 14550)


def test_time_starts_with_the_first_client_when_asked():
    sim = Simulator(SimulatorConfig(vehicle="copter", endpoints=["tcpin:127.0.0.1:0"], speedup=8.0, wait_for_client=True))
    sim.start()
    try:
        assert sim.steps == 0
        c = MavClient(f"tcp:127.0.0.1:{tcp_port(sim)}")
        c.set_interval(mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 10)
        first = c.wait("SYSTEM_TIME")
        assert first.time_boot_ms < 1000  # the clock began at the connection
        c.close()
    finally:
        sim.stop()


def test_rover_drives_up_a_hill_on_the_terrain():
    terrain = lambda n, e: -0.1 * n - 0.05 * math.sin(0.3 * e)  # noqa: E731
    sim = Simulator(SimulatorConfig(vehicle="rover", endpoints=[], ekf_delay_s=1.0), terrain=terrain)
    sim.run_for(1.1)
    a = sim.autopilot
    assert a.set_mode(15) == 0 and a.arm(True) == 0
    from sitl.vehicle import guidance as gd

    t = gd.resolve_local_target("rover", 1, 3580, (20.0, 5.0, 0.0), (0, 0, 0), (0, 0, 0), 0.0, 0.0, a.est_pos(), a.yaw(), a.boot_s)
    assert not isinstance(t, str) and a.set_target(t)
    assert sim.run_until(lambda s: any(k == "statustext" and p[1] == "Reached destination" for _, k, p in s.autopilot.history), 60.0)
    tr = sim.truth()
    assert tr.position_ned_m[2] == pytest.approx(terrain(tr.position_ned_m[0], tr.position_ned_m[1]), abs=1e-9)
    # at rest on the slope, body z is the downward terrain normal and the IMU feels -g along it
    sim.run_for(2.0)
    tr = sim.truth()
    np.testing.assert_allclose(tr.specific_force_m_s2, tr.R_world_body.T @ np.array([0.0, 0.0, -9.80665]), atol=1e-6)
    assert tr.R_world_body[2, 2] < 0.999  # tilted by the slope


def test_cli_rejects_a_bad_endpoint(capsys):
    from sitl.vehicle.main import main

    assert main(["--mavlink", "serial:/dev/ttyUSB0:57600"]) == 2
    assert "tcpin:HOST:PORT" in capsys.readouterr().err
