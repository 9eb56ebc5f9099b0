"""Scale checks against known scenes, the consensus logic, and the estimator end to end."""

from __future__ import annotations

import math

import numpy as np
import pytest
from perception_synth import CAM_HEIGHT_M, K, relative_from_depth, scene_depth, sparse_points

from companion.perception.checks import (
    consensus,
    fit_ground_plane,
    fit_health_check,
    ground_plane_check,
    rangefinder_check,
    vio_ekf_check,
)
from companion.perception.config import ChecksConfig, DepthConfig
from companion.perception.pipeline import MetricDepthEstimator
from companion.types import CheckResult, DepthMap, RelativeDepth, ScaleCheck, ScaleEstimate, SparsePoints, Verdict

# camera optical frame (x right, y down, z forward) with a level camera: NED down = camera +y
T_WORLD_CAM = np.array([[0.0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, -CAM_HEIGHT_M], [0, 0, 0, 1]])
DOWN_CAM = np.array([0.0, 1.0, 0.0])


def depth_map(scale_error: float = 1.0, rng=None) -> DepthMap:
    z = scene_depth() * scale_error
    if rng is not None:
        z = z * (1.0 + 0.01 * rng.standard_normal(z.shape))
    valid = z < 20.0
    z = np.where(valid, z, np.nan).astype(np.float32)
    return DepthMap(0.0, z, np.full(z.shape, 0.05, np.float32), valid, K, T_WORLD_CAM, "test")


def test_world_to_camera_fixture_has_gravity_along_camera_y():
    np.testing.assert_allclose(T_WORLD_CAM[:3, :3].T @ [0, 0, 1], DOWN_CAM)


def test_ground_plane_agrees_on_the_true_scale_and_disagrees_on_a_corrupted_one(rng):
    cfg = ChecksConfig()
    ok = ground_plane_check(depth_map(1.0, rng), cfg, CAM_HEIGHT_M)
    assert ok.result is CheckResult.AGREE, ok.detail
    assert ok.values["height_est_m"] == pytest.approx(CAM_HEIGHT_M, rel=0.03)
    assert ok.values["tilt_deg"] < 2.0
    bad = ground_plane_check(depth_map(1.3, rng), cfg, CAM_HEIGHT_M)
    assert bad.result is CheckResult.DISAGREE
    assert bad.values["ratio"] == pytest.approx(1.3, rel=0.03)
    low = ground_plane_check(depth_map(0.7, rng), cfg, CAM_HEIGHT_M)
    assert low.result is CheckResult.DISAGREE


def test_ground_plane_unavailable_without_ground_or_height():
    dm = depth_map()
    wall = DepthMap(0.0, np.full(dm.depth_m.shape, 4.0, np.float32), dm.sigma_m, np.ones(dm.valid.shape, bool), K,
                    T_WORLD_CAM, "test")
    assert ground_plane_check(wall, ChecksConfig(), CAM_HEIGHT_M).result is CheckResult.UNAVAILABLE
    assert ground_plane_check(dm, ChecksConfig(), 0.0).result is CheckResult.UNAVAILABLE


def test_rangefinder_through_the_ground_plane_and_in_view():
    cfg = ChecksConfig(mounting_height_m=CAM_HEIGHT_M)
    dm = depth_map()
    # straight down: out of a level camera's view -> via the ground plane
    ok = rangefinder_check(dm, cfg, 1.0, DOWN_CAM, max_distance_m=10.0)
    assert ok.result is CheckResult.AGREE and ok.values["range_est_m"] == pytest.approx(1.0, rel=0.02)
    assert "ground plane" in ok.detail
    assert rangefinder_check(dm, cfg, 1.3, DOWN_CAM, max_distance_m=10.0).result is CheckResult.DISAGREE
    # extrapolated along the plane the tolerance is wider (25 %) than in view (12 %): 18 % off agrees there
    assert rangefinder_check(dm, cfg, 1.18, DOWN_CAM, max_distance_m=10.0).result is CheckResult.AGREE
    # an axis 30 deg below the optical axis is in view: range to the ground = h / sin(30 deg)
    ray = np.array([0.0, math.sin(math.radians(30)), math.cos(math.radians(30))])
    rng_true = CAM_HEIGHT_M / math.sin(math.radians(30))
    inview = rangefinder_check(dm, cfg, rng_true, ray, max_distance_m=10.0)
    assert inview.result is CheckResult.AGREE and "in view" in inview.detail
    assert inview.values["range_est_m"] == pytest.approx(rng_true, rel=0.02)
    assert rangefinder_check(dm, cfg, 1.18 * rng_true, ray, max_distance_m=10.0).result is CheckResult.DISAGREE
    assert rangefinder_check(dm, cfg, None, DOWN_CAM).result is CheckResult.UNAVAILABLE
    assert rangefinder_check(dm, cfg, 12.0, DOWN_CAM, max_distance_m=10.0).result is CheckResult.UNAVAILABLE


