"""Metric points the dense depth contradicts: a surface the network missed, or a hole it smoothed over, reaches the map."""

from __future__ import annotations

import math

import numpy as np
import pytest
from perception_synth import relative_from_depth

from companion.errors import ContractError
from companion.mapping.config import MappingConfig
from companion.mapping.mapper import Mapper
from companion.perception.config import DepthConfig
from companion.perception.depth_map import overlay_points
from companion.perception.pipeline import MetricDepthEstimator
from companion.types import CameraIntrinsics, RelativeDepth, SparsePoints
from companion.vehicle import VehicleConfig
from sitl.harness.bench_pipeline import AnalyticScene, camera_pose, truth_points

K = CameraIntrinsics.from_fov(320, 240, 90.0)
LOG = (3.0, 3.4, -2.0, 2.0, 0.35)  # north 3.0-3.4 m, across the view, 0.35 m tall
PIT = (2.5, 3.5, -1.0, 1.0, 0.6)  # north 2.5-3.5 m, east -1-1 m, 0.6 m deep
T_WC = camera_pose(0.0, 0.0, 0.6, 0.0, math.radians(10.0))  # a rover's camera 0.6 m up


def _overlay(depth, sigma, valid, uv, z, s, **kw):
    args = dict(k_sigma=3.0, min_rel=0.15, max_sigma_rel=0.1, radius_px=2, min_range_m=0.2, max_range_m=20.0)
    args.update(kw)
    return overlay_points(depth, sigma, valid, np.asarray(uv, float), np.asarray(z, float),
                               np.asarray(s, float), **args)


def test_a_near_point_writes_its_depth_where_the_dense_depth_is_farther_and_nowhere_else() -> None:
    depth = np.full((20, 20), 8.0, np.float32)
    depth[:, 12:] = 2.0  # something already nearer on the right
    sigma = np.full((20, 20), 0.4, np.float32)
    valid = np.ones((20, 20), bool)
    valid[10, 8] = False  # an edge pixel
    n = _overlay(depth, sigma, valid, [[10, 10]], [3.0], [0.1])
    assert n == (1, 0)
    assert np.all(depth[8:13, 8:12][valid[8:13, 8:12]] == 3.0)  # the square, left of the nearer surface
    assert np.all(depth[:, 12:] == 2.0)  # nearer depth is never pushed away
    assert not valid[10, 8] and depth[7, 10] == 8.0 and depth[10, 7] == 8.0  # invalid stays; outside untouched
    assert np.all(sigma[8:13, 8:12] == pytest.approx(0.4))  # the larger sigma
    # a point that agrees within its sigmas, an uncertain one, one on an invalid pixel: nothing
    for uv, z, s in (([[5, 5]], [7.5], [0.2]), ([[5, 5]], [3.0], [0.5]), ([[8, 10]], [3.0], [0.1])):
        d = np.full((20, 20), 8.0, np.float32)
        assert _overlay(d, sigma.copy(), valid.copy(), uv, z, s) == (0, 0) and np.all(d == 8.0)
    with pytest.raises(ContractError):
        _overlay(depth, sigma[:5], valid, [[1, 1]], [1.0], [0.01])


def test_a_far_point_deepens_only_the_smooth_surface_it_sees_through() -> None:
    depth = np.full((20, 20), 2.0, np.float32)
    depth += np.linspace(0.0, 0.1, 20, dtype=np.float32)[:, None]  # a smooth surface
    depth[:, 12:] = 1.2  # a nearer object beside it
    sigma = np.full((20, 20), 0.05, np.float32)
    valid = np.ones((20, 20), bool)
    before = depth.copy()
    assert _overlay(depth, sigma, valid, [[10, 10]], [3.0], [0.1], far_band_rel=0.1) == (0, 1)
    assert np.all(depth[8:13, 8:12] == 3.0)  # the surface seen through, deepened to the point
    assert np.all(depth[:, 12:] == 1.2)  # the nearer object keeps its depth
    assert np.all(depth[:8] == before[:8]) and np.all(depth[13:] == before[13:])
    # off: a far point changes nothing
    d = before.copy()
    assert _overlay(d, sigma.copy(), valid, [[10, 10]], [3.0], [0.1], far_band_rel=0.0) == (0, 0)
    assert np.all(d == before)


