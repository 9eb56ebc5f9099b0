"""Typed messages passed between stages.

SI units everywhere; every time is ``stamp_s`` on the daemon's one monotonic clock (seconds), unless
a field name says otherwise (``boot_s`` = the autopilot's boot clock). Frames follow the
conventions in :mod:`companion.geometry`. Arrays are numpy; shapes are given in the docstrings.

Relative and metric depth are distinct types on purpose: nothing downstream of perception accepts
:class:`RelativeDepth`, so unscaled depth cannot reach the map.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError

FloatArray = NDArray[np.floating]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics [px] for an image of ``width`` x ``height`` pixels.

    ``distortion`` holds OpenCV's (k1, k2, p1, p2, k3); all zeros for a rectified image.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0):
            raise ContractError(f"focal lengths must be > 0 px, got fx={self.fx} fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise ContractError(f"image size must be positive, got {self.width}x{self.height}")
        if not all(np.isfinite([self.fx, self.fy, self.cx, self.cy])):
            raise ContractError("intrinsics must be finite")

    @property
    def K(self) -> NDArray[np.float64]:
        """3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @staticmethod
    def from_fov(width: int, height: int, hfov_deg: float) -> "CameraIntrinsics":
        """Square-pixel intrinsics with the principal point at the image centre."""
        f = 0.5 * width / np.tan(np.radians(hfov_deg) * 0.5)
        return CameraIntrinsics(f, f, (width - 1) * 0.5, (height - 1) * 0.5, width, height)

    def scaled(self, width: int, height: int) -> "CameraIntrinsics":
        """The same camera resampled to another resolution."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
            width, height, self.distortion,
        )


@dataclass(frozen=True, eq=False)
class Frame:
    """One camera image. ``image`` is uint8 ``[H, W, 3]`` BGR (OpenCV order) or ``[H, W]`` grey."""

    stamp_s: float
    frame_no: int
    image: NDArray[np.uint8]
    intrinsics: CameraIntrinsics
    T_body_cam: NDArray[np.float64]
    source: str = "unknown"
    # name -> 2-D array travelling with the image (e.g. "emulator_inv_depth" from the simulator)
    attachments: dict[str, NDArray[np.generic]] = field(default_factory=dict)
    capture_boot_s: float | None = None  # capture time on the autopilot's boot clock [s], if the source knows it

    def __post_init__(self) -> None:
        img = self.image
        if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
            raise ContractError(f"image must be uint8 [H, W, 3] or [H, W], got {img.dtype} {img.shape}")
        if img.shape[:2] != (self.intrinsics.height, self.intrinsics.width):
            raise ContractError(
                f"image is {img.shape[1]}x{img.shape[0]} but intrinsics are "
                f"{self.intrinsics.width}x{self.intrinsics.height}"
            )


@dataclass(frozen=True)
class ImuSample:
    """One IMU sample in the body frame (FRD): angular rate [rad/s], specific force [m/s^2]."""

    stamp_s: float
    gyro_rad_s: tuple[float, float, float]
    accel_m_s2: tuple[float, float, float]


@dataclass(frozen=True, eq=False)
class Pose:
    """Body pose in the world frame (local NED of the EKF origin).

    ``cov_6x6`` orders (rotation vector [rad], position [m]), with the rotation perturbation applied
    on the right (body side): ``R = R_hat @ exp(dtheta)``.
    """

    stamp_s: float
    T_world_body: NDArray[np.float64]
    cov_6x6: NDArray[np.float64]
    velocity_world_m_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    source: str = "unknown"

    @property
    def position_ned_m(self) -> NDArray[np.float64]:
        return self.T_world_body[:3, 3]


@dataclass(frozen=True, eq=False)
class SparsePoints:
    """Metric points seen in one frame: pixels ``[N, 2]`` (u, v), z-depth ``[N]`` [m], 1-sigma ``[N]`` [m]."""

    stamp_s: float
    uv_px: NDArray[np.float64]
    depth_m: NDArray[np.float64]
    sigma_m: NDArray[np.float64]
    source: str = "unknown"

    def __post_init__(self) -> None:
        n = len(self.depth_m)
        if self.uv_px.shape != (n, 2) or self.sigma_m.shape != (n,):
            raise ContractError(
                f"SparsePoints needs uv_px [N,2], depth_m [N], sigma_m [N]; got "
                f"{self.uv_px.shape}, {self.depth_m.shape}, {self.sigma_m.shape}"
            )

    def __len__(self) -> int:
        return len(self.depth_m)

    @classmethod
    def empty(cls, stamp_s: float, source: str = "unknown") -> "SparsePoints":
        """No points (a frame with nothing metric in it)."""
        return cls(stamp_s, np.zeros((0, 2)), np.zeros(0), np.zeros(0), source=source)

    def concat(self, other: "SparsePoints") -> "SparsePoints":
        """These points followed by ``other``'s (with this stamp; ``other`` itself when these are none)."""
        if len(self) == 0:
            return other
        return SparsePoints(self.stamp_s, np.concatenate([self.uv_px, other.uv_px]),
                            np.concatenate([self.depth_m, other.depth_m]),
                            np.concatenate([self.sigma_m, other.sigma_m]), source=f"{self.source}+{other.source}")


