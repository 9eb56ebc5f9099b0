"""Depth-network emulator: affine-ambiguous inverse depth, drift, noise, smear, sky, failure modes,
and the documented error level after per-frame affine alignment."""

from __future__ import annotations

import numpy as np
import pytest

from companion.errors import ContractError
from sitl.emulator import (
    DepthNetworkEmulator,
    EmulatorFailures,
    EmulatorParams,
    abs_rel_after_alignment,
    fit_affine_inverse,
)

EXACT = dict(noise_rel_near=0.0, noise_rel_per_m=0.0, edge_blur_px=0.0, scale_log_drift_per_frame=0.0,
             shift_rel_drift_per_frame=0.0)


def synthetic_outdoor_depth(width: int = 320, height: int = 240, hfov_deg: float = 90.0,
                            cam_height_m: float = 0.8, pitch_down_deg: float = 5.0, n_trunks: int = 25,
                            seed: int = 0, max_range_m: float = 80.0) -> np.ndarray:
    """Analytic z-depth [m] of a level camera over flat ground among vertical trunks (NaN = sky).

    Rays (x, y, 1) in the optical frame are pitched down into a level frame (x right, y down,
    z forward); ground is the plane y = cam_height_m; trunks are vertical cylinders 8 m tall.
    The ray parameter of a unit-z optical ray is its z-depth.
    """
    rng = np.random.default_rng(seed)
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    u = (np.arange(width) - (width - 1) / 2) / f
    v = (np.arange(height) - (height - 1) / 2) / f
    x, y = np.meshgrid(u, v)
    p = np.radians(pitch_down_deg)
    dx, dy, dz = x, y * np.cos(p) + np.sin(p), -y * np.sin(p) + np.cos(p)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dy > 1e-9, cam_height_m / dy, np.inf)
    a = dx * dx + dz * dz
    for _ in range(n_trunks):
        cz = rng.uniform(2.0, 40.0)
        cx = rng.uniform(-1.0, 1.0) * cz
        r = rng.uniform(0.15, 0.5)
        b = -2 * (dx * cx + dz * cz)
        c = cx * cx + cz * cz - r * r
        disc = b * b - 4 * a * c
        with np.errstate(invalid="ignore"):
            ti = (-b - np.sqrt(disc)) / (2 * a)
        hit = (disc >= 0) & (ti > 0) & (ti * dy > -8.0)
        t = np.where(hit & (ti < t), ti, t)
    t[t > max_range_m] = np.nan
    return t.astype(np.float32)


def test_synthetic_scene_is_outdoor_like() -> None:
    d = synthetic_outdoor_depth()
    assert 0.1 < np.isnan(d).mean() < 0.5  # some sky
    assert np.nanmin(d) < 2.0 and np.nanmax(d) > 40.0


@pytest.mark.parametrize("size", [(320, 240), (640, 480)])
def test_default_error_after_affine_alignment_is_in_published_range(size: tuple[int, int]) -> None:
    w, h = size
    per_scene = []
    for seed in range(3):
        d = synthetic_outdoor_depth(w, h, seed=seed, pitch_down_deg=5 + 5 * seed, cam_height_m=0.8 + seed)
        em = DepthNetworkEmulator(seed=seed)
        per_scene.append(np.mean([abs_rel_after_alignment(em.process(d), d) for _ in range(4)]))
    print(f"emulator AbsRel after alignment at {w}x{h}: {np.round(per_scene, 4)}")
    assert all(0.05 <= v <= 0.1 for v in per_scene), per_scene


def test_without_degradations_output_is_exactly_affine_in_inverse_depth() -> None:
    d = synthetic_outdoor_depth(seed=4)
    em = DepthNetworkEmulator(EmulatorParams(**EXACT), seed=1)
    r = em.process(d)
    a, b = em.affine
    ground = np.isfinite(d)
    np.testing.assert_allclose(r[ground], a / d[ground] + b, rtol=1e-5)
    s, t = fit_affine_inverse(r, d)
    # inverting r = a / z + b gives 1/z = r / a - b / a
    assert s == pytest.approx(1.0 / a, rel=1e-4) and t == pytest.approx(-b / a, rel=1e-3, abs=1e-6)
    assert abs_rel_after_alignment(r, d) < 1e-4


def test_affine_drifts_slowly_and_is_seeded() -> None:
    d = synthetic_outdoor_depth(160, 120)
    em = DepthNetworkEmulator(seed=7)
    ab = []
    for _ in range(200):
        em.process(d)
        ab.append(em.affine)
    a = np.array([v[0] for v in ab])
    step = np.abs(np.diff(np.log(a)))
    assert step.max() < 6 * EmulatorParams().scale_log_drift_per_frame  # slow: no jumps
    assert np.ptp(np.log(a)) > 0.02  # but it does drift
    assert np.all(a > 0)
    again = DepthNetworkEmulator(seed=7)
    np.testing.assert_array_equal(again.process(d), DepthNetworkEmulator(seed=7).process(d))
    assert not np.array_equal(DepthNetworkEmulator(seed=8).process(d), DepthNetworkEmulator(seed=7).process(d))


def test_noise_grows_with_distance() -> None:
    params = EmulatorParams(**{**EXACT, "noise_rel_near": 0.04, "noise_rel_per_m": 0.003})
    rel_std = {}
    for z in (5.0, 40.0):
        d = np.full((120, 160), z, np.float32)
        em = DepthNetworkEmulator(params, seed=3)
        r = em.process(d)
        a, b = em.affine
        z_hat = a / (r - b)
        rel_std[z] = float(np.std(z_hat / z - 1.0))
    expected = (0.04 + 0.003 * 40) / (0.04 + 0.003 * 5)
    assert rel_std[40.0] / rel_std[5.0] == pytest.approx(expected, rel=0.25)