def test_vio_vs_ekf():
    cfg = ChecksConfig()
    assert vio_ekf_check(np.array([3.0, 0, 0]), np.array([3.1, 0, 0]), True, cfg).result is CheckResult.AGREE
    bad = vio_ekf_check(np.array([4.0, 0, 0]), np.array([3.0, 0, 0]), True, cfg)
    assert bad.result is CheckResult.DISAGREE and bad.values["ratio"] == pytest.approx(4 / 3)
    assert vio_ekf_check(np.array([4.0, 0, 0]), np.array([3.0, 0, 0]), False, cfg).result is CheckResult.UNAVAILABLE
    assert vio_ekf_check(np.array([0.4, 0, 0]), np.array([0.5, 0, 0]), True, cfg).result is CheckResult.UNAVAILABLE
    # the tolerance widens with the EKF noise on a short baseline: 15 % off agrees over 1.5 m, not over 10 m
    short = vio_ekf_check(np.array([1.725, 0, 0]), np.array([1.5, 0, 0]), True, cfg, sigma_m=0.05)
    assert short.result is CheckResult.AGREE and short.values["tolerance"] == pytest.approx(0.2)
    long = vio_ekf_check(np.array([11.5, 0, 0]), np.array([10.0, 0, 0]), True, cfg, sigma_m=0.05)
    assert long.result is CheckResult.DISAGREE


def test_fit_health():
    cfg = ChecksConfig(max_scale_jump_rel=0.25)
    good = ScaleEstimate(0.05, 0.01, ((1e-8, 0), (0, 1e-8)), 200, 250, 0.02, True)
    assert fit_health_check(good, cfg, 0.05).result is CheckResult.AGREE
    jump = fit_health_check(good, cfg, 0.035)
    assert jump.result is CheckResult.DISAGREE and "jumped" in jump.detail
    bad = ScaleEstimate(math.nan, math.nan, ((math.nan,) * 2,) * 2, 0, 5, math.nan, False, ("too few usable points",))
    assert fit_health_check(bad, cfg).result is CheckResult.DISAGREE
    assert fit_health_check(None, cfg).result is CheckResult.UNAVAILABLE


def _c(name, result):
    return ScaleCheck(name, result, "x")


def test_consensus_logic():
    A, D, U = CheckResult.AGREE, CheckResult.DISAGREE, CheckResult.UNAVAILABLE
    assert consensus([_c("fit_health", A), _c("ground_plane", A)], 1.0).verdict is Verdict.HEALTHY
    # any disagreement fails, whatever else agrees
    r = consensus([_c("fit_health", A), _c("ground_plane", A), _c("rangefinder", D)], 1.0)
    assert r.verdict is Verdict.FAILED and any("rangefinder disagrees" in x for x in r.reasons)
    assert consensus([_c("fit_health", D), _c("ground_plane", A)], 1.0).verdict is Verdict.FAILED
    # an unavailable reference degrades
    r = consensus([_c("fit_health", A), _c("ground_plane", A), _c("vio_vs_ekf", U)], 1.0)
    assert r.verdict is Verdict.DEGRADED and any("vio_vs_ekf unavailable" in x for x in r.reasons)
    # the fit alone is no independent reference
    r = consensus([_c("fit_health", A)], 1.0)
    assert r.verdict is Verdict.DEGRADED and any("no independent" in x for x in r.reasons)
    assert consensus([_c("ground_plane", A)], 1.0).verdict is Verdict.DEGRADED


