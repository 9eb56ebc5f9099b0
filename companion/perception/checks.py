"""Independent checks of the metric scale, and their consensus for the safety gate.

Each check returns a :class:`ScaleCheck` (agree / disagree / unavailable, with the numbers behind it):

- :func:`ground_plane_check`: a plane fitted robustly to the lower image region of the metric depth
  (camera frame, normal within ``ground_max_tilt_deg`` of gravity) must lie at the camera's known
  mounting height (rovers; copters standing on the ground), or at the distance of the ground the map
  already knows in that view where it knows it.
- :func:`rangefinder_check`: a DISTANCE_SENSOR range against the metric depth along the sensor's axis
  (sampled in the image where the axis is in view, else intersected with the ground plane).
- :func:`takeoff_ground_check`: for an airborne copter without a rangefinder, the ground plane in
  view against the EKF's height above its take-off point (where it stood on the ground, which it
  knows), the ground's relief from the map hung from that point, within the barometer's drift bound.
- :func:`vio_ekf_check`: the VIO's metric displacement over a window against the autopilot EKF's,
  where the EKF is healthy (GPS or other absolute aiding) and the baseline is long enough (the
  daemon runs it with ``vio.source: vio`` unless the autopilot fuses the companion's own ODOMETRY).
- :func:`fit_health_check`: the fit's own health (inliers, residual, covariance) and its jump
  against the filtered scale.

:func:`consensus`: FAILED if any check disagrees (the fit check included); DEGRADED if any check is
unavailable or no independent reference agrees; HEALTHY only when every included check agrees and
at least one independent (non-fit) reference does. A check that is not fitted on the vehicle (no
rangefinder, unknown mounting height) is simply not passed in.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from companion.geometry.camera import backproject_depth_image
from companion.perception.config import ChecksConfig
from companion.types import CheckResult, DepthMap, ScaleCheck, ScaleConsensus, ScaleEstimate, Verdict

log = logging.getLogger(__name__)

FIT_CHECK = "fit_health"


@dataclass(frozen=True)
class GroundPlane:
    """Plane ``n . p = d`` in the camera frame: unit normal ``n`` pointing down (towards the ground),
    ``d`` > 0 the camera's distance to it [m]."""

    normal_cam: NDArray[np.float64]
    distance_m: float
    n_inliers: int
    n_points: int
    tilt_deg: float


def down_in_camera(T_world_cam: NDArray) -> NDArray[np.float64]:
    """Gravity direction (world NED +z) expressed in the camera frame."""
    return np.asarray(T_world_cam, dtype=np.float64)[:3, :3].T @ np.array([0.0, 0.0, 1.0])


def fit_ground_plane(
    depth: DepthMap, cfg: ChecksConfig, down_cam: NDArray | None = None, scale_hint_m: float = 1.0,
    seed: int = 0, pixel_mask: NDArray | None = None,
) -> GroundPlane | None:
    """Robust plane through the valid pixels of the lower image region (None if not found).

    Hypotheses (3-point RANSAC, 128 draws) whose normal is farther than ``ground_max_tilt_deg`` from
    ``down_cam`` (default: from ``depth.T_world_cam``) are discarded; the inlier distance is
    ``ground_inlier_m * scale_hint_m``; the winner is refined by least squares (SVD) on its inliers.
    ``pixel_mask`` (``[H, W]`` bool): only these pixels (e.g. where the map does not contradict level
    ground, :func:`~companion.perception.ground_prior.level_ground_mask`).
    """
    K = depth.intrinsics
    g = down_in_camera(depth.T_world_cam) if down_cam is None else np.asarray(down_cam, dtype=np.float64)
    g = g / np.linalg.norm(g)
    row0 = int(K.height * (1.0 - cfg.ground_region_rows))
    mask = np.zeros((K.height, K.width), bool)
    mask[row0:, :] = depth.valid[row0:, :]
    if pixel_mask is not None:
        mask &= np.asarray(pixel_mask, dtype=bool)
    pts, _ = backproject_depth_image(K, depth.depth_m, mask, stride=max(1, cfg.ground_stride_px))
    return fit_plane_to_points(pts, g, cfg, scale_hint_m, seed)


