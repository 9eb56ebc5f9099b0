"""The VIO-vs-EKF baseline: the two displacements over the same recent window, one VIO world at a time."""

from __future__ import annotations

import numpy as np
import pytest

from vio_helpers import feed

from companion.errors import ContractError
from companion.perception.checks import vio_ekf_check
from companion.perception.config import DepthConfig
from companion.types import CheckResult, ImuSample
from companion.vio.baseline import VioEkfBaseline, window_displacements
from sitl.harness.vio_sequences import copter_trajectory, make_sequence


def _rotz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_the_window_ends_at_the_frame_and_spans_the_window_before_it() -> None:
    t = np.arange(0.0, 10.0, 0.1)
    p_ekf = np.stack([2.0 * t, np.zeros_like(t), np.zeros_like(t)], axis=1)  # 2 m/s north
    p_vio = (_rotz(1.0) @ (1.1 * p_ekf).T).T + 5.0  # its own yaw and origin, 10 % long
    dv, de = window_displacements(t, p_vio, p_ekf, stamp_s=6.02, window_s=3.0, max_gap_s=0.5)
    assert np.linalg.norm(de) == pytest.approx(6.0, abs=1e-9)  # 3.0 s to 6.0 s
    assert np.linalg.norm(dv) / np.linalg.norm(de) == pytest.approx(1.1)
    assert window_displacements(t, p_vio, p_ekf, stamp_s=-1.0, window_s=3.0, max_gap_s=0.5) is None
    # a hole in the samples (the odometry fell behind): no continuous baseline
    keep = (t < 4.0) | (t > 5.0)
    assert window_displacements(t[keep], p_vio[keep], p_ekf[keep], 6.02, 3.0, 0.5) is None


def test_a_new_vio_world_or_an_ekf_jump_starts_the_history_afresh() -> None:
    b = VioEkfBaseline(window_s=1.0, max_gap_s=0.5)
    for k in range(20):
        b.add(0.1 * k, np.array([0.1 * k, 0, 0]), np.array([0.1 * k, 0, 0]), reset_counter=0)
    d = b.displacements(1.9)
    assert d is not None and np.linalg.norm(d[1]) == pytest.approx(1.0)
    b.add(2.0, np.array([50.0, 0, 0]), np.array([2.0, 0, 0]), reset_counter=1)  # re-initialised
    assert b.displacements(2.0) is None
    b.add(2.1, np.array([50.1, 0, 0]), np.array([2.1, 0, 0]), reset_counter=1)
    d = b.displacements(2.1)
    assert d is not None and np.linalg.norm(d[0]) == pytest.approx(0.1)  # only the new world's samples
    b.clear()
    assert b.displacements(2.1) is None
    with pytest.raises(ContractError):
        VioEkfBaseline(window_s=0.0)


def test_a_vio_diverging_on_an_accelerometer_bias_step_fails_the_vio_vs_ekf_check_within_its_window() -> None:
    """The IMU the VIO integrates gets a 1.5 m/s^2 bias step (what the simulator's imu_bias fault
    does to the streamed IMU); the VIO's own health does not see it, its displacement against the
    EKF's (here the truth, a GPS-aided EKF does not run away) does: never before the step, within
    ``checks.vio_window_s`` after it."""
    onset_s, bias = 4.5, np.array([1.5, 1.5, 0.0])
    seq = make_sequence(copter_trajectory(40.0), 7.0, imu_rate_hz=200.0, pixel_sigma_px=0.5, seed=1)
    _, outs = feed(seq, imu_fault=lambda k, t, g, a: [ImuSample(t, tuple(g), tuple(a + (bias if t >= onset_s else 0.0)))])
    cc = DepthConfig().checks
    bl = VioEkfBaseline(cc.vio_window_s)
    results: list[tuple[float, CheckResult]] = []
    for f, o in enumerate(outs):
        if o.pose is None or o.pose.source != "vio":
            continue
        bl.add(o.pose.stamp_s, np.asarray(o.pose.position_ned_m), seq.T_world_body[f, :3, 3], 0)
        d = bl.displacements(o.pose.stamp_s)
        if d is not None:
            results.append((float(seq.cam_t[f]), vio_ekf_check(d[0], d[1], True, cc).result))
    before = [r for t, r in results if t < onset_s]
    assert CheckResult.AGREE in before and CheckResult.DISAGREE not in before, before
    first = next(t for t, r in results if t >= onset_s and r is CheckResult.DISAGREE)
    assert first - onset_s <= cc.vio_window_s, first