def _frames(est: MetricDepthEstimator, n: int, rng, depth_factor: float = 1.0, t0: float = 0.0):
    z = scene_depth()
    rel = relative_from_depth(z, 0.04, 0.015)
    out = []
    for k in range(n):
        pts, _ = sparse_points(z, rng, n=250, outlier_share=0.2)
        pts = type(pts)(pts.stamp_s, pts.uv_px, pts.depth_m * depth_factor, pts.sigma_m * depth_factor)
        dm = est.update(RelativeDepth(t0 + 0.1 * k, rel, "synthetic"), pts, T_WORLD_CAM, K)
        out.append((dm, est.check_scale(dm, mounting_height_m=CAM_HEIGHT_M)))
    return out


def test_estimator_end_to_end_healthy_then_failed_on_a_corrupted_scale(rng):
    est = MetricDepthEstimator(DepthConfig())
    frames = _frames(est, 5, rng)
    dm, cons = frames[-1]
    assert cons.verdict is Verdict.HEALTHY, cons.reasons
    z = scene_depth()
    v = dm.valid
    assert v.mean() > 0.5
    assert np.median(np.abs(dm.depth_m[v] / z[v] - 1.0)) < 0.01
    # edge pixels are invalid in the output
    assert not (v & est.status.edges_dilated).any()
    # the sparse depths become 40 % too large (a VIO scale failure): never healthy
    bad = _frames(est, 8, rng, depth_factor=1.4, t0=1.0)
    assert all(c.verdict is not Verdict.HEALTHY for _, c in bad)
    assert bad[-1][1].verdict is Verdict.FAILED
    assert est.status.filtered.n_resets == 1


def test_estimator_without_scale_returns_an_all_invalid_map(rng):
    est = MetricDepthEstimator(DepthConfig())
    z = scene_depth()
    pts, _ = sparse_points(z, rng, n=5)
    dm = est.update(RelativeDepth(0.0, relative_from_depth(z, 0.04, 0.015), "synthetic"), pts, T_WORLD_CAM, K)
    assert not dm.valid.any() and np.isnan(dm.depth_m).all()
    assert any("no usable metric scale" in r for r in est.status.reasons)
    assert est.check_scale(dm, mounting_height_m=CAM_HEIGHT_M).verdict is Verdict.FAILED


def _ditch_scene(scale_error: float = 1.0) -> tuple[DepthMap, float]:
    """The level camera 1 m up, its lower image mostly over a flat-bottomed ditch 0.7 m deep that
    starts 1.3 m ahead on the right two thirds of the image (a rover stopped in front of it)."""
    z = scene_depth().copy()
    v = np.arange(K.height, dtype=np.float64)[:, None] * np.ones((1, K.width))
    u = np.ones((K.height, 1)) * np.arange(K.width, dtype=np.float64)[None, :]
    dv = v - K.cy
    with np.errstate(divide="ignore"):
        floor = np.where(dv > 0, K.fy * (CAM_HEIGHT_M + 0.7) / dv, np.inf)
    ditch = (z < 12.0) & (z > 1.3) & (u > K.width / 3) & (floor < 12.0)
    z[ditch] = floor[ditch]
    z = z * scale_error
    valid = z < 20.0
    z = np.where(valid, z, np.nan).astype(np.float32)
    return DepthMap(0.0, z, np.full(z.shape, 0.05, np.float32), valid, K, T_WORLD_CAM, "test"), 1.3


