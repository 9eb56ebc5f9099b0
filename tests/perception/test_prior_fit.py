"""The flat-ground prior in the scale fit (fit_with_prior): the bootstrap while the sparse points cannot
pin the scale, never a weight that bends the far field once they can."""

from __future__ import annotations

import math

import numpy as np
import pytest
from perception_synth import K, relative_from_depth, sparse_points

from companion.perception.config import ScaleFitConfig
from companion.perception.ground_prior import flat_ground_points
from companion.perception.scale_fit import fit_scale_shift, fit_with_prior
from companion.types import SparsePoints

S0, T0 = 0.04, 0.015
H_M = 0.6  # camera height over the ground under the vehicle [m]
R_LEVEL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # a level camera: its +y is down
WALL_M = 18.0


def ground_ahead_depth(rise_deg: float, rough_rel: float = 0.0) -> np.ndarray:
    """z-depth [m] of a level camera ``H_M`` above the ground under it, the ground ahead rising at
    ``rise_deg`` against the vehicle's plane, bumps of ``rough_rel`` of the depth, a wall at 18 m."""
    v, u = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    y, x = (v - K.cy) / K.fy, (u - K.cx) / K.fx
    a = math.radians(rise_deg)
    # the plane y + tan(a) z = H_M (camera frame), through the point under the camera
    den = y + math.tan(a)
    with np.errstate(divide="ignore"):
        ground = np.where(den > 1e-6, H_M / den, np.inf)
    z = np.minimum(ground, WALL_M)
    return z * (1.0 + rough_rel * np.sin(0.9 * x * z) * np.sin(1.7 * z))


