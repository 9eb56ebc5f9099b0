"""Frames, rigid transforms and the pinhole camera.

Conventions, stated once for the whole project:

- World frame: local NED (north, east, down) with its origin at the autopilot's EKF origin.
- Body frame: FRD (forward, right, down), as MAVLink and ArduPilot use it.
- Camera frame: OpenCV optical (x right, y down, z forward along the optical axis).
- ``T_a_b`` is a 4x4 homogeneous transform mapping points expressed in frame ``b`` into frame ``a``:
  ``p_in_a = T_a_b @ p_in_b``. Chains read left to right: ``T_world_cam = T_world_body @ T_body_cam``.
- ``R_a_b`` is the rotation part of ``T_a_b``.
- Quaternions are ``(w, x, y, z)``, Hamilton, and ``q_a_b`` rotates ``b`` vectors into ``a``.
- Euler angles are MAVLink's: roll about x, pitch about y, yaw about z, applied as
  ``R_world_body = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

No ENU anywhere unless a function name says ``enu``.
"""

from companion.geometry.camera import (
    backproject,
    backproject_depth_image,
    pixel_rays,
    project,
)
from companion.geometry.se3 import (
    R_body_cam_forward,
    euler_from_R,
    invert,
    make_T,
    quat_from_R,
    quat_multiply,
    R_from_euler,
    R_from_quat,
    skew,
    so3_exp,
    so3_log,
    transform_points,
)

__all__ = [
    "R_body_cam_forward",
    "R_from_euler",
    "R_from_quat",
    "backproject",
    "backproject_depth_image",
    "euler_from_R",
    "invert",
    "make_T",
    "pixel_rays",
    "project",
    "quat_from_R",
    "quat_multiply",
    "skew",
    "so3_exp",
    "so3_log",
    "transform_points",
]
