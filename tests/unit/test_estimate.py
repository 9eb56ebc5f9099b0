"""The EKF's jumps found in its samples, and a rover's height from its ground track."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.geometry.estimate import EstimateJumps, GroundTrack
from companion.io.vehicle_state import quat_from_euler


def test_position_jumps_are_steps_the_velocity_does_not_explain():
    j = EstimateJumps(position_jump_m=0.75)
    v = np.array([2.0, 0.0, 0.0])
    t = np.arange(0.0, 5.0, 0.1)
    # driving at 2 m/s, samples 0.1 s apart, with 10 cm of noise: no jump
    rng = np.random.default_rng(0)
    for k, tk in enumerate(t):
        assert j.position(tk, v * tk + rng.normal(0.0, 0.1, 3), v) is None, k
    # the EKF origin set: z from the altitude above sea level to about 0
    jump = j.position(5.0, np.array([10.0, 0.0, 583.7]), v)
    assert jump is not None and jump.kind == "position" and jump.size > 500
    # a 1 m reset sideways while driving
    assert j.position(5.1, np.array([10.2, 0.0, 583.7]), v) is None
    jump = j.position(5.2, np.array([10.4, 1.0, 583.7]), v)
    assert jump is not None and jump.size == pytest.approx(1.0, abs=0.01)
    # samples 2 s apart (a link gap) are not compared
    assert j.position(7.2, np.array([30.0, 1.0, 583.7]), v) is None
    assert j.count == 2


def test_yaw_jumps_are_faster_than_any_turn():
    j = EstimateJumps(yaw_jump_deg=5.0, max_yaw_rate_deg_s=150.0)
    # turning at 120 deg/s, sampled at 50 Hz: no jump, across the +-180 deg wrap too
    yaw = 170.0
    for k in range(100):
        assert j.attitude(0.02 * k, quat_from_euler(0.0, 0.0, math.radians(yaw))) is None
        yaw += 120.0 * 0.02
    # the initial yaw alignment: 13 deg in one sample
    jump = j.attitude(2.0, quat_from_euler(0.0, 0.0, math.radians(yaw + 13.0)))
    assert jump is not None and jump.kind == "yaw" and jump.size == pytest.approx(13.0 - 0.0, abs=3.5)
    assert "yaw jump" in jump.describe()


def test_a_standing_rover_keeps_its_height_whatever_the_barometer_says():
    g = GroundTrack(anchor_distance_m=30.0)
    q = quat_from_euler(0.0, 0.0, 0.3)
    rng = np.random.default_rng(1)
    downs = [g.update(np.array([1.0, 2.0, 0.1 * math.sin(0.3 * k) + rng.normal(0.0, 0.02)]), q) for k in range(500)]
    assert np.ptp(downs) == 0.0  # the first EKF z, held: it has not moved


def test_a_driving_rover_climbs_its_slope_not_the_barometers_wander():
    slope = math.radians(5.0)
    # driving north up a 5 deg slope: the body pitched nose-up 5 deg (the ground's normal tilts back)
    q = quat_from_euler(0.0, slope, 0.0)
    g = GroundTrack(anchor_distance_m=30.0)
    rng = np.random.default_rng(2)
    truth, track, ekf = [], [], []
    for k in range(200):  # 20 m at 0.1 m a sample
        n = 0.1 * k
        d_true = -n * math.tan(slope)
        z = d_true + 0.1 * math.sin(0.5 * k) + rng.normal(0.0, 0.03)  # barometer: +-0.1 m wander and noise
        truth.append(d_true)
        ekf.append(z)
        track.append(g.update(np.array([n, 0.0, z]), q))
    err_track = np.abs(np.array(track) - truth)
    err_ekf = np.abs(np.array(ekf) - truth)
    assert err_track.max() < 0.1 and err_track.max() < 0.5 * err_ekf.max()
    # sample to sample it moves by the slope, not by the barometer's steps
    assert np.abs(np.diff(track)).max() < 0.1 * math.tan(slope) + 0.01
    g.reset()
    assert g.update(np.array([0.0, 0.0, 5.0]), q) == 5.0  # re-anchored on the EKF
