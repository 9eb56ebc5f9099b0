"""Renderer geometry: depth against independent closed-form intersections, projection of known
points, KLT tracks against the known camera motion, and the frame contract."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from companion.errors import ContractError
from companion.geometry import R_from_euler, invert, make_T, project, transform_points
from companion.types import CameraIntrinsics
from sitl.camera import bench
from sitl.camera.render import CameraModel, Renderer, look_at
from sitl.world import World, generate_world
from sitl.world.geometry import LABEL_GROUND, LABEL_ROCK, LABEL_SKY, LABEL_TRUNK
from sitl.world.spec import Pose2D, Rock, ScenarioSpec, TerrainSpec, Tree

K_SMALL = CameraIntrinsics.from_fov(96, 72, 90.0)


def flat_world(**kw: object) -> World:
    spec = ScenarioSpec(name="t", bounds_ne_m=((-5.0, -10.0), (35.0, 10.0)), start=Pose2D(0.0, 0.0, 0.0),
                        goal=Pose2D(30.0, 0.0), terrain=TerrainSpec(resolution_m=0.25, margin_m=10.0))
    return World(replace(spec, **kw))  # type: ignore[arg-type]


def world_rays(K: CameraIntrinsics, T_world_cam: np.ndarray) -> np.ndarray:
    """Independent pinhole rays: world directions [H, W, 3] with unit camera z (so t = z-depth)."""
    u, v = np.meshgrid(np.arange(K.width, dtype=np.float64), np.arange(K.height, dtype=np.float64))
    cam = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)
    return cam @ T_world_cam[:3, :3].T


def test_flat_ground_depth_is_height_over_ray_descent():
    w = flat_world()
    T = make_T(R_from_euler(0.0, 0.0, 0.3), [2.0, 1.0, -1.2]) @ CameraModel(pitch_down_deg=25.0).T_body_cam()
    out = Renderer(w, K_SMALL).render(T, noise_sigma=0.0)
    d = world_rays(K_SMALL, T)
    o = T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(d[..., 2] > 0, (0.0 - o[2]) / d[..., 2], np.inf)  # ground plane down = 0
    hit = o[:2] + z[..., None] * d[..., :2]
    inside = np.isfinite(z) & np.all((hit > [-14.0, -19.0]) & (hit < [44.0, 19.0]), axis=-1)
    assert inside.sum() > 0.4 * inside.size
    np.testing.assert_allclose(out.depth_m[inside], z[inside], rtol=2e-5)
    assert np.all(out.labels[inside] == LABEL_GROUND)
    up = d[..., 2] < 0
    assert up.any() and np.all(np.isnan(out.depth_m[up])) and np.all(out.labels[up] == LABEL_SKY)


def _ray_cylinder(o: np.ndarray, d: np.ndarray, c: np.ndarray, r: float) -> np.ndarray:
    """Nearest positive t of rays o + t d [H, W, 3] with the infinite vertical cylinder at c (n, e)."""
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    oc = o[:2] - c
    b = 2 * (oc[0] * d[..., 0] + oc[1] * d[..., 1])
    cc = oc @ oc - r * r
    disc = b * b - 4 * a * cc
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / (2 * a)
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _ray_sphere(o: np.ndarray, d: np.ndarray, c: np.ndarray, r: float) -> np.ndarray:
    oc = o - c
    a = np.sum(d * d, axis=-1)
    b = 2 * (d @ oc)
    cc = oc @ oc - r * r
    disc = b * b - 4 * a * cc
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / (2 * a)
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def test_cylinder_and_sphere_depth_match_closed_form_intersections():
    # a bare trunk (no canopy) and a spherical rock (height = 0.75 radius) on flat ground
    w = flat_world(trees=(Tree(8.0, -0.8, 0.4, 6.0),), rocks=(Rock(6.0, 1.2, 0.8, 0.6),))
    K = CameraIntrinsics.from_fov(120, 90, 80.0)
    T = look_at([0.0, 0.0, -1.5], [7.0, 0.0, -0.8])
    out = Renderer(w, K).render(T, noise_sigma=0.0)
    d = world_rays(K, T)
    o = T[:3, 3]
    t_cyl = _ray_cylinder(o, d, np.array([8.0, -0.8]), 0.4)
    z_cyl = o[2] + t_cyl * d[..., 2]
    t_cyl = np.where((z_cyl >= -6.0) & (z_cyl <= 0.5), t_cyl, np.inf)
    # vertical semi-axis 0.6 / 0.75 = 0.8 = radius; centre down = ground - height + 0.8 = 0.2
    t_sph = _ray_sphere(o, d, np.array([6.0, 1.2, 0.2]), 0.8)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_gnd = np.where(d[..., 2] > 0, -o[2] / d[..., 2], np.inf)
    t_all = np.minimum(np.minimum(t_cyl, t_sph), t_gnd)
    kind = np.argmin(np.stack([t_cyl, t_sph, t_gnd]), axis=0)
    # compare away from silhouettes, where one pixel's shift could change the surface, and on the
    # terrain grid only (it ends 10 m beyond the bounds)
    hit = o + t_all[..., None] * d
    stable = np.isfinite(t_all) & np.all((hit[..., :2] > [-14.0, -19.0]) & (hit[..., :2] < [44.0, 19.0]), axis=-1)
    for t_k in (t_cyl, t_sph):
        near = np.isfinite(t_k).astype(np.uint8)
        edge = cv2.dilate(near, np.ones((3, 3), np.uint8)) != cv2.erode(near, np.ones((3, 3), np.uint8))
        stable &= ~edge
    for k, label in ((0, LABEL_TRUNK), (1, LABEL_ROCK), (2, LABEL_GROUND)):
        m = stable & (kind == k)
        assert m.sum() > 30, f"surface {k} covers too few pixels"
        np.testing.assert_allclose(out.depth_m[m], t_all[m], rtol=1e-5)
        assert np.all(out.labels[m] == label)


def test_known_world_points_project_to_pixels_with_their_depth_including_distortion():
    w = flat_world(trees=(Tree(6.0, 0.0, 0.5, 8.0),))
    for dist in [(0.0, 0.0, 0.0, 0.0, 0.0), (-0.25, 0.06, 0.0, 0.0, 0.0)]:
        K = CameraIntrinsics(70.0, 70.0, 59.5, 44.5, 120, 90, dist)
        T = look_at([0.0, 0.3, -1.0], [6.0, 0.0, -1.0])
        out = Renderer(w, K).render(T, noise_sigma=0.0)
        # points on the trunk surface facing the camera, at several heights and azimuths
        cam_ne = T[:2, 3]
        base = np.arctan2(cam_ne[1] - 0.0, cam_ne[0] - 6.0)
        pts = np.array([[6.0 + 0.5 * math.cos(base + a), 0.5 * math.sin(base + a), -h]
                        for a in (-0.6, -0.2, 0.0, 0.3, 0.6) for h in (0.3, 1.0, 1.6, 2.2)])
        p_cam = transform_points(invert(T), pts)
        uv, _ = cv2.projectPoints(p_cam, np.zeros(3), np.zeros(3), K.K, np.array(dist))
        uv = uv.reshape(-1, 2)
        cols = np.round(uv[:, 0]).astype(int)
        rows = np.round(uv[:, 1]).astype(int)
        assert np.all((cols >= 1) & (cols < K.width - 1) & (rows >= 1) & (rows < K.height - 1))
        assert np.all(out.labels[rows, cols] == LABEL_TRUNK)
        # within half a pixel the depth of a cylinder seen at ~6 m changes by < 2 cm
        np.testing.assert_allclose(out.depth_m[rows, cols], p_cam[:, 2], atol=0.02)
        if dist[0] == 0.0:
            uv_pin, z = project(K, p_cam)
            np.testing.assert_allclose(uv_pin, uv, atol=1e-9)


def test_every_rendered_pixel_lies_on_the_worlds_collision_surfaces():
    w = generate_world("forest", "hard", 4)
    K = CameraIntrinsics.from_fov(128, 96, 90.0)
    cam = CameraModel()
    gd = w.terrain_down_m(0.0, 0.0)
    for height, pitch in ((0.3, 10.0), (4.0, 30.0)):
        T = make_T(R_from_euler(0.0, 0.0, w.start_yaw_rad), [0.0, 0.0, gd - height]) @ replace(
            cam, pitch_down_deg=pitch).T_body_cam()
        out = Renderer(w, K).render(T, noise_sigma=0.0)
        valid = np.isfinite(out.depth_m)
        assert valid.mean() > 0.5
        rays = world_rays(K, T)
        pts = T[:3, 3] + out.depth_m[valid][:, None].astype(np.float64) * rays[valid]
        dist = w.distance_to_surface_m(pts)
        # float32 depth: relative resolution 6e-8 times up to ~100 m
        assert np.max(dist) < 2e-3 + 1e-6 * np.max(out.depth_m[valid]) * 10
        labels = set(np.unique(out.labels).tolist())
        assert {LABEL_GROUND, LABEL_TRUNK} <= labels


def test_klt_tracks_follow_the_known_camera_motion():
    w = generate_world("forest", "medium", 2)
    K = CameraIntrinsics.from_fov(320, 240, 90.0)
    r = Renderer(w, K)
    cam = CameraModel()
    gd = w.terrain_down_m(0.0, 0.0)
    T1 = make_T(R_from_euler(0.0, 0.0, w.start_yaw_rad), [0.0, 0.0, gd - 0.3]) @ cam.T_body_cam()
    # 15 Hz at 1.5 m/s forward with a 6 deg/s turn
    step = make_T(R_from_euler(0.0, 0.0, math.radians(0.4)), [0.1, 0.0, 0.0])
    T2 = make_T(R_from_euler(0.0, 0.0, w.start_yaw_rad), [0.0, 0.0, gd - 0.3]) @ step @ cam.T_body_cam()
    rng = np.random.default_rng(0)
    f1 = r.render(T1, rng=rng)
    f2 = r.render(T2, rng=rng)
    g1 = cv2.cvtColor(f1.bgr, cv2.COLOR_BGR2GRAY)
    g2 = cv2.cvtColor(f2.bgr, cv2.COLOR_BGR2GRAY)
    # corners on surfaces (not sky) and away from depth discontinuities, where tracking is ambiguous
    z = np.nan_to_num(f1.depth_m, nan=1e4)
    jump = cv2.dilate((np.abs(cv2.Laplacian(np.log(z), cv2.CV_32F)) > 0.05).astype(np.uint8), np.ones((7, 7)))
    mask = ((jump == 0) & np.isfinite(f1.depth_m)).astype(np.uint8) * 255
    p1 = cv2.goodFeaturesToTrack(g1, 300, 0.01, 6, mask=mask)
    assert p1 is not None and len(p1) >= 100, "the textures must give corners"
    uv1 = p1.reshape(-1, 2)
    # prediction: back-project with the rendered depth, move into the second camera, project
    depth = f1.depth_m[np.round(uv1[:, 1]).astype(int), np.round(uv1[:, 0]).astype(int)].astype(np.float64)
    p_cam1 = np.stack([(uv1[:, 0] - K.cx) / K.fx * depth, (uv1[:, 1] - K.cy) / K.fy * depth, depth], axis=1)
    pred, _ = project(K, transform_points(invert(T2) @ T1, p_cam1))
    # only features that stay well inside the second image can be tracked
    keep = np.all((pred > 12) & (pred < [K.width - 12, K.height - 12]), axis=1)
    assert keep.sum() >= 80
    p2, st, _ = cv2.calcOpticalFlowPyrLK(g1, g2, p1[keep], None, winSize=(15, 15), maxLevel=3)
    ok = st.ravel() == 1
    assert ok.mean() > 0.9
    uv2 = p2.reshape(-1, 2)[ok]
    err = np.linalg.norm(uv2 - pred[keep][ok], axis=1)
    flow = np.linalg.norm(uv2 - uv1[keep][ok], axis=1)
    assert np.median(flow) > 1.0, "the motion must be visible"
    assert np.median(err) < 0.3
    assert np.mean(err < 1.0) > 0.85


def test_render_is_deterministic_and_noise_has_the_requested_sigma():
    w = generate_world("forest", "easy", 1)
    r = Renderer(w, K_SMALL)
    T = make_T(R_from_euler(0.0, 0.0, w.start_yaw_rad), [0.0, 0.0, w.terrain_down_m(0.0, 0.0) - 0.3]) @ \
        CameraModel().T_body_cam()
    a = r.render(T, noise_sigma=0.0)
    b = r.render(T, noise_sigma=0.0)
    np.testing.assert_array_equal(a.bgr, b.bgr)
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    n1 = r.render(T, noise_sigma=6.0, rng=np.random.default_rng(1))
    n2 = r.render(T, noise_sigma=6.0, rng=np.random.default_rng(2))
    assert not np.array_equal(n1.bgr, n2.bgr)
    np.testing.assert_array_equal(n1.depth_m, a.depth_m)
    mid = (a.bgr > 30) & (a.bgr < 225)  # away from clipping
    diff = n1.bgr.astype(float)[mid] - a.bgr.astype(float)[mid]
    assert abs(diff.mean()) < 0.3
    assert diff.std() == pytest.approx(6.0, rel=0.1)


def test_exposure_scales_brightness_and_motion_blur_keeps_the_capture_geometry():
    w = generate_world("forest", "easy", 1)
    r = Renderer(w, K_SMALL, blur_samples=4)
    T = make_T(R_from_euler(0.0, 0.0, w.start_yaw_rad), [0.0, 0.0, w.terrain_down_m(0.0, 0.0) - 0.3]) @ \
        CameraModel().T_body_cam()
    a = r.render(T, noise_sigma=0.0)
    dark = r.render(T, noise_sigma=0.0, exposure=0.5)
    m = a.bgr > 20
    ratio = dark.bgr.astype(float)[m] / a.bgr.astype(float)[m]
    assert np.median(ratio) == pytest.approx(0.5, abs=0.02)
    assert (r.render(T, noise_sigma=0.0, exposure=8.0).bgr == 255).mean() > 0.5  # blown out
    same = r.render(T, noise_sigma=0.0, motion_blur_T_prev=T)
    assert np.abs(same.bgr.astype(int) - a.bgr.astype(int)).max() <= 1
    T_prev = T @ make_T(R_from_euler(0.0, math.radians(3.0), 0.0))
    blur = r.render(T, noise_sigma=0.0, motion_blur_T_prev=T_prev)
    np.testing.assert_array_equal(blur.depth_m, a.depth_m)
    np.testing.assert_array_equal(blur.labels, a.labels)
    # blur removes high-frequency energy
    lap = lambda img: cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), cv2.CV_32F).var()  # noqa: E731
    assert lap(blur.bgr) < 0.8 * lap(a.bgr)


def test_bad_inputs_raise_contract_errors():
    w = flat_world()
    r = Renderer(w, K_SMALL)
    with pytest.raises(ContractError, match="4x4"):
        r.render(np.eye(3))
    with pytest.raises(ContractError, match="orthonormal"):
        r.render(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ContractError, match="intrinsics"):
        Renderer(w, "640x480")  # type: ignore[arg-type]


def test_bench_render_prints_the_documented_keys(capsys):
    assert bench.main(["--json", "--frames", "2", "--runs", "1", "--difficulty", "easy"]) == 0
    res = json.loads(capsys.readouterr().out)
    for key in ("fps_320x240", "fps_640x480", "threads", "primitives"):
        assert key in res
    assert res["fps_320x240"] > 0 and res["fps_640x480"] > 0
