"""Triangulation from EKF poses: depths agree with the truth within their own sigma."""

from __future__ import annotations

import numpy as np

from companion.types import Pose
from companion.vio.config import EkfTriangulationConfig
from companion.vio.ekf_triangulation import EkfTriangulator
from sitl.harness.vio_sequences import make_sequence, rover_trajectory


def _run(seq, pose_noise_m: float, rng, cfg=None):
    tri = EkfTriangulator(seq.intrinsics, seq.T_body_cam, cfg or EkfTriangulationConfig(pose_sigma_m=max(pose_noise_m, 1e-3)))
    z_all, err_all = [], []
    out = None
    for f in range(len(seq.cam_t)):
        T = seq.T_world_body[f].copy()
        T[:3, 3] += rng.normal(0, pose_noise_m, 3)
        ids, uv = seq.tracks[f]
        out = tri.add(seq.cam_t[f], Pose(seq.cam_t[f], T, np.eye(6)), ids, uv)
        if len(out) and f > 5:
            # map back through pixels (the output keeps the input pixels)
            lookup = {tuple(u): d for u, d in zip(map(tuple, uv), seq.depths[f])}
            zt = np.array([lookup[tuple(u)] for u in out.uv_px])
            z_all.append(out.sigma_m)
            err_all.append(out.depth_m - zt)
    return np.concatenate(err_all), np.concatenate(z_all), out


def test_depths_within_sigma_on_noisy_pixels_and_poses():
    rng = np.random.default_rng(1)
    seq = make_sequence(rover_trajectory(30.0), 8.0, pixel_sigma_px=1.0, seed=2)
    err, sig, _ = _run(seq, 0.01, rng)
    assert err.size > 2000
    nerr = err / sig
    # errors are consistent with the reported sigma: ~68 % within 1 sigma, > 97 % within 3 sigma
    assert 0.55 < np.mean(np.abs(nerr) < 1.0) < 0.85, np.mean(np.abs(nerr) < 1.0)
    assert np.mean(np.abs(nerr) < 3.0) > 0.97


def test_noise_free_is_exact():
    rng = np.random.default_rng(1)
    seq = make_sequence(rover_trajectory(30.0), 4.0, pixel_sigma_px=0.0, seed=3)
    err, sig, _ = _run(seq, 0.0, rng)
    assert np.max(np.abs(err)) < 1e-6


def test_unhealthy_ekf_reports_nothing_and_restarts():
    seq = make_sequence(rover_trajectory(30.0), 3.0, seed=4)
    tri = EkfTriangulator(seq.intrinsics, seq.T_body_cam)
    for f in range(10):
        ids, uv = seq.tracks[f]
        out = tri.add(seq.cam_t[f], Pose(seq.cam_t[f], seq.T_world_body[f], np.eye(6)), ids, uv)
    assert len(out) > 20
    ids, uv = seq.tracks[10]
    out = tri.add(seq.cam_t[10], None, ids, uv, ekf_healthy=False)
    assert len(out) == 0 and "not healthy" in tri.reasons[0]
    out = tri.add(seq.cam_t[11], Pose(seq.cam_t[11], seq.T_world_body[11], np.eye(6)), *seq.tracks[11])
    assert len(out) == 0  # history restarted: one frame is not enough