def test_a_ditch_the_map_knows_is_kept_out_of_the_ground_plane_check_and_a_scale_error_still_shows() -> None:
    from companion.perception.ground_prior import level_ground_mask

    cfg = ChecksConfig(ground_tolerance_rel=0.2)
    dm, start = _ditch_scene()
    # unmasked, the ditch floor outnumbers the strip of level ground: a false disagreement
    assert ground_plane_check(dm, cfg, CAM_HEIGHT_M).result is CheckResult.DISAGREE

    def level_at(p: np.ndarray) -> np.ndarray:
        # the map knows the ditch (world north = camera z, east = camera x): north beyond 1.3 m,
        # right of the image's first third
        right = p[:, 1] > (K.width / 3 - K.cx) * p[:, 0] / K.fx
        return ~((p[:, 0] > start) & right)

    R_ground_cam = T_WORLD_CAM[:3, :3]  # level camera: gravity is the ground's normal
    mask = level_ground_mask(K, R_ground_cam, CAM_HEIGHT_M, T_WORLD_CAM, level_at)
    assert mask[: int(0.6 * K.height)].all()  # above the lower region nothing is assumed
    assert not mask[-1, -1] and mask[-1, 0]  # ditch right, level ground left
    check = ground_plane_check(dm, cfg, CAM_HEIGHT_M,
                               plane=fit_ground_plane(dm, cfg, scale_hint_m=CAM_HEIGHT_M, pixel_mask=mask))
    assert check.result is CheckResult.AGREE
    assert check.values["height_est_m"] == pytest.approx(CAM_HEIGHT_M, rel=0.03)
    # the mask does not depend on the depth: a scale error is still refuted on the level pixels
    bad, _ = _ditch_scene(scale_error=1.4)
    est = MetricDepthEstimator(DepthConfig())
    cons = est.check_scale(bad, mounting_height_m=CAM_HEIGHT_M, ground_mask=mask)
    gp = next(c for c in cons.checks if c.name == "ground_plane")
    assert gp.result is CheckResult.DISAGREE and gp.values["ratio"] == pytest.approx(1.4, rel=0.03)


def test_a_vehicle_stopped_facing_one_surface_keeps_its_scale(rng):
    """Points all on the box at 3 m (a copter holding in front of a trunk): scale and shift are not
    separable, and without the held shift the scale went stale after a second and never came back,
    since only moving gives points at other depths."""
    est = MetricDepthEstimator(DepthConfig())
    _frames(est, 5, rng)
    z = scene_depth()
    rel = relative_from_depth(z, 0.04, 0.015)
    h, w = z.shape
    for k in range(30):  # three seconds
        n = 120
        u, v = rng.uniform(0.42 * w, 0.58 * w, n), rng.uniform(0.32 * h, 0.68 * h, n)
        zt = z[v.astype(int), u.astype(int)]
        pts = SparsePoints(0.0, np.stack([u, v], 1), zt * (1.0 + 0.02 * rng.standard_normal(n)), 0.02 * zt)
        dm = est.update(RelativeDepth(1.0 + 0.1 * k, rel, "synthetic"), pts, T_WORLD_CAM, K)
        assert est.status.usable, est.status.reasons
        assert est.status.fit.shift_held
    assert np.nanmedian(dm.depth_m[int(0.35 * h):int(0.65 * h), int(0.45 * w):int(0.55 * w)]) == pytest.approx(3.0, rel=0.02)
    assert np.median(np.abs(dm.depth_m[dm.valid] / z[dm.valid] - 1.0)) < 0.02


RISE_AT_M = 1.5  # a level terrace rises ahead of the wheels from here (world north) ...
RISE_M = 0.3  # ... by this much


def _terrace_depth(rise_m: float = RISE_M, scale_error: float = 1.0) -> DepthMap:
    """A level camera ``CAM_HEIGHT_M`` above its wheels on flat ground that steps up by ``rise_m`` at
    ``RISE_AT_M`` ahead (a rover at the foot of a rise); sky above the horizon."""
    v = np.arange(K.height, dtype=np.float64)[:, None] * np.ones((1, K.width))
    dv = v - K.cy
    with np.errstate(divide="ignore", invalid="ignore"):
        low = np.where(dv > 0, K.fy * CAM_HEIGHT_M / dv, np.inf)
        high = np.where(dv > 0, K.fy * (CAM_HEIGHT_M - rise_m) / dv, np.inf)
    z = np.where(high >= RISE_AT_M, high, np.where(low < RISE_AT_M, low, RISE_AT_M)) * scale_error
    valid = z < 20.0
    z = np.where(valid, z, np.nan).astype(np.float32)
    return DepthMap(0.0, z, np.full(z.shape, 0.05, np.float32), valid, K, T_WORLD_CAM, "test")