def fit_plane_to_points(
    points_cam: NDArray, down_cam: NDArray, cfg: ChecksConfig, scale_hint_m: float = 1.0, seed: int = 0,
) -> GroundPlane | None:
    """The robust plane of :func:`fit_ground_plane` through camera-frame points ``[N, 3]`` (the same
    estimator for the measured depth and for what the map predicts, so both read a curved ground alike)."""
    g = np.asarray(down_cam, dtype=np.float64)
    g = g / np.linalg.norm(g)
    P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    n_pts = len(P)
    if n_pts < cfg.ground_min_points:
        return None
    rng = np.random.default_rng(seed)
    m = 128
    idx = rng.integers(0, n_pts, size=(m, 3))
    a, b, c = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
    nrm = np.cross(b - a, c - a)
    ln = np.linalg.norm(nrm, axis=1)
    ok = ln > 1e-9
    nrm = nrm[ok] / ln[ok, None]
    a = a[ok]
    nrm *= np.sign(nrm @ g)[:, None]  # orient downwards
    cos_tilt = math.cos(math.radians(cfg.ground_max_tilt_deg))
    keep = (nrm @ g) >= cos_tilt
    if not np.any(keep):
        return None
    nrm, a = nrm[keep], a[keep]
    d_h = np.einsum("ij,ij->i", nrm, a)
    keep = d_h > 0  # the camera must be above the plane
    if not np.any(keep):
        return None
    nrm, d_h = nrm[keep], d_h[keep]
    th = cfg.ground_inlier_m * scale_hint_m
    res = np.abs(P @ nrm.T - d_h[None, :])  # [N, M]
    score = np.minimum(res, th).sum(axis=0)
    best = int(np.argmin(score))
    inl = res[:, best] < th
    if int(inl.sum()) < cfg.ground_min_points:
        return None
    Q = P[inl]
    ctr = Q.mean(axis=0)
    _, _, vt = np.linalg.svd(Q - ctr, full_matrices=False)
    n = vt[2]
    if n @ g < 0:
        n = -n
    d = float(n @ ctr)
    tilt = math.degrees(math.acos(float(np.clip(n @ g, -1.0, 1.0))))
    if d <= 0 or tilt > cfg.ground_max_tilt_deg:
        return None
    return GroundPlane(n, d, int(inl.sum()), n_pts, tilt)


def ground_plane_check(
    depth: DepthMap, cfg: ChecksConfig, mounting_height_m: float | None = None, down_cam: NDArray | None = None,
    plane: GroundPlane | None = None, mapped_distance_m: float | None = None,
) -> ScaleCheck:
    """Ground-plane distance in the metric depth vs the known camera mounting height, or, where given,
    ``mapped_distance_m``: the distance to the ground the map knows in that view (a dip, a rise;
    :func:`~companion.perception.ground_prior.mapped_ground_points`)."""
    h = cfg.mounting_height_m if mounting_height_m is None else mounting_height_m
    name = "ground_plane"
    if not h or h <= 0:
        return ScaleCheck(name, CheckResult.UNAVAILABLE, "mounting height unknown")
    gp = plane if plane is not None else fit_ground_plane(depth, cfg, down_cam, scale_hint_m=h)
    if gp is None:
        return ScaleCheck(name, CheckResult.UNAVAILABLE, "no ground plane in the lower image region",
                          {"height_ref_m": h})
    mapped = mapped_distance_m is not None and math.isfinite(mapped_distance_m) and mapped_distance_m > 0
    ref = float(mapped_distance_m) if mapped else h
    what = f"mapped ground {ref:.3f} m (mounting height {h:.3f} m)" if mapped else f"mounting height {h:.3f} m"
    ratio = gp.distance_m / ref
    vals = {"height_est_m": gp.distance_m, "height_ref_m": ref, "mounting_height_m": h, "ratio": ratio,
            "n_inliers": float(gp.n_inliers), "tilt_deg": gp.tilt_deg}
    err = abs(ratio - 1.0)
    if err > cfg.ground_tolerance_rel:
        return ScaleCheck(name, CheckResult.DISAGREE,
                          f"ground plane {gp.distance_m:.3f} m below the camera, {what} "
                          f"(ratio {ratio:.3f}, tolerance {cfg.ground_tolerance_rel:.0%})", vals)
    return ScaleCheck(name, CheckResult.AGREE, f"ground plane at {gp.distance_m:.3f} m vs {what}", vals)