def abs_rel(est, rel: np.ndarray, z: np.ndarray, lo_m: float, hi_m: float) -> float:  # type: ignore[no-untyped-def]
    d = 1.0 / (est.scale * rel.astype(np.float64) + est.shift)
    m = (z > lo_m) & (z <= hi_m)
    return float(np.mean(np.abs(d[m] - z[m]) / z[m]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_prior_does_not_bend_the_far_field_once_the_sparse_points_pin_the_scale(seed: int) -> None:
    """The ground ahead rises 3 deg against the body's plane: the flat-ground prior's depths there are
    off by up to a half, all the same way. Fitted with the sparse points (the old rule: every frame),
    its 480 points outnumber the 60 sparse ones and bend the fit; fit_with_prior leaves it out, so
    near and far field are as good as without a prior."""
    z = ground_ahead_depth(3.0, rough_rel=0.02)
    rel = relative_from_depth(z, S0, T0)
    rng = np.random.default_rng(seed)
    pts, _ = sparse_points(np.minimum(z, 30.0), rng, n=60, outlier_share=0.15)
    prior = flat_ground_points(K, R_LEVEL, H_M, 0.0, stride_px=8)  # the daemon's density at 640x480
    assert len(prior) > 4 * len(pts)
    cfg = ScaleFitConfig(prior_drop_scale_sigma_rel=0.05)
    alone = fit_scale_shift(rel, pts, None, cfg)
    est, used = fit_with_prior(rel, pts, prior, None, cfg)
    both = fit_scale_shift(rel, pts.concat(prior), None, cfg)
    assert alone.healthy and est.healthy and not used
    for lo, hi in ((0.0, 5.0), (10.0, 20.0)):
        assert abs_rel(est, rel, z, lo, hi) <= abs_rel(alone, rel, z, lo, hi) + 1e-9
        assert abs_rel(est, rel, z, lo, hi) < 0.01
    # the rule it replaces, the prior in every fit, bends it: 10 % near, and worse far too (the
    # regression this pins)
    assert abs_rel(both, rel, z, 0.0, 5.0) > 0.05
    assert abs_rel(both, rel, z, 10.0, 20.0) > abs_rel(est, rel, z, 10.0, 20.0)
    # the default (0) keeps the prior in every fit: exactly the old rule
    old, used_old = fit_with_prior(rel, pts, prior, None, ScaleFitConfig())
    assert used_old and (old.scale, old.shift) == (both.scale, both.shift)


def test_a_rover_with_too_few_sparse_points_still_gets_its_scale_from_the_prior() -> None:
    """Standing still on level ground: 8 sparse points (fewer than the fit needs) or none. The prior
    enters and gives the near field its metric scale; with no sparse points at all the fit is exactly
    the prior's own."""
    z = ground_ahead_depth(0.0)
    rel = relative_from_depth(z, S0, T0)
    prior = flat_ground_points(K, R_LEVEL, H_M, 0.0)
    cfg = ScaleFitConfig(prior_drop_scale_sigma_rel=0.05)
    pts, _ = sparse_points(np.minimum(z, 30.0), np.random.default_rng(3), n=8, outlier_share=0.0)
    assert not fit_scale_shift(rel, pts, None, cfg).healthy  # too few on their own
    est, used = fit_with_prior(rel, pts, prior, None, cfg)
    assert used and est.healthy
    assert abs_rel(est, rel, z, 0.0, 5.0) < 0.02
    none = SparsePoints(0.0, np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    est0, used0 = fit_with_prior(rel, none, prior, None, cfg)
    only = fit_scale_shift(rel, prior, None, cfg)
    assert used0 and est0.healthy
    assert (est0.scale, est0.shift, est0.cov_2x2) == (only.scale, only.shift, only.cov_2x2)


def test_an_uncertain_sparse_fit_takes_the_prior_in() -> None:
    """Enough sparse points for a fit, all within a metre of each other in depth on the wall (a rover
    facing one surface): healthy perhaps, but its scale is not pinned to prior_drop_scale_sigma_rel;
    the prior joins (and with the threshold at infinity it never does)."""
    z = ground_ahead_depth(0.0)
    rel = relative_from_depth(z, S0, T0)
    rng = np.random.default_rng(4)
    n = 25
    u, v = rng.uniform(5, K.width - 5, n), rng.uniform(5, 40, n)  # the wall's top rows only
    zt = z[v.astype(int), u.astype(int)]
    pts = SparsePoints(0.0, np.stack([u, v], 1), zt * (1.0 + 0.08 * rng.standard_normal(n)), 0.08 * zt)
    prior = flat_ground_points(K, R_LEVEL, H_M, 0.0)
    cfg = ScaleFitConfig(prior_drop_scale_sigma_rel=0.001)
    est, used = fit_with_prior(rel, pts, prior, None, cfg)
    assert used and est.n_points > n
    _, never = fit_with_prior(rel, pts, prior, None, ScaleFitConfig(prior_drop_scale_sigma_rel=math.inf))
    assert not never or not fit_scale_shift(rel, pts, None, cfg).healthy


def test_the_prior_is_made_only_when_the_fit_needs_it() -> None:
    """The estimator's prior may be a function (the daemon's: the level mask and the flat-ground points
    cost a millisecond a frame): it is called only when the sparse points do not pin the scale."""
    z = ground_ahead_depth(0.0)
    rel = relative_from_depth(z, S0, T0)
    prior = flat_ground_points(K, R_LEVEL, H_M, 0.0)
    calls: list[int] = []

    def make() -> SparsePoints:
        calls.append(1)
        return prior

    cfg = ScaleFitConfig(prior_drop_scale_sigma_rel=0.05)
    many, _ = sparse_points(np.minimum(z, 30.0), np.random.default_rng(5), n=80, outlier_share=0.1)
    est, used = fit_with_prior(rel, many, make, None, cfg)
    assert est.healthy and not used and calls == []
    few, _ = sparse_points(np.minimum(z, 30.0), np.random.default_rng(5), n=6, outlier_share=0.0)
    est, used = fit_with_prior(rel, few, make, None, cfg)
    assert est.healthy and used and calls == [1]