def _mapped(ground_up_at, usable_at=None):
    from companion.perception.ground_prior import mapped_ground_points

    cfg = ChecksConfig()
    wheels = np.array([0.0, 0.0, 0.0])  # NED: the camera is CAM_HEIGHT_M above them
    return mapped_ground_points(K, T_WORLD_CAM[:3, :3], CAM_HEIGHT_M, T_WORLD_CAM, ground_up_at, wheels,
                                usable_at=usable_at, lower_fraction=cfg.ground_region_rows,
                                stride_px=cfg.ground_stride_px)


def _ground_check(dm: DepthMap, mapped, known_min_fraction: float = 0.5) -> ScaleCheck:
    """The estimator's ground-plane check as the daemon runs it (``mapped`` None: level ground)."""
    cfg = DepthConfig(checks=ChecksConfig(ground_known_min_fraction=known_min_fraction))
    cons = MetricDepthEstimator(cfg).check_scale(dm, mounting_height_m=CAM_HEIGHT_M, mapped_ground=mapped)
    return next(c for c in cons.checks if c.name == "ground_plane")


def test_a_rise_the_map_knows_is_the_ground_plane_checks_reference_and_a_scale_error_still_shows() -> None:
    """At the foot of a rise (seed 6 of the medium forest: a rover in a dip read 0.78 of its height
    and held for good) the level-ground reference refutes the right depth; the mapped ground's relief
    predicts what the plane reads, and a scale error still shows against it."""

    def terrace(p: np.ndarray) -> np.ndarray:
        return np.where(p[:, 0] >= RISE_AT_M, RISE_M, 0.0)

    right = _terrace_depth()
    level = _ground_check(right, None)
    assert level.result is CheckResult.DISAGREE
    assert level.values["ratio"] == pytest.approx((CAM_HEIGHT_M - RISE_M) / CAM_HEIGHT_M, abs=0.05)
    mapped = _mapped(terrace)
    assert mapped is not None and mapped.pixel_mask(K.height, K.width)[-1].all()
    ok = _ground_check(right, mapped)
    assert ok.result is CheckResult.AGREE, ok.detail
    assert ok.values["ratio"] == pytest.approx(1.0, abs=0.03)
    assert ok.values["height_ref_m"] == pytest.approx(CAM_HEIGHT_M - RISE_M, rel=0.05)
    for err in (1.35, 0.65):
        bad = _ground_check(_terrace_depth(scale_error=err), mapped)
        assert bad.result is CheckResult.DISAGREE
        assert (bad.values["ratio"] - 1.0) * (err - 1.0) > 0.2 * abs(err - 1.0)  # refuted on the right side


def test_a_map_that_took_in_a_scale_error_does_not_vouch_for_it() -> None:
    """Flat ground mapped while the depth was 1.4x too far lies uniformly 0.4 m too low: taken at its
    level it would predict exactly the wrong plane; its relief (none) predicts the level one."""

    def lowered(p: np.ndarray) -> np.ndarray:
        return np.full(len(p), -0.4 * CAM_HEIGHT_M)

    mapped = _mapped(lowered)
    assert mapped is not None
    bad = _ground_check(_terrace_depth(rise_m=0.0, scale_error=1.4), mapped)
    assert bad.result is CheckResult.DISAGREE
    assert bad.values["ratio"] == pytest.approx(1.4, rel=0.03)


