"""Configuration of depth inference, scale recovery, scale checks and edge masking."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass
class ModelConfig:
    # network input height, width [px]; multiples of 14 (ViT patch). The default is the shipped
    # model's fixed size (companion/perception/models/MODEL_CARD.md); a Depth Anything V2 export
    # sets its own (EXPORT.md)
    input_hw: tuple[int, int] = (238, 322)
    providers: tuple[str, ...] = ("TensorRT", "CUDA", "CPU")  # execution providers, tried in this order
    intra_op_threads: int = 0  # onnxruntime threads inside one operator (0 = onnxruntime's default)
    inter_op_threads: int = 1  # onnxruntime threads across operators
    min_finite_fraction: float = 0.99  # an output with fewer finite pixels than this is a model error [-]

    def validate(self) -> None:
        h, w = self.input_hw
        if h <= 0 or w <= 0 or h % 14 or w % 14:
            raise ValueError(f"input_hw must be positive multiples of 14, got {self.input_hw}")
        known = {"TensorRT", "CUDA", "CPU"}
        if not self.providers or not set(self.providers) <= known:
            raise ValueError(f"providers must be a non-empty subset of {sorted(known)}, got {self.providers}")
        for name in ("intra_op_threads", "inter_op_threads"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 (0: onnxruntime's choice), got {getattr(self, name)}")


@dataclass
class ScaleFitConfig:
    mode: Literal["scale_shift", "scale_only"] = "scale_shift"  # metric 1/z = s*rel + t, or s*rel with t = 0
    min_points: int = 20  # fewer usable sparse points than this: no fit [-]
    min_inliers: int = 15  # fewer inliers than this: unhealthy [-]
    min_inlier_ratio: float = 0.4  # lower inlier share of the usable points: unhealthy [-]
    min_depth_m: float = 0.3  # sparse points nearer than this are not used [m]
    max_depth_m: float = 30.0  # sparse points farther than this are not used [m]
    sigma_floor_rel: float = 0.02  # each point's inverse-depth sigma is at least this share of 1/z [-]
    ransac_iterations: int = 64  # hypotheses drawn (2-point samples; 1-point in scale_only)
    ransac_threshold: float = 3.0  # inlier if |residual| < this many sigmas [-]
    ransac_seed: int = 0  # seed of the sampler, so a fit is reproducible
    irls_loss: Literal["huber", "tukey"] = "tukey"  # robust loss of the refinement
    irls_iterations: int = 8  # refinement iterations (stops early on convergence)
    huber_k: float = 1.345  # Huber corner [robust sigmas]
    tukey_c: float = 4.685  # Tukey cut-off [robust sigmas]
    max_residual_rel: float = 0.25  # RMS relative inverse-depth residual of the inliers above this: unhealthy [-]
    max_scale_sigma_rel: float = 0.1  # 1-sigma of the scale above this share of it: unhealthy [-]
    min_rel_spread: float = 1e-6  # spread (std) of the relative values at the points below this: degenerate
    # a fitted shift less certain than this (1-sigma) is not used: the filter's shift is held, or 0
    # before there is one (points near the camera only pin s r + t there; mapping.fit doc) [1/m]
    max_shift_sigma: float = 0.01
    # the flat-ground prior's points enter the fit only while the sparse points alone do not give a
    # healthy scale this certain (1-sigma share of the scale; fit_with_prior); 0: in every fit (the
    # default: the rover's recovery from a scale failure was tuned with it, docs/perception.md) [-]
    prior_drop_scale_sigma_rel: float = 0.0

    def validate(self) -> None:
        if self.min_points < 3 or self.min_inliers < 2:
            raise ValueError("min_points must be >= 3 and min_inliers >= 2")
        if not 0.0 < self.min_depth_m < self.max_depth_m:
            raise ValueError(f"need 0 < min_depth_m < max_depth_m, got {self.min_depth_m}, {self.max_depth_m}")
        if self.ransac_iterations < 1 or self.ransac_threshold <= 0:
            raise ValueError("ransac_iterations must be >= 1 and ransac_threshold > 0")
        if not self.prior_drop_scale_sigma_rel >= 0:
            raise ValueError(f"prior_drop_scale_sigma_rel must be >= 0, got {self.prior_drop_scale_sigma_rel}")


@dataclass
class ScaleFilterConfig:
    kind: Literal["kalman", "ema"] = "kalman"  # temporal filter on (log s, t); ema is the simple baseline
    ema_alpha: float = 0.2  # EMA weight of the new value [-]
    process_logs_per_sqrt_s: float = 0.03  # random-walk density of log(scale) (~1 %/frame at 10 Hz) [1/sqrt(s)]
    process_shift_per_sqrt_s: float = 0.003  # random-walk density of the shift [1/m/sqrt(s)]
    meas_floor_logs: float = 0.04  # added 1-sigma of a measured log(scale): frame-to-frame fit scatter from biased sparse points (triangulation, ground prior) [-]
    meas_floor_shift: float = 0.02  # added 1-sigma of a measured shift: its fits scatter most (near points only) [1/m]
    gate_chi2: float = 13.8  # Mahalanobis^2 above this rejects a measurement (2 dof, 99.9 %) [-]
    reset_after_rejections: int = 5  # this many consecutive rejections: re-initialise on the new value
    max_age_s: float = 1.0  # no accepted measurement for this long: the scale is stale and unusable [s]
    default_dt_s: float = 0.1  # prediction step when stamps do not advance [s]

    def validate(self) -> None:
        if not 0.0 < self.ema_alpha <= 1.0:
            raise ValueError(f"ema_alpha must be in (0, 1], got {self.ema_alpha}")
        if self.gate_chi2 <= 0 or self.reset_after_rejections < 1 or self.max_age_s <= 0:
            raise ValueError("gate_chi2, reset_after_rejections and max_age_s must be > 0")


@dataclass
class EdgeConfig:
    rel_threshold: float = 0.05  # edge where |Sobel grad of 1/z| / (1/z) exceeds this [1/px]
    dilate_radius_px: int = 6  # edge mask grown by this radius (the emulator bench: 0.05 / 6 px removes ~95 % of mixed-depth phantoms) [px]
    sky_rel_below: float = 0.0  # relative values <= this are sky (the network's far plateau) [-]
    # the pixel figures above (and sigma.edge_decay_px) hold for an image this wide; other widths
    # scale them (threshold / k, radius * k, k = width / this), so the mask covers the same angles [px]
    reference_width_px: int = 640

    def validate(self) -> None:
        if self.reference_width_px <= 0:
            raise ValueError(f"reference_width_px must be > 0, got {self.reference_width_px}")
        if self.rel_threshold <= 0 or self.dilate_radius_px < 0:
            raise ValueError("rel_threshold must be > 0 and dilate_radius_px >= 0")


@dataclass
class SigmaConfig:
    model_sigma_rel: float = 0.05  # network error 1-sigma as a share of depth (grows with depth) [-]
    edge_sigma_rel: float = 0.2  # extra 1-sigma share of depth right next to an edge [-]
    edge_decay_px: float = 6.0  # the edge term decays with this length scale away from edges [px]


@dataclass
class PointOverlayConfig:
    """Metric points the dense depth contradicts (perception.depth_map.overlay_points)."""

    # a sparse metric point nearer than the dense depth at its pixel by more than this many combined
    # sigma (and by min_rel) is a surface the network missed (a log's face read as the ground behind
    # it): its pixel's neighbourhood takes the point's depth, so the map sees the surface there
    enabled: bool = True
    k_sigma: float = 3.0  # [sigma]
    min_rel: float = 0.15  # and the dense depth farther than (1 + this) x the point's [-]
    max_sigma_rel: float = 0.1  # only points whose own 1-sigma is at most this share of their depth [-]
    radius_px: int = 8  # half side of the square written around the point, at edges.reference_width_px [px]
    # > 0: a point *farther* than the dense depth (the same test) gives its depth to the pixels of its
    # square whose dense depth lies within this share of the dense depth at its pixel (the smooth
    # surface it sees through: a hole the network reads as level ground); 0: near points only [-]
    far_band_rel: float = 0.1

    def validate(self) -> None:
        if not (self.k_sigma >= 0 and self.min_rel >= 0 and self.max_sigma_rel > 0 and self.radius_px >= 1
                and 0 <= self.far_band_rel < 1):
            raise ValueError("point_overlay needs k_sigma >= 0, min_rel >= 0, max_sigma_rel > 0, radius_px >= 1, "
                             "0 <= far_band_rel < 1")


@dataclass
class ChecksConfig:
    mounting_height_m: float = 0.0  # camera height above flat ground when on the ground (0 = unknown) [m]
    ground_region_rows: float = 0.35  # the ground plane is fitted in this lower share of the image [-]
    ground_stride_px: int = 8  # pixel stride of the ground-plane samples [px]
    ground_min_points: int = 80  # fewer plane inliers than this: unavailable [-]
    ground_inlier_m: float = 0.05  # plane RANSAC inlier distance, relative to the mounting height [-]
    ground_max_tilt_deg: float = 15.0  # plane normal farther than this from gravity: not the ground [deg]
    # with at least this share of the check's rays meeting mapped ground (no obstacle, not hidden), the
    # plane is fitted there and judged against the map's prediction; with fewer (and the ground under
    # the vehicle mapped) the check is unavailable: level ground is not assumed [-]
    ground_known_min_fraction: float = 0.5
    # the map's ground is a reference only where it was seen from at least this far from the camera
    # now: a map made from the very viewpoint of the depth it judges took in that depth's errors
    # (a rover standing at its start) [m]
    ground_view_baseline_m: float = 0.5
    ground_tolerance_rel: float = 0.2  # |height ratio - 1| above this disagrees (rough ground: +-10 % is normal) [-]
    rangefinder_tolerance_rel: float = 0.12  # |rangefinder / depth - 1| above this disagrees, axis in view [-]
    # the same when the axis is out of view and the depth is extrapolated to it along the ground plane
    # fitted ahead: relief between there and the ground below adds its own error (a 4-6 m extrapolation
    # over gentle terrain misses by 10-15 %); a scale failure (tens of %) still disagrees [-]
    rangefinder_plane_tolerance_rel: float = 0.25
    vio_min_baseline_m: float = 1.0  # EKF displacement shorter than this: unavailable [m]
    vio_tolerance_rel: float = 0.1  # |VIO / EKF displacement - 1| above this (+ 3 sigma / baseline) disagrees [-]
    vio_ekf_sigma_m: float = 0.05  # 1-sigma of the VIO - EKF displacement difference over the window [m]
    vio_window_s: float = 3.0  # the VIO-vs-EKF window: the displacements over the last this long [s]
    max_scale_jump_rel: float = 0.25  # |fit / filtered scale - 1| above this: unhealthy fit [-]
    # take-off ground (an airborne copter without a rangefinder): the ground in view against the EKF's
    # height above the point it took off from, the mapped relief hung from that point (within this
    # radius of it the map must know the ground) [m]
    takeoff_anchor_radius_m: float = 3.0
    # the barometer's drift bound over a flight: added to the tolerance as this over the height [m]
    baro_drift_bound_m: float = 0.3


@dataclass
class DepthConfig:
    backend: Literal["onnx", "emulator", "oracle"] = "onnx"  # onnx: the network; emulator/oracle exist in simulation only (set by `companion sim`)
    # ONNX file of the depth network (backend onnx), e.g. a Depth Anything V2 export (EXPORT.md);
    # "" = the model shipped in the package, trained on the simulator's worlds only (models/MODEL_CARD.md)
    model_path: str = ""
    max_range_m: float = 20.0  # depth beyond this is not used [m]
    min_range_m: float = 0.2  # depth nearer than this is not used [m]
    edge_mask: bool = True  # mask depth discontinuities (Sobel + dilation)
    smoothing: bool = True  # temporal filter on the scale/shift
    model: ModelConfig = field(default_factory=ModelConfig)  # network runner
    fit: ScaleFitConfig = field(default_factory=ScaleFitConfig)  # robust scale/shift fit
    filter: ScaleFilterConfig = field(default_factory=ScaleFilterConfig)  # temporal filter
    edges: EdgeConfig = field(default_factory=EdgeConfig)  # edge mask
    sigma: SigmaConfig = field(default_factory=SigmaConfig)  # per-pixel uncertainty
    point_overlay: PointOverlayConfig = field(default_factory=PointOverlayConfig)  # metric points the dense depth contradicts
    checks: ChecksConfig = field(default_factory=ChecksConfig)  # independent scale references

    def validate(self) -> None:
        if not 0.0 < self.min_range_m < self.max_range_m:
            raise ValueError(f"need 0 < min_range_m < max_range_m, got {self.min_range_m}, {self.max_range_m}")
        for sub in (self.model, self.fit, self.filter, self.edges, self.point_overlay):
            sub.validate()
        if not self.checks.vio_window_s > 0:
            raise ValueError(f"checks.vio_window_s must be > 0, got {self.checks.vio_window_s}")
        if not self.checks.ground_view_baseline_m >= 0:
            raise ValueError(f"checks.ground_view_baseline_m must be >= 0, got {self.checks.ground_view_baseline_m}")