def _frames(est: MetricDepthEstimator, rng, n_frames: int, truth: AnalyticScene, network: AnalyticScene):
    """The sparse points see ``truth``; the 'network' sees ``network`` (the truth without what it missed)."""
    z_true = truth.depth_map(K, T_WC).depth_m
    z_net = network.depth_map(K, T_WC).depth_m
    rel = relative_from_depth(np.where(np.isfinite(z_net), z_net, 1e6), 0.04, 0.0)
    out = []
    for k in range(n_frames):
        p = truth_points(z_true, rng, 0.1 * k, 250, 0.02, 0.0, 0.5, 15.0)
        out.append(est.update(RelativeDepth(0.1 * k, rel, "synthetic"),
                              SparsePoints(p.stamp_s, p.uv_px, p.depth_m, p.sigma_m, "vio"), T_WC, K))
    return out


LEVEL = AnalyticScene(sigma_k=0.002)  # the network runs the ground smoothly through what it missed
WITH_LOG = AnalyticScene(boxes=[LOG], sigma_k=0.002)
WITH_PIT = AnalyticScene(ditches=[PIT], sigma_k=0.002)


def _rover_traversability(dm):
    mapper = Mapper(MappingConfig(resolution_m=0.2, size_m=16.0), VehicleConfig(kind="rover"), 0.3)
    mapper.update(dm, (0.0, 0.0, 0.0))
    return mapper.traversability


def _window(trav, n0: float, e0: float, n1: float, e1: float):
    i0, j0 = trav.grid.cell_of(n0, e0)
    i1, j1 = trav.grid.cell_of(n1, e1)
    return np.s_[i0:i1 + 1, j0:j1 + 1]


@pytest.mark.parametrize("far_band", [0.1, 0.0])
def test_points_in_a_pit_the_network_read_as_level_ground_put_the_pit_in_the_map(rng, far_band: float) -> None:
    cfg = DepthConfig()
    cfg.point_overlay.far_band_rel = far_band
    est = MetricDepthEstimator(cfg)
    trav = _rover_traversability(_frames(est, rng, 5, WITH_PIT, LEVEL)[-1])
    w = _window(trav, 2.6, -0.8, 3.4, 0.8)
    pit = trav.lethal[w] | trav.negative[w]
    assert pit.any() == (far_band > 0)
    assert (est.status.far_points > 0) == (far_band > 0)


def _log_lethal(dm) -> bool:
    trav = _rover_traversability(dm)
    return bool(trav.lethal[_window(trav, 2.9, -1.5, 3.5, 1.5)].any())


@pytest.mark.parametrize("enabled", [True, False])
def test_points_on_a_log_the_network_ran_into_the_ground_put_the_log_in_the_map(rng, enabled: bool) -> None:
    cfg = DepthConfig()
    cfg.point_overlay.enabled = enabled
    est = MetricDepthEstimator(cfg)
    dm = _frames(est, rng, 5, WITH_LOG, LEVEL)[-1]
    assert est.status.usable
    # without the points the log is not in the map: the network's depth carries no step there
    assert _log_lethal(dm) == enabled
    assert (est.status.near_points > 0) == enabled


def test_depth_that_agrees_with_its_points_is_left_alone(rng) -> None:
    est = MetricDepthEstimator(DepthConfig())
    frames = _frames(est, rng, 5, WITH_LOG, WITH_LOG)
    assert est.status.near_points == 0 and est.status.far_points == 0
    assert _log_lethal(frames[-1])


def test_only_a_ground_vehicle_deepens_its_depth_at_far_points() -> None:
    # a copter flies over holes; beside a thin trunk the far rule's band could take in the trunk
    from companion.config import Config
    from companion.stages import build_stages

    rover, copter = Config(), Config()
    copter.vehicle.kind = "copter"
    assert build_stages(rover, None).estimator.cfg.point_overlay.far_band_rel == pytest.approx(0.1)
    est = build_stages(copter, None).estimator
    assert est.cfg.point_overlay.far_band_rel == 0.0 and est.cfg.point_overlay.enabled
    assert copter.depth.point_overlay.far_band_rel == pytest.approx(0.1)  # the configuration itself unchanged
