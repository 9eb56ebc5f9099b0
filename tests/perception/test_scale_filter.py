"""Kalman filter on (log s, t) and the EMA baseline."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.perception.config import ScaleFilterConfig
from companion.perception.scale_filter import EmaScaleFilter, FilterState, ScaleKalmanFilter
from companion.types import ScaleEstimate

S0, T0 = 0.05, 0.02
SD_S, SD_T = 0.001, 0.0005


def meas(s: float, t: float, healthy: bool = True) -> ScaleEstimate:
    return ScaleEstimate(s, t, ((SD_S**2, 0.0), (0.0, SD_T**2)), 200, 300, 0.02, healthy,
                         () if healthy else ("synthetic failure",))


def run_noisy(kf: ScaleKalmanFilter, rng: np.random.Generator, n: int, t0_s: float = 0.0):
    out = None
    for k in range(n):
        out = kf.update(meas(S0 + SD_S * rng.standard_normal(), T0 + SD_T * rng.standard_normal()), t0_s + 0.1 * k)
    return out


def test_kalman_converges_to_the_true_parameters(rng):
    # constant truth: a small process noise lets the filter average many frames
    kf = ScaleKalmanFilter(ScaleFilterConfig(process_logs_per_sqrt_s=0.01, process_shift_per_sqrt_s=0.002))
    raw_err, filt_err = [], []
    for k in range(80):
        m = meas(S0 + SD_S * rng.standard_normal(), T0 + SD_T * rng.standard_normal())
        out = kf.update(m, 0.1 * k)
        if k >= 30:
            raw_err.append(m.scale - S0)
            filt_err.append(out.scale - S0)
    assert out.state is FilterState.TRACKING and out.usable and out.n_rejected == 0
    sd_s = math.sqrt(out.cov_2x2[0, 0])
    assert abs(out.scale - S0) < 3 * sd_s
    assert abs(out.shift - T0) < 3 * math.sqrt(out.cov_2x2[1, 1])
    # smoother than the raw fits, and its sigma says so
    assert np.sqrt(np.mean(np.square(filt_err))) < 0.6 * np.sqrt(np.mean(np.square(raw_err)))
    assert sd_s < SD_S


def test_kalman_rejects_a_jump_counts_it_and_resets_after_persistent_jumps(rng):
    cfg = ScaleFilterConfig(reset_after_rejections=4)
    kf = ScaleKalmanFilter(cfg)
    settled = run_noisy(kf, rng, 40)
    out = kf.update(meas(1.5 * S0, T0), 4.0)
    assert not out.accepted and out.state is FilterState.COASTING
    assert out.n_rejected == 1 and out.consecutive_rejections == 1
    assert out.scale == pytest.approx(settled.scale, rel=0.01)  # not pulled by the jump
    assert out.mahalanobis2 > cfg.gate_chi2
    assert any("gated" in r for r in out.reasons)
    # a good measurement ends the run of rejections
    out = kf.update(meas(S0, T0), 4.1)
    assert out.accepted and out.consecutive_rejections == 0
    # a persistent jump: rejected 3 times, then the filter resets onto it and says so
    states = [kf.update(meas(1.5 * S0, T0), 4.2 + 0.1 * k) for k in range(4)]
    assert [s.accepted for s in states] == [False, False, False, True]
    assert states[-1].state is FilterState.RESET and states[-1].n_resets == 1
    assert states[-1].n_rejected == 5  # one earlier jump + four here
    assert states[-1].scale == pytest.approx(1.5 * S0, rel=1e-9)
    assert any("reset after 4 consecutive" in r for r in states[-1].reasons)


def test_kalman_coasts_then_goes_stale_and_never_keeps_a_stale_scale_silently(rng):
    cfg = ScaleFilterConfig(max_age_s=0.5)
    kf = ScaleKalmanFilter(cfg)
    run_noisy(kf, rng, 10)  # last accepted at 0.9 s
    coast = kf.update(meas(S0, T0, healthy=False), 1.2)
    assert coast.state is FilterState.COASTING and coast.usable
    assert coast.age_s == pytest.approx(0.3)
    stale = kf.update(None, 1.5)
    assert stale.state is FilterState.STALE and not stale.usable
    assert stale.age_s == pytest.approx(0.6)
    assert any("stale" in r for r in stale.reasons)
    # the prediction inflated the covariance while coasting
    assert stale.cov_2x2[0, 0] > coast.cov_2x2[0, 0]


def test_kalman_before_any_measurement_is_uninitialised():
    out = ScaleKalmanFilter().update(None, 0.0)
    assert out.state is FilterState.UNINITIALISED and not out.usable and math.isnan(out.scale)


def test_ema_baseline_follows_the_reference_numbers():
    ema = EmaScaleFilter(ScaleFilterConfig(ema_alpha=0.2))
    got = [ema.update(meas(s, 0.0), 0.1 * k).scale for k, s in enumerate([11.0, 14.5, 10.8, 11.2])]
    # 11.0 ; 0.8*11 + 0.2*14.5 = 11.7 ; 0.8*11.7 + 0.2*10.8 = 11.52 ; 0.8*11.52 + 0.2*11.2 = 11.456
    np.testing.assert_allclose(got, [11.0, 11.7, 11.52, 11.456], rtol=1e-12)
    out = ema.update(None, 5.0)
    assert out.state is FilterState.STALE and not out.usable


class _TextbookScaleKF:
    """The filter's equations written out (the module docstring), as the scale filter computed them
    before it ran on filterpy: the reference the filterpy-based filter must agree with."""

    def __init__(self, cfg: ScaleFilterConfig, scale_only: bool) -> None:
        self.cfg, self.scale_only = cfg, scale_only
        self.x = self.P = self.stamp_s = None
        self.consecutive = 0

    def update(self, est: ScaleEstimate | None, stamp_s: float) -> tuple[bool, float]:
        cfg = self.cfg
        if self.x is not None:
            dt = stamp_s - self.stamp_s
            dt = dt if dt > 0 else cfg.default_dt_s
            q = np.diag([cfg.process_logs_per_sqrt_s**2, 0.0 if self.scale_only else cfg.process_shift_per_sqrt_s**2])
            self.P, self.stamp_s = self.P + q * dt, stamp_s
        if est is None or not est.healthy:
            return False, math.nan
        J = np.diag([1.0 / est.scale, 1.0])
        R = J @ np.array(est.cov_2x2) @ J.T + np.diag([cfg.meas_floor_logs**2, cfg.meas_floor_shift**2])
        z = np.array([math.log(est.scale), est.shift])
        if self.x is None:
            self.x, self.P, self.stamp_s, self.consecutive = z, R, stamp_s, 0
            return True, 0.0
        y, S = z - self.x, self.P + R
        d2 = float(y @ np.linalg.solve(S, y))
        if d2 > cfg.gate_chi2:
            self.consecutive += 1
            if self.consecutive >= cfg.reset_after_rejections:
                self.x, self.P, self.stamp_s, self.consecutive = z, R, stamp_s, 0
                return True, d2
            return False, d2
        K = self.P @ np.linalg.inv(S)
        self.x = self.x + K @ y
        I_K = np.eye(2) - K
        self.P = I_K @ self.P @ I_K.T + K @ R @ K.T
        self.consecutive = 0
        return True, d2


@pytest.mark.parametrize("scale_only", [False, True])
def test_kalman_on_filterpy_agrees_with_the_textbook_equations(rng, scale_only):
    # a long sequence through every branch: noisy tracking, unhealthy fits, gaps, jumps that are
    # gated, a persistent jump that resets, repeated stamps (default dt)
    cfg = ScaleFilterConfig(reset_after_rejections=3)
    kf, ref = ScaleKalmanFilter(cfg, scale_only=scale_only), _TextbookScaleKF(cfg, scale_only)
    s, t, stamp = S0, T0, 0.0
    branches = set()
    for k in range(400):
        stamp += 0.0 if k % 97 == 5 else float(rng.uniform(0.03, 0.3))
        if k % 53 == 20:
            s *= 1.6  # a jump: gated, and reset onto once it persists
        s *= math.exp(0.01 * rng.standard_normal())
        r = rng.uniform()
        est = None if r < 0.05 else meas(s * math.exp(0.02 * rng.standard_normal()), t + SD_T * rng.standard_normal(),
                                         healthy=r > 0.1)
        out = kf.update(est, stamp)
        accepted, d2 = ref.update(est, stamp)
        assert out.accepted == accepted, k
        branches.add(out.state)
        if not math.isnan(d2):
            assert out.mahalanobis2 == pytest.approx(d2, rel=1e-9, abs=1e-12), k
        np.testing.assert_allclose(kf.x, ref.x, rtol=1e-10, atol=1e-14, err_msg=f"state at step {k}")
        np.testing.assert_allclose(kf.P, ref.P, rtol=1e-9, atol=1e-18, err_msg=f"covariance at step {k}")
    assert {FilterState.TRACKING, FilterState.COASTING, FilterState.RESET} <= branches
    assert kf.n_rejected > 0 and kf.n_resets > 0
