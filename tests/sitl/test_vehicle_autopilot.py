"""The simulated autopilot without sockets: EKF start-up, arming, GUIDED semantics, timeouts,
takeoff/land/RTL, AUTO missions, determinism. Stepped in the test's thread (``run_for``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.vehicle import guidance as gd
from sitl.vehicle.autopilot import ACCEPTED, DENIED, FAILED, LANDED_IN_AIR, LANDED_ON_GROUND, UNSUPPORTED
from sitl.vehicle.mission import MissionItem
from sitl.vehicle.simulator import Simulator, SimulatorConfig


def make(vehicle: str, **kw) -> Simulator:
    return Simulator(SimulatorConfig(vehicle=vehicle, endpoints=[], ekf_delay_s=kw.pop("ekf_delay_s", 1.0), **kw))


def texts(sim: Simulator) -> list[str]:
    return [p[1] for _, k, p in sim.autopilot.history if k == "statustext"]


def ready_and_armed(sim: Simulator, mode: int) -> None:
    sim.run_for(1.1)
    assert sim.autopilot.set_mode(mode) == ACCEPTED
    assert sim.autopilot.arm(True) == ACCEPTED


def local_target(sim: Simulator, frame: int, mask: int, pos=(0, 0, 0), vel=(0, 0, 0), acc=(0, 0, 0), yaw=0.0, yaw_rate=0.0):
    a = sim.autopilot
    t = gd.resolve_local_target(sim.config.vehicle, frame, mask, pos, vel, acc, yaw, yaw_rate, a.est_pos(), a.yaw(), a.boot_s)
    assert not isinstance(t, str), t
    return t


# ---------------------------------------------------------------- type_mask semantics (pure)
@pytest.mark.parametrize(
    "mask, kind, has_yaw, has_rate",
    [(3576, "pos", False, False), (3527, "vel", False, False), (3135, "accel", False, False), (3520, "posvel", False, False),
     (3072, "posvel", False, False), (2552, "pos", True, False), (2496, "posvel", True, False), (2503, "vel", True, False),
     (2559, "yaw_only", True, False), (1535, "yaw_only", False, True)],
)
def test_copter_type_masks_from_the_notes(mask, kind, has_yaw, has_rate):
    t = gd.resolve_local_target("copter", 1, mask, (1, 2, -3), (0.5, 0, 0), (0.1, 0, 0), 1.0, 0.2, (0, 0, 0), 0.0, 0.0)
    assert not isinstance(t, str)
    assert t.kind == kind
    assert (t.yaw_rad is not None) == has_yaw
    assert (t.yaw_rate_rad_s is not None) == has_rate
    if kind == "posvel" and mask == 3072:
        assert t.acc == (0.1, 0, 0)


@pytest.mark.parametrize(
    "mask, kind", [(3580, "pos"), (3559, "heading_speed"), (2535, "heading_speed"), (1511, "turnrate_speed")],
)
def test_rover_type_masks_from_the_notes(mask, kind):
    t = gd.resolve_local_target("rover", 1, mask, (10, 5, 99), (1.0, 1.0, 0), (0, 0, 0), 0.5, 0.3, (0, 0, 0), 0.0, 0.0)
    assert not isinstance(t, str)
    assert t.kind == kind
    if mask == 3580:  # a position wins; rover ignores z
        assert t.pos == (10, 5, 0.0)
    if mask == 3559:  # velocity only: heading along the vector, speed its length
        assert t.yaw_rad == pytest.approx(math.pi / 4) and t.speed_m_s == pytest.approx(math.sqrt(2))
    if mask == 2535:
        assert t.yaw_rad == pytest.approx(0.5)
    if mask == 1511:
        assert t.yaw_rate_rad_s == pytest.approx(0.3) and t.speed_m_s == pytest.approx(math.sqrt(2))


def test_local_frames_known_answers():
    cur, yaw = (10.0, 20.0, -5.0), math.pi / 2  # facing east
    args = dict(vel=(1.0, 0.0, 0.0), acc=(0, 0, 0), yaw_rad=0.0, yaw_rate_rad_s=0.0, current_pos=cur, current_yaw_rad=yaw, stamp_s=0.0)
    f1 = gd.resolve_local_target("copter", 1, 3520, pos=(1.0, 2.0, -3.0), **args)
    f7 = gd.resolve_local_target("copter", 7, 3520, pos=(1.0, 2.0, -3.0), **args)
    f8 = gd.resolve_local_target("copter", 8, 3520, pos=(1.0, 2.0, -3.0), **args)
    f9 = gd.resolve_local_target("copter", 9, 3520, pos=(1.0, 2.0, -3.0), **args)
    assert f1.pos == (1.0, 2.0, -3.0) and f1.vel == (1.0, 0.0, 0.0)
    assert f7.pos == (11.0, 22.0, -8.0) and f7.vel == (1.0, 0.0, 0.0)
    # BODY_NED: position from the origin, velocity along the heading (east)
    assert f8.pos == (1.0, 2.0, -3.0)
    np.testing.assert_allclose(f8.vel, (0.0, 1.0, 0.0), atol=1e-12)
    # BODY_OFFSET_NED: 1 m forward (east) and 2 m right (south) of the current position
    np.testing.assert_allclose(f9.pos, (10.0 - 2.0, 21.0, -8.0), atol=1e-12)
    assert isinstance(gd.resolve_local_target("copter", 3, 3576, pos=(0, 0, 0), **args), str)
    assert isinstance(gd.resolve_local_target("copter", 1, 3576, pos=(math.nan, 0, 0), **args), str)
    # NaN in an ignored field is fine (many GCSs send NaN for unused fields)
    assert not isinstance(gd.resolve_local_target("copter", 1, 3576, pos=(1, 2, 3), vel=(math.nan,) * 3, acc=(0, 0, 0), yaw_rad=math.nan,
                                                  yaw_rate_rad_s=0.0, current_pos=cur, current_yaw_rad=0.0, stamp_s=0.0), str)


# ---------------------------------------------------------------- EKF start-up and arming
def test_ekf_phases_and_arm_refusal():
    sim = make("copter", ekf_delay_s=2.0)
    a = sim.autopilot
    sim.run_for(0.05)
    assert a.ekf_flags() & 1024  # uninitialised
    assert a.set_mode(4) == ACCEPTED  # GUIDED accepted while disarmed even before the EKF is ready
    assert a.arm(True) == FAILED
    assert any(t.startswith("Arm: ") for t in texts(sim))
    sim.run_for(0.96)  # just past 1.0 s: origin at half the delay
    assert a.origin_set and a.home is not None and (a.ekf_flags() & 0x33F) != 0x33F
    assert a.arm(True) == FAILED
    sim.run_for(1.01)
    assert a.ekf_flags() == 0x33F
    assert a.arm(True) == ACCEPTED and a.armed
    assert a.set_mode(123) == FAILED  # no such mode


def test_copter_refuses_to_arm_in_land_and_disarm_in_flight():
    sim = make("copter")
    sim.run_for(1.1)
    a = sim.autopilot
    assert a.set_mode(9) == ACCEPTED
    assert a.arm(True) == FAILED and "Arm: Mode not armable" in texts(sim)
    assert a.set_mode(4) == ACCEPTED and a.arm(True) == ACCEPTED
    assert a.takeoff(3.0) == ACCEPTED
    sim.run_for(4.0)
    assert a.arm(False) == FAILED and a.armed
    assert a.takeoff(math.nan) == DENIED


# ---------------------------------------------------------------- copter GUIDED
def test_copter_takeoff_position_target_is_held_and_land_disarms():
    sim = make("copter")
    ready_and_armed(sim, 4)
    a = sim.autopilot
    assert a.takeoff(5.0) == ACCEPTED
    assert sim.run_until(lambda s: s.autopilot.landed_state == LANDED_IN_AIR, 10.0)
    assert sim.truth().position_ned_m[2] == pytest.approx(-5.0, abs=0.2)
    assert a.set_target(local_target(sim, 1, 3576, pos=(20.0, -10.0, -8.0)))
    sim.run_for(20.0)  # far beyond GUID_TIMEOUT: a position target never times out
    np.testing.assert_allclose(sim.truth().position_ned_m, (20.0, -10.0, -8.0), atol=0.05)
    assert a.set_mode(9) == ACCEPTED
    assert sim.run_until(lambda s: not s.autopilot.armed, 30.0)
    assert a.landed_state == LANDED_ON_GROUND
    np.testing.assert_allclose(sim.truth().position_ned_m, (20.0, -10.0, 0.0), atol=0.1)


def test_copter_velocity_target_times_out_after_guid_timeout():
    sim = make("copter")
    ready_and_armed(sim, 4)
    a = sim.autopilot
    a.takeoff(5.0)
    sim.run_until(lambda s: s.autopilot.landed_state == LANDED_IN_AIR, 10.0)
    x0 = float(sim.truth().position_ned_m[0])
    assert a.set_target(local_target(sim, 1, 3527, vel=(2.0, 0.0, 0.0)))
    sim.run_for(2.5)
    assert sim.truth().velocity_ned_m_s[0] == pytest.approx(2.0, abs=0.05)  # still moving before the timeout
    sim.run_for(6.0)
    v = sim.truth().velocity_ned_m_s
    assert np.linalg.norm(v) < 0.02  # stopped
    travelled = float(sim.truth().position_ned_m[0]) - x0
    # about 3 s at up to 2 m/s plus the braking distance; far less than 8.5 s of flight would give
    assert 4.5 < travelled < 8.0


def test_copter_yaw_targets_and_body_frame_velocity():
    sim = make("copter")
    ready_and_armed(sim, 4)
    a = sim.autopilot
    a.takeoff(4.0)
    sim.run_until(lambda s: s.autopilot.landed_state == LANDED_IN_AIR, 10.0)
    assert a.set_target(local_target(sim, 1, 2559, yaw=math.pi / 2))  # yaw only: hold position, turn east
    p0 = sim.truth().position_ned_m.copy()
    sim.run_for(4.0)
    assert a.yaw() == pytest.approx(math.pi / 2, abs=0.01)
    np.testing.assert_allclose(sim.truth().position_ned_m, p0, atol=0.05)
    assert a.set_target(local_target(sim, 8, 3527, vel=(1.0, 0.0, 0.0)))  # BODY_NED forward = east now
    sim.run_for(2.0)
    v = sim.truth().velocity_ned_m_s
    assert v[1] == pytest.approx(1.0, abs=0.05) and abs(v[0]) < 0.05


def test_guided_ignored_when_not_guided_or_landed():
    sim = make("copter")
    ready_and_armed(sim, 5)  # LOITER
    a = sim.autopilot
    assert not a.set_target(local_target(sim, 1, 3576, pos=(5, 0, -5)))
    a.set_mode(4)
    assert not a.set_target(local_target(sim, 1, 3576, pos=(5, 0, -5)))  # landed: needs a takeoff first
    sim.run_for(2.0)
    assert sim.truth().position_ned_m[2] == 0.0


def test_copter_rtl_returns_home_and_lands():
    sim = make("copter")
    ready_and_armed(sim, 4)
    a = sim.autopilot
    a.params.set("RTL_ALT", 800)
    a.takeoff(5.0)
    sim.run_until(lambda s: s.autopilot.landed_state == LANDED_IN_AIR, 10.0)
    a.set_target(local_target(sim, 1, 3576, pos=(15.0, 5.0, -5.0)))
    sim.run_for(10.0)
    assert a.set_mode(6) == ACCEPTED
    peak = []
    assert sim.run_until(lambda s: (peak.append(-s.truth().position_ned_m[2]) or False) or not s.autopilot.armed, 60.0)
    assert max(peak) == pytest.approx(8.0, abs=0.3)  # climbed to RTL_ALT first
    np.testing.assert_allclose(sim.truth().position_ned_m, (0.0, 0.0, 0.0), atol=0.5)


# ---------------------------------------------------------------- rover GUIDED
def test_rover_velocity_target_stops_after_3s_with_statustext():
    sim = make("rover")
    ready_and_armed(sim, 15)
    a = sim.autopilot
    assert a.set_target(local_target(sim, 1, 3559, vel=(1.0, 0.0, 0.0)))
    sim.run_for(2.5)
    assert sim.truth().velocity_ned_m_s[0] == pytest.approx(1.0, abs=0.01)
    sim.run_for(3.0)
    assert abs(a.model.speed_m_s) < 1e-9
    assert "target not received last 3secs, stopping" in texts(sim)


def test_rover_position_target_within_wp_radius():
    sim = make("rover")
    ready_and_armed(sim, 15)
    a = sim.autopilot
    assert a.set_target(local_target(sim, 1, 3580, pos=(0.0, 12.0, 0.0)))  # east, needs a turn
    assert sim.run_until(lambda s: "Reached destination" in texts(s), 40.0)
    sim.run_for(3.0)
    p = sim.truth().position_ned_m
    assert math.hypot(p[0], p[1] - 12.0) < a.params.get("WP_RADIUS") + 0.5
    assert abs(a.model.speed_m_s) < 1e-9
    assert a.takeoff(3.0) == UNSUPPORTED


# ---------------------------------------------------------------- AUTO
def _item(seq, cmd, sim, n=0.0, e=0.0, alt=0.0, frame=3, p1=0.0):
    lat, lon, _ = sim.origin.to_global(n, e, 0.0)
    x, y = (int(round(lat * 1e7)), int(round(lon * 1e7))) if (n or e) else (0, 0)
    return MissionItem(seq, frame, cmd, 0, 1, p1, 0.0, 0.0, 0.0, x, y, alt)


def test_copter_auto_mission_flies_and_lands():
    sim = make("copter")
    items = [_item(0, 16, sim), _item(1, 22, sim, alt=4.0), _item(2, 16, sim, 10.0, 0.0, 4.0), _item(3, 16, sim, 10.0, 10.0, 6.0),
             _item(4, 21, sim, 10.0, 10.0, 0.0)]
    sim.server.mission.lists[0] = items
    sim.run_for(1.1)
    a = sim.autopilot
    assert a.set_mode(3) == ACCEPTED and a.arm(True) == ACCEPTED
    assert sim.run_until(lambda s: not s.autopilot.armed, 90.0)
    reached = [p for _, k, p in a.history if k == "item_reached"]
    assert reached == [1, 2, 3, 4]
    np.testing.assert_allclose(sim.truth().position_ned_m, (10.0, 10.0, 0.0), atol=1.0)


def test_rover_auto_mission_ends_in_hold():
    sim = make("rover")
    sim.server.mission.lists[0] = [_item(0, 16, sim), _item(1, 16, sim, 15.0, 0.0), _item(2, 16, sim, 15.0, 15.0)]
    sim.run_for(1.1)
    a = sim.autopilot
    assert a.set_mode(10) == ACCEPTED and a.arm(True) == ACCEPTED
    assert sim.run_until(lambda s: s.autopilot.mode == "HOLD", 90.0)
    p = sim.truth().position_ned_m
    assert math.hypot(p[0] - 15.0, p[1] - 15.0) < 3.0
    assert "Mission Complete" in texts(sim)


def test_same_seed_same_run():
    def run(seed: int) -> tuple[np.ndarray, np.ndarray]:
        sim = make("copter", seed=seed)
        ready_and_armed(sim, 4)
        sim.autopilot.takeoff(3.0)
        sim.run_for(3.0)
        return sim.truth().position_ned_m, sim.imu.accel.copy()

    p1, i1 = run(5)
    p2, i2 = run(5)
    p3, i3 = run(6)
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(i1, i2)
    assert not np.array_equal(i1, i3)


def test_global_int_targets_and_reposition_frames():
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    sim = make("copter")
    ready_and_armed(sim, 4)
    a = sim.autopilot
    a.takeoff(5.0)
    sim.run_until(lambda s: s.autopilot.landed_state == LANDED_IN_AIR, 10.0)
    lat, lon, _ = sim.origin.to_global(12.0, -7.0, 0.0)
    # relative-to-home altitude 6 m (frame 6), position only
    msg = mavlink.MAVLink_set_position_target_global_int_message(0, 1, 1, 6, 3576, int(round(lat * 1e7)), int(round(lon * 1e7)), 6.0,
                                                                 0, 0, 0, 0, 0, 0, 0, 0)
    msg._header = mavlink.MAVLink_header(msg.id, srcSystem=255, srcComponent=190)
    sim.server.handle(None, msg)  # type: ignore[arg-type]
    sim.run_for(15.0)
    np.testing.assert_allclose(sim.truth().position_ned_m, (12.0, -7.0, -6.0), atol=0.05)
    # DO_REPOSITION with an AMSL altitude (frame 5): 590 m = 6 m above the 584 m origin
    lat2, lon2, _ = sim.origin.to_global(-5.0, 4.0, 0.0)
    cmd = mavlink.MAVLink_command_int_message(1, 1, 5, 192, 0, 0, -1, 1, 0, math.nan, int(round(lat2 * 1e7)), int(round(lon2 * 1e7)), 590.0)
    cmd._header = mavlink.MAVLink_header(cmd.id, srcSystem=255, srcComponent=190)
    assert sim.server._reposition(cmd) == ACCEPTED
    sim.run_for(15.0)
    np.testing.assert_allclose(sim.truth().position_ned_m, (-5.0, 4.0, -6.0), atol=0.05)


def test_downward_rangefinder_reads_height_above_the_terrain_only_when_fitted():
    from sitl.vehicle.mavlink_server import DISTANCE_SENSOR

    bare = make("copter")
    assert not bare.server.build_supported(DISTANCE_SENSOR) and bare.rangefinder_m() is None
    # terrain rising 0.1 m per metre north: 1 m higher at 10 m north of home
    sim = Simulator(SimulatorConfig(vehicle="copter", endpoints=[], ekf_delay_s=1.0, rangefinder_max_m=20.0,
                                    rangefinder_noise_m=0.0), terrain=lambda n, e: -0.1 * n)
    ready_and_armed(sim, 4)
    a = sim.autopilot
    assert a.takeoff(5.0) == ACCEPTED
    assert sim.run_until(lambda s: s.autopilot.landed_state == LANDED_IN_AIR, 10.0)
    assert a.set_target(local_target(sim, 1, 3576, pos=(10.0, 0.0, -5.0)))
    sim.run_for(15.0)
    msg = sim.server.build(DISTANCE_SENSOR)
    assert msg.orientation == 25 and msg.min_distance == 20 and msg.max_distance == 2000
    # 5 m above home is 4 m above the ground there
    assert msg.current_distance == pytest.approx(400, abs=3)


def test_odometry_is_kept_in_the_frames_ardupilot_takes_and_dropped_in_others():
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    sim = make("rover")
    nan = float("nan")
    cov = [0.01] * 21

    def odometry(frame_id: int, child_frame_id: int):
        m = mavlink.MAVLink_odometry_message(1_000_000, frame_id, child_frame_id, 1.0, 2.0, -0.5, [1.0, 0, 0, 0],
                                             0.5, 0, 0, nan, nan, nan, cov, [nan] + [0.0] * 20, 2, 3, 77)
        m._header = mavlink.MAVLink_header(m.id, srcSystem=1, srcComponent=191)
        return m

    ignored = sim.server.ignored
    sim.server.handle(None, odometry(mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_BODY_FRD))  # type: ignore[arg-type]
    sim.server.handle(None, odometry(mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD))  # type: ignore[arg-type]
    assert [r[1:] for r in sim.server.received_odometry] == [(1.0, 2.0, -0.5, 77, 2)]
    assert sim.server.ignored == ignored + 1
