"""Point cloud and ground segmentation on analytic scenes with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.errors import ContractError
from companion.geometry import make_T
from companion.mapping.cloud import depth_to_cloud
from companion.mapping.grid import GridSpec
from companion.mapping.ground import LABEL_GROUND, LABEL_OBSTACLE, obstacle_points, segment_ground
from companion.types import CameraIntrinsics, DepthMap
from sitl.harness.bench_pipeline import AnalyticScene, camera_pose

K = CameraIntrinsics.from_fov(320, 240, 90.0)


def _plane_depth(z_m: float) -> DepthMap:
    d = np.full((K.height, K.width), z_m, np.float32)
    return DepthMap(1.0, d, np.full_like(d, 0.05), np.ones(d.shape, bool), K, np.eye(4), "test")


def test_fronto_parallel_plane_lands_at_its_depth_and_extent() -> None:
    T = make_T(None, [10.0, -3.0, -2.0])  # camera frame axes = world axes, offset
    dm = DepthMap(1.0, _plane_depth(4.0).depth_m, _plane_depth(4.0).sigma_m, np.ones((240, 320), bool), K, T, "t")
    cloud = depth_to_cloud(dm, stride_px=1, max_range_m=10.0)
    assert len(cloud) == 320 * 240
    p = cloud.points_ned_m
    # camera z (world x here) = 4 m in front of the camera centre
    np.testing.assert_allclose(p[:, 2], 4.0 - 2.0, atol=1e-5)
    # 90 deg horizontal FOV: x spans +-z * (w-1)/2 / fx
    half = 4.0 * (K.width - 1) / 2 / K.fx
    assert p[:, 0].min() == pytest.approx(10.0 - half, abs=1e-4)
    assert p[:, 0].max() == pytest.approx(10.0 + half, abs=1e-4)
    # camera z is world down here: the depth sigma projects fully on the height, plus range x attitude sigma
    rng = np.linalg.norm(p - np.array([10.0, -3.0, -2.0]), axis=1)
    np.testing.assert_allclose(cloud.sigma_m, np.hypot(0.05, 0.005 * rng), rtol=1e-4)


def test_height_sigma_is_the_vertical_projection_and_acceptance_bounds_both_projections() -> None:
    # a camera looking horizontally north (optical z = north, y = down), 0.5 m above flat ground
    R = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    T = make_T(R, [0.0, 0.0, -0.5])
    d = np.full((K.height, K.width), np.nan, np.float32)
    rows = np.arange(K.height)
    below = (rows - K.cy) / K.fy  # ray down per metre of z-depth
    ground_rows = below > 0.02
    d[ground_rows, :] = (0.5 / below[ground_rows])[:, None]
    ok = np.isfinite(d) & (d <= 12.0)
    sig = np.where(ok, 0.05 * d, np.nan).astype(np.float32)  # 5 % of depth
    dm = DepthMap(1.0, np.where(ok, d, np.nan).astype(np.float32), sig, ok, K, T, "t")
    cloud = depth_to_cloud(dm, stride_px=1, max_range_m=12.0, max_sigma_m=0.3, attitude_sigma_rad=0.0)
    p = cloud.points_ned_m
    np.testing.assert_allclose(p[:, 2], 0.0, atol=1e-4)  # on the ground
    # height sigma = depth sigma x ray_down: at z 4 m the depth sigma is 0.2 m, the height's 0.025 m
    near4 = np.abs(p[:, 0] - 4.0) < 0.2
    assert near4.any()
    np.testing.assert_allclose(cloud.sigma_m[near4], 0.05 * 0.5, rtol=0.05)
    # accepted only while the horizontal projection (~ the depth sigma here) stays <= 0.3 m: z <= 6 m
    assert 5.8 < p[:, 0].max() <= 6.0 + 1e-3


def test_cloud_filters_invalid_far_and_uncertain_pixels_and_strides() -> None:
    dm = _plane_depth(4.0)
    dm.valid[:, :10] = False
    dm.sigma_m[:, 10:20] = 2.0
    dm.depth_m[:, 20:30] = 50.0
    dm.depth_m[:, 30:40] = np.nan
    cloud = depth_to_cloud(dm, stride_px=2, max_range_m=15.0, max_sigma_m=0.6)
    assert len(cloud) == (240 // 2) * ((320 - 40) // 2)
    with pytest.raises(ContractError, match="stride"):
        depth_to_cloud(dm, stride_px=0)


def test_ground_plane_and_box_cloud_land_where_the_scene_puts_them() -> None:
    scene = AnalyticScene(boxes=[(4.0, 5.0, -0.5, 0.5, 1.5)])
    T = camera_pose(0.0, 0.0, 1.2, yaw_rad=0.0, pitch_down_rad=math.radians(20))
    dm = scene.depth_map(K, T)
    cloud = depth_to_cloud(dm, stride_px=1, max_range_m=12.0, max_sigma_m=10.0)
    p = cloud.points_ned_m
    elev = -p[:, 2]
    on_box = (p[:, 0] >= 4.0 - 1e-3) & (p[:, 0] <= 5.0) & (np.abs(p[:, 1]) <= 0.5 + 1e-3) & (elev > 1e-3)
    assert on_box.sum() > 500
    # box face at north = 4 m, between the ground and 1.5 m
    assert np.all(elev[on_box] <= 1.5 + 1e-3)
    assert np.all(np.abs(p[on_box, 0] - 4.0) < 1e-3)
    # everything else is on the ground plane
    np.testing.assert_allclose(elev[~on_box], 0.0, atol=1e-3)


def test_ground_segmentation_on_slope_with_boxes() -> None:
    slope = math.tan(math.radians(10))
    boxes = [(4.0, 4.8, -1.8, -1.0, 0.6), (6.0, 7.0, 1.0, 2.0, 1.0)]
    scene = AnalyticScene(slope_n=slope, boxes=boxes)
    T = camera_pose(0.0, 0.0, 1.5, pitch_down_rad=math.radians(25), ground_elev_m=0.0)
    dm = scene.depth_map(K, T)
    cloud = depth_to_cloud(dm, stride_px=2, max_range_m=10.0, max_sigma_m=10.0)
    grid = GridSpec.centred(0.0, 0.0, 100, 0.2)
    seg = segment_ground(cloud, grid, slope_limit_deg=30.0, obstacle_threshold_m=0.12)
    ii, jj = np.nonzero(seg.label > 0)
    ne = grid.centres_ne(np.stack([ii, jj], 1))
    in_box = np.zeros(len(ii), bool)
    for n0, n1, e0, e1, _ in boxes:
        in_box |= (ne[:, 0] > n0 - 0.2) & (ne[:, 0] < n1 + 0.2) & (ne[:, 1] > e0 - 0.2) & (ne[:, 1] < e1 + 0.2)
    lab = seg.label[ii, jj]
    # every obstacle cell lies on a box; most box cells are obstacles; ground cells are on the slope
    assert np.all(in_box[lab == LABEL_OBSTACLE])
    assert (lab[in_box] == LABEL_OBSTACLE).mean() > 0.6
    for n0, n1, e0, e1, _ in boxes:
        box_cells = in_box & (ne[:, 0] > n0 - 0.2) & (ne[:, 0] < n1 + 0.2) & (ne[:, 1] > e0 - 0.2) & (ne[:, 1] < e1 + 0.2)
        assert (lab[box_cells] == LABEL_OBSTACLE).sum() >= 3
    g_true = slope * ne[:, 0]
    ground_cells = (lab == LABEL_GROUND) & ~in_box
    err = seg.ground[ii, jj][ground_cells] - g_true[ground_cells]
    # cell quantisation on a 10 deg slope: within half a cell's rise, plus smoothing
    assert np.abs(err).max() < 0.2 * slope + 0.03
    # the ground estimate under the boxes stays near the slope, not at the box tops
    g_box = seg.ground[ii, jj][in_box] - g_true[in_box]
    assert np.abs(g_box).max() < 0.35
    pts_obst = obstacle_points(cloud, seg, 0.12)
    elev = -cloud.points_ned_m[:, 2]
    # points flagged as obstacles are really above the slope
    assert np.all(elev[pts_obst] - slope * cloud.points_ned_m[pts_obst, 0] > 0.05)


def test_noisy_flat_ground_is_one_surface_but_a_real_step_is_not() -> None:
    from companion.mapping.cloud import PointCloud
    from companion.mapping.grid import GridSpec
    from companion.mapping.ground import bin_cloud, segment_ground

    rng = np.random.default_rng(3)
    g = GridSpec.centred(0.0, 0.0, 20, 0.2)
    # 40 points per cell over 4 m x 4 m of flat ground, height noise 0.05 m (what the points say)
    n = 400 * 40
    ne = rng.uniform(-2.0, 2.0, (n, 2))
    elev = rng.normal(0.0, 0.05, n)
    # one cell holds a 0.3 m step: half its points on the ground, half on top
    box = (ne[:, 0] >= 0.0) & (ne[:, 0] < 0.2) & (ne[:, 1] >= 0.0) & (ne[:, 1] < 0.2)
    elev[box & (np.arange(n) % 2 == 0)] += 0.3
    pts = np.column_stack([ne, -elev]).astype(np.float32)
    cloud = PointCloud(0.0, pts, np.full(n, 0.05, np.float32), np.array([0.0, 0.0, -3.0]), 4, 300.0)
    cells = bin_cloud(cloud, g)
    i, j = g.cell_of(0.1, 0.1)
    flat = cells.count > 0
    flat[i, j] = False
    # flat cells: low = high = the mean (not the noise extremes, ~+-2 sigma apart)
    np.testing.assert_allclose(cells.low[flat], cells.high[flat])
    assert np.abs(cells.high[flat]).max() < 0.05
    assert cells.high[i, j] - cells.low[i, j] > 0.25  # the step keeps its extremes
    seg = segment_ground(cloud, g, obstacle_threshold_m=0.12, hidden_range_m=0.0)
    assert seg.label[i, j] == 2 and (seg.label[flat] == 1).all()


def test_hidden_ground_range_is_where_a_ditch_that_wide_is_first_flagged() -> None:
    from companion.mapping.ground import hidden_ground_range_m

    # analytic: at the returned range the gap rule's threshold (factor x sample spacing) equals the width
    h, step, factor, width = 0.5, 4 / 160.0, 3.0, 0.8
    d = hidden_ground_range_m(width, h, step, 0.5, factor)
    assert factor * (d * d + h * h) / h * step == pytest.approx(width, rel=1e-9)
    assert hidden_ground_range_m(0.5, h, step, 0.5, factor) == 0.0  # no wider than the minimum gap: never
    # an edge loss (the lip's rows the depth's blur and the edge mask take) shortens it: the hidden
    # angle w h / (d^2 + h^2) at the shorter range covers the loss and the rule's threshold
    loss = math.radians(6.0)
    d_loss = hidden_ground_range_m(width, h, step, 0.5, factor, loss)
    assert d_loss < d
    assert width * h / (d_loss * d_loss + h * h) == pytest.approx(factor * step + loss, rel=1e-9)
    # the segmentation itself: a 0.8 m wide, 0.5 m deep ditch across the way is flagged as hidden
    # ground from inside that range and not from well beyond it (camera 0.5 m up, stride 4 px)
    flagged = {}
    for dist in (0.8 * d, 1.3 * d):
        scene = AnalyticScene(ditches=[(dist, dist + width, -2.0, 2.0, 0.5)], sigma_k=0.002)
        T = camera_pose(0.0, 0.0, h, pitch_down_rad=math.radians(10.0))
        cloud = depth_to_cloud(scene.depth_map(K, T, 0.0), stride_px=4)
        g = GridSpec.centred(0.0, 0.0, 100, 0.2)
        seg = segment_ground(cloud, g, hidden_range_m=10.0, hidden_min_gap_m=0.5, hidden_spacing_factor=factor)
        i0, i1 = g.cell_of(dist + 0.1, 0.0)[0], g.cell_of(dist + width - 0.1, 0.0)[0]
        j0, j1 = g.cell_of(0.0, -0.6)[1], g.cell_of(0.0, 0.6)[1]
        flagged[dist] = float(seg.hidden[i0:i1 + 1, j0:j1 + 1].mean())
    near, far = flagged[0.8 * d], flagged[1.3 * d]
    assert near > 0.5 and far < 0.1, flagged
