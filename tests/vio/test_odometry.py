"""The VIO estimate as ODOMETRY: frames, covariance layout, quality and reset counting (analytic cases)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import Config, from_dict
from companion.errors import ConfigError
from companion.geometry import R_from_quat, make_T
from companion.types import Pose, VioHealth
from companion.vio.odometry import QUALITY_FAILED, OdometryReporter, odometry_quality


def _yawed_pose(stamp_s: float, yaw_rad: float, p: tuple[float, float, float], v: tuple[float, float, float],
                rot_var: tuple[float, float, float] = (1e-4, 2e-4, 3e-4), pos_var: float = 0.01) -> Pose:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    cov = np.diag([*rot_var, pos_var, pos_var, pos_var])
    return Pose(stamp_s, make_T(R, np.array(p)), cov, np.array(v, dtype=float), "vio")


def _health(**kw) -> VioHealth:
    base = dict(stamp_s=0.0, initialised=True, tracked_features=120, parallax_px=20.0, scale_observable=True,
                imu_rate_hz=200.0)
    base.update(kw)
    return VioHealth(**base)


def test_a_vehicle_heading_east_reports_forward_speed_in_its_body_frame_and_its_attitude():
    rep = OdometryReporter()
    m = rep.message(_yawed_pose(1.0, math.pi / 2, (3.0, 4.0, -1.0), (0.0, 2.0, -0.5)), _health(), 0.02, 0, True,
                    1_000_000)
    assert m is not None and (m.frame_id, m.child_frame_id) == (20, 12)
    assert m.position_frd_m == pytest.approx((3.0, 4.0, -1.0))
    assert m.velocity_body_frd_m_s == pytest.approx((2.0, 0.0, -0.5))  # east is forward; down stays down
    np.testing.assert_allclose(R_from_quat(np.array(m.q_wxyz)) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    c = m.pose_covariance
    assert len(c) == 21 and (c[0], c[6], c[11]) == pytest.approx((0.01, 0.01, 0.01))  # x, y, z variances
    # the body's roll/pitch variances swap in the world frame when heading east; yaw stays
    assert (c[15], c[18], c[20]) == pytest.approx((2e-4, 1e-4, 3e-4))
    assert c[1] == 0.0 and math.isnan(m.velocity_covariance[0])
    assert m.quality == 90  # a 2 % scale 1-sigma


def test_quality_fails_without_a_vouched_scale_or_an_initialised_vio_and_falls_with_the_scale_sigma():
    assert odometry_quality(_health(), 0.0, True, 0.2) == 100
    assert odometry_quality(_health(), 0.0, False, 0.2) == QUALITY_FAILED  # the scale consensus failed
    assert odometry_quality(_health(initialised=False), 0.0, True, 0.2) == QUALITY_FAILED
    assert odometry_quality(_health(), float("nan"), True, 0.2) == 0  # unknown
    qs = [odometry_quality(_health(), s, True, 0.2) for s in (0.02, 0.06, 0.12, 0.199, 1.0)]
    assert qs == sorted(qs, reverse=True) and qs[0] == 90 and qs[-1] == 1
    assert odometry_quality(_health(scale_observable=False), 0.0, True, 0.2) == 50  # kept, not refreshed


def test_reset_counter_counts_reinitialisations_and_jumps_not_motion():
    rep = OdometryReporter(jump_m=0.5)
    counters = []
    for k in range(10):  # 1 m/s north at 10 Hz: each estimate where the last one's velocity puts it
        m = rep.message(_yawed_pose(0.1 * k, 0.0, (0.1 * k, 0.0, 0.0), (1.0, 0.0, 0.0)), _health(), 0.02, 0, True, k)
        counters.append(m.reset_counter)
    m = rep.message(_yawed_pose(1.0, 0.0, (1.9, 0.0, 0.0), (1.0, 0.0, 0.0)), _health(), 0.02, 0, True, 10)  # 0.9 m jump
    counters.append(m.reset_counter)
    m = rep.message(_yawed_pose(1.1, 0.0, (7.0, 0.0, 0.0), (0.0, 0.0, 0.0)), _health(), 0.02, 1, True, 11)  # re-initialised
    counters.append(m.reset_counter)
    assert counters == [0] * 10 + [1, 2]
    assert rep.message(None, _health(initialised=False), 0.02, 1, True, 12) is None  # nothing to send
    # 300 more estimates standing still but alternating 1 m apart: 299 jumps (the first after the gap
    # has nothing to jump from); the counter wraps at 256 as MAVLink's uint8 does
    counters = [rep.message(_yawed_pose(1.2 + 0.1 * k, 0.0, (float(k % 2), 0.0, 0.0), (0, 0, 0)), _health(), 0.02, 1,
                            True, 13 + k).reset_counter for k in range(300)]
    assert counters[0] == 2 and counters[-1] == (1 + 1 + 299) % 256
    assert max(counters) == 255 and counters[counters.index(255) + 1] == 0


def test_the_first_poses_of_each_initialisation_are_not_sent():
    """The alignment's first poses move by up to a metre as the window settles (a rover: 1.0 m within
    0.6 s, the truth 0.07 m): for ``settle_s`` after each initialisation nothing is sent."""
    rep = OdometryReporter(settle_s=1.0)
    sent = [rep.message(_yawed_pose(0.1 * k, 0.0, (0.0, 0.0, 0.0), (0, 0, 0)), _health(), 0.02, 0, True, k) is not None
            for k in range(15)]
    assert sent == [False] * 10 + [True] * 5
    again = [rep.message(_yawed_pose(1.5 + 0.1 * k, 0.0, (5.0, 0.0, 0.0), (0, 0, 0)), _health(), 0.02, 1, True, 15 + k)
             is not None for k in range(12)]  # re-initialised: settles again
    assert again == [False] * 10 + [True] * 2


def test_sending_the_ekf_sources_pose_back_to_the_ekf_is_refused():
    with pytest.raises(ConfigError, match="config.vio: odometry.send needs source: vio"):
        from_dict(Config, {"vio": {"source": "ekf", "odometry": {"send": True}}})
    from_dict(Config, {"vio": {"source": "vio", "odometry": {"send": True}}})  # accepted: raises nothing
    with pytest.raises(ConfigError, match="jump_m must be > 0"):
        from_dict(Config, {"vio": {"odometry": {"jump_m": 0.0}}})
