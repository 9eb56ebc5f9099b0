"""Robust scale/shift fit: known answers on seeded synthetic scenes, and an agreement test of the covariance."""

from __future__ import annotations

import numpy as np
import pytest
from perception_synth import relative_from_depth, scene_depth, sparse_points

from companion.perception.config import ScaleFitConfig
from companion.perception.scale_fit import fit_scale_shift, sample_bilinear
from companion.types import RelativeDepth, SparsePoints

S0, T0 = 0.04, 0.015


def test_bilinear_sampling_is_exact_on_a_linear_image_and_respects_the_mask():
    h, w = 20, 30
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    img = 2.0 * uu + 3.0 * vv + 1.0
    uv = np.array([[3.25, 4.5], [10.0, 10.0], [28.9, 18.2], [29.0, 19.0], [-0.5, 3.0], [30.0, 3.0]])
    val, ok = sample_bilinear(img, uv)
    assert ok.tolist() == [True, True, True, True, False, False]
    np.testing.assert_allclose(val[ok], 2.0 * uv[ok, 0] + 3.0 * uv[ok, 1] + 1.0, rtol=1e-12)
    mask = np.ones((h, w), bool)
    mask[5, 4] = False  # in the 2x2 support of the first sample only
    _, ok2 = sample_bilinear(img, uv, mask)
    assert ok2.tolist() == [False, True, True, True, False, False]


def test_recovers_known_scale_and_shift_with_30_percent_outliers(rng):
    z = scene_depth()
    rel = RelativeDepth(0.0, relative_from_depth(z, S0, T0), "synthetic")
    pts, out = sparse_points(z, rng, n=300, outlier_share=0.3)
    est = fit_scale_shift(rel, pts, None, ScaleFitConfig())
    assert est.healthy, est.reasons
    assert est.scale == pytest.approx(S0, rel=0.01)
    assert est.shift == pytest.approx(T0, abs=0.002)
    # the inliers are about the clean points (gross outliers are at least x1.6 off)
    assert abs(est.n_inliers - int((~out).sum())) <= 10
    assert est.residual < 0.04


@pytest.mark.parametrize("loss", ["huber", "tukey"])
def test_covariance_matches_the_empirical_spread_over_seeds(loss):
    """Agreement test: predicted cov of (s, t) vs the spread of the estimates over 200 seeded draws."""
    z = scene_depth()
    relmap = relative_from_depth(z, S0, T0)
    cfg = ScaleFitConfig(irls_loss=loss)
    est_st, covs = [], []
    for seed in range(200):
        pts, _ = sparse_points(z, np.random.default_rng(seed), n=150, outlier_share=0.2)
        e = fit_scale_shift(relmap, pts, None, cfg)
        assert e.healthy, e.reasons
        est_st.append((e.scale, e.shift))
        covs.append(np.array(e.cov_2x2))
    est_st = np.array(est_st)
    emp = np.cov(est_st.T)
    pred = np.mean(covs, axis=0)
    emp_sd, pred_sd = np.sqrt(np.diag(emp)), np.sqrt(np.diag(pred))
    np.testing.assert_allclose(pred_sd, emp_sd, rtol=0.3)
    corr_e = emp[0, 1] / (emp_sd[0] * emp_sd[1])
    corr_p = pred[0, 1] / (pred_sd[0] * pred_sd[1])
    assert corr_p == pytest.approx(corr_e, abs=0.15)
    # unbiased
    assert np.mean(est_st[:, 0]) == pytest.approx(S0, abs=3 * emp_sd[0] / np.sqrt(200) + 1e-5)


def test_scale_only_mode(rng):
    z = scene_depth()
    relmap = relative_from_depth(z, S0, 0.0)
    pts, _ = sparse_points(z, rng, n=200, outlier_share=0.3)
    est = fit_scale_shift(relmap, pts, None, ScaleFitConfig(mode="scale_only"))
    assert est.healthy, est.reasons
    assert est.scale == pytest.approx(S0, rel=0.01)
    assert est.shift == 0.0
    assert est.cov_2x2[1][1] == 0.0 and est.cov_2x2[0][0] > 0.0


def test_too_few_points_is_unhealthy_with_the_reason(rng):
    z = scene_depth()
    pts, _ = sparse_points(z, rng, n=12, outlier_share=0.0)
    est = fit_scale_shift(relative_from_depth(z, S0, T0), pts, None, ScaleFitConfig(min_points=20))
    assert not est.healthy
    assert np.isnan(est.scale)
    assert any("too few usable points: 12 < 20" in r for r in est.reasons)