def test_without_mapped_ground_at_the_wheels_level_ground_is_assumed_and_without_it_ahead_nothing_is() -> None:
    def only_far(p: np.ndarray) -> np.ndarray:
        return np.where(p[:, 0] > 2.0, 0.0, np.nan)

    def only_near(p: np.ndarray) -> np.ndarray:
        return np.where(np.hypot(p[:, 0], p[:, 1]) < 0.6, 0.0, np.nan)

    assert _mapped(only_far) is None  # nothing known where the wheels are (the start): level ground
    near = _mapped(only_near)
    assert near is not None and near.known_fraction < 0.1 and len(near.points_cam) == 0
    # the vehicle's ground mapped, the ground in view not (a rover at an edge it has not seen past):
    # neither refuted nor vouched for against a level plane that may not be there
    unknown = _ground_check(_terrace_depth(), near)
    assert unknown.result is CheckResult.UNAVAILABLE and "not mapped" in unknown.detail
    assert _mapped(lambda p: np.zeros(len(p))).known_fraction == 1.0


def _in_ditch(p: np.ndarray) -> np.ndarray:
    """The ditch of :func:`_ditch_scene` in world NED (north = camera z, east = camera x)."""
    right = p[:, 1] > (K.width / 3 - K.cx) * p[:, 0] / K.fx
    return (p[:, 0] > 1.3) & right


def test_a_ditch_the_map_knows_is_predicted_and_one_it_hides_is_left_out() -> None:
    """Seed 4 of the medium forest: a rover at the edge of a ditch read its floor, 1.8 x its height,
    and held for good against the level-ground reference. With the ditch mapped the map predicts the
    floor the check reads; with it hidden (not usable) its rays are left out; either way a scale
    error still shows."""
    dm, _ = _ditch_scene()
    assert _ground_check(dm, None).result is CheckResult.DISAGREE  # the level reference

    def mapped_floor(p: np.ndarray) -> np.ndarray:
        return np.where(_in_ditch(p), -0.7, 0.0)

    known = _mapped(mapped_floor)
    assert known is not None
    ok = _ground_check(dm, known)
    assert ok.result is CheckResult.AGREE, ok.detail
    assert ok.values["height_ref_m"] > 1.2 * CAM_HEIGHT_M  # the floor, as the map predicts
    bad, _ = _ditch_scene(scale_error=1.4)
    assert _ground_check(bad, known).result is CheckResult.DISAGREE

    hidden = _mapped(lambda p: np.zeros(len(p)), usable_at=lambda p: ~_in_ditch(p))
    assert 0.3 < hidden.known_fraction < 0.9
    assert not hidden.pixel_mask(K.height, K.width)[-1, -1]  # the ditch's rays are out
    ok = _ground_check(dm, hidden, known_min_fraction=0.3)
    assert ok.result is CheckResult.AGREE, ok.detail
    assert ok.values["height_est_m"] == pytest.approx(CAM_HEIGHT_M, rel=0.03)
    assert _ground_check(bad, hidden, known_min_fraction=0.3).values["ratio"] == pytest.approx(1.4, rel=0.03)
    assert _ground_check(dm, hidden, known_min_fraction=0.9).result is CheckResult.UNAVAILABLE


def test_takeoff_ground_check_an_airborne_copter_without_a_rangefinder() -> None:
    """A copter 1 m above the level of the point it took off from (home, NED origin): the ground in
    view against that height, the mapped relief hung from home. The map's own level took in whatever
    scale it was built with (here 0.4 m too low): it must not matter; a scale error must show; with
    home out of the map the check has no reference and is not run (a reference gone, not degraded)."""
    from companion.perception.ground_prior import mapped_ground_points

    def lowered(p: np.ndarray) -> np.ndarray:
        return np.full(len(p), -0.4)

    cfg = DepthConfig()
    cc = cfg.checks
    home = np.array([0.0, 0.0, 0.0])

    def check(dm: DepthMap, ground_up_at) -> ScaleCheck | None:
        tk = mapped_ground_points(K, T_WORLD_CAM[:3, :3], CAM_HEIGHT_M, T_WORLD_CAM, ground_up_at, home,
                                  lower_fraction=cc.ground_region_rows, stride_px=cc.ground_stride_px,
                                  anchor_radius_m=cc.takeoff_anchor_radius_m)
        cons = MetricDepthEstimator(cfg).check_scale(dm, height_above_takeoff_m=CAM_HEIGHT_M, takeoff_ground=tk)
        return next((c for c in cons.checks if c.name == "takeoff_ground"), None)

    ok = check(depth_map(), lowered)
    assert ok.result is CheckResult.AGREE, ok.detail
    assert ok.values["ratio"] == pytest.approx(1.0, abs=0.03)
    # the tolerance grows by the barometer's drift bound over the height: 0.2 + 0.3 / 1 m
    assert ok.values["tolerance"] == pytest.approx(cc.ground_tolerance_rel + cc.baro_drift_bound_m / CAM_HEIGHT_M, rel=0.05)
    for err in (1.7, 0.4):
        bad = check(depth_map(scale_error=err), lowered)
        assert bad.result is CheckResult.DISAGREE, (err, bad.detail)
    assert check(depth_map(), lambda p: np.full(len(p), np.nan)) is None
    # an independent reference: with it agreeing the consensus is no longer "no reference agrees"
    assert "no independent scale reference agrees" not in consensus([ok], 0.0).reasons