@dataclass(frozen=True, eq=False)
class RelativeDepth:
    """Raw network output: relative *inverse* depth ``[H, W]`` (affine-ambiguous, larger = nearer).

    Never normalised per frame. ``source`` names the model (or ``emulator``).
    """

    stamp_s: float
    inv_depth: NDArray[np.float32]
    source: str


@dataclass(frozen=True)
class ScaleEstimate:
    """Metric inverse depth = ``scale`` * relative + ``shift`` [1/m], with the 2x2 covariance of (scale, shift)."""

    scale: float
    shift: float
    cov_2x2: tuple[tuple[float, float], tuple[float, float]]
    n_inliers: int
    n_points: int
    residual: float
    healthy: bool
    reasons: tuple[str, ...] = ()
    shift_held: bool = False  # the points did not separate scale from shift: the shift was held at a prior


@dataclass(frozen=True, eq=False)
class DepthMap:
    """Metric z-depth ``[H, W]`` [m] with per-pixel 1-sigma [m] and a validity mask.

    Invalid pixels (edges, sky, beyond range, non-finite) have ``valid == False``; their depth is NaN.
    """

    stamp_s: float
    depth_m: NDArray[np.float32]
    sigma_m: NDArray[np.float32]
    valid: BoolArray
    intrinsics: CameraIntrinsics
    T_world_cam: NDArray[np.float64]
    source: str

    def __post_init__(self) -> None:
        shp = (self.intrinsics.height, self.intrinsics.width)
        for name in ("depth_m", "sigma_m", "valid"):
            if getattr(self, name).shape != shp:
                raise ContractError(f"DepthMap.{name} must be {shp}, got {getattr(self, name).shape}")


class Verdict(enum.Enum):
    """Consensus of the scale checks."""

    HEALTHY = "healthy"
    DEGRADED = "degraded"
    FAILED = "failed"


class CheckResult(enum.Enum):
    AGREE = "agree"
    DISAGREE = "disagree"
    UNAVAILABLE = "unavailable"


@dataclass(frozen=True)
class ScaleCheck:
    """One independent scale reference: its name, outcome and the numbers behind it."""

    name: str
    result: CheckResult
    detail: str
    values: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class ScaleConsensus:
    stamp_s: float
    verdict: Verdict
    checks: tuple[ScaleCheck, ...]
    reasons: tuple[str, ...]


@dataclass(frozen=True)
class VioHealth:
    stamp_s: float
    initialised: bool
    tracked_features: int
    parallax_px: float
    scale_observable: bool
    imu_rate_hz: float
    reasons: tuple[str, ...] = ()


@dataclass(frozen=True)
class OdometryMessage:
    """MAVLink ODOMETRY's fields, in its units and frames (:mod:`companion.vio.odometry`)."""

    time_usec: int
    position_frd_m: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float]
    velocity_body_frd_m_s: tuple[float, float, float]
    pose_covariance: tuple[float, ...]  # 21: upper triangle, row-major, of (x, y, z, roll, pitch, yaw)
    velocity_covariance: tuple[float, ...]  # 21, NaN first: unknown
    reset_counter: int
    quality: int
    frame_id: int = 20  # MAV_FRAME_LOCAL_FRD
    child_frame_id: int = 12  # MAV_FRAME_BODY_FRD
    estimator_type: int = 3  # MAV_ESTIMATOR_TYPE_VIO


@dataclass(frozen=True, eq=False)
class Path:
    """Planned path: waypoints ``[N, 2]`` north/east [m] in the world frame, plus a target down [m] each."""

    stamp_s: float
    waypoints_ne_m: NDArray[np.float64]
    down_m: NDArray[np.float64]
    cost: float


class Action(enum.Enum):
    PROCEED = "proceed"
    SLOW = "slow"
    HOLD = "hold"


@dataclass(frozen=True)
class Setpoint:
    """A position + velocity + yaw target in the world frame (local NED)."""

    stamp_s: float
    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]
    yaw_rad: float
    # SET_POSITION_TARGET_LOCAL_NED type_mask (set bit = ignore); None: the MAVLink layer picks one
    type_mask: int | None = None


@dataclass(frozen=True)
class GateDecision:
    stamp_s: float
    action: Action
    allow_descent: bool
    speed_limit_m_s: float
    reasons: tuple[str, ...]
