"""IMU preintegration against analytic trajectories and finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from companion.errors import ContractError
from companion.geometry import so3_exp, so3_log
from companion.vio.preintegration import (
    G_WORLD,
    ImuNoise,
    Preintegration,
    predict_state,
    right_jacobian_inv_so3,
    right_jacobian_so3,
)
from sitl.harness.vio_sequences import copter_trajectory

NOISE = ImuNoise(2e-3, 2e-2, 2e-5, 5e-4)
Z3 = np.zeros(3)


def test_constant_rotation_rate_gives_exact_exp():
    w = np.array([0.3, -0.2, 0.5])
    t = np.arange(0.0, 1.0001, 0.005)
    gyro = np.tile(w, (t.size, 1))
    acc = np.tile([0.0, 0.0, -9.80665], (t.size, 1))
    pre = Preintegration.from_samples(t, gyro, acc, 0.1, 0.9, Z3, Z3, NOISE)
    assert pre.dt_s == pytest.approx(0.8, abs=1e-12)
    np.testing.assert_allclose(pre.dR, so3_exp(w * 0.8), atol=1e-12)


def test_constant_acceleration_gives_exact_velocity_and_position():
    R0 = so3_exp([0.1, -0.2, 0.7])  # fixed attitude, no rotation
    a_world = np.array([0.5, -1.0, 0.2])
    f_body = R0.T @ (a_world - G_WORLD)
    t = np.arange(0.0, 2.0001, 0.025)  # 40 Hz
    pre = Preintegration.from_samples(t, np.zeros((t.size, 3)), np.tile(f_body, (t.size, 1)), 0.0, 2.0, Z3, Z3, NOISE)
    v0, p0 = np.array([1.0, 2.0, 0.0]), np.array([3.0, 0.0, -1.0])
    R1, p1, v1 = predict_state(R0, p0, v0, pre, Z3, Z3)
    np.testing.assert_allclose(R1, R0, atol=1e-12)
    np.testing.assert_allclose(v1, v0 + a_world * 2.0, atol=1e-10)
    np.testing.assert_allclose(p1, p0 + v0 * 2.0 + 0.5 * a_world * 4.0, atol=1e-10)


@pytest.mark.parametrize("rate_hz,tol_m", [(200.0, 2e-3), (40.0, 3e-2)])
def test_general_motion_matches_truth(rate_hz, tol_m):
    traj = copter_trajectory(40.0)
    t = np.arange(0.0, 3.0 + 1e-9, 1.0 / rate_hz)
    s = traj.state(t)
    pre = Preintegration.from_samples(t, s["gyro"], s["accel"], 0.0, 1.0, Z3, Z3, NOISE)
    s1 = traj.state(np.array([0.0, 1.0]))
    R1, p1, v1 = predict_state(s1["R"][0], s1["p"][0], s1["v"][0], pre, Z3, Z3)
    assert np.linalg.norm(so3_log(R1.T @ s1["R"][1])) < tol_m
    np.testing.assert_allclose(p1, s1["p"][1], atol=tol_m)
    np.testing.assert_allclose(v1, s1["v"][1], atol=3 * tol_m)


def test_bias_jacobians_match_finite_differences(rng):
    traj = copter_trajectory(40.0)
    t = np.arange(0.0, 2.0, 0.005)
    s = traj.state(t)
    bg0, ba0 = np.array([0.01, -0.02, 0.005]), np.array([0.1, 0.05, -0.1])
    pre = Preintegration.from_samples(t, s["gyro"], s["accel"], 0.2, 0.7, bg0, ba0, NOISE)
    for _ in range(3):
        dbg = rng.normal(0, 1e-3, 3)
        dba = rng.normal(0, 1e-2, 3)
        exact = Preintegration.from_samples(t, s["gyro"], s["accel"], 0.2, 0.7, bg0 + dbg, ba0 + dba, NOISE)
        dR, dv, dp = pre.corrected(bg0 + dbg, ba0 + dba)
        # first-order correction closes >95 % of the change caused by the bias perturbation
        for approx, ex, base in ((dv, exact.dv, pre.dv), (dp, exact.dp, pre.dp)):
            assert np.linalg.norm(approx - ex) < 0.05 * np.linalg.norm(ex - base)
        assert np.linalg.norm(so3_log(dR.T @ exact.dR)) < 0.05 * np.linalg.norm(so3_log(pre.dR.T @ exact.dR))


def test_covariance_matches_monte_carlo():
    """Propagated covariance of (dtheta, dv, dp) agrees with the spread of noisy integrations."""
    rng = np.random.default_rng(3)
    rate = 100.0
    t = np.arange(0.0, 0.5 + 1e-9, 1.0 / rate)
    traj = copter_trajectory(40.0)
    s = traj.state(t)
    noise = ImuNoise(0.01, 0.1, 0.0, 0.0)
    ref = Preintegration.from_samples(t, s["gyro"], s["accel"], 0.0, 0.5, Z3, Z3, noise)
    errs = []
    for _ in range(300):
        g = s["gyro"] + rng.normal(0, noise.gyro_rad_s_rt_hz * np.sqrt(rate), s["gyro"].shape)
        a = s["accel"] + rng.normal(0, noise.accel_m_s2_rt_hz * np.sqrt(rate), s["accel"].shape)
        p = Preintegration.from_samples(t, g, a, 0.0, 0.5, Z3, Z3, noise)
        errs.append(np.concatenate([so3_log(ref.dR.T @ p.dR), p.dv - ref.dv, p.dp - ref.dp]))
    emp = np.var(np.array(errs), axis=0)
    # the midpoint rule averages adjacent samples: the empirical variance sits between 1/2 and 1 of the model
    ratio = emp / np.diag(ref.cov)[:9]
    assert np.all(ratio > 0.3) and np.all(ratio < 1.3), ratio


def test_residual_zero_at_truth_and_merge_equals_whole():
    traj = copter_trajectory(40.0)
    t = np.arange(0.0, 2.0, 0.005)
    s = traj.state(t)
    a = Preintegration.from_samples(t, s["gyro"], s["accel"], 0.1, 0.4, Z3, Z3, NOISE)
    b = Preintegration.from_samples(t, s["gyro"], s["accel"], 0.4, 0.8, Z3, Z3, NOISE)
    whole = Preintegration.from_samples(t, s["gyro"], s["accel"], 0.1, 0.8, Z3, Z3, NOISE)
    m = a.merge(b)
    np.testing.assert_allclose(m.dp, whole.dp, atol=1e-12)
    np.testing.assert_allclose(m.cov, whole.cov, atol=1e-15)
    st = traj.state(np.array([0.1, 0.8]))
    r = whole.residual(st["R"][0], st["p"][0], st["v"][0], Z3, Z3, st["R"][1], st["p"][1], st["v"][1], Z3, Z3)
    assert np.max(np.abs(r)) < 1e-3
    L = whole.sqrt_information()
    np.testing.assert_allclose(L.T @ L, np.linalg.inv(whole.cov + np.eye(15) * 1e-12), rtol=1e-6)


def test_right_jacobians_are_inverse_and_first_order():
    phi = np.array([0.4, -0.3, 0.8])
    np.testing.assert_allclose(right_jacobian_so3(phi) @ right_jacobian_inv_so3(phi), np.eye(3), atol=1e-12)
    d = np.array([1e-6, -2e-6, 1.5e-6])
    np.testing.assert_allclose(so3_exp(phi + d), so3_exp(phi) @ so3_exp(right_jacobian_so3(phi) @ d), atol=1e-11)


def test_samples_not_bracketing_the_segment_raise():
    t = np.arange(0.0, 1.0, 0.01)
    with pytest.raises(ContractError, match="bracket"):
        Preintegration.from_samples(t, np.zeros((t.size, 3)), np.zeros((t.size, 3)), 0.5, 1.5, Z3, Z3, NOISE)


def test_compiled_integration_agrees_with_reference_loop():
    traj = copter_trajectory(40.0)
    t = np.arange(0.0, 2.0, 0.005)
    s = traj.state(t)
    pre = Preintegration.from_samples(t, s["gyro"], s["accel"], 0.1, 0.9, np.array([0.01, 0.0, -0.01]), np.array([0.1, 0.0, 0.05]), NOISE)
    ref = Preintegration.from_samples(t, s["gyro"], s["accel"], 0.1, 0.9, np.array([0.01, 0.0, -0.01]), np.array([0.1, 0.0, 0.05]), NOISE)
    ref.integrate_reference()
    for name in ("dR", "dv", "dp", "J_R_bg", "J_v_bg", "J_v_ba", "J_p_bg", "J_p_ba", "cov"):
        np.testing.assert_allclose(getattr(pre, name), getattr(ref, name), rtol=1e-10, atol=1e-14, err_msg=name)
    assert pre.dt_s == pytest.approx(ref.dt_s, abs=1e-12)
