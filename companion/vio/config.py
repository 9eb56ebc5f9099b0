"""Configuration of the metric-odometry source (VIO or EKF-pose triangulation)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from companion.types import CameraIntrinsics

# The geometric pixel parameters (corner spacing, keyframe parallax, the rotation check's outlier
# flow, ``EstimatorConfig.init_min_parallax_px``) are given at this focal length, 320 px wide with a
# 90 deg field of view, where they were tuned; a camera with another focal length uses them scaled by
# :func:`pixel_scale`, so they span the same angle at any resolution (:func:`frontend_pixels`).
REFERENCE_FOCAL_PX = 160.0


@dataclass
class ImuMonitorConfig:
    min_rate_hz: float = 30.0  # below this the IMU is too slow for VIO [Hz]
    max_gap_s: float = 0.1  # a gap longer than this between samples counts as a gap [s]
    max_gap_fraction: float = 0.05  # more than this share of the recent time in gaps: too gappy [-]
    reboot_backjump_s: float = 0.5  # time going back by more than this means the autopilot rebooted [s]
    max_accel_m_s2: float = 160.0  # larger |specific force| is a corrupt sample [m/s^2]
    max_gyro_rad_s: float = 35.0  # larger |rate| is a corrupt sample [rad/s]
    window_s: float = 1.0  # length of the recent history the verdict is computed over [s]
    buffer_s: float = 10.0  # samples older than this are dropped [s]

    def validate(self) -> None:
        for name in ("min_rate_hz", "max_gap_s", "window_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.buffer_s < self.window_s:
            raise ValueError(f"buffer_s {self.buffer_s} must be >= window_s {self.window_s}")


@dataclass
class FrontendConfig:
    """Front-end settings. ``min_distance_px``, ``rotation_check_px`` and ``keyframe_parallax_px`` are pixels at
    ``REFERENCE_FOCAL_PX`` (scaled to the camera); the other ``[px]`` values are image pixels (:func:`frontend_pixels`)."""

    max_features: int = 200  # tracked corners per frame
    grid_rows: int = 6  # detection grid, rows
    grid_cols: int = 8  # detection grid, columns
    quality_level: float = 0.01  # Shi-Tomasi quality relative to the best corner [-]
    min_distance_px: float = 15.0  # minimum spacing between corners [px]
    flat_gradient_grey_px: float = 1.8  # rms image gradient below this is textureless (sensor noise only) [grey levels/px]
    max_flat_fraction: float = 0.05  # a KLT window more textureless than this is on a silhouette: no corner, track dropped [-]
    klt_window_px: int = 15  # KLT window side [px] (15 beat 21 on rendered rover and copter frames: less patch deformation over the ground)
    klt_levels: int = 3  # pyramid levels above the base image
    klt_levels_predicted: int = 1  # pyramid levels when starting from a flow prediction
    predict_flow: bool = True  # KLT starts from each track's last rotation-compensated flow (rotation-only retry on failure)
    affine_refine: bool = True  # refine each KLT position by affine LK against the track's own template (no drift on expanding ground)
    affine_window_px: int = 15  # template side [px] (an even value is rounded up to odd)
    affine_iterations: int = 15  # inverse-compositional iterations per track and frame
    affine_eps_px: float = 0.02  # converged when an iteration moves the centre less than this [px]
    affine_max_last_step_px: float = 0.1  # not converged, the last iteration moving the centre more than this rejects the track [px]
    affine_max_rms: float = 12.0  # rms template residual (offset removed) above this rejects a track [grey levels]
    affine_max_shift_px: float = 3.0  # refinement moving a KLT position farther than this rejects the track [px]
    affine_max_stretch: float = 3.0  # warp singular values beyond [1/x, x] reject the track [-]
    affine_reanchor_stretch: float = 1.3  # warp singular values beyond [1/x, x] take a new template [-]
    fb_max_px: float = 1.0  # forward-backward disagreement above this rejects a track [px]
    ransac_px: float = 1.0  # essential-matrix RANSAC threshold [px]
    rotation_check_px: float = 25.0  # tracks this far from the IMU-rotation prediction + epipolar fit are outliers [px]
    keyframe_parallax_px: float = 12.0  # median rotation-compensated parallax that makes a keyframe [px]
    keyframe_min_tracks: int = 60  # fewer tracks than this makes a keyframe [-]
    opencv_threads: int = 1  # cv2.setNumThreads; 1 keeps the front end off the other stages' cores


@dataclass
class EstimatorConfig:
    """Back-end settings; the reprojection noise and thresholds (``pixel_sigma_px``, ``huber_px``,
    ``outlier_px``) are image pixels (a tracker's noise is about constant in pixels), while
    ``init_min_parallax_px`` is pixels at ``REFERENCE_FOCAL_PX`` (a geometric threshold, scaled)."""

    window_size: int = 12  # frames in the sliding window (a copter: COPTER_WINDOW_SIZE, see vio_config_for)
    max_pending_frames: int = 3  # frames waiting for the IMU to reach them (link latency)
    gyro_noise_rad_s_rt_hz: float = 2.0e-3  # gyro white noise density [rad/s/sqrt(Hz)]
    accel_noise_m_s2_rt_hz: float = 2.0e-2  # accelerometer white noise density [m/s^2/sqrt(Hz)]
    gyro_bias_rw_rad_s2_rt_hz: float = 2.0e-5  # gyro bias random walk [rad/s^2/sqrt(Hz)]
    accel_bias_rw_m_s3_rt_hz: float = 5.0e-4  # accelerometer bias random walk [m/s^3/sqrt(Hz)]
    pixel_sigma_px: float = 1.0  # feature position noise [px]
    huber_px: float = 2.0  # Huber threshold of the reprojection residual [px]
    outlier_px: float = 6.0  # observations with a larger residual after a solve are dropped [px]
    max_iterations: int = 4  # least-squares iterations per frame
    solver: Literal["lm_schur", "scipy"] = "lm_schur"  # lm_schur: LM with landmark Schur complement; scipy: least_squares trf/lsmr
    init_min_frames: int = 20  # frames needed before the initialisation is tried
    init_attempt_every: int = 2  # frames between initialisation attempts (each tries a structure from motion)
    init_retry_frames: int = 5  # frames after an attempt whose structure from motion succeeded (it cost the most) [-]
    init_window_frames: int = 24  # frames (keyframes + newest) the initialisation window holds at most
    init_min_accel_std_m_s2: float = 0.15  # specific-force excitation below this: not exciting enough [m/s^2]
    init_max_scale_rel_sigma: float = 0.25  # linear-alignment scale 1-sigma above this (relative): refuse [-]
    init_max_window_scale_rel_sigma: float = 0.05  # after the window solve: scale 1-sigma above this refuses the initialisation [-]
    init_min_parallax_px: float = 15.0  # parallax of the SfM reference pair [px]
    # the initialisation's gyro bias estimate above this refuses it: a calibrated MEMS gyro's bias is a
    # few mrad/s, a larger estimate says the window's visual rotations are wrong (a climbing copter's
    # structure from motion gave 0.074 rad/s, and a scale 25 % off) [rad/s]
    init_max_gyro_bias_rad_s: float = 0.03
    scale_min_accel_std_m_s2: float = 0.1  # window excitation below this: scale reported unobservable [m/s^2]
    scale_max_rel_sigma: float = 0.2  # window scale 1-sigma (from the window's covariance) above this: scale reported unobservable [-]
    min_landmark_obs: int = 3  # frames that must see a landmark before it enters the optimisation
    max_landmarks: int = 150  # landmarks in the optimisation (the best-tracked first)
    min_depth_m: float = 0.3  # landmarks nearer than this are rejected [m]
    max_depth_m: float = 80.0  # landmarks farther than this are rejected [m]


def pixel_scale(intrinsics: CameraIntrinsics) -> float:
    """Image pixels per reference pixel: the camera's mean focal length over ``REFERENCE_FOCAL_PX``.

    Rounded to 1e-9: ``from_fov(320, 240, 90)`` gives 160.00000000000003 px, and the reference camera
    must get the configured values exactly (a corner spacing of 15.000000000000004 px already picks
    other corners: OpenCV compares integer corner distances against it).
    """
    return round(0.5 * (float(intrinsics.fx) + float(intrinsics.fy)) / REFERENCE_FOCAL_PX, 9)


@dataclass(frozen=True)
class FrontendPixels:
    """:class:`FrontendConfig`'s pixel parameters for one camera, in its image pixels (:func:`frontend_pixels`)."""

    scale: float  # image pixels per reference pixel (:func:`pixel_scale`) [-]
    # geometric: angles, scaled
    min_distance_px: float
    rotation_check_px: float
    keyframe_parallax_px: float
    # the tracker's patches and precision: image pixels, as configured
    klt_window_px: int
    klt_levels: int
    klt_levels_predicted: int
    affine_window_px: int  # odd
    affine_eps_px: float
    affine_max_last_step_px: float
    affine_max_shift_px: float
    fb_max_px: float
    ransac_px: float


def frontend_pixels(cfg: FrontendConfig, intrinsics: CameraIntrinsics) -> FrontendPixels:
    """``cfg``'s pixel parameters at ``intrinsics``: the geometric ones scaled by ``s =`` :func:`pixel_scale`.

    Scaled by ``s`` (they stand for angles: the same corner layout, keyframe spacing and outlier
    flow at any resolution): ``min_distance_px``, ``keyframe_parallax_px``, ``rotation_check_px``
    (and the back end scales ``EstimatorConfig.init_min_parallax_px`` the same way).

    Kept in image pixels (they describe the tracker's patches and its sub-pixel precision, which are
    about constant in pixels): the KLT and affine windows, the pyramid depths, the forward-backward,
    RANSAC and affine convergence thresholds. Measured on the rendered rover drive at 640x480
    (150 frames, tracks against the rendered truth): with these in image pixels the tracks' median
    error is 0.18 px (0.22 px at 320x240, so half the angle) and 74 tracks a frame survive; scaled
    by 2 (31 px windows, 4 pyramid levels, 2 px thresholds) the error grows to 0.54 px and 36
    survive (a larger patch deforms more over the ground, and more windows reach into the sky and
    are dropped as silhouettes); one more pyramid level alone loses more tracks to KLT, not fewer (the flow
    prediction already starts KLT near the answer).
    """
    s = pixel_scale(intrinsics)
    if not s > 0:
        raise ValueError(f"focal length must be > 0, got {intrinsics.fx}, {intrinsics.fy}")
    return FrontendPixels(
        scale=s,
        min_distance_px=cfg.min_distance_px * s,
        rotation_check_px=cfg.rotation_check_px * s,
        keyframe_parallax_px=cfg.keyframe_parallax_px * s,
        klt_window_px=int(cfg.klt_window_px),
        klt_levels=cfg.klt_levels,
        klt_levels_predicted=cfg.klt_levels_predicted,
        affine_window_px=2 * (int(cfg.affine_window_px) // 2) + 1,
        affine_eps_px=cfg.affine_eps_px,
        affine_max_last_step_px=cfg.affine_max_last_step_px,
        affine_max_shift_px=cfg.affine_max_shift_px,
        fb_max_px=cfg.fb_max_px,
        ransac_px=cfg.ransac_px,
    )


@dataclass
class EkfTriangulationConfig:
    min_observations: int = 3  # frames a feature must be seen in
    min_parallax_deg: float = 1.0  # ray angle below this: depth not reported [deg]
    max_rel_sigma: float = 0.2  # depth 1-sigma/depth above this: not reported [-]
    max_frames: int = 12  # observations of a track used: its first (longest baseline) and the most recent
    pixel_sigma_px: float = 1.0  # feature position noise [px]
    pose_sigma_m: float = 0.02  # relative position noise of the EKF poses between frames [m]
    max_reproj_px: float = 3.0  # rms reprojection above this rejects the point [px]


@dataclass
class OdometryOutputConfig:
    send: bool = False  # send the VIO to the autopilot as ODOMETRY (needs source: vio; ArduPilot VISO_TYPE 3)
    max_scale_rel_sigma: float = 0.2  # quality falls from 100 to 1 as the window's scale 1-sigma reaches this [-]
    jump_m: float = 0.5  # a position jump beyond this from the previous estimate counts as a reset [m]
    # nothing is sent for this long after each initialisation: its first poses are the alignment's and
    # moved 1.0 m within 0.6 s of a rover's initialisation (truth 0.07 m), velocity as rough [s]
    settle_s: float = 1.0

    def validate(self) -> None:
        if not self.settle_s >= 0:
            raise ValueError(f"odometry.settle_s must be >= 0, got {self.settle_s}")
        if not (self.max_scale_rel_sigma > 0 and self.jump_m > 0):
            raise ValueError(f"odometry.max_scale_rel_sigma and odometry.jump_m must be > 0, got "
                             f"{self.max_scale_rel_sigma}, {self.jump_m}")


@dataclass
class ExcitationConfig:
    """Stop-and-go while the VIO initialises (on the EKF triangulation's points meanwhile): moving at one
    speed leaves the metric scale unobservable (the accelerometer sees only gravity), so the speed
    limit swings between its full value and ``1 - depth`` of it every ``period_s``."""

    enabled: bool = True  # only with source: vio, while the VIO is not initialised
    period_s: float = 4.0  # one slow-fast-slow swing [s]
    depth: float = 0.8  # the speed limit falls to (1 - depth) of itself at the slow end [-]

    def validate(self) -> None:
        if not (self.period_s > 0 and 0.0 <= self.depth <= 1.0):
            raise ValueError(f"excitation.period_s must be > 0 and excitation.depth in [0, 1], got "
                             f"{self.period_s}, {self.depth}")


# A rover observes its scale only while it speeds up, brakes or turns: 12 frames hold more of that
# than 10 (rendered rover, 40 Hz IMU: median landmark depth error 3.2 -> 2.7 %, back end 10.9 -> 14.2
# ms). A copter's manoeuvres observe it within 10 (0.8 % either way), where its larger landmark count
# keeps the back end at 13 ms instead of 16.
COPTER_WINDOW_SIZE = 10


@dataclass
class VioConfig:
    source: Literal["vio", "ekf"] = "vio"  # vio: visual-inertial estimator; ekf: triangulate from EKF poses
    max_features: int = 200  # tracked corners per frame (copied into the front end)
    imu: ImuMonitorConfig = field(default_factory=ImuMonitorConfig)
    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    ekf: EkfTriangulationConfig = field(default_factory=EkfTriangulationConfig)
    odometry: OdometryOutputConfig = field(default_factory=OdometryOutputConfig)
    excitation: ExcitationConfig = field(default_factory=ExcitationConfig)

    def validate(self) -> None:
        self.imu.validate()
        self.odometry.validate()
        self.excitation.validate()
        if self.odometry.send and self.source != "vio":
            raise ValueError(f"odometry.send needs source: vio (the {self.source!r} source's pose is the "
                             "autopilot's own EKF; sending it back would feed the EKF itself)")
        if self.estimator.init_window_frames < self.estimator.init_min_frames:
            raise ValueError("estimator.init_window_frames must be >= init_min_frames")
        for name in ("init_attempt_every", "init_retry_frames"):
            if getattr(self.estimator, name) < 1:
                raise ValueError(f"estimator.{name} must be >= 1, got {getattr(self.estimator, name)}")
        if self.estimator.window_size < 4:
            raise ValueError(f"estimator.window_size must be >= 4, got {self.estimator.window_size}")
        if self.max_features < 20:
            raise ValueError(f"max_features must be >= 20, got {self.max_features}")


def vio_config_for(kind: str, base: VioConfig | None = None) -> VioConfig:
    """``base`` (default: the defaults) as a user would set it for a vehicle of ``kind`` ("rover" or
    "copter"): a copter's estimator window is :data:`COPTER_WINDOW_SIZE` frames."""
    base = base or VioConfig()
    if kind == "copter":
        return replace(base, estimator=replace(base.estimator, window_size=COPTER_WINDOW_SIZE))
    return base