def rangefinder_check(
    depth: DepthMap, cfg: ChecksConfig, distance_m: float | None, ray_cam: NDArray,
    origin_cam_m: NDArray | None = None, min_distance_m: float = 0.0, max_distance_m: float = math.inf,
    plane: GroundPlane | None = None, window_px: int = 5,
) -> ScaleCheck:
    """A downward rangefinder's range against the metric depth along its axis.

    ray_cam: the sensor axis in the camera frame; origin_cam_m: the sensor position in the camera frame
    [m] (default: at the camera). ``distance_m`` None (no recent DISTANCE_SENSOR) or outside the sensor's
    [min_distance_m, max_distance_m] makes the check unavailable.
    """
    name = "rangefinder"
    if distance_m is None or not math.isfinite(distance_m):
        return ScaleCheck(name, CheckResult.UNAVAILABLE, "no rangefinder reading")
    if not (min_distance_m < distance_m < max_distance_m):
        return ScaleCheck(name, CheckResult.UNAVAILABLE,
                          f"rangefinder {distance_m:.2f} m outside its range {min_distance_m}-{max_distance_m} m")
    ray = np.asarray(ray_cam, dtype=np.float64)
    ray = ray / np.linalg.norm(ray)
    o = np.zeros(3) if origin_cam_m is None else np.asarray(origin_cam_m, dtype=np.float64)
    K = depth.intrinsics
    est: float | None = None
    how = ""
    p = o + ray * distance_m  # where the sensor says the ground is
    if p[2] > 0:
        u = K.fx * p[0] / p[2] + K.cx
        v = K.fy * p[1] / p[2] + K.cy
        if 0 <= u < K.width and 0 <= v < K.height:
            r0, c0 = int(round(v)), int(round(u))
            sl = (slice(max(0, r0 - window_px), r0 + window_px + 1), slice(max(0, c0 - window_px), c0 + window_px + 1))
            zz = depth.depth_m[sl][depth.valid[sl]]
            if zz.size >= 3:
                z = float(np.median(zz))
                # the depth pixel's point on the camera ray through (u, v), intersected with the sensor axis:
                # with the sensor near the camera the range is the point's distance from the sensor
                q = np.array([(u - K.cx) / K.fx, (v - K.cy) / K.fy, 1.0]) * z
                est = float(np.linalg.norm(q - o))
                how = "in view"
    if est is None:
        gp = plane if plane is not None else fit_ground_plane(depth, cfg, scale_hint_m=distance_m)
        if gp is None:
            return ScaleCheck(name, CheckResult.UNAVAILABLE, "rangefinder axis out of view and no ground plane",
                              {"range_ref_m": distance_m})
        denom = float(gp.normal_cam @ ray)
        if denom <= 1e-3:
            return ScaleCheck(name, CheckResult.UNAVAILABLE, "rangefinder axis does not meet the ground plane",
                              {"range_ref_m": distance_m})
        # n . (o + lambda ray) = d  =>  lambda = (d - n . o) / (n . ray)
        est = (gp.distance_m - float(gp.normal_cam @ o)) / denom
        how = "via the ground plane"
    ratio = distance_m / est if est > 0 else math.inf
    vals = {"range_ref_m": distance_m, "range_est_m": est, "ratio": ratio}
    tol = cfg.rangefinder_tolerance_rel if how == "in view" else cfg.rangefinder_plane_tolerance_rel
    if abs(ratio - 1.0) > tol:
        return ScaleCheck(name, CheckResult.DISAGREE,
                          f"rangefinder {distance_m:.2f} m vs depth {est:.2f} m {how} (ratio {ratio:.3f})", vals)
    return ScaleCheck(name, CheckResult.AGREE, f"rangefinder {distance_m:.2f} m vs depth {est:.2f} m {how}", vals)