def test_depth_discontinuity_is_smeared_over_several_pixels() -> None:
    d = np.full((60, 200), 20.0, np.float32)
    d[:, :100] = 2.0  # a trunk face at 2 m left of column 100, background at 20 m right
    em = DepthNetworkEmulator(EmulatorParams(**{**EXACT, "edge_blur_px": 3.0}), seed=0)
    r = em.process(d)
    a, b = em.affine
    near, far = a / 2.0 + b, a / 20.0 + b
    row = r[30]
    intermediate = (row < near - 0.05 * (near - far)) & (row > far + 0.05 * (near - far))
    cols = np.flatnonzero(intermediate)
    # sigma 3 px at 640 px width -> ~0.94 px here; a 5 %..95 % band spans about 3 sigma
    assert 2 <= cols.size <= 6 and cols.min() >= 96 and cols.max() <= 103
    np.testing.assert_allclose(row[:90], near, rtol=1e-4)
    np.testing.assert_allclose(row[110:], far, rtol=1e-4)
    big = DepthNetworkEmulator(EmulatorParams(**{**EXACT, "edge_blur_px": 12.0}), seed=0).process(d)[30]
    assert np.count_nonzero((big < near - 0.05 * (near - far)) & (big > far + 0.05 * (near - far))) > cols.size


def test_sky_gets_a_finite_far_value() -> None:
    d = synthetic_outdoor_depth(seed=2)
    em = DepthNetworkEmulator(EmulatorParams(**EXACT), seed=0)
    r = em.process(d)
    a, b = em.affine
    sky = np.isnan(d)
    assert np.all(np.isfinite(r))
    np.testing.assert_allclose(r[sky], a * EmulatorParams().sky_inv_depth + b, rtol=1e-5)
    assert r[sky].max() < r[~sky].min()  # farther than everything seen


def test_textureless_patch_is_flat_and_wrong_and_switchable() -> None:
    d = synthetic_outdoor_depth(seed=5, n_trunks=0)
    em = DepthNetworkEmulator(EmulatorParams(**EXACT), seed=0)
    em.set_textureless_patches([(0.6, 0.3, 0.3, 0.4)])
    r = em.process(d)
    patch = (slice(144, 216), slice(96, 224))
    assert np.ptp(r[patch]) == 0.0
    mask = np.ones_like(d, bool)
    mask[patch] = False
    s, t = fit_affine_inverse(r, d, mask)
    z_hat = 1.0 / (s * r[patch] + t)
    assert np.median(np.abs(z_hat - d[patch]) / d[patch]) > 0.2
    em.set_textureless_patches([])
    assert np.ptp(em.process(d)[patch]) > 0
    with pytest.raises(ContractError, match="fractions"):
        em.set_textureless_patches([(0.5, 0.5, 2.0, 0.1)])


def test_affine_jump_at_frame_and_on_request() -> None:
    d = synthetic_outdoor_depth(160, 120)
    em = DepthNetworkEmulator(seed=0, failures=EmulatorFailures(jump_at_frame=5, jump_scale_factor=2.0))
    a = []
    for _ in range(8):
        em.process(d)
        a.append(em.affine[0])
    ratios = np.array(a[1:]) / np.array(a[:-1])
    assert ratios[4] == pytest.approx(2.0, rel=0.05)  # frame index 5 vs 4
    assert np.all(np.abs(np.delete(ratios, 4) - 1.0) < 0.06)
    before = em.affine[0]
    em.trigger_affine_jump(scale_factor=0.5, shift_rel=0.0)
    em.process(d)
    assert em.affine[0] / before == pytest.approx(0.5, rel=0.05)


def test_bad_input_is_rejected() -> None:
    em = DepthNetworkEmulator()
    with pytest.raises(ContractError, match="float"):
        em.process(np.ones((10, 10), np.uint16))
    with pytest.raises(ContractError, match=r"\[H, W\]"):
        em.process(np.ones((10, 10, 3), np.float32))
    with pytest.raises(ValueError, match="smooth_noise_share"):
        DepthNetworkEmulator(EmulatorParams(smooth_noise_share=2.0))


def test_on_rendered_forest() -> None:
    from sitl.camera.render import Renderer
    from sitl.world import generate_world

    from companion.geometry import R_body_cam_forward, make_T
    from companion.types import CameraIntrinsics

    world = generate_world(scenario="forest", difficulty="medium", seed=0)
    K = CameraIntrinsics.from_fov(320, 240, 90.0)
    n, e = world.start_ne_m
    down = float(world.terrain_down_m(n, e)) - 0.6
    T = make_T(R_body_cam_forward(np.radians(5.0)), (n, e, down))
    out = Renderer(world, K).render(T)
    em = DepthNetworkEmulator(seed=0)
    vals = [abs_rel_after_alignment(em.process(out.depth_m), out.depth_m) for _ in range(3)]
    print(f"emulator AbsRel after alignment on a rendered forest: {np.round(vals, 4)}")
    assert 0.05 <= float(np.mean(vals)) <= 0.1


def test_a_broken_networks_nan_output_while_set_then_the_emulator_carries_on() -> None:
    d = synthetic_outdoor_depth(seed=4)
    em = DepthNetworkEmulator(EmulatorParams(**EXACT), seed=1)
    em.failures.nan_output = True
    assert np.isnan(em.process(d)).all()
    em.failures.nan_output = False
    r = em.process(d)
    a, b = em.affine
    np.testing.assert_allclose(r[np.isfinite(d)], a / d[np.isfinite(d)] + b, rtol=1e-5)
