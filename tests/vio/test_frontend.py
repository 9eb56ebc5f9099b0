"""Front end on images of a textured plane warped by the exact plane-induced homographies."""

from __future__ import annotations

import cv2
import numpy as np

from companion.geometry import so3_exp
from companion.types import CameraIntrinsics
from companion.vio.config import FrontendConfig, frontend_pixels
from companion.vio.frontend import FeatureTracker

K = CameraIntrinsics.from_fov(320, 240, 80.0)
PX = frontend_pixels(FrontendConfig(), K)


def _texture(rng: np.random.Generator, size: int = 1400) -> np.ndarray:
    img = rng.uniform(0, 255, (size, size)).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 3.0)
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return img.astype(np.uint8)


def _homography(R_cur_ref: np.ndarray, t_cur_ref: np.ndarray, depth_m: float, cam: CameraIntrinsics = K) -> np.ndarray:
    """Pixels of the reference camera -> current camera, for the plane z = depth_m in the reference camera."""
    n = np.array([0.0, 0.0, 1.0])
    H = cam.K @ (R_cur_ref + np.outer(t_cur_ref, n) / depth_m) @ np.linalg.inv(cam.K)
    return H / H[2, 2]


def _render(tex: np.ndarray, H_ref_to_cur: np.ndarray, cam: CameraIntrinsics = K) -> np.ndarray:
    # the reference image is the texture's centre crop, so the plane fills the view
    c = (tex.shape[1] - cam.width) / 2, (tex.shape[0] - cam.height) / 2
    T = np.array([[1.0, 0.0, -c[0]], [0.0, 1.0, -c[1]], [0.0, 0.0, 1.0]])
    return cv2.warpPerspective(tex, H_ref_to_cur @ T, (cam.width, cam.height), flags=cv2.INTER_LINEAR)


def _run(motions, predict: bool, rng_seed: int = 0, cfg: FrontendConfig | None = None, cam: CameraIntrinsics = K):
    rng = np.random.default_rng(rng_seed)
    tex = _texture(rng)
    tr = FeatureTracker(cam, cfg or FrontendConfig(max_features=150))
    first: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    errs, frames = [], []
    R_prev = np.eye(3)
    for R, t in motions:
        H = _homography(R, t, 6.0, cam)
        out = tr.track(_render(tex, H, cam), (R @ R_prev.T) if predict and frames else None)
        for i, uv in zip(out.ids, out.uv_px):
            if int(i) not in first:
                first[int(i)] = (uv, np.linalg.inv(H))
            else:
                uv0, Hinv0 = first[int(i)]
                p_ref = Hinv0 @ np.array([*uv0, 1.0])
                p = H @ p_ref
                errs.append(np.linalg.norm(p[:2] / p[2] - uv))
        frames.append(out)
        R_prev = R
    return frames, np.array(errs)


def test_tracks_follow_the_true_motion_with_persistent_ids():
    motions = [(so3_exp([0.0, 0.01 * k, 0.0]), np.array([0.05 * k, 0.0, -0.08 * k])) for k in range(12)]
    frames, errs = _run(motions, predict=True)
    assert errs.size > 800
    assert np.median(errs) < 0.2 and np.percentile(errs, 95) < 1.0, (np.median(errs), np.percentile(errs, 95))
    assert frames[-1].n_tracked > 100
    # ids persist: most of the first frame's ids are still tracked 5 frames later
    assert len(set(frames[0].ids) & set(frames[5].ids)) > 0.8 * len(frames[0].ids)


def test_imu_rotation_prediction_keeps_tracks_through_fast_rotation():
    motions = [(so3_exp([0.0, 0.1 * k, 0.0]), np.zeros(3)) for k in range(5)]  # 5.7 deg per frame (~33 px)
    with_pred, errs = _run(motions, predict=True)
    # every track still in view survives (about 15 % per frame leave the image)
    assert min(f.n_tracked / len(p.ids) for p, f in zip(with_pred, with_pred[1:])) > 0.75
    assert np.percentile(errs, 95) < 1.0
    # rotation-compensated parallax of a pure rotation stays small: no keyframe from rotation alone
    assert all(f.parallax_px < 2.0 for f in with_pred[1:])


def test_keyframe_when_translation_parallax_accumulates():
    motions = [(np.eye(3), np.array([0.06 * k, 0.0, 0.0])) for k in range(10)]
    frames, _ = _run(motions, predict=True)
    kf = [f.keyframe for f in frames]
    assert kf[0] and any(kf[3:]) and not all(kf[1:])


