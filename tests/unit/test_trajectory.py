import numpy as np

from companion.geometry import R_from_euler, quat_from_R
from companion.geometry.trajectory import PoseHistory, slerp


def test_interpolates_between_samples_and_refuses_far_extrapolation():
    h = PoseHistory(max_extrapolation_s=0.05)
    for k in range(11):
        t = 0.1 * k
        h.add_position(t, [2.0 * t, 0.0, 0.0])  # 2 m/s north
        h.add_attitude(t + 0.01, quat_from_R(R_from_euler(0, 0, 0.5 * t)))  # yaw 0.5 rad/s
    T = h.T_world_body_at(0.555)
    np.testing.assert_allclose(T[:3, 3], [1.11, 0, 0], atol=1e-9)
    yaw = np.arctan2(T[1, 0], T[0, 0])
    np.testing.assert_allclose(yaw, 0.5 * (0.555 - 0.01), atol=1e-6)
    assert h.T_world_body_at(1.2) is None
    assert h.T_world_body_at(1.04) is not None


def test_time_going_backwards_restarts_the_history():
    h = PoseHistory()
    h.add_position(10.0, [1, 0, 0])
    h.add_attitude(10.0, [1, 0, 0, 0])
    h.add_position(0.5, [5, 0, 0])
    h.add_attitude(0.5, [1, 0, 0, 0])
    assert h.T_world_body_at(10.0) is None
    np.testing.assert_allclose(h.T_world_body_at(0.5)[:3, 3], [5, 0, 0])


def test_slerp_halfway_is_half_the_angle():
    q0 = quat_from_R(R_from_euler(0, 0, 0.0))
    q1 = quat_from_R(R_from_euler(0, 0, 1.0))
    q = slerp(q0, q1, 0.5)
    np.testing.assert_allclose(q, quat_from_R(R_from_euler(0, 0, 0.5)), atol=1e-12)


def test_wait_covering_returns_once_a_later_sample_arrives_and_times_out_otherwise():
    import threading

    h = PoseHistory()
    h.add_position(1.0, [0, 0, 0])
    h.add_attitude(1.0, [1, 0, 0, 0])
    assert h.wait_covering(1.0, timeout_s=0.0)
    assert not h.wait_covering(1.05, timeout_s=0.05)  # nothing after 1.05 s arrives

    def later():
        h.add_position(1.1, [1, 0, 0])
        h.add_attitude(1.1, [1, 0, 0, 0])

    threading.Timer(0.05, later).start()
    assert h.wait_covering(1.05, timeout_s=5.0)
    np.testing.assert_allclose(h.T_world_body_at(1.05)[:3, 3], [0.5, 0, 0], atol=1e-9)  # interpolated, not held