def test_points_beyond_the_usable_range_do_not_count(rng):
    z = scene_depth()
    pts, _ = sparse_points(z, rng, n=100, outlier_share=0.0)
    far = pts.depth_m > 5.0
    est = fit_scale_shift(relative_from_depth(z, S0, T0), pts, None, ScaleFitConfig(max_depth_m=5.0, min_points=3))
    assert est.n_points == int((~far).sum())


def test_edge_pixels_are_excluded_from_the_fit(rng):
    """Points whose bilinear support touches a masked (edge) pixel must not enter the fit."""
    z = scene_depth()
    relmap = relative_from_depth(z, S0, T0)
    pts, _ = sparse_points(z, rng, n=300, outlier_share=0.0)
    # corrupt the relative map in a band (as a smeared edge would) and mask that band
    band = np.zeros(z.shape, bool)
    band[:, 100:160] = True
    bad = relmap.copy()
    bad[band] *= 3.0
    u = pts.uv_px[:, 0]
    clean = (u < 99) | (u >= 160)
    est_masked = fit_scale_shift(bad, pts, ~band, ScaleFitConfig())
    ref = SparsePoints(0.0, pts.uv_px[clean], pts.depth_m[clean], pts.sigma_m[clean])
    est_ref = fit_scale_shift(relmap, ref, None, ScaleFitConfig())
    assert est_masked.n_points == int(clean.sum())
    assert est_masked.scale == pytest.approx(est_ref.scale, rel=1e-9)
    assert est_masked.shift == pytest.approx(est_ref.shift, rel=1e-9, abs=1e-12)
    assert est_masked.scale == pytest.approx(S0, rel=0.01)


def test_rejects_a_relative_map_that_decreases_with_inverse_depth(rng):
    z = scene_depth()
    pts, _ = sparse_points(z, rng, n=100, outlier_share=0.0)
    est = fit_scale_shift(-relative_from_depth(z, S0, T0), pts, None, ScaleFitConfig())
    assert not est.healthy


@pytest.mark.parametrize("mode,loss", [("scale_shift", "tukey"), ("scale_shift", "huber"), ("scale_only", "tukey")])
def test_numba_core_agrees_with_the_numpy_statement(mode, loss):
    z = scene_depth()
    relmap = relative_from_depth(z, S0, 0.0 if mode == "scale_only" else T0)
    cfg = ScaleFitConfig(mode=mode, irls_loss=loss)
    for seed in range(20):
        pts, _ = sparse_points(z, np.random.default_rng(seed), n=120, outlier_share=0.3)
        a = fit_scale_shift(relmap, pts, None, cfg, use_numba=True)
        b = fit_scale_shift(relmap, pts, None, cfg, use_numba=False)
        assert a.healthy == b.healthy and a.n_inliers == b.n_inliers and a.n_points == b.n_points
        assert a.scale == pytest.approx(b.scale, rel=1e-9)
        assert a.shift == pytest.approx(b.shift, rel=1e-7, abs=1e-12)
        np.testing.assert_allclose(np.array(a.cov_2x2), np.array(b.cov_2x2), rtol=1e-6, atol=1e-18)
        assert a.residual == pytest.approx(b.residual, rel=1e-9)


def _points_on_the_box(z, rng, n=120, noise_rel=0.02):
    """Points on the box at 3 m only: one depth, so scale and shift are not separable."""
    h, w = z.shape
    u = rng.uniform(0.42 * w, 0.58 * w, n)
    v = rng.uniform(0.32 * h, 0.68 * h, n)
    zt = z[v.astype(int), u.astype(int)]
    return SparsePoints(0.0, np.stack([u, v], 1), zt * (1.0 + noise_rel * rng.standard_normal(n)), noise_rel * zt)