def takeoff_ground_check(measured: GroundPlane | None, predicted: GroundPlane | None, height_above_takeoff_m: float,
                         cfg: ChecksConfig, known_fraction: float) -> ScaleCheck:
    """The ground plane in the metric depth against the plane the map predicts in the same view when its
    relief is hung from the take-off point, the camera ``height_above_takeoff_m`` above it (EKF).

    The map's *level* is the depth's (a wrong scale moves it with the depth); the take-off point's is
    the vehicle's own (it stood there), so a scale error shows as a plane at the wrong distance. The
    tolerance is ``ground_tolerance_rel`` plus the barometer's drift bound over the predicted distance.
    (With nothing mapped around the take-off point, out of the map, the check is not run at all.)
    """
    name = "takeoff_ground"
    if known_fraction < cfg.ground_known_min_fraction:
        return ScaleCheck(name, CheckResult.UNAVAILABLE,
                          f"the ground in view is not mapped ({known_fraction:.0%} of the rays)",
                          {"known_fraction": known_fraction})
    if measured is None or predicted is None:
        return ScaleCheck(name, CheckResult.UNAVAILABLE, "no ground plane in the lower image region",
                          {"height_above_takeoff_m": height_above_takeoff_m})
    ratio = measured.distance_m / predicted.distance_m
    tol = cfg.ground_tolerance_rel + cfg.baro_drift_bound_m / predicted.distance_m
    vals = {"height_est_m": measured.distance_m, "height_ref_m": predicted.distance_m,
            "height_above_takeoff_m": height_above_takeoff_m, "ratio": ratio, "tolerance": tol}
    what = (f"ground plane {measured.distance_m:.2f} m below the camera, {predicted.distance_m:.2f} m from the "
            f"take-off point's height {height_above_takeoff_m:.2f} m and the mapped relief")
    if abs(ratio - 1.0) > tol:
        return ScaleCheck(name, CheckResult.DISAGREE, f"{what} (ratio {ratio:.3f}, tolerance {tol:.0%})", vals)
    return ScaleCheck(name, CheckResult.AGREE, what, vals)


