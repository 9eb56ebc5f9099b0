"""Simulated camera: sensor + frame server + the daemon's sim source over loopback, lockstep, faults,
the control socket, the truth judge, and follow mode against the simulated vehicle's SIM_STATE."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from netutil import wait_until

from companion.io import framestream as fs
from companion.io.camera import SimStreamSource
from sitl.camera.follow import TruthJudge, static_truth
from sitl.camera.render import CameraModel, Renderer
from sitl.camera.server import CameraControlServer, CameraSensor, FrameServer
from sitl.emulator import DepthNetworkEmulator, abs_rel_after_alignment
from sitl.truth import VehicleTruth
from sitl.world import generate_world

REPO = Path(__file__).resolve().parents[2]
CAM = CameraModel(width=160, height=120, rate_hz=10.0)
K = CAM.intrinsics()


@pytest.fixture(scope="module")
def world():
    return generate_world(scenario="forest", difficulty="medium", seed=0)


@pytest.fixture(scope="module")
def renderer(world):
    r = Renderer(world, K)
    r.render(np.eye(4))  # the first call compiles the ray caster (minutes on a cold cache): do it before any wait
    return r


def _truth(world, boot_s: float) -> VehicleTruth:
    return static_truth(world, boot_s)


def _wait(pred, timeout_s: float = 10.0) -> bool:
    return wait_until(pred, timeout_s)


class Rig:
    """A started frame server + sensor + connected daemon-side source."""

    def __init__(self, renderer, *, lockstep: bool = False, source_kw=None, **sensor_kw):
        self.server = FrameServer("127.0.0.1", 0).start()
        self.sensor = CameraSensor(renderer, K, CAM.T_body_cam(), self.server, rate_hz=CAM.rate_hz,
                                   lockstep=lockstep, **sensor_kw)
        kw = dict(stall_timeout_s=0.5, reconnect_initial_s=0.05, reconnect_max_s=0.2, queue_size=64)
        kw.update(source_kw or {})
        self.source = SimStreamSource(self.server.uri, CAM.T_body_cam(), lockstep=lockstep, **kw)
        self.source.open()
        assert self.server.wait_for_clients(1)

    def close(self) -> None:
        self.source.close()
        self.sensor.close()


def _run_physics(sensor: CameraSensor, world, t0: float, t1: float, dt: float = 1 / 400) -> None:
    for k in range(int(round((t1 - t0) / dt))):
        sensor.step(_truth(world, t0 + k * dt))


def _step_read(rig: Rig, world, boot_s: float):
    """One lockstep step (which blocks until the ack) with the daemon reading meanwhile."""
    t = threading.Thread(target=rig.sensor.step, args=(_truth(world, boot_s),), daemon=True)
    t.start()
    f = rig.source.read(timeout_s=10.0)
    t.join(10.0)
    assert not t.is_alive()
    return f


def test_frames_follow_the_rate_with_boot_stamps_and_emulator_attachment(world, renderer) -> None:
    rig = Rig(renderer, lockstep=True, emulator=DepthNetworkEmulator(seed=0))
    try:
        # 400 Hz physics, 10 Hz camera -> 5 frames; the physics waits for each ack
        t = threading.Thread(target=_run_physics, args=(rig.sensor, world, 5.0, 5.5), daemon=True)
        t.start()
        frames = [rig.source.read(timeout_s=10.0) for _ in range(5)]
        t.join(10.0)
        assert all(f is not None for f in frames)
        assert rig.source.read(timeout_s=0.05) is None
        assert rig.sensor.stats.ack_timeouts == 0
        np.testing.assert_allclose([f.capture_boot_s for f in frames], 5.0 + 0.1 * np.arange(5), atol=1e-5)
        assert [f.frame_no for f in frames] == list(range(5))
        f = frames[2]
        assert f.intrinsics.width == 160 and f.intrinsics.fx == pytest.approx(K.fx, rel=1e-6)
        assert set(f.attachments) == {fs.ATTACH_EMULATOR_INV_DEPTH}  # no truth depth unless asked
        # the image and the emulator output show the view from the true pose
        T_world_cam = static_truth(world, 0.0).T_world_body @ CAM.T_body_cam()
        truth = renderer.render(T_world_cam)
        assert np.abs(f.image.astype(int) - truth.bgr.astype(int)).mean() < 6.0  # only sensor noise differs
        assert abs_rel_after_alignment(f.attachments[fs.ATTACH_EMULATOR_INV_DEPTH], truth.depth_m) < 0.12
    finally:
        rig.close()


def test_oracle_depth_only_when_asked(world, renderer) -> None:
    rig = Rig(renderer, lockstep=True, emulator=None, attach_oracle=True)
    try:
        f = _step_read(rig, world, 1.0)
        assert f is not None and set(f.attachments) == {fs.ATTACH_ORACLE_DEPTH}
        T_world_cam = static_truth(world, 0.0).T_world_body @ CAM.T_body_cam()
        np.testing.assert_array_equal(f.attachments[fs.ATTACH_ORACLE_DEPTH], renderer.render(T_world_cam).depth_m)
    finally:
        rig.close()


def test_lockstep_step_waits_for_the_ack(world, renderer) -> None:
    rig = Rig(renderer, lockstep=True, ack_timeout_s=30.0)
    try:
        t = threading.Thread(target=rig.sensor.step, args=(_truth(world, 2.0),), daemon=True)
        t.start()
        assert _wait(lambda: rig.sensor.stats.frames_sent == 1)
        assert t.is_alive()  # sent, but blocked until the daemon consumes the frame
        assert rig.source.read(timeout_s=10.0) is not None
        t.join(10.0)
        assert not t.is_alive() and rig.sensor.stats.ack_timeouts == 0
    finally:
        rig.close()


def test_two_clients_get_every_frame_and_only_lockstep_ones_are_waited_for(world, renderer) -> None:
    rig = Rig(renderer, lockstep=True, ack_timeout_s=30.0)  # rig.source declares lockstep
    viewer = SimStreamSource(rig.server.uri, CAM.T_body_cam())  # a second, free-running client
    viewer.open()
    try:
        assert rig.server.wait_for_clients(2)
        f1 = _step_read(rig, world, 3.0)  # returns once the lockstep client read, whatever the viewer does
        f2 = viewer.read(timeout_s=10.0)
        assert f1 is not None and f2 is not None and f1.frame_no == f2.frame_no == 0
        np.testing.assert_array_equal(f1.image, f2.image)
        assert rig.sensor.stats.ack_timeouts == 0
    finally:
        viewer.close()
        rig.close()


def test_lockstep_gives_up_after_the_ack_timeout(world, renderer) -> None:
    rig = Rig(renderer, lockstep=True, ack_timeout_s=0.2)
    try:
        rig.sensor.step(_truth(world, 2.0))  # nobody reads: returns after the timeout
        assert rig.sensor.stats.ack_timeouts == 1
    finally:
        rig.close()


def test_faults_frozen_dropped_loss_and_exposure(world, renderer) -> None:
    rig = Rig(renderer, lockstep=True, source_kw={"frozen_after_frames": 3})
    try:
        s, src = rig.sensor, rig.source
        normal = _step_read(rig, world, 0.0)
        # frozen: the same image with new numbers and stamps
        s.set_faults(frozen=True)
        frozen = [_step_read(rig, world, 0.1 * k) for k in range(1, 4)]
        assert all(np.array_equal(f.image, normal.image) for f in frozen)
        assert [f.frame_no for f in frozen] == [1, 2, 3]
        np.testing.assert_allclose([f.capture_boot_s for f in frozen], [0.1, 0.2, 0.3], atol=1e-6)
        assert src.health().frozen
        s.set_faults(frozen=False)
        # dropped: frame numbers are used up, so the daemon sees the gap
        s.set_faults(drop_prob=1.0)
        s.step(_truth(world, 0.4))
        s.step(_truth(world, 0.5))
        s.set_faults(drop_prob=0.0)
        f = _step_read(rig, world, 0.6)
        assert f.frame_no == 6 and s.stats.frames_dropped_fault == 2
        assert src.health().dropped == 2 and not src.health().frozen
        # exposure blow-out
        s.set_faults(exposure_gain=8.0)
        bright = _step_read(rig, world, 0.7)
        assert np.mean(bright.image >= 250) > 0.5 > np.mean(normal.image >= 250)
        s.set_faults(exposure_gain=1.0)
        # stream loss: the daemon sees the disconnection, then reconnects
        s.set_faults(stream_loss=True)
        assert _wait(lambda: not src.health().connected)
        s.step(_truth(world, 0.8))  # nobody connected: nothing sent
        s.set_faults(stream_loss=False)
        assert _wait(lambda: src.health().connected and src.health().reconnects == 1)
        assert rig.server.wait_for_clients(1)
        f = _step_read(rig, world, 0.9)
        assert f is not None and f.capture_boot_s == pytest.approx(0.9)
    finally:
        rig.close()


def test_control_socket(world, renderer) -> None:
    rig = Rig(renderer, emulator=DepthNetworkEmulator(seed=0))
    ctl = CameraControlServer(rig.sensor).start()
    try:
        with socket.create_connection(("127.0.0.1", ctl.port), timeout=5) as c:
            f = c.makefile("rwb")

            def ask(obj) -> dict:
                f.write((json.dumps(obj) if not isinstance(obj, str) else obj).encode() + b"\n")
                f.flush()
                return json.loads(f.readline())

            r = ask({"faults": {"frozen": True, "exposure_gain": 6.0}})
            assert r["ok"] and r["faults"]["frozen"] and r["faults"]["exposure_gain"] == 6.0
            assert rig.sensor.faults.frozen
            assert ask({"faults": {"drop_prob": 3}}) == {"ok": False, "error": "drop_prob must be in [0, 1], got 3"}
            assert "unknown camera fault" in ask({"faults": {"smoke": True}})["error"]
            assert "unknown request key" in ask({"reboot": 1})["error"]
            assert "not JSON" in ask("{oops")["error"]
            a0 = rig.sensor.emulator.affine[0]
            assert ask({"emulator_jump": {"scale_factor": 3.0, "shift_rel": 0.0}})["ok"]
            rig.sensor.emulator.process(np.full((4, 4), 5.0, np.float32))
            assert rig.sensor.emulator.affine[0] / a0 == pytest.approx(3.0, rel=0.05)
            st = ask({"status": True})
            assert st["ok"] and st["clients"] == 1 and "frames_sent" in st["stats"]
    finally:
        ctl.close()
        rig.close()


def test_truth_judge_counts_collisions_and_path(world) -> None:
    tree = max(world.trees, key=lambda t: t.radius_m)
    judge = TruthJudge(world, radius_m=0.35, goal_radius_m=1.0)
    # a straight 20 m walk east through the trunk, then a jump next to the goal
    ns = np.full(201, tree.north_m)
    es = tree.east_m - 10.0 + 0.1 * np.arange(201)
    for n, e in zip(ns, es):
        judge.update(float(n), float(e), 0.0)
    assert judge.collisions >= 1
    assert judge.min_clearance_m < -tree.radius_m + 0.05  # the centre passed through the trunk
    assert judge.path_length_m == pytest.approx(20.0, abs=1e-6)
    assert not judge.reached_goal
    g = world.goal_ne_m
    judge.update(float(g[0]) + 0.5, float(g[1]), 0.0)
    assert judge.reached_goal
    s = judge.summary()
    assert set(s) >= {"collisions", "min_clearance_m", "path_length_m", "reached_goal"}
    # a clear spot gives no collision
    j2 = TruthJudge(world, radius_m=0.35)
    n0, e0 = world.start_ne_m
    j2.update(float(n0), float(e0), 0.0)
    assert j2.collisions == 0 and j2.min_clearance_m == pytest.approx(world.clearance_m(n0, e0) - 0.35)


def _copter_flight(world, judge: TruthJudge, start, end, cruise_m: float = 3.0, rate_hz: float = 20.0,
                   land_speed_m_s: float = 0.5) -> None:
    """Feed ``judge`` a copter's truth: resting 2 s at ``start``, climbing at 1 m/s, flying to ``end``
    at 2 m/s, descending at ``land_speed_m_s`` and resting 2 s there (world NED, on the terrain)."""
    dt = 1.0 / rate_hz

    def at(n, e, h, v):
        judge.update(n, e, float(world.terrain_down_m(n, e)) - h, np.asarray(v, dtype=float))

    n0, e0 = start
    for _ in range(int(2 * rate_hz)):
        at(n0, e0, 0.0, (0, 0, 0))
    for h in np.arange(0.0, cruise_m, 1.0 * dt):
        at(n0, e0, h, (0, 0, -1.0))
    d = np.array(end) - np.array(start)
    steps = max(int(np.linalg.norm(d) / (2.0 * dt)), 1)
    v = np.append(d / (steps * dt), 0.0)
    for k in range(1, steps + 1):
        n, e = np.array(start) + d * k / steps
        at(n, e, cruise_m, v)
    n1, e1 = end
    for h in np.arange(cruise_m, -1e-9, -land_speed_m_s * dt):
        at(n1, e1, max(h, 0.0), (0, 0, land_speed_m_s))
    for _ in range(int(2 * rate_hz)):
        at(n1, e1, 0.0, (0, 0, 0))


def _clear_spot(world, near, radius: float = 1.5):
    """A point near ``near`` with ``radius`` of ground clearance (no trunk, rock, log or hole)."""
    for r in np.arange(0.0, 10.0, 0.25):
        for a in np.linspace(0, 2 * np.pi, 16, endpoint=False):
            n, e = near[0] + r * np.cos(a), near[1] + r * np.sin(a)
            if world.clearance_m(n, e) > radius and world.clearance_m(n, e, float(world.terrain_down_m(n, e)) - 3.0) > radius:
                return float(n), float(e)
    raise AssertionError("no clear spot")


def test_copter_judge_tells_resting_taking_off_and_landing_from_hitting_something(world) -> None:
    """The --follow judge for a copter: resting on its legs, taking off and landing softly are not
    collisions (the ground under it is no obstacle); touching a trunk is, on the ground or in the
    air, and so is a touchdown fast enough to be a crash. The summary says what it counted."""
    start = _clear_spot(world, world.start_ne_m)
    goal = _clear_spot(world, (start[0] + 6.0, start[1]))
    judge = TruthJudge(world, radius_m=0.35, three_d=True)
    _copter_flight(world, judge, start, goal)
    s = judge.summary()
    assert s["collisions"] == 0 and s["min_clearance_m"] > 0, s
    assert (s["takeoffs"], s["touchdowns"], s["hard_touchdowns"], s["obstacle_contacts"]) == (1, 1, 0, 0)
    assert s["ground_samples"] > 60 and "not collisions" in s["counted"]
    # the same flight ending in a fall (4 m/s down) is a crash into the ground
    crash = TruthJudge(world, radius_m=0.35, three_d=True)
    _copter_flight(world, crash, start, goal, land_speed_m_s=4.0)
    c = crash.summary()
    assert c["collisions"] == 1 and c["hard_touchdowns"] == 1 and c["obstacle_contacts"] == 0
    # a copter landing beside a trunk, touching it with its footprint: a collision on the ground
    tree = min(world.trees, key=lambda t: np.hypot(t.north_m - start[0], t.east_m - start[1]))
    beside = (tree.north_m + tree.radius_m + 0.2, tree.east_m)
    trunk = TruthJudge(world, radius_m=0.35, three_d=True)
    _copter_flight(world, trunk, start, beside, cruise_m=1.0)
    t = trunk.summary()
    assert t["obstacle_contacts"] >= 1 and t["collisions"] >= 1 and t["min_clearance_m"] < 0
    # a ground vehicle's judge has no ground phases to tell
    assert "touchdowns" not in TruthJudge(world, radius_m=0.35).summary()


def test_camera_rides_on_the_simulated_vehicle(world, renderer) -> None:
    from sitl.vehicle import Simulator, SimulatorConfig

    sim = Simulator(SimulatorConfig(vehicle="rover", endpoints=[], lockstep=True, ekf_delay_s=0.0))
    rig = Rig(renderer, lockstep=True, emulator=DepthNetworkEmulator(seed=1))
    sim.add_sensor(rig.sensor)
    try:
        got = []
        t = threading.Thread(target=sim.run_for, args=(0.35,), daemon=True)
        t.start()
        while len(got) < 4:
            f = rig.source.read(timeout_s=20.0)
            assert f is not None
            got.append(f)
        t.join(20.0)
        assert not t.is_alive()
        stamps = [f.capture_boot_s for f in got]
        assert np.all(np.diff(stamps) == pytest.approx(0.1, abs=1e-3))
        assert sim.boot_s == pytest.approx(0.35, abs=0.01)
    finally:
        rig.close()


def _drive_north(endpoint: str, speed_m_s: float, duration_s: float) -> None:
    """GUIDED + arm + velocity targets over MAVLink, as a companion would drive the rover."""
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(endpoint, source_system=250, source_component=190)
    try:
        assert m.wait_heartbeat(timeout=10) is not None
        for cmd, p1, p2 in ((176, 1, 15), (400, 1, 0)):  # DO_SET_MODE GUIDED, ARM
            m.mav.command_long_send(1, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0)
            ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=10)
            assert ack is not None and ack.command == cmd and ack.result == 0
        t_end = time.monotonic() + duration_s
        while time.monotonic() < t_end:
            # LOCAL_NED velocity target (rover type_mask 3559), re-sent at 10 Hz
            m.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3559, 0, 0, 0, speed_m_s, 0, 0, 0, 0, 0, 0, 0)
            time.sleep(0.1)
        for _ in range(3):
            m.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3559, 0, 0, 0, 0.0, 0, 0, 0, 0, 0, 0, 0)
    finally:
        m.close()


def test_follow_mode_against_the_simulated_vehicle(tmp_path: Path, world, renderer) -> None:
    from sitl.vehicle import Simulator, SimulatorConfig

    # the renderer fixture compiled (and cached) the ray caster, so the child process starts warm
    sim = Simulator(SimulatorConfig(vehicle="rover", endpoints=["tcpin:127.0.0.1:0"], ekf_delay_s=0.0))
    sim.start()
    endpoint = sim.endpoints[0].replace("tcpin:", "tcp:")
    probe = FrameServer("127.0.0.1", 0).start()
    cam_port = probe.port
    probe.close()
    summary = tmp_path / "summary.json"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl", "camera", "--follow", endpoint,
         "--scenario", "forest", "--difficulty", "medium", "--seed", "0", "--port", str(cam_port),
         "--width", "160", "--height", "120", "--rate-hz", "10", "--summary", str(summary)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=REPO, env=env,
    )
    try:
        line = proc.stdout.readline().decode()
        assert "camera serving" in line, line
        src = SimStreamSource(f"tcp:127.0.0.1:{cam_port}", CAM.T_body_cam(), queue_size=1)
        src.open()
        try:
            f = src.read(timeout_s=60.0)
            assert f is not None
            assert fs.ATTACH_EMULATOR_INV_DEPTH in f.attachments
            assert 0.0 < f.capture_boot_s <= sim.boot_s + 0.2  # the vehicle's boot clock
            assert f.image.shape == (120, 160, 3)
            _drive_north(endpoint, 1.0, 2.0)
            assert _wait(lambda: np.linalg.norm(sim.truth().velocity_ned_m_s) < 1e-3)
            stopped_boot_s = sim.boot_s
            # a frame captured after the stop proves the follower has seen the final position
            assert _wait(lambda: (g := src.read(timeout_s=1.0)) is not None and g.capture_boot_s > stopped_boot_s + 0.1)
        finally:
            src.close()
        final_ned = sim.truth().position_ned_m.copy()
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, out.decode()
    finally:
        if proc.poll() is None:
            proc.kill()
        sim.stop()
    s = json.loads(summary.read_text())
    assert s["end_reason"] == "SIGTERM"
    assert final_ned[0] > 1.0  # the rover did drive north
    # judged in our world: the vehicle's local NED placed at the world's start
    assert s["path_length_m"] == pytest.approx(float(np.hypot(*final_ned[:2])), abs=0.1)
    end_ne = world.start_ne_m + final_ned[:2]
    assert s["final_goal_distance_m"] == pytest.approx(float(np.hypot(*(world.goal_ne_m - end_ne))), abs=0.1)
    assert s["collisions"] == 0 and s["reached_goal"] is False
    assert s["min_clearance_m"] <= world.clearance_m(*world.start_ne_m) - world.vehicle_radius_m + 1e-6
    assert s["samples"] > 0 and s["camera"]["frames_sent"] >= 2


def test_follow_mode_ends_with_the_link(tmp_path: Path, world, renderer) -> None:
    from sitl.vehicle import Simulator, SimulatorConfig

    sim = Simulator(SimulatorConfig(vehicle="rover", endpoints=["tcpin:127.0.0.1:0"], ekf_delay_s=0.0))
    sim.start()
    summary = tmp_path / "s.json"
    stopped = False
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl", "camera", "--follow", sim.endpoints[0].replace("tcpin:", "tcp:"),
         "--port", "0", "--width", "80", "--height", "60", "--summary", str(summary), "-v"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    try:
        for raw in proc.stdout:  # wait until the follower has the first truth
            if b"follow origin" in raw:
                break
        sim.stop()  # the external SITL goes away
        stopped = True
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        if not stopped:
            sim.stop()
    assert proc.returncode == 0, out.decode()
    s = json.loads(summary.read_text())
    assert s["end_reason"].startswith("link ended") and s["samples"] > 0


def test_a_network_that_raises_sends_frames_without_depth_and_the_daemons_backend_says_so(world, renderer) -> None:
    """The emulated network's ``raises`` failure: each frame goes out without its depth output, and
    the daemon's emulator backend raises on it (the perception stage fails, the gate holds on it)."""
    from companion.app import EmulatorBackend
    from companion.errors import ModelError

    rig = Rig(renderer, lockstep=True, emulator=DepthNetworkEmulator(seed=0))
    try:
        rig.sensor.emulator.failures.raises = True
        f = _step_read(rig, world, 0.0)
        assert f is not None and fs.ATTACH_EMULATOR_INV_DEPTH not in f.attachments
        assert rig.sensor.stats.frames_without_depth == 1 and rig.sensor.stats.frames_sent == 1
        with pytest.raises(ModelError, match=f"depth network gave no output for frame {f.frame_no}"):
            EmulatorBackend().infer(f)
        rig.sensor.emulator.failures.raises = False
        f = _step_read(rig, world, 0.1)
        assert f is not None and EmulatorBackend().infer(f).inv_depth.shape == f.image.shape[:2]
    finally:
        rig.close()