def test_points_at_one_depth_hold_the_shift_given_a_prior_and_pin_the_depth_there(rng):
    z = scene_depth()
    relmap = relative_from_depth(z, S0, T0)
    pts = _points_on_the_box(z, rng)
    alone = fit_scale_shift(relmap, pts, None, ScaleFitConfig())
    assert not alone.healthy  # degenerate: no spread in the relative depth at the points
    held = fit_scale_shift(relmap, pts, None, ScaleFitConfig(), shift_prior=T0)
    assert held.healthy and held.shift_held, held.reasons
    # with the right shift held the scale is the true one: the wall at 12 m, which no point is on, is right
    assert held.scale == pytest.approx(S0, rel=0.01)
    assert 1.0 / (held.scale * float(relmap[10, 10]) + held.shift) == pytest.approx(12.0, rel=0.02)
    # a wrong prior still puts the surface the points are on at its depth (and no other claim is made)
    off = fit_scale_shift(relmap, pts, None, ScaleFitConfig(), shift_prior=T0 + 0.05)
    assert off.healthy and off.shift_held
    r_box = float(relmap[120, 160])
    assert 1.0 / (off.scale * r_box + off.shift) == pytest.approx(3.0, rel=0.01)
    # and a filter that knows the shift learns the scale from such a fit but keeps its shift
    from companion.perception.config import ScaleFilterConfig
    from companion.perception.scale_filter import ScaleKalmanFilter

    good, _ = sparse_points(z, rng, n=300, outlier_share=0.1)
    kf = ScaleKalmanFilter(ScaleFilterConfig())
    kf.update(fit_scale_shift(relmap, good, None, ScaleFitConfig()), 0.0)
    shift0 = kf.update(None, 0.1).shift
    after = kf.update(off, 0.2)
    assert after.accepted
    assert abs(after.shift - shift0) < 0.05 * 0.05  # moved by under 5 % of the held shift's offset


def test_points_at_many_depths_fit_the_shift_whatever_the_prior(rng):
    z = scene_depth()
    pts, _ = sparse_points(z, rng, n=300, outlier_share=0.3)
    est = fit_scale_shift(relative_from_depth(z, S0, T0), pts, None, ScaleFitConfig(), shift_prior=T0 + 0.05)
    assert est.healthy and not est.shift_held
    assert est.shift == pytest.approx(T0, abs=0.002)


def test_a_shift_the_points_cannot_pin_is_held_at_the_prior_or_zero():
    """Points on the ground 1.4-1.7 m ahead only (a rover's flat-ground prior and near tracks): they
    pin s r + t there, not the shift (1-sigma 0.05 1/m against a true 0.015). Its fitted value would
    set the depth of everything farther away (the 12 m wall anywhere from 5 m to 47 m over five
    draws); the fit holds the filter's shift instead, or 0 before there is one, and says so."""
    import math

    z = scene_depth()
    relmap = relative_from_depth(z, S0, T0)
    r_wall, r_near = float(relmap[10, 10]), float(relmap[226, 160])
    walls: dict[str, list[float]] = {"free": [], "zero": [], "prior": []}
    for seed in range(5):
        rng = np.random.default_rng(seed)
        n = 80
        u, v = rng.uniform(5, 315, n), rng.uniform(215, 238, n)
        zt = z[v.astype(int), u.astype(int)]
        pts = SparsePoints(0.0, np.stack([u, v], 1), zt * (1.0 + 0.04 * rng.standard_normal(n)), 0.04 * zt)
        fits = {"free": fit_scale_shift(relmap, pts, None, ScaleFitConfig(max_shift_sigma=math.inf)),
                "zero": fit_scale_shift(relmap, pts, None, ScaleFitConfig()),
                "prior": fit_scale_shift(relmap, pts, None, ScaleFitConfig(), shift_prior=T0)}
        free = fits["free"]
        assert free.healthy and not free.shift_held and math.sqrt(free.cov_2x2[1][1]) > 0.02
        assert fits["zero"].healthy and fits["zero"].shift_held
        assert fits["prior"].healthy and fits["prior"].shift_held
        for name, e in fits.items():
            # near the points every variant is right
            assert 1.0 / (e.scale * r_near + e.shift) == pytest.approx(z[226, 160], rel=0.03), name
            inv_wall = e.scale * r_wall + e.shift
            walls[name].append(1.0 / inv_wall if inv_wall > 0 else math.inf)
    # the true shift held: the wall is right; 0 held: a bounded, repeatable error; free: anything
    assert np.allclose(walls["prior"], 12.0, rtol=0.03)
    assert max(walls["zero"]) / min(walls["zero"]) < 1.05 and all(11.0 < w < 15.0 for w in walls["zero"])
    assert max(walls["free"]) / min(walls["free"]) > 2.0