def test_the_vio_vs_ekf_check_in_the_consensus_judges_only_a_long_enough_baseline(rng) -> None:
    """An airborne copter on its VIO, nothing else to check against: a 5 m baseline where the VIO and
    the EKF agree vouches for the scale (healthy); a VIO 30 % long fails it; standing or hovering
    (0.3 m) the check is no evidence either way and is left out (degraded: no reference agrees,
    not "vio_vs_ekf unavailable" holding a vehicle another reference vouches for)."""
    est = MetricDepthEstimator(DepthConfig())
    dm, _ = _frames(est, 5, rng)[-1]  # a usable scale

    def cons(vio_m: float, ekf_m: float):
        return est.check_scale(dm, include_vio=True, ekf_healthy=True, vio_displacement_m=np.array([0.0, vio_m, 0.0]),
                               ekf_displacement_m=np.array([ekf_m, 0.0, 0.0]))  # the VIO's yaw is its own

    ok = cons(5.05, 5.0)
    assert "no independent scale reference agrees" not in ok.reasons
    assert any(c.name == "vio_vs_ekf" and c.result is CheckResult.AGREE for c in ok.checks)
    assert cons(6.5, 5.0).verdict is Verdict.FAILED
    short = cons(0.3, 0.3)
    assert not any(c.name == "vio_vs_ekf" for c in short.checks)
    assert short.verdict is Verdict.DEGRADED and "no independent scale reference agrees" in short.reasons
    # beside a ground plane that agrees, a standing rover stays healthy with the short baseline left out
    rover = est.check_scale(dm, mounting_height_m=CAM_HEIGHT_M, include_vio=True, ekf_healthy=True,
                            vio_displacement_m=np.zeros(3), ekf_displacement_m=np.zeros(3))
    assert rover.verdict is Verdict.HEALTHY, rover.reasons


