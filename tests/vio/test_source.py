"""The configured metric source: EKF triangulation selectable, same outputs as the VIO."""

from __future__ import annotations

import cv2
import numpy as np

from companion.types import Frame, ImuSample, Pose
from companion.vio.config import VioConfig
from companion.vio.initialization import imu_excitation
from companion.vio.preintegration import ImuNoise, Preintegration
from companion.vio.source import MetricOdometry
from sitl.harness.vio_sequences import ImuModel, constant_velocity_trajectory, copter_trajectory, make_sequence, rover_trajectory


def test_ekf_source_gives_metric_points_with_the_ekf_pose():
    seq = make_sequence(rover_trajectory(30.0), 2.0, pixel_sigma_px=0.5, seed=5)
    cfg = VioConfig(source="ekf")
    mo = MetricOdometry(cfg, seq.intrinsics, seq.T_body_cam)
    out = None
    for f, t in enumerate(seq.cam_t):
        for j in np.flatnonzero((seq.imu_t > t - 0.1) & (seq.imu_t <= t)):
            mo.add_imu(ImuSample(float(seq.imu_t[j]), tuple(seq.imu_gyro[j]), tuple(seq.imu_accel[j])))
        pose = Pose(float(t), seq.T_world_body[f], np.eye(6) * 1e-4)
        out = mo.process_tracks(float(t), *seq.tracks[f], ekf_pose=pose, ekf_healthy=True)
    assert out is not None and out.pose is not None and out.health.initialised
    lookup = {tuple(u): d for u, d in zip(map(tuple, seq.tracks[-1][1]), seq.depths[-1])}
    truth = np.array([lookup[tuple(u)] for u in out.points.uv_px])
    assert len(truth) > 50
    assert np.median(np.abs(out.points.depth_m - truth) / truth) < 0.03
    bad = mo.process_tracks(float(seq.cam_t[-1]) + 0.1, *seq.tracks[-1], ekf_pose=None, ekf_healthy=False)
    assert bad.pose is None and len(bad.points) == 0 and not bad.health.initialised


def test_front_end_runs_on_frames_through_the_same_entry():
    seq = make_sequence(copter_trajectory(40.0), 1.0, seed=6)
    K = seq.intrinsics
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (K.height + 80, K.width + 80)).astype(np.float32), (0, 0), 3.0)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    mo = MetricOdometry(VioConfig(), K, seq.T_body_cam)
    for j in range(seq.imu_t.size):
        mo.add_imu(ImuSample(float(seq.imu_t[j]), tuple(seq.imu_gyro[j]), tuple(seq.imu_accel[j])))
    outs = []
    for k in range(4):
        img = np.ascontiguousarray(tex[20 + k : 20 + k + K.height, 40 + 2 * k : 40 + 2 * k + K.width])
        outs.append(mo.add_frame(Frame(float(seq.cam_t[k]), k, img, K, seq.T_body_cam)))
    assert outs[-1].health.tracked_features > 50
    assert not outs[-1].health.initialised and any("initialising" in r for r in outs[-1].health.reasons)


def test_excitation_separates_constant_velocity_from_manoeuvres():
    noise = ImuNoise(2e-3, 2e-2, 2e-5, 5e-4)
    out = {}
    for name, traj in (("cv", constant_velocity_trajectory(2.0)), ("copter", copter_trajectory(40.0))):
        seq = make_sequence(traj, 2.0, imu_rate_hz=200.0, imu=ImuModel(), seed=1)
        pres = [Preintegration.from_samples(seq.imu_t, seq.imu_gyro, seq.imu_accel, a, b, np.zeros(3), np.zeros(3), noise)
                for a, b in zip(seq.cam_t[:-1], seq.cam_t[1:])]
        out[name] = imu_excitation(pres, noise.accel_m_s2_rt_hz)
    assert out["cv"] < 0.05 < 0.2 < out["copter"], out


