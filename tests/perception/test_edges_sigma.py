"""Edge mask, validity and per-pixel sigma."""

from __future__ import annotations

import numpy as np
import pytest
from perception_synth import CAM_HEIGHT_M, K, scene_depth

from companion.perception.depth_map import metric_depth_arrays, metric_depth_arrays_reference
from companion.perception.edges import distance_to_edges_px, edge_mask, validity_mask


@pytest.mark.parametrize("radius", [0, 3, 5])
def test_step_edge_is_found_and_dilated_by_the_radius(radius):
    h, w, c = 60, 80, 40
    inv = np.full((h, w), 1.0 / 10.0, np.float32)
    inv[:, :c] = 1.0 / 3.0  # near on the left of column c, far on the right
    raw, dil = edge_mask(inv, rel_threshold=0.08, dilate_radius_px=radius)
    cols_raw = np.flatnonzero(raw.any(axis=0))
    # the 3x3 Sobel responds on both columns next to the step
    assert cols_raw.tolist() == [c - 1, c]
    assert raw[:, c - 1].all() and raw[:, c].all()
    cols = np.flatnonzero(dil[h // 2])
    assert cols.tolist() == list(range(c - 1 - radius, c + radius + 1))
    # the disk does not grow past the radius anywhere
    assert dil.sum(axis=1).max() == 2 + 2 * radius


def test_edge_threshold_is_invariant_to_the_scale_of_inverse_depth():
    inv = (1.0 / scene_depth()).astype(np.float32)
    raw1, _ = edge_mask(inv, 0.08, 5)
    raw2, _ = edge_mask(inv * 37.0, 0.08, 5)
    assert np.array_equal(raw1, raw2)
    assert raw1.any()


def test_smooth_ground_is_not_an_edge():
    z = scene_depth()
    raw, _ = edge_mask((1.0 / z).astype(np.float32), 0.08, 5)
    # ground rows nearer than 6 m, away from the box and its base
    v = np.arange(K.height)
    rows = v[(v - K.cy) > K.fy * CAM_HEIGHT_M / 6.0]
    assert not raw[rows][:, :100].any()


def test_validity_rejects_nonfinite_nonpositive_out_of_range_and_sky():
    z = np.array([[1.0, np.nan, np.inf, -2.0, 0.0, 25.0, 0.1, 5.0]])
    sky = np.zeros_like(z, bool)
    sky[0, 7] = True
    ok = validity_mask(z, 0.2, 20.0, sky)
    assert ok.tolist() == [[True, False, False, False, False, False, False, False]]


def _maps(model=0.05, edge=0.2, cov=((1e-7, -2e-8), (-2e-8, 4e-8))):
    z = scene_depth()
    s, t = 0.04, 0.015
    rel = ((1.0 / z - t) / s).astype(np.float32)
    raw, dil = edge_mask(rel, 0.08, 5)
    dist = distance_to_edges_px(raw)
    keep = ~dil
    args = (rel, s, t, np.array(cov), keep, dist, model, edge, 6.0, 0.2, 20.0)
    return z, dist, keep, args


def test_numba_kernel_agrees_with_the_numpy_reference():
    _, _, _, args = _maps()
    d1, s1, v1 = metric_depth_arrays(*args)
    d2, s2, v2 = metric_depth_arrays_reference(*args)
    assert np.array_equal(v1, v2)
    np.testing.assert_allclose(d1[v1], d2[v2], rtol=1e-5)
    np.testing.assert_allclose(s1[v1], s2[v2], rtol=1e-4)  # float32 vs float64
    assert np.isnan(d1[~v1]).all()


def test_depth_is_recovered_and_masked_pixels_are_invalid():
    z, _, keep, args = _maps()
    d, _, v = metric_depth_arrays(*args)
    assert not v[~keep].any()
    np.testing.assert_allclose(d[v], z[v], rtol=1e-5)


def test_a_zero_inverse_depth_with_no_shift_is_an_invalid_pixel_not_an_error():
    # a network's ReLU gives exactly 0 on the sky; a scale-only fit has no shift: 1 / (s * 0 + 0)
    z = scene_depth()
    s = 0.04
    rel = (1.0 / z / s).astype(np.float32)
    rel[:20] = 0.0
    keep = np.ones(rel.shape, bool)
    d, sg, v = metric_depth_arrays(rel, s, 0.0, np.eye(2) * 1e-8, keep, np.full(rel.shape, 50.0, np.float32),
                                   0.05, 0.2, 6.0, 0.2, 20.0)
    assert not v[:20].any() and np.isnan(d[:20]).all() and np.isnan(sg[:20]).all()
    np.testing.assert_allclose(d[v], z[v], rtol=1e-5)
    assert v[20:].mean() > 0.5


def test_sigma_grows_with_depth_on_the_ground():
    z, dist, _, args = _maps()
    d, s, v = metric_depth_arrays(*args)
    col = 20  # left of the box, far from edges below the horizon
    rows = [r for r in range(int(K.cy) + 15, K.height) if v[r, col] and dist[r, col] > 40]
    zz, ss = d[rows, col], s[rows, col]
    order = np.argsort(zz)
    assert len(rows) > 20
    assert np.all(np.diff(ss[order]) > 0)


def test_sigma_is_larger_next_to_an_edge_at_the_same_depth():
    z, dist, keep, args = _maps()
    d, s, v = metric_depth_arrays(*args)
    # the box face (3 m): just inside the mask border vs the box centre
    r = K.height // 2
    inside = [c for c in range(int(0.4 * K.width), int(0.6 * K.width)) if v[r, c]]
    near, centre = inside[0], inside[len(inside) // 2]
    assert d[r, near] == pytest.approx(d[r, centre], rel=1e-6)
    assert dist[r, near] < dist[r, centre]
    assert s[r, near] > 1.2 * s[r, centre]


def test_fit_term_matches_monte_carlo_propagation():
    """Agreement test: analytic sigma of z = 1/(s r + t) vs sampling (s, t) from its covariance."""
    cov = np.array([[4e-6, -1e-6], [-1e-6, 2e-6]])
    _, _, _, args = _maps(model=0.0, edge=0.0, cov=cov)
    d, s, v = metric_depth_arrays(*args)
    rel, s0, t0 = args[0], args[1], args[2]
    rng = np.random.default_rng(7)
    st = rng.multivariate_normal([s0, t0], cov, size=200000)
    for (r, c) in [(200, 20), (150, 100), (120, 160)]:
        zs = 1.0 / (st[:, 0] * rel[r, c] + st[:, 1])
        assert s[r, c] == pytest.approx(np.std(zs), rel=0.05)


def test_numba_edge_mask_agrees_with_opencv_sobel(rng):
    inv = (1.0 / scene_depth()).astype(np.float32) * (1 + 0.02 * rng.standard_normal((K.height, K.width))).astype(np.float32)
    inv[10:20, 10:30] = np.nan
    inv[50, 50] = -1.0
    from companion.perception.edges import edge_mask_reference

    raw1, dil1 = edge_mask(inv, 0.08, 5)
    raw2, dil2 = edge_mask_reference(inv, 0.08, 5)
    # float rounding may flip pixels sitting exactly on the threshold; allow a handful
    assert (raw1 != raw2).sum() <= 5
    assert (dil1 != dil2).sum() <= 5 * 121


def test_half_resolution_distance_is_within_two_pixels():
    z = scene_depth()
    raw, _ = edge_mask((1.0 / z).astype(np.float32), 0.08, 5)
    exact = distance_to_edges_px(raw, half_resolution=False)
    approx = distance_to_edges_px(raw, half_resolution=True)
    near = exact < 60
    assert np.abs(approx[near] - exact[near]).max() <= 2.0


def test_affine_argument_equals_transforming_the_image_first():
    rel = ((1.0 / scene_depth() - 0.015) / 0.04).astype(np.float32)
    a, _ = edge_mask(rel, 0.05, 6, affine=(0.04, 0.015))
    b, _ = edge_mask((rel * np.float32(0.04) + np.float32(0.015)).astype(np.float32), 0.05, 6)
    assert (a != b).sum() <= 3
    assert a.any()


def test_edge_proximity_matches_the_exponential_of_the_exact_distance():
    from companion.perception.edges import edge_proximity

    z = scene_depth()
    raw, _ = edge_mask((1.0 / z).astype(np.float32), 0.08, 5)
    exact = np.exp(-distance_to_edges_px(raw, half_resolution=False) / 6.0)
    approx = edge_proximity(raw, 6.0)
    # a distance error of <= 2 px changes exp(-d/6) by at most a factor exp(2/6)
    np.testing.assert_array_less(np.abs(approx - exact), 0.4 * exact + 1e-6)
    assert approx[raw].min() == pytest.approx(1.0)


def test_edge_proximity_on_an_odd_sized_image():
    from companion.perception.edges import edge_proximity

    raw = np.zeros((61, 81), bool)
    raw[30, 40] = raw[60, 80] = True
    exact = np.exp(-distance_to_edges_px(raw, half_resolution=False) / 6.0)
    approx = edge_proximity(raw, 6.0)
    assert approx.shape == raw.shape
    np.testing.assert_array_less(np.abs(approx - exact), 0.4 * exact + 1e-6)


@pytest.mark.parametrize("shape", [(61, 81), (60, 80)])
def test_the_depth_kernel_reads_a_half_resolution_edge_proximity_as_its_nearest_upsampling(shape):
    """The estimator hands the kernel the half-resolution proximity (no full-resolution copy): the
    depth, sigma and validity are exactly those of the upsampled map, odd sizes included."""
    from companion.errors import ContractError
    from companion.perception.edges import edge_proximity

    rng = np.random.default_rng(7)
    h, w = shape
    raw = rng.random(shape) < 0.02
    half = edge_proximity(raw, 6.0, half=True)
    full = edge_proximity(raw, 6.0)
    assert half.shape == ((h + 1) // 2, (w + 1) // 2)
    np.testing.assert_array_equal(full, np.repeat(np.repeat(half, 2, axis=0), 2, axis=1)[:h, :w])
    rel = (0.05 + rng.random(shape)).astype(np.float32)
    keep = rng.random(shape) > 0.2
    C = np.array([[1e-4, 1e-5], [1e-5, 1e-4]])
    a = metric_depth_arrays(rel, 1.0, 0.01, C, keep, None, 0.05, 0.2, 6.0, 0.2, 20.0, edge_prox=half)
    b = metric_depth_arrays(rel, 1.0, 0.01, C, keep, None, 0.05, 0.2, 6.0, 0.2, 20.0, edge_prox=full)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert a[2].any() and not a[2].all()
    with pytest.raises(ContractError, match="ceil"):
        metric_depth_arrays(rel, 1.0, 0.01, C, keep, None, 0.05, 0.2, 6.0, 0.2, 20.0, edge_prox=half[:-1])
