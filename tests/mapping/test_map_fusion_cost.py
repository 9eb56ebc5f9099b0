"""Elevation-map fusion, re-centring and decay; traversability of ditches and unknown cells; costmap inflation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.errors import ContractError
from companion.mapping.cloud import PointCloud
from companion.mapping.config import MappingConfig
from companion.mapping.costmap import build_costmap, clearance_map
from companion.mapping.elevation_map import ElevationMap, shift_layer
from companion.mapping.grid import CellHistory, GridSpec
from companion.mapping.ground import segment_ground
from companion.mapping.traversability import assess
from companion.types import CameraIntrinsics
from companion.vehicle import VehicleConfig
from sitl.harness.bench_pipeline import AnalyticScene, camera_pose

K = CameraIntrinsics.from_fov(320, 240, 90.0)


def _cloud_at(points_ne_elev: np.ndarray, sigma: float, cam_ned=(0.0, 0.0, -1.0)) -> PointCloud:
    p = np.asarray(points_ne_elev, np.float32).copy()
    p[:, 2] = -p[:, 2]
    return PointCloud(0.0, p, np.full(len(p), sigma, np.float32), np.array(cam_ned, float), 4, 160.0)


def _small_cfg(**kw) -> MappingConfig:
    return MappingConfig(resolution_m=0.2, size_m=8.0, hidden_range_m=0.0, **kw)


def test_fusion_variance_decreases_and_estimate_converges(rng) -> None:
    cfg = _small_cfg(decay_var_rate_m2_s=0.0)
    m = ElevationMap(cfg)
    true_h, sigma = 0.3, 0.1
    i, j = m.grid.cell_of(1.05, 1.05)
    vars_, ests = [], []
    for k in range(40):
        z = true_h + sigma * rng.standard_normal()
        # a densely sampled cell (as many points as it takes to lower a top surface), all at z
        pts = [[1.05, 1.05, z]] * cfg.top_lower_min_points
        seg = segment_ground(_cloud_at(pts, sigma), m.grid, hidden_range_m=0.0)
        m.fuse(seg, float(k) * 0.1)
        vars_.append(float(m.elevation_var[i, j]))
        ests.append(float(m.elevation[i, j]))
    assert all(b < a for a, b in zip(vars_, vars_[1:]))
    # Kalman with equal measurement variances: v_n = sigma^2 / n
    assert vars_[-1] == pytest.approx(sigma**2 / 40, rel=1e-3)
    assert abs(ests[-1] - true_h) < 4 * sigma / math.sqrt(40)
    assert m.count[i, j] == 40
    assert m.last_update_s[i, j] == pytest.approx(3.9)


def test_measurement_outside_the_gate_replaces_the_cell() -> None:
    m = ElevationMap(_small_cfg(decay_var_rate_m2_s=0.0))
    i, j = m.grid.cell_of(0.5, 0.5)
    for k in range(10):
        m.fuse(segment_ground(_cloud_at([[0.5, 0.5, 0.0]], 0.05), m.grid, hidden_range_m=0.0), k * 0.1)
    m.fuse(segment_ground(_cloud_at([[0.5, 0.5, 1.0]], 0.05), m.grid, hidden_range_m=0.0), 1.1)
    assert m.elevation[i, j] == pytest.approx(1.0)
    assert m.elevation_var[i, j] == pytest.approx(0.05**2)


def test_the_ground_is_its_steepest_views_so_a_ditch_seen_up_close_stays_a_ditch() -> None:
    # a rover 0.8 m from a ditch cell sees its bottom (-0.3 m); backing away to 3 m it sees only the
    # far wall's rim there (-0.1 m, well within the fusion gate of a far view's sigma), frame after
    # frame: the ground must stay the near view's; a view at least as steep updates it as usual
    cfg = _small_cfg(decay_var_rate_m2_s=0.0)
    m = ElevationMap(cfg)
    i, j = m.grid.cell_of(1.1, 0.5)

    def see(elev: float, cam_north: float, sigma: float, t: float) -> None:
        cloud = _cloud_at([[1.1, 0.5, elev]] * cfg.top_lower_min_points, sigma, cam_ned=(cam_north, 0.5, -0.6))
        m.fuse(segment_ground(cloud, m.grid, hidden_range_m=0.0), t)

    for k in range(5):
        see(-0.3, 0.3, 0.03, 0.1 * k)
    assert m.ground[i, j] == pytest.approx(-0.3, abs=0.01)
    assert math.degrees(m.ground_view[i, j]) == pytest.approx(math.degrees(math.atan2(0.9, 0.8)), abs=1.0)
    for k in range(30):
        see(-0.1, -1.9, 0.15, 1.0 + 0.1 * k)
    assert m.ground[i, j] == pytest.approx(-0.3, abs=0.01), "a grazing view filled the ditch in"
    assert m.count[i, j] == 35 and m.elevation[i, j] > -0.28  # the top surface still takes every view
    # the same far frames on a cell first seen from afar do move its ground (views no steeper)
    i2, j2 = m.grid.cell_of(1.9, 0.5)
    for k in range(10):
        m.fuse(segment_ground(_cloud_at([[1.9, 0.5, -0.2 if k < 5 else -0.1]] * cfg.top_lower_min_points, 0.15,
                                        cam_ned=(-1.1, 0.5, -0.6)), m.grid, hidden_range_m=0.0), 5.0 + 0.1 * k)
    assert -0.2 < m.ground[i2, j2] < -0.12
    # a steeper view of the first cell than any before replaces its ground with what it sees
    see(0.0, 0.9, 0.03, 9.0)
    assert m.ground[i, j] == pytest.approx(0.0, abs=0.01)
    # a copter's map (steep views from its cruise height; a landing spot follows the newest depth) fuses every view
    m = ElevationMap(cfg, vehicle=VehicleConfig(kind="copter"))
    for k in range(5):
        see(-0.3, 0.3, 0.03, 0.1 * k)
    for k in range(30):
        see(-0.1, -1.9, 0.15, 1.0 + 0.1 * k)
    assert m.ground[i, j] > -0.28


def test_sparse_lower_samples_keep_a_small_obstacles_top() -> None:
    # a small rock's top (0.2 m) is hit in every other frame; the frames in between put only a
    # couple of points in the cell, lower down (its face): a plain average would settle near
    # 0.165, below a 0.15 m step limit once the ground is subtracted noisily; the top must stay.
    cfg = _small_cfg(decay_var_rate_m2_s=0.0)
    m = ElevationMap(cfg)
    i, j = m.grid.cell_of(0.5, 0.5)
    top = [[0.5, 0.5, 0.2], [0.45, 0.5, 0.2]]
    face = [[0.5, 0.5, 0.14], [0.45, 0.5, 0.13]]
    for k in range(20):
        m.fuse(segment_ground(_cloud_at(top if k % 2 == 0 else face, 0.03), m.grid, hidden_range_m=0.0), k * 0.1)
    assert m.elevation[i, j] > 0.19
    assert m.count[i, j] == 20
    # a phantom top seen once and then only low (sparsely) sinks, if slowly, and is never replaced
    m2 = ElevationMap(cfg)
    m2.fuse(segment_ground(_cloud_at([[0.5, 0.5, 0.4], [0.45, 0.5, 0.4]], 0.03), m2.grid, hidden_range_m=0.0), 0.0)
    heights = []
    for k in range(1, 40):
        m2.fuse(segment_ground(_cloud_at([[0.5, 0.5, 0.0], [0.45, 0.5, 0.0]], 0.03), m2.grid, hidden_range_m=0.0), k * 0.1)
        heights.append(float(m2.elevation[i, j]))
    assert all(b < a for a, b in zip(heights, heights[1:]))
    assert heights[0] > 0.35 and heights[-1] < 0.15
    # a densely sampled frame that sees the cell low replaces it at once (outside the gate)
    dense = [[0.5, 0.5, 0.0]] * cfg.top_lower_min_points
    m.fuse(segment_ground(_cloud_at(dense, 0.03), m.grid, hidden_range_m=0.0), 2.1)
    assert m.elevation[i, j] == pytest.approx(0.0, abs=1e-6)


def test_recentering_keeps_overlapping_content() -> None:
    m = ElevationMap(_small_cfg(decay_var_rate_m2_s=0.0))
    pts = [[1.1, -0.7, 0.4], [-1.3, 1.5, 0.9], [3.5, 3.5, 0.2]]
    m.fuse(segment_ground(_cloud_at(pts, 0.05), m.grid, hidden_range_m=0.0), 0.0)
    before = {tuple(p[:2]): float(m.elevation[m.grid.cell_of(p[0], p[1])]) for p in pts}
    assert m.recenter(2.0, 1.0)
    # the first two points are still inside the moved map, at the same world place
    for p in pts[:2]:
        i, j = m.grid.cell_of(p[0], p[1])
        assert m.grid.contains(i, j)
        assert m.elevation[i, j] == pytest.approx(before[tuple(p[:2])])
        assert m.count[i, j] == 1
    assert m.count.sum() == 3  # the third (north-east corner) stays inside too after this move
    m.recenter(-10.0, 0.0)
    assert m.count.sum() == 0
    with pytest.raises(ContractError):
        m.fuse(segment_ground(_cloud_at(pts, 0.05), GridSpec(0, 0, m.grid.size, 0.2), hidden_range_m=0.0), 1.0)


def test_cell_history_keeps_what_moving_grids_flagged_in_world_cells() -> None:
    h = CellHistory(half_size=50)
    a = GridSpec.centred(0.0, 0.0, 20, 0.1)
    fa = np.zeros((20, 20), bool)
    fa[3, 4] = True
    h.mark(a, fa)
    b = GridSpec.centred(1.0, -0.5, 20, 0.1)  # the vehicle moved: a shifted window
    fb = np.zeros((20, 20), bool)
    fb[10, 10] = True
    h.mark(b, fb)
    h.mark(b, np.zeros((20, 20), bool))  # a later clear grid does not erase the record
    got = sorted(map(tuple, np.round(h.flagged_ne(), 3)))
    want = sorted(tuple(np.round(g.centre_ne(i, j), 3)) for g, (i, j) in ((a, (3, 4)), (b, (10, 10))))
    assert got == want
    far = GridSpec.centred(100.0, 100.0, 20, 0.1)  # outside the record's square: dropped, no error
    h.mark(far, np.ones((20, 20), bool))
    assert len(h.flagged_ne()) == 2
    with pytest.raises(ValueError, match="resolution"):
        h.mark(GridSpec.centred(0.0, 0.0, 20, 0.2), fa)


def test_shift_layer_is_an_integer_translation() -> None:
    a = np.arange(25).reshape(5, 5)
    b = shift_layer(a, 1, -2, -1)
    assert b[0, 2] == a[1, 0] and b[3, 4] == a[4, 2]
    assert (b[4, :] == -1).all() and (b[:, :2] == -1).all()


def test_stale_cells_decay_to_unknown() -> None:
    cfg = _small_cfg(decay_var_rate_m2_s=0.01, unknown_var_m2=0.05)
    m = ElevationMap(cfg)
    i, j = m.grid.cell_of(0.5, 0.5)
    m.fuse(segment_ground(_cloud_at([[0.5, 0.5, 0.2]], 0.1), m.grid, hidden_range_m=0.0), 0.0)
    v0 = float(m.elevation_var[i, j])
    m.decay(2.0)
    assert m.elevation_var[i, j] == pytest.approx(v0 + 0.02, rel=1e-4)
    assert m.count[i, j] == 1
    m.decay(6.0)  # 0.01 + 0.06 > 0.05
    assert m.count[i, j] == 0 and np.isnan(m.elevation[i, j])


def _scene_map(scene: AnalyticScene, vehicle: VehicleConfig, height_m: float = 1.0, **cfg_kw):
    cfg = MappingConfig(resolution_m=0.2, size_m=24.0, **cfg_kw)
    m = ElevationMap(cfg)
    T = camera_pose(0.0, 0.0, height_m, pitch_down_rad=math.radians(20))
    dm = scene.depth_map(K, T, 0.0)
    seg = m.integrate(dm)
    trav = assess(m, vehicle, (0.0, 0.0))
    return m, seg, trav


@pytest.mark.parametrize("near_m", [2.0, 3.0])
def test_ditch_is_not_free_for_the_rover(near_m: float) -> None:
    """A 1.4 m wide, 0.8 m deep ditch seen from a 1 m high camera. From 2 m the ray over its rim
    falls 27 deg, steeper than the rover's 20 deg slope limit: no drivable ground hides under it, the
    ditch is lethal. From 3 m it falls 18 deg: a valley could hide there too, so the hidden ground
    costs and the rover keeps able to stop before it (``stop_clearance_m``) until it is seen or the
    ray steepens."""
    ditch = (near_m, near_m + 1.4, -1.0, 1.0, 0.8)
    m, seg, trav = _scene_map(AnalyticScene(ditches=[ditch], sigma_k=0.002), VehicleConfig(kind="rover"))
    g = m.grid
    i0, j0 = g.cell_of(near_m + 0.2, -0.1)
    i1, j1 = g.cell_of(near_m + 1.2, 0.1)
    assert trav.negative[i0:i1 + 1, j0:j1 + 1].mean() > 0.5
    cm = build_costmap(trav, 0.0, 0.35, 0.3)
    line = slice(g.cell_of(near_m, 0.0)[0], g.cell_of(near_m + 1.4, 0.0)[0] + 1), g.cell_of(0.0, 0.0)[1]
    if near_m == 2.0:
        assert trav.lethal[i0:i1 + 1, j0:j1 + 1].mean() > 0.8, "the ditch's cells must be lethal"
        assert np.isinf(cm.cost[line]).any()  # no straight drive across
    else:
        k1 = g.cell_of(near_m + 0.8, 0.0)[0]  # the hidden part (its far wall, seen, is a step)
        assert not trav.lethal[i0:k1 + 1, j0:j1 + 1].any()
        assert (cm.cost[i0:k1 + 1, j0:j1 + 1] >= 1.0 + MappingConfig().hidden_cost).all()
        assert (cm.stop_clearance_m[line] < 0.35).any()  # a rover stops before it
    # flat ground beside and before it is free
    assert np.isfinite(cm.cost[g.cell_of(1.0, 0.0)])
    # the same ground without the ditch has nothing lethal or hidden there
    _, _, trav0 = _scene_map(AnalyticScene(sigma_k=0.002), VehicleConfig(kind="rover"))
    assert not trav0.lethal[i0:i1 + 1, j0:j1 + 1].any() and not trav0.negative[i0:i1 + 1, j0:j1 + 1].any()


def test_small_object_is_lethal_below_the_step_limit_but_a_ground_step_is_not() -> None:
    from companion.mapping.traversability import assess_layers

    cfg = _small_cfg(max_obstacle_height_m=0.10)
    g = GridSpec.centred(0.0, 0.0, 20, 0.2)
    n = g.size
    ground = np.zeros((n, n), np.float32)
    elev = ground.copy()
    count = np.ones((n, n), np.int32)
    var = np.full((n, n), 1e-4, np.float32)
    hidden = np.zeros((n, n), bool)
    rover = VehicleConfig(kind="rover", max_step_m=0.15)
    # a 0.12 m object standing on flat ground: lethal (below the 0.15 m step limit)
    elev[10, 10] = 0.12
    t = assess_layers(g, elev, var, ground, count, hidden, rover, cfg)
    assert t.lethal[10, 10] and t.obstacle_height_m[10, 10] == pytest.approx(0.12)
    # an 0.08 m one is not, and costs in proportion to its height
    elev[10, 10] = 0.08
    t = assess_layers(g, elev, var, ground, count, hidden, rover, cfg)
    assert not t.lethal[10, 10] and t.cost[10, 10] == pytest.approx(0.8, abs=1e-5)
    # a 0.12 m step of the ground itself (a kerb: top = ground on both sides) is driven over
    ground2 = np.where(np.arange(n)[:, None] >= 10, np.float32(0.12), np.float32(0.0)) * np.ones((1, n), np.float32)
    t = assess_layers(g, ground2.copy(), var, ground2, count, hidden, rover, cfg)
    assert not t.lethal[8:12, 5:15].any()


def test_hidden_ground_behind_an_obstacle_is_a_shadow_not_a_ditch() -> None:
    box = (3.0, 3.6, -0.6, 0.6, 0.8)
    m, seg, trav = _scene_map(AnalyticScene(boxes=[box], sigma_k=0.002), VehicleConfig(kind="rover"))
    g = m.grid
    i, j = g.cell_of(4.4, 0.0)  # in the box's shadow
    assert m.count[i, j] == 0
    assert not trav.negative[i, j]
    assert trav.unknown[i, j]


def test_unknown_cells_are_not_free_beyond_the_allowance() -> None:
    cfg = _small_cfg(unknown_cost=0.6, unknown_allowance_m=0.8)
    m = ElevationMap(cfg)
    trav = assess(m, VehicleConfig(), (0.0, 0.0))
    cm = build_costmap(trav, 0.0, 0.35, 0.3)
    near = cm.cost[m.grid.cell_of(0.3, 0.3)]
    far = cm.cost[m.grid.cell_of(2.5, 2.5)]
    assert near == pytest.approx(1.0)
    assert far == pytest.approx(1.6)
    # a known flat cell costs less than an unknown one
    m.fuse(segment_ground(_cloud_at([[2.5, 2.5, 0.0]], 0.05), m.grid, hidden_range_m=0.0), 0.0)
    cm2 = build_costmap(assess(m, VehicleConfig(), (0.0, 0.0)), 0.0, 0.35, 0.3)
    assert cm2.cost[m.grid.cell_of(2.5, 2.5)] < far


def test_costmap_inflation_radius_grows_with_sigma() -> None:
    n, res = 61, 0.1
    lethal = np.zeros((n, n), bool)
    lethal[30, 30] = True
    radii = []
    for sigma in (0.02, 0.1, 0.3):
        sig = np.full((n, n), sigma, np.float32)
        clear = clearance_map(lethal, sig, res, 2.0)
        blocked = clear < 0.5
        radii.append(np.abs(np.nonzero(blocked[30])[0] - 30).max() * res)
        for i, j in ((30, 40), (37, 37), (30 + 4, 30 + 9)):
            d = math.hypot(i - 30, j - 30) * res
            exact = d - 0.05 - 2.0 * sigma
            # conservative, and within 3 % of the distance
            assert exact - 0.03 * d <= clear[i, j] <= exact + 1e-6
    assert radii[0] < radii[1] < radii[2]


def test_clearance_uses_each_obstacles_own_sigma(rng) -> None:
    n, res, k = 80, 0.2, 2.0
    lethal = rng.random((n, n)) < 0.01
    sig = rng.uniform(0.0, 0.6, (n, n)).astype(np.float32)
    clear = clearance_map(lethal, sig, res, k)
    oi, oj = np.nonzero(lethal)
    for i, j in rng.integers(0, n, (40, 2)):
        d = np.hypot(oi - i, oj - j) * res
        exact = np.min(d - 0.5 * res - k * sig[oi, oj])
        assert exact - 0.03 * d.max() - 1e-6 <= clear[i, j] <= exact + 1e-5


def test_chamfer_bound_constant_holds() -> None:
    from companion.mapping.costmap import _CHAMFER5_MAX_OVER, _weighted_chamfer

    n = 201
    lethal = np.zeros((n, n), bool)
    lethal[100, 100] = True
    f = _weighted_chamfer(lethal, np.zeros((n, n), np.float32), 1.0, math.sqrt(2), math.sqrt(5))
    ii, jj = np.mgrid[:n, :n]
    ex = np.hypot(ii - 100, jj - 100)
    ex[100, 100] = 1.0
    assert (f / ex).max() <= _CHAMFER5_MAX_OVER


def test_copter_flies_over_low_obstacles_but_not_tall_ones() -> None:
    boxes = [(3.0, 3.6, -1.6, -1.0, 0.8), (3.0, 3.6, 1.0, 1.6, 3.0)]
    v = VehicleConfig(kind="copter", cruise_height_m=3.0)
    m, _, trav = _scene_map(AnalyticScene(boxes=boxes, sigma_k=0.002), v, height_m=3.5)
    g = m.grid
    low = trav.lethal[g.cell_of(3.0, -1.4)[0]:g.cell_of(3.6, -1.0)[0] + 1, g.cell_of(0, -1.6)[1]:g.cell_of(0, -1.0)[1]]
    tall = trav.lethal[g.cell_of(3.0, 1.0)[0]:g.cell_of(3.6, 1.0)[0] + 1, g.cell_of(0, 1.0)[1]:g.cell_of(0, 1.6)[1]]
    assert not low.any()
    assert tall.any()
    _, _, trav_r = _scene_map(AnalyticScene(boxes=boxes, sigma_k=0.002), VehicleConfig(kind="rover"), height_m=1.0)
    assert trav_r.lethal[g.cell_of(3.0, -1.4)[0]:g.cell_of(3.6, -1.0)[0] + 1,
                         g.cell_of(0, -1.6)[1]:g.cell_of(0, -1.0)[1]].any()


def test_rover_passes_under_a_canopy_but_not_under_a_low_branch() -> None:
    high = (3.0, 4.0, -1.0, 1.0, 1.6, 3.0)  # bottom 1.6 m: above a 0.8 m rover + 0.4 m margin
    low = (3.0, 4.0, -1.0, 1.0, 0.5, 3.0)  # bottom 0.5 m: in the way
    rover = VehicleConfig(kind="rover", height_m=0.8)
    for slab, blocked in ((high, False), (low, True)):
        scene = AnalyticScene(overhangs=[slab], sigma_k=0.002)
        cfg = MappingConfig(resolution_m=0.2, size_m=24.0)
        m = ElevationMap(cfg, vehicle=rover)
        for north in (0.0, 0.5, 1.0, 1.5):
            m.integrate(scene.depth_map(K, camera_pose(north, 0.0, 0.6, 0.0, math.radians(5)), 0.0), (0.0, 0.0))
        trav = assess(m, rover, (0.0, 0.0))
        g = m.grid
        i0, j0 = g.cell_of(3.0, -0.9)
        i1, j1 = g.cell_of(4.0, 0.9)
        assert trav.lethal[i0:i1, j0:j1 + 1].any() == blocked, slab
    # a copter cruising at 3 m maps the slab (it reaches its flight level) and a canopy within its
    # vertical clearance above its top (3.0 + 0.2 + 0.8 m; one at 3.9 m was dropped as overhead, and a
    # copter flying 0.4 m high over grass touched it: medium seed 1), but not one above that
    copter = VehicleConfig(kind="copter", cruise_height_m=3.0, height_m=0.4)
    for slab, mapped in ((high, True), ((3.0, 4.0, -1.0, 1.0, 3.9, 6.0), True), ((3.0, 4.0, -1.0, 1.0, 4.6, 6.0), False)):
        m = ElevationMap(MappingConfig(resolution_m=0.2, size_m=24.0), vehicle=copter)
        m.integrate(AnalyticScene(overhangs=[slab]).depth_map(K, camera_pose(0.0, 0.0, 3.0, 0.0, math.radians(5)), 0.0))
        assert (np.nanmax(m.elevation) > 1.5) == mapped


def test_mapper_builds_a_costmap_stamped_with_the_capture_time_and_judges_ground_below() -> None:
    from companion.mapping.mapper import Mapper

    scene = AnalyticScene(boxes=[(4.0, 5.0, -0.5, 0.5, 1.0)], sigma_k=0.002)
    mapper = Mapper(MappingConfig(resolution_m=0.2, size_m=24.0), VehicleConfig(kind="copter"), 0.3)
    for k, north in enumerate((0.0, 0.5, 1.0)):
        cm = mapper.update(scene.depth_map(K, camera_pose(north, 0.0, 3.0, 0.0, math.radians(35)), 10.0 + k),
                           (north, 0.0, -3.0))
    assert cm.stamp_s == 12.0
    assert cm.obstacle_height_m[cm.cell_of(4.1, 0.0)] > 0.5
    flat = mapper.ground_below(3.0, 2.0, 1.0)
    assert flat.known_fraction > 0.8 and flat.slope_deg < 2.0 and flat.max_obstacle_m < 0.1
    on_box = mapper.ground_below(4.5, 0.0, 1.0)
    assert on_box.max_obstacle_m > 0.5
    assert set(mapper.timings_ms) >= {"cloud", "ground", "map", "costmap"}


def test_noisy_flat_ground_reads_flat_in_a_copters_map_and_ratchets_up_in_a_rovers(rng) -> None:
    # flat ground at 0 m seen sparsely (three points per cell per frame) through 5 cm of noise: the
    # rover's map keeps the top of what it saw (a low rock must not be averaged away) and so reads the
    # noise as a few centimetres of obstacle; the copter's, which judges landing spots, averages it out
    sigma = 0.05
    heights = {}
    for kind in ("rover", "copter"):
        m = ElevationMap(_small_cfg(decay_var_rate_m2_s=0.0), vehicle=VehicleConfig(kind=kind))
        i, j = m.grid.cell_of(0.5, 0.5)
        for k in range(60):
            z = sigma * rng.standard_normal(3)
            pts = [[0.5, 0.5, z[0]], [0.45, 0.5, z[1]], [0.5, 0.45, z[2]]]
            seg = segment_ground(_cloud_at(pts, sigma), m.grid, hidden_range_m=0.0)
            m.fuse(seg, k * 0.1)
        heights[kind] = float(m.elevation[i, j])
    frame_sigma = sigma / math.sqrt(3)  # each frame's cell height is the mean of its three points
    assert abs(heights["copter"]) < 3 * frame_sigma / math.sqrt(60)
    assert heights["rover"] > 0.5 * frame_sigma


def test_costmap_says_where_it_knows_the_ground_is_not_level() -> None:
    from companion.mapping.costmap import Costmap

    g = GridSpec.centred(0.0, 0.0, 20, 0.1)
    clearance = np.full((20, 20), 1.0, np.float32)
    ground = np.full((20, 20), np.nan, np.float32)
    ground[10, 10] = 0.0  # level with the query
    ground[10, 12] = -0.5  # a ditch floor
    clearance[12, 10] = -0.05  # a lethal cell
    negative = np.zeros((20, 20), bool)
    negative[14, 14] = True  # ground hidden behind an edge, not lethal (a shallow ray over it)
    cm = Costmap(0.0, g, np.ones((20, 20), np.float32), clearance, ground, np.zeros((20, 20), np.float32),
                 np.zeros((20, 20), bool), 0.65, clearance, negative)
    pts = np.array([[*g.centre_ne(10, 10), 0.0], [*g.centre_ne(10, 12), 0.0], [*g.centre_ne(12, 10), 0.0],
                    [*g.centre_ne(5, 5), 0.0], [50.0, 50.0, 0.0], [*g.centre_ne(10, 12), 0.45],
                    [*g.centre_ne(14, 14), 0.0]])
    # level; ditch floor 0.5 m down; lethal; unmapped; outside the map; the floor's own height; hidden
    assert cm.level_at(pts, tol_m=0.2).tolist() == [True, False, False, True, True, True, False]
    # asked what it *knows* is level: never seen and outside the map are not
    assert cm.level_at(pts, tol_m=0.2, unknown=False).tolist() == [True, False, False, False, False, True, False]


def test_the_map_keeps_where_each_cells_ground_was_seen_from_and_the_costmap_filters_by_it() -> None:
    """``ground_seen_from`` is the box of viewpoints behind a cell's ground (reset when a measurement
    replaces it, moved with the map, forgotten with the cell); ``Costmap.ground_up_at`` gives no ground
    where every view came from within the baseline of a point."""
    cfg = _small_cfg(decay_var_rate_m2_s=0.0)
    m = ElevationMap(cfg)
    i, j = m.grid.cell_of(2.1, 0.5)

    def see(elev: float, cam_ne: tuple[float, float], t: float) -> None:
        cloud = _cloud_at([[2.1, 0.5, elev]] * cfg.top_lower_min_points, 0.05, cam_ned=(*cam_ne, -0.6))
        m.fuse(segment_ground(cloud, m.grid, hidden_range_m=0.0), t)

    assert np.isnan(m.ground_seen_from[:, i, j]).all()
    # every view 1.5 m from the cell, as steep as each other (the steepest-view rule stays out of it)
    see(0.0, (0.6, 0.5), 0.0)
    see(0.0, (2.1, -1.0), 0.1)
    np.testing.assert_allclose(m.ground_seen_from[:, i, j], [0.6, 2.1, -1.0, 0.5], atol=1e-6)
    see(-0.3, (2.1, 2.0), 0.2)  # far outside the fusion gate (and steeper): the ground is this view's alone
    np.testing.assert_allclose(m.ground_seen_from[:, i, j], [2.1, 2.1, 2.0, 2.0], atol=1e-6)
    see(-0.3, (3.6, 0.5), 0.3)
    np.testing.assert_allclose(m.ground_seen_from[:, i, j], [2.1, 3.6, 0.5, 2.0], atol=1e-6)
    cm = build_costmap(assess(m, VehicleConfig()), 0.3, 0.3, 0.2, ground_seen_from=m.ground_seen_from.copy())
    p = np.array([[2.1, 0.5, -1.0]])
    assert cm.ground_up_at(p)[0] == pytest.approx(-0.3, abs=0.05)
    assert cm.ground_up_at(p, seen_away_from_ne_m=np.array([2.1, 2.0]), min_baseline_m=1.0)[0] == pytest.approx(-0.3, abs=0.05)
    assert np.isnan(cm.ground_up_at(p, seen_away_from_ne_m=np.array([2.85, 1.25]), min_baseline_m=1.2)[0])
    no_views = build_costmap(assess(m, VehicleConfig()), 0.3, 0.3, 0.2)  # a costmap that does not say
    assert np.isnan(no_views.ground_up_at(p, seen_away_from_ne_m=np.array([9.0, 9.0]), min_baseline_m=0.5)[0])
    m.recenter(2.0, 0.0, slack_cells=0)
    i2, j2 = m.grid.cell_of(2.1, 0.5)
    assert (i2, j2) != (i, j)
    np.testing.assert_allclose(m.ground_seen_from[:, i2, j2], [2.1, 3.6, 0.5, 2.0], atol=1e-6)
    m.config = _small_cfg(decay_var_rate_m2_s=1e3)  # age the cell out: unknown, and so are its views
    m.decay(10.0)
    assert m.count[i2, j2] == 0 and np.isnan(m.ground_seen_from[:, i2, j2]).all()
