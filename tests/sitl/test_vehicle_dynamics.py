"""Vehicle dynamics and IMU model: analytic cases, agreement between code paths, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.geometry import euler_from_R
from sitl.vehicle.dynamics import GRAVITY_M_S2, CopterModel, RoverModel
from sitl.vehicle.imu import ImuModel, ImuNoiseConfig

DT = 1.0 / 400.0
G_NED = np.array([0.0, 0.0, GRAVITY_M_S2])


def test_rover_flat_fast_path_agrees_with_terrain_path():
    fast = RoverModel()
    general = RoverModel(terrain=lambda n, e: 0.0)
    for k in range(1200):
        cmd = (2.0, 0.6 * math.sin(k * DT))
        a = fast.step(DT, *cmd)
        b = general.step(DT, *cmd)
        if k > 2:  # the finite-difference path needs two steps of history
            np.testing.assert_allclose(a.position_ned_m, b.position_ned_m, atol=1e-9)
            np.testing.assert_allclose(a.velocity_ned_m_s, b.velocity_ned_m_s, atol=2e-3)
            np.testing.assert_allclose(a.gyro_rad_s, b.gyro_rad_s, atol=1e-6)
            np.testing.assert_allclose(a.specific_force_m_s2, b.specific_force_m_s2, atol=0.05)


def test_rover_limits_accel_speed_and_turning_radius():
    r = RoverModel()
    r.limits.accel_m_s2 = 1.0
    r.limits.turn_radius_m = 2.0
    speeds = []
    for _ in range(400):  # 1 s at full demand
        r.step(DT, 10.0, 5.0)
        speeds.append(r.speed_m_s)
        # a car turns no tighter than its radius
        assert abs(r.yaw_rate_rad_s) <= r.speed_m_s / 2.0 + 1e-12
    assert speeds[-1] == pytest.approx(1.0, abs=1e-9)  # 1 m/s^2 for 1 s
    for _ in range(4000):
        r.step(DT, 10.0, 0.0)
    assert r.speed_m_s == pytest.approx(r.limits.max_speed_m_s)
    # no turning on the spot
    r2 = RoverModel()
    r2.step(DT, 0.0, 1.0)
    assert r2.yaw_rate_rad_s == 0.0


def test_rover_on_a_slope_follows_it_and_feels_gravity():
    slope = 0.2  # the ground rises 0.2 m per metre north (down decreases)
    terrain = lambda n, e: -slope * n  # noqa: E731
    r = RoverModel(terrain=terrain)
    roll, pitch, _ = euler_from_R(r.state.R_world_body)
    assert pitch == pytest.approx(math.atan(slope), abs=1e-9)  # nose up
    assert roll == pytest.approx(0.0, abs=1e-9)
    for _ in range(3000):  # accelerate then cruise uphill
        s = r.step(DT, 1.5, 0.0)
    assert s.position_ned_m[2] == pytest.approx(terrain(s.position_ned_m[0], 0.0), abs=1e-9)
    # at constant speed the accelerometer reads only the ground reaction: R^T (0, 0, -g)
    np.testing.assert_allclose(s.specific_force_m_s2, s.R_world_body.T @ -G_NED, atol=1e-6)
    # facing east on the same slope it rolls instead: the right (south) side is lower, roll > 0
    r_e = RoverModel(terrain=terrain, yaw_rad=math.pi / 2)
    roll_e, pitch_e, _ = euler_from_R(r_e.state.R_world_body)
    assert pitch_e == pytest.approx(0.0, abs=1e-9)
    assert roll_e == pytest.approx(math.atan(slope), abs=1e-9)


def test_copter_hover_and_attitude_lag():
    c = CopterModel()
    for _ in range(400):
        s = c.step(DT, (0.0, 0.0, -0.5), 0.0, True)
    assert not s.on_ground
    # demand 2 m/s^2 north: the demanded pitch is atan(2 / g) nose down, reached with tau = 0.12 s
    want = -math.atan2(2.0, GRAVITY_M_S2)
    for _ in range(int(0.12 / DT)):
        c.step(DT, (2.0, 0.0, 0.0), 0.0, True)
    assert c.pitch == pytest.approx(want * (1 - math.exp(-1)), rel=0.03)
    for _ in range(800):
        c.step(DT, (2.0, 0.0, 0.0), 0.0, True)
    assert c.pitch == pytest.approx(want, rel=1e-3)


def test_copter_imu_integrates_to_the_true_velocity():
    """World-frame integration of R f + g reproduces the velocity: the IMU is consistent with the motion."""
    c = CopterModel()
    v_int = np.zeros(3)
    prev = c.state
    prev_R, prev_f = prev.R_world_body.copy(), prev.specific_force_m_s2.copy()
    for k in range(2400):
        t = k * DT
        cmd = (1.5 * math.sin(t), 1.0 * math.cos(0.7 * t), -0.8 if t < 3 else 0.3)
        s = c.step(DT, cmd, 0.4, True)
        a_world = s.R_world_body @ s.specific_force_m_s2 + G_NED
        a_prev = prev_R @ prev_f + G_NED
        if k > 0:
            v_int += 0.5 * (a_world + a_prev) * DT
        prev_R, prev_f = s.R_world_body.copy(), s.specific_force_m_s2.copy()
    assert not s.on_ground
    np.testing.assert_allclose(v_int, s.velocity_ned_m_s, atol=0.02)
    # gyro matches the attitude change: integrate body rates and compare yaw
    assert s.gyro_rad_s[2] == pytest.approx(0.4 * math.cos(c.roll) * math.cos(c.pitch), abs=0.05)


def test_copter_lands_on_terrain_and_rests():
    c = CopterModel(terrain=lambda n, e: -2.0)  # ground 2 m above the origin
    assert c.state.position_ned_m[2] == pytest.approx(-2.0)
    for _ in range(400):
        s = c.step(DT, (0.0, 0.0, 3.0), 0.0, True)  # push down
    assert s.on_ground and s.position_ned_m[2] == pytest.approx(-2.0)
    np.testing.assert_allclose(s.specific_force_m_s2, [0.0, 0.0, -GRAVITY_M_S2], atol=1e-9)


def test_imu_noise_and_bias_walk_statistics():
    cfg = ImuNoiseConfig(gyro_bias_init_sigma=0.0, accel_bias_init_sigma=0.0, gyro_bias_walk=0.0, accel_bias_walk=0.0)
    imu = ImuModel(np.random.default_rng(7), cfg)
    g = np.array([[*imu.step(DT, np.zeros(3), -G_NED)[0]] for _ in range(20000)])
    assert np.std(g) == pytest.approx(cfg.gyro_noise_density * math.sqrt(cfg.bandwidth_hz), rel=0.03)
    assert abs(np.mean(g)) < 5e-5
    # bias random walk: variance after T seconds is walk^2 T
    walks = []
    for seed in range(200):
        m = ImuModel(np.random.default_rng(seed), ImuNoiseConfig(gyro_bias_init_sigma=0.0))
        for _ in range(400):
            m.step(DT, np.zeros(3), -G_NED)
        walks.append(m.gyro_bias.copy())
    assert np.var(np.array(walks)) == pytest.approx(ImuNoiseConfig().gyro_bias_walk**2 * 1.0, rel=0.2)


def test_imu_is_deterministic_per_seed():
    a = ImuModel(np.random.default_rng(3))
    b = ImuModel(np.random.default_rng(3))
    c = ImuModel(np.random.default_rng(4))
    for _ in range(50):
        ga, _ = a.step(DT, np.zeros(3), -G_NED)
        gb, _ = b.step(DT, np.zeros(3), -G_NED)
        gc, _ = c.step(DT, np.zeros(3), -G_NED)
    np.testing.assert_array_equal(ga, gb)
    assert not np.allclose(ga, gc)