def test_terrain_following_drive_rides_the_terrain_and_its_imu_integrates_to_the_truth():
    from companion.vio.preintegration import predict_state
    from sitl.harness.vio_sequences import rover_loop_trajectory, terrain_following_trajectory

    def terrain(n, e):  # rolling ground, down [m]
        return 0.4 * np.sin(0.3 * np.asarray(n)) + 0.2 * np.cos(0.5 * np.asarray(e))

    tr = terrain_following_trajectory(rover_loop_trajectory(), terrain, 12.0)
    seq = make_sequence(tr, 12.0, imu_rate_hz=400.0, imu=ImuModel.perfect(), seed=1, max_tracks=1)
    p = seq.T_world_body[:, :3, 3]
    assert np.max(np.abs(p[:, 2] - terrain(p[:, 0], p[:, 1]))) < 0.05  # on the ground (wheelbase-averaged)
    noise = ImuNoise(2e-3, 2e-2, 2e-5, 5e-4)
    for k in range(0, len(seq.cam_t) - 5, 20):  # 0.5 s of IMU reproduces the true motion
        a, b = seq.cam_t[k], seq.cam_t[k + 5]
        pre = Preintegration.from_samples(seq.imu_t, seq.imu_gyro, seq.imu_accel, a, b, np.zeros(3), np.zeros(3), noise)
        R, pj, _ = predict_state(seq.T_world_body[k, :3, :3], p[k], seq.velocity[k], pre, np.zeros(3), np.zeros(3))
        assert np.linalg.norm(pj - p[k + 5]) < 2e-3
        assert np.linalg.norm(R - seq.T_world_body[k + 5, :3, :3]) < 1e-3


def test_blas_thread_limit_reaches_scipy_too():
    import os

    import scipy

    from companion.vio.threads import _set_in, limit_blas_threads

    assert limit_blas_threads(1)
    libdir = os.path.join(os.path.dirname(os.path.dirname(scipy.__file__)), "scipy.libs")
    if not os.path.isdir(libdir):
        print(f"scipy without a bundled OpenBLAS ({libdir} missing): nothing to limit")
        return
    assert _set_in(libdir, 1)


def test_the_ekf_triangulation_stands_in_until_the_vio_initialises():
    """``source: vio``: before the VIO has initialised, a healthy EKF's triangulated points stand in
    (a copter gets the motion it initialises from), said so and with the EKF's pose; then the VIO's own
    output; an EKF without absolute aiding gives no stand-in (the VIO's "not initialised" stays)."""
    seq = make_sequence(copter_trajectory(40.0), 5.0, imu_rate_hz=200.0, imu=ImuModel(), pixel_sigma_px=0.5, seed=1)
    mo = MetricOdometry(VioConfig(), seq.intrinsics, seq.T_body_cam)
    blind = MetricOdometry(VioConfig(), seq.intrinsics, seq.T_body_cam)
    sources, stand_in_points = [], 0
    for f, t in enumerate(seq.cam_t):
        for j in np.flatnonzero((seq.imu_t > t - 0.1) & (seq.imu_t <= t)):
            s = ImuSample(float(seq.imu_t[j]), tuple(seq.imu_gyro[j]), tuple(seq.imu_accel[j]))
            mo.add_imu(s)
            blind.add_imu(s)
        pose = Pose(float(t), seq.T_world_body[f], np.eye(6) * 1e-4, source="ekf")
        out = mo.process_tracks(float(t), *seq.tracks[f], ekf_pose=pose, ekf_healthy=True)
        if out.pose is not None:
            sources.append(out.pose.source)
            if out.pose.source == "ekf":
                assert out.health.initialised and out.health.reasons[0].startswith("EKF triangulation stands in")
                stand_in_points += len(out.points)
        b = blind.process_tracks(float(t), *seq.tracks[f], ekf_pose=None, ekf_healthy=False)
        assert b.pose is None or b.pose.source == "vio"
    assert mo.vio.initialised and sources[-1] == "vio", sources[-5:]
    assert sources[0] == "ekf" and stand_in_points > 100
    # once the VIO has it, the stand-in never returns while the VIO stays initialised
    first_vio = sources.index("vio")
    assert set(sources[first_vio:]) == {"vio"}