def test_essential_matrix_rejects_outliers():
    rng = np.random.default_rng(4)
    tr = FeatureTracker(K)
    P = np.c_[rng.uniform(-4, 4, 300), rng.uniform(-3, 3, 300), rng.uniform(4, 15, 300)]
    R = so3_exp([0.01, 0.03, -0.02])
    t = np.array([0.3, 0.05, 0.1])
    uv0 = P[:, :2] / P[:, 2:3] * K.fx + (K.cx, K.cy)
    P1 = P @ R.T + t
    uv1 = P1[:, :2] / P1[:, 2:3] * K.fx + (K.cx, K.cy) + rng.normal(0, 0.3, (300, 2))
    out = rng.choice(300, 60, replace=False)
    uv1[out] += rng.uniform(8, 30, (60, 2)) * rng.choice([-1, 1], (60, 2))
    keep = tr._geometric_inliers(uv0, uv1, np.ones(300, bool), R)
    inl = np.setdiff1d(np.arange(300), out)
    assert keep[out].mean() < 0.05
    assert keep[inl].mean() > 0.95


def test_no_corners_in_textureless_noise_beside_texture():
    """The top half is flat grey with pixel noise (sky), the bottom textured: corners come from the texture
    only, although every grid cell of the sky has a locally 'best' corner."""
    from companion.vio.frontend import grid_corners

    rng = np.random.default_rng(3)
    img = np.clip(150 + rng.normal(0, 2.0, (K.height, K.width)), 0, 255).astype(np.uint8)
    img[K.height // 2 :] = _texture(rng)[: K.height - K.height // 2, : K.width]
    pts = grid_corners(img, np.zeros((0, 2)), 150, FrontendConfig(), PX)
    assert len(pts) > 30
    in_sky = np.mean(pts[:, 1] < K.height // 2 - 8)
    assert in_sky < 0.03, in_sky  # judged per cell, half of them would be there


def test_flow_prediction_recovers_tracks_under_large_translation():
    """About 50 px of translation a frame, beyond what the pyramid finds from the rotation guess alone:
    with each track's previous flow as KLT's guess the tracks come back within a few frames."""
    motions = [(np.eye(3), np.array([0.0, -1.6 * k, 0.0])) for k in range(8)]
    with_pred, errs = _run(motions, predict=True)
    assert with_pred[-1].n_tracked > 60, [f.n_tracked for f in with_pred]
    assert np.median(errs) < 0.5, np.median(errs)
    without = [f.n_tracked for f in _run(motions, predict=True, cfg=FrontendConfig(max_features=150, predict_flow=False))[0]]
    assert with_pred[-1].n_tracked > 1.5 * without[-1], (without, [f.n_tracked for f in with_pred])


def test_pixel_parameters_follow_the_focal_length_where_they_stand_for_angles():
    """320x240 at 90 deg is the reference (every value as configured); at 640x480 the corner spacing, keyframe
    parallax and rotation-check flow double, while windows, pyramids and precision thresholds stay in pixels."""
    cfg = FrontendConfig()
    ref = frontend_pixels(cfg, CameraIntrinsics.from_fov(320, 240, 90.0))
    assert ref.scale == 1.0  # exactly: the reference camera runs the configured values
    assert (ref.min_distance_px, ref.keyframe_parallax_px, ref.rotation_check_px) == (
        cfg.min_distance_px, cfg.keyframe_parallax_px, cfg.rotation_check_px)
    for w, h in [(320, 240), (640, 480), (1280, 960)]:
        px = frontend_pixels(cfg, CameraIntrinsics.from_fov(w, h, 90.0))
        s = w / 320
        assert np.isclose(px.scale, s)
        assert np.isclose(px.min_distance_px, cfg.min_distance_px * s)
        assert np.isclose(px.keyframe_parallax_px, cfg.keyframe_parallax_px * s)
        assert np.isclose(px.rotation_check_px, cfg.rotation_check_px * s)
        assert (px.klt_window_px, px.klt_levels, px.klt_levels_predicted, px.affine_window_px) == (
            cfg.klt_window_px, cfg.klt_levels, cfg.klt_levels_predicted, cfg.affine_window_px)
        assert (px.fb_max_px, px.ransac_px, px.affine_max_shift_px) == (cfg.fb_max_px, cfg.ransac_px, cfg.affine_max_shift_px)
    # a narrower field of view at the same width is a longer focal length: more pixels per degree
    assert np.isclose(frontend_pixels(cfg, CameraIntrinsics.from_fov(320, 240, 60.0)).scale, np.tan(np.radians(45)) / np.tan(np.radians(30)))


def test_same_motion_tracks_and_keyframes_alike_at_320x240_and_640x480():
    """One camera motion seen at two resolutions (90 deg): sub-pixel tracks at both, and keyframes on the
    same frames, since the keyframe parallax is an angle (unscaled, 640x480 would take twice as many)."""
    motions = [(np.eye(3), np.array([0.1 * k, 0.0, -0.03 * k])) for k in range(12)]  # 2.7 reference px a frame
    kfs, tracked = {}, {}
    for w, h in [(320, 240), (640, 480)]:
        cam = CameraIntrinsics.from_fov(w, h, 90.0)
        frames, errs = _run(motions, predict=True, cam=cam)
        assert errs.size > 800, (w, errs.size)
        assert np.median(errs) < 0.2 and np.percentile(errs, 95) < 1.0, (w, np.median(errs), np.percentile(errs, 95))
        kfs[w] = [f.keyframe for f in frames]
        tracked[w] = min(f.n_tracked for f in frames[1:])
        # parallax in pixels is twice as large at twice the focal length
        kfs[f"par{w}"] = np.array([f.parallax_px for f in frames[1:]]) / (w / 320)
    assert 2 <= sum(kfs[320][1:]) <= 4, kfs[320]
    assert kfs[320] == kfs[640], (kfs[320], kfs[640])
    assert np.allclose(kfs["par320"], kfs["par640"], atol=1.0, rtol=0.1), (kfs["par320"], kfs["par640"])
    assert min(tracked.values()) > 100, tracked


def _ground_homography(R_cur_ref: np.ndarray, t_cur_ref: np.ndarray, height_m: float, texels_per_m: float,
                       tex_size: int) -> np.ndarray:
    """Texture pixels -> current camera pixels for a ground plane ``height_m`` below the reference camera
    (its y axis points down), the texture laid on it at ``texels_per_m``, centred under the camera."""
    a0 = tex_size / 2
    M = np.array([[1 / texels_per_m, 0, -a0 / texels_per_m], [0, 0, height_m], [0, 1 / texels_per_m, -a0 / texels_per_m]])
    H = K.K @ (R_cur_ref @ M + np.outer(t_cur_ref, [0.0, 0.0, 1.0]))
    return H / H[2, 2]


def _drive_over_ground(cfg: FrontendConfig) -> np.ndarray:
    """Camera 0.5 m above textured ground, pitched 40 deg down, driving 6 cm a frame: ground patches
    grow up to about 3x over a track's life. Returns the errors [px] of tracks 4 or more frames old
    against the true position of the ground point each was detected on."""
    rng = np.random.default_rng(0)
    tex = _texture(rng)
    a = np.radians(40.0)
    R0 = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])
    tr = FeatureTracker(K, cfg)
    first: dict[int, np.ndarray] = {}
    errs = []
    for k in range(12):
        centre = np.array([0.0, 0.0, 0.06 * k])  # forward along the ground, in the reference camera
        H = _ground_homography(R0, -R0 @ centre, 0.5, 300.0, tex.shape[0])
        img = cv2.warpPerspective(tex, H, (K.width, K.height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        out = tr.track(img, np.eye(3) if k else None)
        for i, uv, age in zip(out.ids, out.uv_px, out.age):
            if int(i) not in first:
                first[int(i)] = np.linalg.inv(H) @ np.array([*uv, 1.0])
            elif age >= 4:
                p = H @ first[int(i)]
                errs.append(np.linalg.norm(p[:2] / p[2] - uv))
    return np.array(errs)


def test_affine_refinement_keeps_expanding_ground_tracks_on_their_surface_point():
    """Translational KLT follows the gradient-weighted centroid of an expanding patch, so it slides
    over the ground; the affine refinement against each track's template stays on the detected point."""
    errs = _drive_over_ground(FrontendConfig(max_features=150))
    assert errs.size > 300
    assert np.median(errs) < 0.15 and np.percentile(errs, 90) < 0.4, (np.median(errs), np.percentile(errs, 90))
    translational = _drive_over_ground(FrontendConfig(max_features=150, affine_refine=False))
    assert np.median(translational) > 4 * np.median(errs), (np.median(translational), np.median(errs))


def test_no_corner_or_track_on_the_outline_of_texture_against_a_flat_background():
    """Texture below, flat noisy grey above (the sky over a horizon): a window straddling the outline
    holds a T-junction that slides as the camera moves. No corner is placed there, and tracks that the
    texture's motion carries onto the outline are dropped."""
    from companion.vio.frontend import grid_corners

    rng = np.random.default_rng(5)
    tex = _texture(rng)
    half = FrontendConfig().klt_window_px // 2
    edge = K.height // 2

    def frame(shift_px: int) -> np.ndarray:
        img = np.clip(150 + rng.normal(0, 2.0, (K.height, K.width)), 0, 255).astype(np.uint8)
        img[edge:] = tex[shift_px : shift_px + K.height - edge, : K.width]
        return img

    pts = grid_corners(frame(0), np.zeros((0, 2)), 150, FrontendConfig(), PX)
    assert len(pts) > 30
    # the gradient operators (Sobel, 3x3 box) spread the outline by 2 px
    assert np.all(pts[:, 1] > edge + half - 3), np.sort(pts[:, 1])[:5]
    unmasked = grid_corners(frame(0), np.zeros((0, 2)), 150, FrontendConfig(max_flat_fraction=1.0), PX)
    assert np.any(np.abs(unmasked[:, 1] - edge) < half)  # the outline has corners a plain detector takes
    tr = FeatureTracker(K, FrontendConfig(max_features=150))
    dropped = 0
    for k in range(8):  # the texture scrolls up into the outline, 3 px a frame
        out = tr.track(frame(3 * k), np.eye(3) if k else None)
        dropped += tr.last_losses.get("silhouette", 0)
        # (>=: sky noise now and then lifts a pixel of the window's sky row above the flat threshold, and a
        # corner on the row below the 2 px spread passes; seen with the 17.9 px corner spacing of this 80 deg camera)
        assert np.all(out.uv_px[:, 1] >= edge + half - 3)
    assert dropped > 0


def test_affine_lk_recovers_a_known_warp_and_flags_what_it_cannot_fit():
    """A patch warped by a known affine map (1.25x scale, shear, 3 px shift): the refinement starts from
    the identity and recovers the centre to a few hundredths of a pixel (bilinear resampling limits it);
    a template of another texture does not fit."""
    from companion.vio.affine_klt import refine_affine, sample_templates

    rng = np.random.default_rng(2)
    tex = _texture(rng, 400).astype(np.float32)
    centre = np.array([[200.0, 200.0]])
    tpl = sample_templates(tex, centre, 7)
    A_true = np.array([[1.25, 0.10], [-0.05, 1.20]])
    uv_true = np.array([123.4, 117.8])
    # warped image: pixel x maps back into the texture at centre + A_true^-1 (x - uv_true)
    M = np.linalg.inv(A_true)
    affine = np.hstack([M, (centre[0] - M @ uv_true)[:, None]])
    img = cv2.warpAffine(tex, affine, (320, 240), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    A, uv, rms, last_step = refine_affine(img, tpl, np.eye(2)[None], (uv_true + [2.0, -2.0])[None], 30, 0.005)
    assert np.linalg.norm(uv[0] - uv_true) < 0.05, uv[0]
    assert np.allclose(A[0], A_true, atol=0.03), A[0]
    assert rms[0] < 2.0 and last_step[0] < 0.005
    other = sample_templates(_texture(np.random.default_rng(9), 400).astype(np.float32), centre, 7)
    _, _, rms_other, _ = refine_affine(img, other, np.eye(2)[None], uv_true[None], 30, 0.005)
    assert rms_other[0] > 5 * rms[0]


def test_the_front_end_warm_up_tracks_its_texture_through_the_affine_refinement(monkeypatch):
    """The daemon compiles the front end's kernels before it goes live: on a fresh install the first
    tracked frame compiled the affine refinement in the loop (several seconds, the GIL held)."""
    import companion.vio.frontend as fe_mod
    from companion.vio.warmup import warm_up_frontend

    calls = []
    real = fe_mod.refine_affine

    def counting(*a, **kw):
        calls.append(len(a[1]))
        return real(*a, **kw)

    monkeypatch.setattr(fe_mod, "refine_affine", counting)
    assert warm_up_frontend() > 50
    assert calls and max(calls) > 50  # refined the tracks it kept
