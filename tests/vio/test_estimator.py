"""Visual-inertial estimator on synthetic sequences with analytic truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.geometry import so3_log
from companion.types import ImuSample
from companion.vio.config import VioConfig
from sitl.harness.bench_vio import align_yaw_translation, metrics, run_sequence
from sitl.harness.vio_sequences import (
    ImuModel,
    constant_velocity_trajectory,
    copter_trajectory,
    make_sequence,
)
from vio_helpers import feed


@pytest.mark.parametrize("rate_hz", [200.0, 40.0])
def test_converges_to_truth_on_noise_free_data(rate_hz):
    seq = make_sequence(copter_trajectory(40.0), 3.5, imu_rate_hz=rate_hz, imu=ImuModel.perfect(), pixel_sigma_px=0.0, seed=1)
    res = run_sequence(seq)
    m = metrics(seq, res)
    assert m["initialised"] == 1.0
    assert m["init_time_s"] < 3.0
    assert m["scale_error_pct"] < 1.0, m
    assert m["ate_rmse_m"] < 0.03, m
    assert m["landmark_depth_err_pct"] < 1.0, m
    # gravity direction (roll/pitch) is observable: compare with the truth after the yaw alignment
    R_al, _ = align_yaw_translation(res.p_est, seq.T_world_body[res.frame_idx, :3, 3])
    last = res.frame_idx[-1]
    dR = (R_al @ res.R_est[-1]).T @ seq.T_world_body[last, :3, :3]
    assert np.degrees(np.linalg.norm(so3_log(dR))) < 0.5
    out = res.outputs[-1]
    assert out.health.initialised and out.health.scale_observable
    assert out.pose is not None and np.all(np.linalg.eigvalsh(out.pose.cov_6x6) > 0)


def test_estimates_gyro_bias_on_noise_free_pixels():
    imu = ImuModel(gyro_noise=0.0, accel_noise=0.0, gyro_bias_rw=0.0, accel_bias_rw=0.0,
                   gyro_bias0=(0.004, -0.003, 0.005), accel_bias0=(0.0, 0.0, 0.0))
    seq = make_sequence(copter_trajectory(40.0), 3.5, imu_rate_hz=200.0, imu=imu, pixel_sigma_px=0.0, seed=2)
    est, outs = feed(seq)
    assert est.initialised
    np.testing.assert_allclose(est.window[-1].bg, imu.gyro_bias0, atol=3e-4)


def test_an_initialisation_with_an_implausible_gyro_bias_is_refused_with_the_reason():
    # the window's visual rotations and the gyro disagree by 0.05 rad/s: either the gyro is far off
    # its calibration or (what a climbing copter showed) the structure from motion's rotations are
    # wrong and so is the scale it would align; either way it is not an initialisation to accept
    imu = ImuModel(gyro_noise=0.0, accel_noise=0.0, gyro_bias_rw=0.0, accel_bias_rw=0.0,
                   gyro_bias0=(0.04, -0.03, 0.0), accel_bias0=(0.0, 0.0, 0.0))
    seq = make_sequence(copter_trajectory(40.0), 3.5, imu_rate_hz=200.0, imu=imu, pixel_sigma_px=0.0, seed=2)
    est, outs = feed(seq)
    assert not est.initialised
    assert any("gyro bias estimate 0.050 rad/s > 0.030" in r for o in outs for r in o.health.reasons)
    cfg = VioConfig()
    cfg.estimator.init_max_gyro_bias_rad_s = 0.06  # a gyro known to be that far off: it initialises and finds it
    est, _ = feed(seq, cfg)
    assert est.initialised
    np.testing.assert_allclose(est.window[-1].bg, imu.gyro_bias0, atol=3e-4)


def test_noisy_sequence_depths_have_honest_sigma():
    seq = make_sequence(copter_trajectory(40.0), 5.0, imu_rate_hz=200.0, imu=ImuModel(), pixel_sigma_px=0.7, seed=1)
    res = run_sequence(seq)
    m = metrics(seq, res)
    assert m["initialised"] == 1.0
    # 2.5 s after initialisation (accepted at a window scale 1-sigma <= 5 %) the scale is within 2 sigma
    assert m["scale_error_pct"] < 10.0, m
    assert m["landmark_depth_err_pct"] < 10.0, m
    # reported sigmas are not overconfident: most errors within 3 sigma
    assert m["landmark_depth_within_3sigma_pct"] > 90.0, m


def test_constant_velocity_is_reported_unobservable_not_initialised():
    seq = make_sequence(constant_velocity_trajectory(2.0), 4.0, imu_rate_hz=200.0, imu=ImuModel(), pixel_sigma_px=0.5, seed=3)
    est, outs = feed(seq)
    assert not est.initialised
    assert all(o.pose is None for o in outs)
    last = outs[-1].health
    assert not last.initialised and not last.scale_observable
    assert any("not exciting enough" in r for r in last.reasons), last.reasons


def test_nan_samples_are_dropped_and_estimation_still_initialises():
    seq = make_sequence(copter_trajectory(40.0), 3.5, imu_rate_hz=200.0, imu=ImuModel.perfect(), pixel_sigma_px=0.0, seed=1)

    def nan_every_7th(k, t, g, a):
        if k % 7 == 3:
            return [ImuSample(t, (np.nan, 0.0, 0.0), tuple(a))]
        return [ImuSample(t, tuple(g), tuple(a))]

    est, outs = feed(seq, imu_fault=nan_every_7th)
    assert est.imu.stats.non_finite > 50
    assert est.initialised and outs[-1].pose is not None


def test_imu_gap_gives_clear_health_then_recovers():
    seq = make_sequence(copter_trajectory(40.0), 7.5, imu_rate_hz=200.0, imu=ImuModel.perfect(), pixel_sigma_px=0.0, seed=1)

    def gap(k, t, g, a):
        return [] if 3.0 <= t < 3.4 else [ImuSample(t, tuple(g), tuple(a))]

    est, outs = feed(seq, imu_fault=gap)
    stamps = seq.cam_t[: len(outs)]
    during = [o for o, t in zip(outs, stamps) if 3.1 <= t < 3.6]
    # frames first wait for the IMU, then the stalled stream is named: no pose meanwhile
    assert during and all(o.pose is None and not o.health.initialised for o in during)
    assert any("IMU" in r and ("gappy" in r or "stale" in r) for o in during for r in o.health.reasons)
    assert est.reset_counter >= 1
    assert outs[-1].health.initialised and outs[-1].pose is not None  # re-initialised after the gap


def test_autopilot_reboot_resets_and_recovers():
    seq = make_sequence(copter_trajectory(40.0), 7.0, imu_rate_hz=200.0, imu=ImuModel.perfect(), pixel_sigma_px=0.0, seed=1)
    t_reboot, offset = 3.3, 1000.0  # stamps jump back: IMU and camera share the new time base

    def shifted(k, t, g, a):
        return [ImuSample(t + offset if t < t_reboot else t, tuple(g), tuple(a))]

    cam_shift = lambda t: t + offset if t < t_reboot else t  # noqa: E731
    est, outs = feed(seq, imu_fault=shifted, cam_time_shift=cam_shift)
    assert est.imu.reset_counter == 1
    before = [o for o, t in zip(outs, seq.cam_t) if 2.0 < t < t_reboot]
    after = [o for o, t in zip(outs, seq.cam_t) if t_reboot <= t < t_reboot + 0.5]
    assert before and before[-1].health.initialised
    assert after and not after[0].health.initialised
    assert any("reboot" in r for r in after[0].health.reasons), after[0].health.reasons
    assert outs[-1].health.initialised  # recovered


def test_imu_rate_propagation_between_frames_matches_truth():
    seq = make_sequence(copter_trajectory(40.0), 4.0, imu_rate_hz=200.0, imu=ImuModel.perfect(), pixel_sigma_px=0.0, seed=1)
    est, outs = feed(seq)
    assert est.initialised
    f = est.window[-1]
    t_q = f.stamp_s + 0.015
    pose = est.propagate_to(t_q)
    assert pose is not None
    k = int(np.argmin(np.abs(seq.cam_t - f.stamp_s)))
    st = seq.trajectory.state(np.array([seq.cam_t[k], t_q]))
    # relative motion over 15 ms agrees with the truth to well under a millimetre
    d_est = pose.T_world_body[:3, 3] - f.p
    d_true = st["p"][1] - st["p"][0]
    R_al, _ = align_yaw_translation(np.array([f.p, f.p + np.array([1.0, 0.0, 0.0])]), np.array([st["p"][0], st["p"][0] + f.R[:, 0] * 0 + np.array([1.0, 0.0, 0.0])]))
    assert np.linalg.norm(d_est) == pytest.approx(np.linalg.norm(d_true), abs=5e-4)
    assert pose.cov_6x6[3, 3] > outs[-1].pose.cov_6x6[3, 3]


def _window_problem():
    """An initialised copter estimator and what its solver is handed for one window: the residual +
    Jacobian function ``fj``, the state ``x0`` and the pose-block size ``n``."""
    import companion.vio.estimator as est_mod

    seq = make_sequence(copter_trajectory(40.0), 3.0, imu_rate_hz=200.0, imu=ImuModel(), pixel_sigma_px=0.5, seed=1)
    est, _ = feed(seq)
    assert est.initialised
    captured = {}
    real = est_mod.levenberg_marquardt_schur

    def capture(fun_jac, x0, n_pose, iters):
        captured["fj"], captured["x0"], captured["n"] = fun_jac, x0, n_pose
        return real(fun_jac, x0, n_pose, iters)

    est_mod.levenberg_marquardt_schur = capture
    try:
        est._solve(max_iterations=1)
    finally:
        est_mod.levenberg_marquardt_schur = real
    return est, captured


def test_analytic_jacobian_agrees_with_finite_differences():
    """The sliding-window Jacobian (IMU, prior, reprojection blocks) equals central differences."""
    est, captured = _window_problem()
    fj, x0 = captured["fj"], captured["x0"]
    x = x0 + np.random.default_rng(0).normal(0, 1e-3, x0.size)
    J = fj(x)[1].toarray()
    h = 1e-6
    K = len(est.window)
    cols = [*range(0, 15), *range(15 * (K - 1), 15 * K), *range(15 * K, min(x.size, 15 * K + 15))]
    for c in cols:  # the oldest frame (prior + IMU), the newest, 15 inverse depths
        xp, xm = x.copy(), x.copy()
        xp[c] += h
        xm[c] -= h
        num = (fj(xp)[0] - fj(xm)[0]) / (2 * h)
        assert np.max(np.abs(J[:, c] - num) / np.maximum(np.abs(num), 1.0)) < 1e-4, c


def test_gross_outlier_tracks_are_rejected():
    seq = make_sequence(copter_trajectory(40.0), 4.0, imu_rate_hz=200.0, imu=ImuModel.perfect(), pixel_sigma_px=0.0, seed=1)
    rng = np.random.default_rng(9)
    for f, (ids, uv) in enumerate(seq.tracks):
        bad = rng.random(ids.size) < 0.05  # 5 % of observations jump 10-30 px
        uv[bad] += rng.uniform(10, 30, (int(bad.sum()), 2)) * rng.choice([-1, 1], (int(bad.sum()), 2))
    res = run_sequence(seq)
    m = metrics(seq, res)
    assert m["scale_error_pct"] < 2.0, m
    assert m["ate_rmse_m"] < 0.1, m


def test_scale_reported_unobservable_once_motion_becomes_constant_velocity():
    from sitl.harness.vio_sequences import excite_then_cruise_trajectory

    seq = make_sequence(excite_then_cruise_trajectory(4.0), 20.0, imu_rate_hz=200.0, imu=ImuModel(), pixel_sigma_px=0.5, seed=4)
    cfg = VioConfig()
    cfg.estimator.window_size = 10  # the times below are a 10-frame window's (the default 12 holds the manoeuvre ~3 s longer)
    est, outs = feed(seq, cfg)
    by_t = dict(zip(seq.cam_t[: len(outs)], outs))
    excited = [o for t, o in by_t.items() if 3.0 < t < 3.8 and o.health.initialised]
    # the window (keyframes every ~1.3 s when cruising: 24 px of parallax, the 12 reference px at this
    # 640x480 camera) keeps the manoeuvre for ~13 s, then only cruise
    cruise = [o for t, o in by_t.items() if t > 17.5]
    assert excited and all(o.health.scale_observable for o in excited)
    assert cruise and all(o.health.initialised and not o.health.scale_observable for o in cruise)
    assert all(any("scale not observable" in r for r in o.health.reasons) for o in cruise)
    # the reported scale 1-sigma is the current window's, not the initialisation's: it shrinks while
    # the manoeuvre fills the window and grows once the window holds only the constant-velocity cruise
    sig = {t: o.scale_rel_sigma for t, o in by_t.items() if o.health.initialised}
    t_init = min(sig)
    during = [s for t, s in sig.items() if 5.0 < t < 8.0]
    late = [s for t, s in sig.items() if t > 17.5]
    assert during and max(during) < 0.5 * sig[t_init], (sig[t_init], max(during))
    assert max(during) < 0.03, during
    assert late and min(late) > 0.2 > 3 * max(during), late
    assert all(any("window scale 1-sigma" in r for r in by_t[t].health.reasons) for t in sig if t > 17.5)


def test_frames_wait_for_late_imu_and_are_processed_in_order():
    seq = make_sequence(copter_trajectory(40.0), 3.5, imu_rate_hz=200.0, imu=ImuModel.perfect(), pixel_sigma_px=0.0, seed=1)
    est, outs = feed(seq, imu_lead_s=-0.06)  # IMU arrives 60 ms after the frame it brackets
    assert any("waiting for IMU" in r for r in outs[0].health.reasons)
    processed = [o.health.stamp_s for o in outs[1:]]
    assert processed == pytest.approx(list(seq.cam_t[: len(processed)]))  # one frame behind, none lost
    assert est.initialised and outs[-1].pose is not None


def test_dense_normal_matrix_agrees_with_sparse_product():
    import scipy.sparse as sp

    from companion.vio.estimator import jtj_dense

    rng = np.random.default_rng(0)
    J = sp.random(400, 60, density=0.05, random_state=1, format="csr")
    J.data[:] = rng.normal(size=J.data.size)
    np.testing.assert_allclose(jtj_dense(J), (J.T @ J).toarray(), rtol=1e-12, atol=1e-12)


def test_normal_equations_from_factor_blocks_agree_with_the_assembled_jacobian():
    """The solver's J^T J and J^T r, built from the prior/IMU/reprojection blocks, equal the sparse product."""
    from companion.vio.estimator import NX, jtj_dense

    est, captured = _window_problem()
    x = captured["x0"] + np.random.default_rng(1).normal(0, 1e-3, captured["x0"].size)
    r, Jb = captured["fj"](x)
    n = captured["n"]
    assert n == NX * len(est.window) and Jb.vis.shape[0] > 100
    J = Jb.tocsr()
    H = jtj_dense(J)
    Hpp, Hpl, hll, g = Jb.normal_equations(r)
    scale = np.abs(H).max()
    np.testing.assert_allclose(Hpp, H[:n, :n], rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(Hpl, H[:n, n:], rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(hll, np.diag(H)[n:], rtol=1e-10)
    np.testing.assert_allclose(np.diag(H[n:, n:]), np.linalg.norm(H[n:, n:], axis=1), rtol=1e-12)  # landmark block diagonal
    gs = J.T @ r
    np.testing.assert_allclose(g, gs, rtol=0, atol=1e-10 * np.abs(gs).max())


def _sfm_window_scene(seed: int = 0, F: int = 6, P: int = 80):
    """Cameras 0.3 m apart along x looking down +z at points 4-12 m away (camera-0 frame), exact
    normalised observations, and poses and points perturbed from the truth as an SfM would leave them."""
    from companion.geometry import so3_exp

    rng = np.random.default_rng(seed)
    R_true = np.array([so3_exp(rng.normal(0, 0.02, 3)) if k else np.eye(3) for k in range(F)])
    c_true = np.array([[0.3 * k, 0.02 * k * k, 0.05 * k] for k in range(F)])
    c_true[1:] /= np.linalg.norm(c_true[-1])  # |c_last| = 1: the window's scale convention
    X_true = np.c_[rng.uniform(-4, 4, P), rng.uniform(-2, 2, P), rng.uniform(4, 12, P)]
    obs = []
    for k in range(F):
        pc = (X_true - c_true[k]) @ R_true[k]  # R^T (X - c) per row
        obs.append({i: pc[i, :2] / pc[i, 2] for i in range(P)})
    R0 = np.array([R_true[0], *[R_true[k] @ so3_exp(rng.normal(0, 0.01, 3)) for k in range(1, F)]])
    c0 = c_true + np.r_[np.zeros((1, 3)), rng.normal(0, 0.02, (F - 1, 3))]
    points = {i: X_true[i] + rng.normal(0, 0.05, 3) for i in range(P)}
    return R_true, c_true, X_true, obs, R0, c0, points


def test_sfm_bundle_adjustment_jacobian_agrees_with_finite_differences_and_recovers_the_window(monkeypatch):
    import companion.vio.initialization as init_mod

    R_true, c_true, X_true, obs, R0, c0, points = _sfm_window_scene()
    captured = {}
    real = init_mod.least_squares

    def spy(fun, x0, jac, **kw):
        captured.update(fun=fun, jac=jac, n=x0.size)
        return real(fun, x0, jac=jac, **kw)

    monkeypatch.setattr(init_mod, "least_squares", spy)
    R, c = init_mod.bundle_adjust(R0, c0, points, obs, focal_px=320.0, max_evaluations=100)
    fun, jac = captured["fun"], captured["jac"]
    x = np.random.default_rng(1).normal(0, 1e-3, captured["n"])
    J = jac(x).toarray()
    h = 1e-6
    for col in range(J.shape[1]):
        xp, xm = x.copy(), x.copy()
        xp[col] += h
        xm[col] -= h
        num = (fun(xp) - fun(xm)) / (2 * h)
        assert np.max(np.abs(J[:, col] - num) / np.maximum(np.abs(num), 1.0)) < 1e-4, col
    # noise-free observations: the adjusted window is the truth up to its scale (|c_last| is held at
    # the initial guess's), from perturbations of 0.6 deg, 2 cm and 5 cm
    rot_err = max(np.linalg.norm(so3_log(R[k].T @ R_true[k])) for k in range(len(R)))
    assert rot_err < 1e-5
    s = 1.0 / np.linalg.norm(c[-1])
    assert np.max(np.abs(s * c - c_true)) < 1e-5
    assert max(np.linalg.norm(s * points[i] - X_true[i]) for i in points) < 1e-4


def test_initialisation_is_retried_only_on_a_new_view(monkeypatch):
    """An attempt costs a structure from motion and window solves: a vehicle standing still adds no
    keyframe and no parallax, so the one failed attempt is not repeated every other frame (in a
    mission that starved the odometry stage); a moving one brings new views and new attempts."""
    import companion.vio.estimator as est_mod

    calls = []
    real = est_mod.initialise

    def counting(*a, **kw):
        calls.append(len(a[0]))
        return real(*a, **kw)

    monkeypatch.setattr(est_mod, "initialise", counting)
    still = make_sequence(constant_velocity_trajectory(0.0), 4.0, imu_rate_hz=200.0, imu=ImuModel(), pixel_sigma_px=0.5, seed=3)
    est, outs = feed(still)
    assert len(outs) > 30 and len(calls) == 1
    last = outs[-1].health
    assert not last.initialised
    assert any(r.startswith("not initialised: motion not exciting enough") for r in last.reasons), last.reasons
    assert "initialising: waiting for motion (this view was tried)" in last.reasons
    calls.clear()
    moving = make_sequence(constant_velocity_trajectory(2.0), 4.0, imu_rate_hz=200.0, imu=ImuModel(), pixel_sigma_px=0.5, seed=3)
    feed(moving)
    assert len(calls) >= 3


def test_stop_and_go_excites_the_initialisation_above_its_threshold():
    """The speed limit the daemon drives at while a rover's VIO waits to initialise: full, then
    (1 - depth) of it half a period later; the acceleration it asks for at the gate's 0.5 m/s slow
    limit clears the initialisation's excitation threshold, which constant speed never does."""
    from companion.vio.config import EstimatorConfig, ExcitationConfig
    from companion.vio.initialization import excitation_speed_factor

    ex = ExcitationConfig()
    assert excitation_speed_factor(0.0, ex.period_s, ex.depth) == pytest.approx(1.0)
    assert excitation_speed_factor(ex.period_s / 2, ex.period_s, ex.depth) == pytest.approx(1.0 - ex.depth)
    t = np.linspace(0.0, 3 * ex.period_s, 3001)
    v = 0.5 * np.array([excitation_speed_factor(x, ex.period_s, ex.depth) for x in t])
    accel = np.gradient(v, t)
    assert np.std(accel) > EstimatorConfig().init_min_accel_std_m_s2
    with pytest.raises(ValueError, match="excitation"):
        ExcitationConfig(depth=1.5).validate()


def test_a_first_frame_that_shares_no_features_is_dropped_from_the_initialisation_window():
    """A view that changes completely (a takeoff, a sharp turn) leaves the window's first frame with
    no feature in common with any later one: it can never be the structure from motion's reference,
    so it goes instead of blocking every attempt until the window slides (which a hover never does)."""
    from dataclasses import replace as _replace

    seq = make_sequence(copter_trajectory(40.0), 3.5, imu_rate_hz=200.0, imu=ImuModel.perfect(), pixel_sigma_px=0.0, seed=1)
    ids0, uv0 = seq.tracks[0]
    tracks = [(ids0 + 10**6, uv0), *seq.tracks[1:]]  # frame 0's features are never seen again
    est, outs = feed(_replace(seq, tracks=tracks))
    assert est.initialised
    assert not any("features common to the first" in r for o in outs for r in o.health.reasons)


def test_an_estimator_that_fell_behind_its_imu_buffer_resets_instead_of_waiting_for_good():
    """Frames skipped for longer than the IMU buffer holds (an odometry stage that fell behind and
    dropped frames): the samples bridging the last window frame and the next are gone, and no
    IMU will ever arrive for them. The estimator resets and initialises again (it waited for good)."""
    from dataclasses import replace as _replace

    from companion.vio.estimator import VioEstimator

    cfg = VioConfig()
    cfg = _replace(cfg, imu=_replace(cfg.imu, buffer_s=2.0, window_s=1.0))
    seq = make_sequence(copter_trajectory(40.0), 9.0, imu_rate_hz=200.0, imu=ImuModel.perfect(), pixel_sigma_px=0.0, seed=1)
    est = VioEstimator(cfg, seq.intrinsics, seq.T_body_cam)
    j, outs = 0, []
    for f, t in enumerate(seq.cam_t):
        while j < seq.imu_t.size and seq.imu_t[j] <= t + 0.02:
            est.add_imu(ImuSample(float(seq.imu_t[j]), tuple(seq.imu_gyro[j]), tuple(seq.imu_accel[j])))
            j += 1
        if 3.5 <= t < 6.0:
            continue  # the frames the odometry dropped; the IMU kept coming
        outs.append((t, est.add_tracks(float(t), *seq.tracks[f])))
    before = [o for t, o in outs if t < 3.5]
    after = [o for t, o in outs if t >= 6.0]
    assert before[-1].health.initialised
    assert any(r.startswith("reset: IMU no longer reaches back") for r in after[0].health.reasons), after[0].health.reasons
    assert after[-1].health.initialised and after[-1].pose is not None


def test_the_warm_up_initialises_a_throw_away_estimator_so_every_back_end_kernel_runs(monkeypatch):
    """The daemon compiles the back end's kernels before it goes live (a fresh install otherwise
    compiled them at the first initialisation, in the loop: its odometry fell behind and reset)."""
    import companion.vio.estimator as est_mod
    from companion.vio.warmup import warm_up_estimator

    solved = []
    real = est_mod.VioEstimator._solve

    def counting(self, *a, **kw):
        solved.append(len(self.window))
        return real(self, *a, **kw)

    monkeypatch.setattr(est_mod.VioEstimator, "_solve", counting)
    assert warm_up_estimator()
    assert solved  # the window solve (IMU, reprojection and normal-equation kernels) ran


def test_a_backlog_solved_newest_only_still_initialises_and_converges():
    """The daemon's odometry, when newer frames already wait, tracks the older ones and solves the
    newest only (companion.app: a full backlog never drains otherwise): the back end then sees every
    second frame, its preintegration bridging two frame intervals, and still converges."""
    full = make_sequence(copter_trajectory(40.0), 8.0, imu_rate_hz=200.0, imu=ImuModel.perfect(), pixel_sigma_px=0.0, seed=1)
    seq = dataclasses.replace(full, cam_t=full.cam_t[::2], T_world_body=full.T_world_body[::2], velocity=full.velocity[::2],
                              tracks=full.tracks[::2], depths=full.depths[::2])
    m = metrics(seq, run_sequence(seq))
    assert m["initialised"] == 1.0
    assert m["scale_error_pct"] < 1.0, m
    assert m["ate_rmse_m"] < 0.05, m