def _ray_depth(T_world_cam: np.ndarray, slope: float = 0.0, scale_error: float = 1.0) -> DepthMap:
    """z-depth of the ground ``down = slope x north`` (world NED; 0: level with the wheels at the
    origin) seen from ``T_world_cam``, times ``scale_error``; sky beyond 20 m."""
    v, u = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    d = np.stack([(u + 0.5 - K.cx) / K.fx, (v + 0.5 - K.cy) / K.fy, np.ones_like(u)], -1) @ T_world_cam[:3, :3].T
    c = T_world_cam[:3, 3]
    den = d[..., 2] - slope * d[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(den > 1e-6, (slope * c[0] - c[2]) / den, np.inf) * scale_error
    valid = np.isfinite(z) & (z > 0) & (z < 20.0)
    return DepthMap(0.0, np.where(valid, z, np.nan).astype(np.float32), np.full(z.shape, 0.05, np.float32), valid, K,
                    T_world_cam, "test")


def _rover_at(north_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T_body_cam of the default mounting, T_world_body, T_world_cam) of a rover at ``north_m``."""
    from companion.app import T_body_cam_from_config
    from companion.config import Config

    T_bc = T_body_cam_from_config(Config())
    T_wb = np.eye(4)
    T_wb[0, 3] = north_m
    return T_bc, T_wb, T_wb @ T_bc


def _map_from(north_m: float, slope: float = 0.0):
    """A rover's real map after five frames of the ground ``slope`` seen from ``north_m``."""
    from companion.mapping.config import MappingConfig
    from companion.mapping.mapper import Mapper
    from companion.vehicle import VehicleConfig

    m = Mapper(MappingConfig(), VehicleConfig(kind="rover"), 0.3)
    _, T_wb, T_wc = _rover_at(north_m)
    for k in range(5):
        dm = _ray_depth(T_wc, slope)
        cm = m.update(DepthMap(0.1 * k, dm.depth_m, dm.sigma_m, dm.valid, K, T_wc, "test"), tuple(T_wb[:3, 3]))
    return cm


def _rover_ground_check(cm, north_m: float, scale_error: float, baseline_m: float):
    """The ground-plane check as the daemon runs it for a rover at ``north_m`` on level ground."""
    from companion.config import Config
    from companion.stages import ground_prior, ground_reference
    from companion.types import Frame, SparsePoints

    cfg = Config()
    cfg.depth.checks.ground_view_baseline_m = baseline_m
    T_bc, T_wb, T_wc = _rover_at(north_m)
    h = -T_bc[2, 3]
    frame = Frame(1.0, 1, np.zeros((K.height, K.width), np.uint8), K, T_bc)
    mapped = ground_reference(cfg, frame, T_wb, h, cm, None).mapped
    none = SparsePoints(1.0, np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    level = ground_prior(cfg, frame, T_wb, none, h, cm, None).level_mask()
    cons = MetricDepthEstimator(cfg.depth).check_scale(
        _ray_depth(T_wc, scale_error=scale_error), mounting_height_m=h, mapped_ground=mapped,
        ground_mask=level if mapped is None else None)
    return mapped, next(c for c in cons.checks if c.name == "ground_plane")


def test_a_map_made_from_the_same_viewpoint_never_judges_its_depth() -> None:
    """A rover held for good at its start (issue: one mission in thirty): the map of the ground
    around it was made from its first frames, whose depth was wrong (here: the ground came out on an
    11-degree slope), and later, right, depth from the same place disagreed with that map; refuted
    depth is never mapped and a rover that does not move gets no new view. Ground seen only from
    within ``ground_view_baseline_m`` is no reference: the check falls back to the mounting height."""
    start_map = _map_from(0.0, slope=0.2)
    creep_m = 0.3  # the rover crept forward before it was held: the ground at its wheels is mapped
    mapped, old = _rover_ground_check(start_map, creep_m, 1.0, baseline_m=0.0)  # every view counts
    assert mapped is not None and old.result is CheckResult.DISAGREE, old.detail  # the failure, reproduced
    mapped, now = _rover_ground_check(start_map, creep_m, 1.0, baseline_m=ChecksConfig().ground_view_baseline_m)
    assert mapped is None and now.result is CheckResult.AGREE, now.detail
    assert "mounting height" in now.detail and "mapped" not in now.detail
    # a scale failure at the same place still shows against the mounting height
    _, bad = _rover_ground_check(start_map, creep_m, 1.4, baseline_m=ChecksConfig().ground_view_baseline_m)
    assert bad.result is CheckResult.DISAGREE


def test_ground_mapped_from_elsewhere_still_judges_the_depth() -> None:
    """The same kind of map seen from 1 m further on is a reference again: right depth agrees with it, a
    scale failure disagrees with it (not with an assumed level plane)."""
    cm = _map_from(0.0)
    ahead_m = 1.0
    mapped, ok = _rover_ground_check(cm, ahead_m, 1.0, baseline_m=ChecksConfig().ground_view_baseline_m)
    assert mapped is not None and mapped.known_fraction >= ChecksConfig().ground_known_min_fraction
    assert ok.result is CheckResult.AGREE and "mapped ground" in ok.detail, ok.detail
    _, bad = _rover_ground_check(cm, ahead_m, 1.4, baseline_m=ChecksConfig().ground_view_baseline_m)
    assert bad.result is CheckResult.DISAGREE and "mapped ground" in bad.detail, bad.detail
    assert bad.values["ratio"] == pytest.approx(1.4, rel=0.05)
