"""Relative depth + sparse metric points -> metric :class:`DepthMap`: fit, filter, mask and sigma.

:class:`MetricDepthEstimator` is a thin stateful wrapper over the pure functions of this package:

1. edge mask on the inverse depth (:mod:`edges`), made scale-invariant by using the last filtered
   (s, t) when there is one; edge pixels never enter the fit (whatever ``edge_mask`` says) and are
   removed from the output when ``edge_mask`` is on;
2. robust fit of (s, t) on the sparse points (:func:`fit_scale_shift`), holding the filtered shift
   when the points lie at one depth, with a given prior's points (the flat-ground prior) only while
   the sparse points alone do not pin the scale (:func:`fit_with_prior`);
3. temporal filter (Kalman on (log s, t), or none when ``smoothing`` is off);
4. metric depth, per-pixel sigma and validity (:mod:`depth_map`).

When no usable scale exists (never initialised, or stale: no accepted fit for ``filter.max_age_s``)
the returned map is entirely invalid, and :attr:`status` says why; a stale scale is never used.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError
from companion.perception import checks as _checks
from companion.perception.config import DepthConfig
from companion.perception.depth_map import metric_depth_arrays, overlay_points
from companion.perception.edges import edge_mask, edge_proximity
from companion.perception.ground_prior import PRIOR_SOURCE, MappedGround
from companion.perception.scale_filter import (
    EmaScaleFilter,
    FilteredScale,
    FilterState,
    ScaleKalmanFilter,
)
from companion.perception.scale_fit import fit_with_prior
from companion.types import (
    CameraIntrinsics,
    DepthMap,
    RelativeDepth,
    ScaleCheck,
    ScaleConsensus,
    ScaleEstimate,
    SparsePoints,
)

log = logging.getLogger(__name__)


@dataclass
class EstimatorStatus:
    """What the last :meth:`MetricDepthEstimator.update` did (for the gate, logs and benchmarks)."""

    stamp_s: float = math.nan
    fit: ScaleEstimate | None = None
    filtered: FilteredScale | None = None
    scale_used: float = math.nan
    shift_used: float = math.nan
    usable: bool = False
    reference_scale: float = math.nan  # filtered scale before this frame (for the jump check)
    valid_fraction: float = 0.0
    stage_ms: dict[str, float] = field(default_factory=dict)
    stage_cpu_ms: dict[str, float] = field(default_factory=dict)  # the same stages' thread CPU time [ms]
    reasons: tuple[str, ...] = ()
    prior_used: bool = False  # the prior's points entered this frame's fit (fit_with_prior)
    near_points: int = 0  # metric points the dense depth put too far, written into it (overlay_points)
    far_points: int = 0  # and those it put too near (far_band_rel > 0)
    edges_raw: NDArray[np.bool_] | None = None
    edges_dilated: NDArray[np.bool_] | None = None


class MetricDepthEstimator:
    """Stateful metric-depth stage: ``update(rel, points, T_world_cam, intrinsics) -> DepthMap``."""

    def __init__(self, cfg: DepthConfig | None = None) -> None:
        self.cfg = cfg or DepthConfig()
        self.cfg.validate()
        self._kf = self._make_filter()
        self.status = EstimatorStatus()

    def _make_filter(self) -> ScaleKalmanFilter | EmaScaleFilter:
        if self.cfg.filter.kind == "ema":
            return EmaScaleFilter(self.cfg.filter)
        return ScaleKalmanFilter(self.cfg.filter, scale_only=self.cfg.fit.mode == "scale_only")

    def reset(self) -> None:
        self._kf = self._make_filter()
        self.status = EstimatorStatus()

    def update(
        self, rel: RelativeDepth, points: SparsePoints, T_world_cam: NDArray, intrinsics: CameraIntrinsics,
        sky: NDArray | None = None, prior: SparsePoints | Callable[[], SparsePoints | None] | None = None,
    ) -> DepthMap:
        """One frame. ``rel.inv_depth`` must be ``[intrinsics.height, intrinsics.width]``; ``sky`` an optional
        mask; ``prior`` metric points that join the fit only while ``points`` alone do not pin the scale
        (the flat-ground prior, or a function that makes them, called only then:
        :func:`~companion.perception.scale_fit.fit_with_prior`)."""
        if not isinstance(rel, RelativeDepth):
            raise ContractError(f"update needs RelativeDepth, got {type(rel).__name__}")
        inv = np.asarray(rel.inv_depth, dtype=np.float32)
        shp = (intrinsics.height, intrinsics.width)
        if inv.shape != shp:
            raise ContractError(f"relative depth is {inv.shape} but the intrinsics are {shp}")
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.shape != (4, 4):
            raise ContractError(f"T_world_cam must be 4x4, got {T.shape}")
        cfg = self.cfg
        ms: dict[str, float] = {}
        cpu: dict[str, float] = {}
        prev = self.status.filtered
        prev_ok = prev is not None and prev.usable
        ref_scale = prev.scale if prev_ok else math.nan  # type: ignore[union-attr]

        # 1. edges, on a metric-like inverse depth when a scale is known (scale/shift invariant then)
        t0, c0 = time.perf_counter(), time.thread_time()
        affine = (prev.scale, prev.shift) if prev_ok else (1.0, 0.0)  # type: ignore[union-attr]
        # thresholds and radii are given for a reference image width: a pixel of a smaller image
        # spans more angle, so the per-pixel gradient of a smooth surface (the ground) is larger
        px_scale = intrinsics.width / cfg.edges.reference_width_px
        rel_threshold = cfg.edges.rel_threshold / px_scale
        radius_px = max(1, round(cfg.edges.dilate_radius_px * px_scale)) if cfg.edges.dilate_radius_px else 0
        decay_px = cfg.sigma.edge_decay_px * px_scale
        raw, dil = edge_mask(inv, rel_threshold, radius_px, affine)
        # pixels that may carry depth at all: finite, not the network's sky plateau, not a given sky mask
        usable_px = inv > np.float32(cfg.edges.sky_rel_below)  # NaN compares False
        if sky is not None:
            usable_px &= ~np.asarray(sky, dtype=bool)
        fit_ok = usable_px & ~dil
        t1, c1 = time.perf_counter(), time.thread_time()
        ms["mask"], cpu["mask"] = (t1 - t0) * 1e3, (c1 - c0) * 1e3

        # 2. fit (edge and invalid pixels excluded); the filtered shift is held when the points do
        # not separate scale from shift (all at one depth); the prior only while the points do not pin it
        est, prior_used = fit_with_prior(inv, points, prior, fit_ok, cfg.fit,
                                         shift_prior=prev.shift if prev_ok else None)  # type: ignore[union-attr]
        t2, c2 = time.perf_counter(), time.thread_time()
        ms["fit"], cpu["fit"] = (t2 - t1) * 1e3, (c2 - c1) * 1e3

        # 3. temporal filter, or the raw fit
        reasons: list[str] = []
        if cfg.smoothing:
            filt = self._kf.update(est, rel.stamp_s)
        else:
            filt = _raw_as_filtered(est, rel.stamp_s)
        usable = filt.usable and math.isfinite(filt.scale) and np.all(np.isfinite(filt.cov_2x2))
        reasons.extend(filt.reasons)
        t3, c3 = time.perf_counter(), time.thread_time()
        ms["filter"], cpu["filter"] = (t3 - t2) * 1e3, (c3 - c2) * 1e3

        # 4. metric depth + sigma + validity
        keep = fit_ok if cfg.edge_mask else usable_px
        n_near = n_far = 0
        if usable:
            prox = edge_proximity(raw, decay_px, half=True)  # read at half resolution by the kernel
            s, t = filt.scale, filt.shift
            depth, sigma, valid = metric_depth_arrays(
                inv, s, t, filt.cov_2x2, keep, None, cfg.sigma.model_sigma_rel, cfg.sigma.edge_sigma_rel,
                decay_px, cfg.min_range_m, cfg.max_range_m, edge_prox=prox)
            over = cfg.point_overlay
            if over.enabled and len(points) and points.source != PRIOR_SOURCE:
                n_near, n_far = overlay_points(depth, sigma, valid, points.uv_px, points.depth_m, points.sigma_m,
                                               over.k_sigma, over.min_rel, over.max_sigma_rel,
                                               max(1, round(over.radius_px * px_scale)), cfg.min_range_m,
                                               cfg.max_range_m, over.far_band_rel)
        else:
            s = t = math.nan
            depth = np.full(shp, np.nan, np.float32)
            sigma = np.full(shp, np.nan, np.float32)
            valid = np.zeros(shp, bool)
            reasons.append(f"no usable metric scale (filter {filt.state.value}): depth map all invalid")
            log.warning("metric depth unavailable at %.3f s: %s", rel.stamp_s, "; ".join(reasons))
        ms["sigma"], cpu["sigma"] = (time.perf_counter() - t3) * 1e3, (time.thread_time() - c3) * 1e3
        ms["total"], cpu["total"] = sum(ms.values()), sum(cpu.values())

        self.status = EstimatorStatus(
            stamp_s=rel.stamp_s, fit=est, filtered=filt, scale_used=s, shift_used=t, usable=bool(usable),
            reference_scale=ref_scale, valid_fraction=cv2.countNonZero(valid.view(np.uint8)) / valid.size,
            stage_ms=ms, stage_cpu_ms=cpu, reasons=tuple(reasons),
            prior_used=prior_used, near_points=n_near, far_points=n_far,
            edges_raw=raw, edges_dilated=dil)
        return DepthMap(stamp_s=rel.stamp_s, depth_m=depth, sigma_m=sigma, valid=valid, intrinsics=intrinsics,
                        T_world_cam=T, source=f"{rel.source}+scale_fit")

    def check_scale(
        self, depth: DepthMap, *, mounting_height_m: float | None = None, rangefinder_m: float | None = None,
        rangefinder_ray_cam: NDArray | None = None, rangefinder_limits_m: tuple[float, float] = (0.0, math.inf),
        rangefinder_origin_cam_m: NDArray | None = None,
        vio_displacement_m: NDArray | None = None, ekf_displacement_m: NDArray | None = None,
        ekf_healthy: bool = False, include_vio: bool = False, ground_mask: NDArray | None = None,
        mapped_ground: MappedGround | None = None, height_above_takeoff_m: float | None = None,
        takeoff_ground: MappedGround | None = None,
    ) -> ScaleConsensus:
        """Run the configured scale checks on ``depth`` (the map this estimator just produced).

        The ground plane runs when a mounting height is known (argument or config); the rangefinder
        when ``rangefinder_ray_cam`` is given (the sensor is fitted); VIO-vs-EKF when ``include_vio``
        and it can judge (a baseline too short, standing or hovering, or an EKF without absolute aiding
        is no evidence either way: left out, the other references decide); the take-off ground check
        while the take-off point is in the map (out of it, that reference is gone, not degraded).
        ``ground_mask``: the pixels the ground plane may be fitted on against the mounting height
        (default: all); ``mapped_ground``: where the lower image's rays meet the mapped ground
        (:func:`~companion.perception.ground_prior.mapped_ground_points`; None: nothing mapped at the
        wheels, level ground assumed). With ``ground_known_min_fraction`` of the rays on it, the plane
        is fitted on those rays' pixels and judged against the plane fitted alike through the map's
        prediction; with fewer, the check is unavailable: the ground in view is not mapped though the
        vehicle's is, and level ground is not assumed there (a ditch's edge, a crest).
        """
        cc = self.cfg.checks
        out: list[ScaleCheck] = []
        ref = self.status.reference_scale
        out.append(_checks.fit_health_check(self.status.fit, cc, ref if math.isfinite(ref) else None))
        h = cc.mounting_height_m if mounting_height_m is None else mounting_height_m
        plane = None
        if h and h > 0:
            if mapped_ground is not None and mapped_ground.known_fraction < cc.ground_known_min_fraction:
                out.append(ScaleCheck("ground_plane", _checks.CheckResult.UNAVAILABLE,
                                      f"the ground in view is not mapped ({mapped_ground.known_fraction:.0%} of the "
                                      "rays), the vehicle's is: level ground not assumed",
                                      {"height_ref_m": h, "known_fraction": mapped_ground.known_fraction}))
            else:
                mask = ground_mask if mapped_ground is None else mapped_ground.pixel_mask(*depth.depth_m.shape)
                plane = (_checks.fit_ground_plane(depth, cc, scale_hint_m=h, pixel_mask=mask)
                         if depth.valid.any() else None)
                predicted = None if mapped_ground is None else _checks.fit_plane_to_points(
                    mapped_ground.points_cam, _checks.down_in_camera(depth.T_world_cam), cc, scale_hint_m=h)
                out.append(_checks.ground_plane_check(
                    depth, cc, h, plane=plane, mapped_distance_m=None if predicted is None else predicted.distance_m))
        if rangefinder_ray_cam is not None:
            out.append(_checks.rangefinder_check(depth, cc, rangefinder_m, rangefinder_ray_cam, rangefinder_origin_cam_m,
                                                 min_distance_m=rangefinder_limits_m[0],
                                                 max_distance_m=rangefinder_limits_m[1], plane=plane))
        if height_above_takeoff_m is not None and takeoff_ground is not None:
            out.append(self._takeoff_ground_check(depth, height_above_takeoff_m, takeoff_ground))
        if include_vio:
            vio = _checks.vio_ekf_check(vio_displacement_m, ekf_displacement_m, ekf_healthy, cc)
            if vio.result is not _checks.CheckResult.UNAVAILABLE:
                out.append(vio)
        if not self.status.usable:
            out.append(ScaleCheck("scale_state", _checks.CheckResult.DISAGREE,
                                  "; ".join(self.status.reasons) or "no usable scale"))
        return _checks.consensus(out, depth.stamp_s)

    def _takeoff_ground_check(self, depth: DepthMap, height_m: float, takeoff: MappedGround) -> ScaleCheck:
        """:func:`~companion.perception.checks.takeoff_ground_check` on ``depth``: the plane fitted on the
        pixels whose rays meet the mapped ground, and the plane through where the map (its relief hung from
        the take-off point, ``height_m`` below the camera) puts them."""
        cc = self.cfg.checks
        measured = predicted = None
        if takeoff.known_fraction >= cc.ground_known_min_fraction and depth.valid.any():
            down = _checks.down_in_camera(depth.T_world_cam)
            measured = _checks.fit_ground_plane(depth, cc, down_cam=down, scale_hint_m=height_m,
                                                pixel_mask=takeoff.pixel_mask(*depth.depth_m.shape))
            predicted = _checks.fit_plane_to_points(takeoff.points_cam, down, cc, scale_hint_m=height_m)
        return _checks.takeoff_ground_check(measured, predicted, height_m, cc, takeoff.known_fraction)


def _raw_as_filtered(est: ScaleEstimate, stamp_s: float) -> FilteredScale:
    """The unfiltered fit in the filter's output type (smoothing off): usable only when healthy."""
    state = FilterState.TRACKING if est.healthy else FilterState.STALE
    reasons = () if est.healthy else ("fit unhealthy, no smoothing: " + "; ".join(est.reasons),)
    return FilteredScale(stamp_s, est.scale, est.shift, np.array(est.cov_2x2, dtype=np.float64), state,
                         0.0 if est.healthy else math.inf, est.healthy, math.nan, 0, 0, 0, reasons)