def vio_ekf_check(
    vio_displacement_m: NDArray | None, ekf_displacement_m: NDArray | None, ekf_healthy: bool, cfg: ChecksConfig,
    sigma_m: float | None = None,
) -> ScaleCheck:
    """Length of the VIO's displacement over a window vs the EKF's over the same window [m].

    The tolerance on the ratio is ``vio_tolerance_rel + 3 sigma / |d_ekf|`` with ``sigma`` [m] the
    1-sigma of the difference of the two displacements (default ``cfg.vio_ekf_sigma_m``), so a short
    baseline with a noisy EKF does not fail a correct scale.
    """
    name = "vio_vs_ekf"
    if vio_displacement_m is None or ekf_displacement_m is None:
        return ScaleCheck(name, CheckResult.UNAVAILABLE, "no displacement window")
    if not ekf_healthy:
        return ScaleCheck(name, CheckResult.UNAVAILABLE, "EKF not healthy (no absolute aiding)")
    dv = float(np.linalg.norm(vio_displacement_m))
    de = float(np.linalg.norm(ekf_displacement_m))
    if de < cfg.vio_min_baseline_m:
        return ScaleCheck(name, CheckResult.UNAVAILABLE,
                          f"EKF baseline {de:.2f} m < {cfg.vio_min_baseline_m} m", {"ekf_m": de, "vio_m": dv})
    ratio = dv / de
    sig = cfg.vio_ekf_sigma_m if sigma_m is None else sigma_m
    tol = cfg.vio_tolerance_rel + 3.0 * sig / de
    vals = {"vio_m": dv, "ekf_m": de, "ratio": ratio, "tolerance": tol}
    if abs(ratio - 1.0) > tol:
        return ScaleCheck(name, CheckResult.DISAGREE, f"VIO moved {dv:.2f} m, EKF {de:.2f} m (ratio {ratio:.3f})", vals)
    return ScaleCheck(name, CheckResult.AGREE, f"VIO {dv:.2f} m vs EKF {de:.2f} m", vals)


def fit_health_check(est: ScaleEstimate | None, cfg: ChecksConfig, reference_scale: float | None = None) -> ScaleCheck:
    """The fit's own health plus its jump against ``reference_scale`` (the filtered scale before this frame)."""
    if est is None:
        return ScaleCheck(FIT_CHECK, CheckResult.UNAVAILABLE, "no fit this frame")
    ratio_in = est.n_inliers / est.n_points if est.n_points else 0.0
    s_sig = math.sqrt(max(est.cov_2x2[0][0], 0.0)) / abs(est.scale) if est.scale and math.isfinite(est.scale) else math.nan
    vals = {"n_inliers": float(est.n_inliers), "n_points": float(est.n_points), "inlier_ratio": ratio_in,
            "residual": est.residual, "scale": est.scale, "shift": est.shift, "scale_sigma_rel": s_sig}
    reasons = list(est.reasons)
    if reference_scale is not None and math.isfinite(reference_scale) and reference_scale > 0 and math.isfinite(est.scale):
        jump = abs(est.scale / reference_scale - 1.0)
        vals["jump_rel"] = jump
        if jump > cfg.max_scale_jump_rel:
            reasons.append(f"scale jumped {jump:.0%} against the filtered {reference_scale:.4g}")
    if not est.healthy or reasons:
        return ScaleCheck(FIT_CHECK, CheckResult.DISAGREE, "; ".join(reasons) or "fit unhealthy", vals)
    return ScaleCheck(FIT_CHECK, CheckResult.AGREE,
                      f"{est.n_inliers}/{est.n_points} inliers, residual {est.residual:.3f}", vals)


def consensus(checks: Sequence[ScaleCheck], stamp_s: float) -> ScaleConsensus:
    """Verdict over the included checks (see the module docstring)."""
    reasons: list[str] = []
    failed = [c for c in checks if c.result is CheckResult.DISAGREE]
    unavailable = [c for c in checks if c.result is CheckResult.UNAVAILABLE]
    independent_agree = [c for c in checks if c.result is CheckResult.AGREE and c.name != FIT_CHECK]
    for c in failed:
        reasons.append(f"{c.name} disagrees: {c.detail}")
    if failed:
        verdict = Verdict.FAILED
    else:
        for c in unavailable:
            reasons.append(f"{c.name} unavailable: {c.detail}")
        if not any(c.name == FIT_CHECK for c in checks):
            reasons.append("no fit-health check")
        if not independent_agree:
            reasons.append("no independent scale reference agrees")
        verdict = Verdict.DEGRADED if reasons else Verdict.HEALTHY
    if verdict is not Verdict.HEALTHY:
        log.info("scale consensus %s: %s", verdict.value, "; ".join(reasons))
    return ScaleConsensus(stamp_s=stamp_s, verdict=verdict, checks=tuple(checks), reasons=tuple(reasons))
