"""SO(3)/SE(3) helpers as pure numpy functions. Conventions: see ``companion.geometry``."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError

Mat3 = NDArray[np.float64]
Mat4 = NDArray[np.float64]


def _check_R(R: NDArray, name: str = "R") -> None:
    if np.shape(R) != (3, 3):
        raise ContractError(f"{name} must be a 3x3 rotation matrix, got shape {np.shape(R)}")


def skew(v: NDArray) -> Mat3:
    """Cross-product matrix: ``skew(a) @ b == cross(a, b)``."""
    x, y, z = np.asarray(v, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(phi: NDArray) -> Mat3:
    """Rodrigues: rotation matrix of the rotation vector ``phi`` [rad]."""
    phi = np.asarray(phi, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(phi))
    K = skew(phi)
    if theta < 1e-8:
        # second-order Taylor expansion keeps orthogonality to ~1e-16 here
        return np.eye(3) + K + 0.5 * K @ K
    # R = I + sin(t)/t K + (1 - cos(t))/t^2 K^2
    return np.eye(3) + (np.sin(theta) / theta) * K + ((1.0 - np.cos(theta)) / theta**2) * K @ K


def so3_log(R: NDArray) -> NDArray[np.float64]:
    """Rotation vector [rad] of a rotation matrix (inverse of :func:`so3_exp`)."""
    _check_R(R)
    R = np.asarray(R, dtype=np.float64)
    cos_t = np.clip((np.trace(R) - 1.0) * 0.5, -1.0, 1.0)
    theta = float(np.arccos(cos_t))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-8:
        return 0.5 * w
    if np.pi - theta < 1e-6:
        # near pi: axis from the symmetric part, sign from w where it is informative
        B = 0.5 * (R + np.eye(3))
        axis = np.sqrt(np.clip(np.diag(B), 0.0, None))
        k = int(np.argmax(axis))
        axis = B[k] / max(axis[k], 1e-12)
        axis /= np.linalg.norm(axis)
        if np.dot(axis, w) < 0:
            axis = -axis
        return theta * axis
    return (theta / (2.0 * np.sin(theta))) * w


def make_T(R: NDArray | None = None, t: NDArray | None = None) -> Mat4:
    """4x4 transform from a rotation and a translation (both optional)."""
    T = np.eye(4)
    if R is not None:
        _check_R(R)
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert(T: NDArray) -> Mat4:
    """Inverse of a rigid transform: ``invert(T_a_b) == T_b_a``."""
    if np.shape(T) != (4, 4):
        raise ContractError(f"T must be 4x4, got shape {np.shape(T)}")
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform_points(T_a_b: NDArray, p_in_b: NDArray) -> NDArray[np.float64]:
    """Map points ``[N, 3]`` (or ``[3]``) in frame b into frame a."""
    p = np.asarray(p_in_b, dtype=np.float64)
    if p.shape[-1] != 3:
        raise ContractError(f"points must be [..., 3], got shape {p.shape}")
    return p @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def R_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Mat3:
    """``R_world_body = Rz(yaw) Ry(pitch) Rx(roll)`` (MAVLink / aerospace ZYX)."""
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def euler_from_R(R: NDArray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) [rad] of ``R_world_body``; inverse of :func:`R_from_euler`."""
    _check_R(R)
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(R[2, 1], R[2, 2]))
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    return roll, pitch, yaw


def R_from_quat(q_wxyz: NDArray) -> Mat3:
    """Rotation matrix of a unit quaternion (w, x, y, z); the quaternion is normalised first."""
    q = np.asarray(q_wxyz, dtype=np.float64).reshape(4)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or n < 1e-9:
        raise ContractError(f"quaternion must be finite and non-zero, got {q}")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_R(R: NDArray) -> NDArray[np.float64]:
    """Unit quaternion (w, x, y, z) with w >= 0 of a rotation matrix (Shepperd's method)."""
    _check_R(R)
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_multiply(a: NDArray, b: NDArray) -> NDArray[np.float64]:
    """Hamilton product ``a * b`` of (w, x, y, z) quaternions."""
    aw, ax, ay, az = np.asarray(a, dtype=np.float64).reshape(4)
    bw, bx, by, bz = np.asarray(b, dtype=np.float64).reshape(4)
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def R_body_cam_forward(pitch_down_rad: float = 0.0) -> Mat3:
    """``R_body_cam`` of a forward-looking camera (optical z along body x), tilted down by ``pitch_down_rad``.

    Camera x (right) = body y, camera y (down) = body z, camera z (forward) = body x, then a
    rotation about the body y axis pitches the optical axis down.
    """
    R0 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    # pitching the camera nose-down is a negative pitch of the body-fixed mount about body y
    return R_from_euler(0.0, -pitch_down_rad, 0.0) @ R0
