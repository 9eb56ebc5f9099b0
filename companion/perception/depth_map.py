"""Relative inverse depth + (scale, shift) with covariance -> metric depth with per-pixel sigma.

Per pixel with relative inverse depth ``r``::

    rho = s r + t,   z = 1 / rho                                        [m]
    var_fit   = (dz/ds, dz/dt) C (dz/ds, dz/dt)^T = (r^2 Css + 2 r Cst + Ctt) z^4
    sigma_mod = model_sigma_rel * z                     (network error growing with depth)
    sigma_edg = edge_sigma_rel * z * exp(-d / edge_decay_px)   (d: distance to the nearest edge [px])
    sigma     = sqrt(var_fit + sigma_mod^2 + sigma_edg^2)

Pixels are invalid (depth NaN) where ``rho`` is not finite and positive, ``z`` is outside
[min_range_m, max_range_m], or the input mask says so (edges, sky). :func:`metric_depth_arrays` is
the fused numba kernel (float32);
:func:`metric_depth_arrays_reference` is the plain float64 numpy statement of the same equations, kept for
the agreement test.
"""

from __future__ import annotations


import cv2
import numba
import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError


# fastmath without nnan/ninf: the NaN handling below must survive. float32 and branch-free so that
# LLVM vectorises the loop; the edge factor exp(-d / decay) is computed before (OpenCV's SIMD exp).
# numpy's error model: a pixel whose inverse depth is exactly 0 (a network's ReLU output on the sky,
# with a scale-only fit's zero shift) divides by zero to inf and is invalid; Python's would raise.
@numba.njit(cache=True, fastmath={"nsz", "arcp", "contract", "afn", "reassoc"}, nogil=True, error_model="numpy")
def _kernel(rel, keep, prox, sh, s, t, css, cst, ctt, k_mod, k_edge, zmin, zmax,
            depth, sigma, valid):  # pragma: no cover - numba
    # prox is read at (i >> sh, j >> sh): full resolution (sh = 0) or half (sh = 1, nearest upsampling,
    # a row at a time into a buffer, so the pixel loop stays contiguous and vectorised)
    H, W = rel.shape
    row = np.empty(W, np.float32)
    nan = np.float32(np.nan)
    s32, t32 = np.float32(s), np.float32(t)
    css32, cst2, ctt32 = np.float32(css), np.float32(2.0 * cst), np.float32(ctt)
    km2, ke = np.float32(k_mod * k_mod), np.float32(k_edge)
    zmin32, zmax32 = np.float32(zmin), np.float32(zmax)
    one, zero = np.float32(1.0), np.float32(0.0)
    for i in range(H):
        if sh == 0:
            row[:] = prox[i]
        elif i % 2 == 0:
            src = prox[i >> 1]
            for j in range(W):
                row[j] = src[j >> 1]
        for j in range(W):
            r = rel[i, j]
            rho = s32 * r + t32
            z = one / rho
            ok = keep[i, j] & (rho > zero) & (z >= zmin32) & (z <= zmax32)
            z2 = z * z
            # var_fit = (r^2 Css + 2 r Cst + Ctt) z^4
            v_fit = (r * r * css32 + r * cst2 + ctt32) * z2 * z2
            e = ke * row[j]
            var = max(v_fit, zero) + z2 * (km2 + e * e)
            sg = np.sqrt(var)
            depth[i, j] = z if ok else nan
            sigma[i, j] = sg if ok else nan
            valid[i, j] = ok


def _check(rel: NDArray, keep: NDArray, dist: NDArray, half_ok: bool = False) -> int:
    """The shift at which ``dist`` is read: 0 at ``rel``'s shape, 1 at half its (rounded up) with ``half_ok``."""
    if rel.ndim == 2 and keep.shape == rel.shape:
        if dist.shape == rel.shape:
            return 0
        if half_ok and dist.shape == ((rel.shape[0] + 1) // 2, (rel.shape[1] + 1) // 2):
            return 1
    raise ContractError(f"rel, keep and dist must share one [H, W] shape (edge_prox: or [ceil(H/2), ceil(W/2)]), "
                        f"got {rel.shape}, {keep.shape}, {dist.shape}")


def metric_depth_arrays(
    rel: NDArray, scale: float, shift: float, cov_2x2: NDArray, keep: NDArray, dist_to_edge_px: NDArray,
    model_sigma_rel: float, edge_sigma_rel: float, edge_decay_px: float, min_range_m: float, max_range_m: float,
    edge_prox: NDArray | None = None,
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.bool_]]:
    """(depth_m, sigma_m, valid), all ``[H, W]``, from relative inverse depth ``rel [H, W]``.

    keep: ``[H, W]`` bool, False for pixels masked upstream (edges, sky). dist_to_edge_px: ``[H, W]``
    float32 distance to the nearest edge [px]. ``cov_2x2`` is the covariance of (scale, shift).
    ``edge_prox``: ``exp(-d / edge_decay_px)`` already computed (e.g. by
    :func:`companion.perception.edges.edge_proximity`), at ``[H, W]`` or at half resolution
    ``[ceil(H/2), ceil(W/2)]`` (read nearest, as upsampled); ``dist_to_edge_px`` is then ignored (may
    be None).
    """
    rel = np.ascontiguousarray(rel, dtype=np.float32)
    keep = np.ascontiguousarray(keep, dtype=np.bool_)
    if edge_prox is not None:
        prox = np.ascontiguousarray(edge_prox, dtype=np.float32)
        sh = _check(rel, keep, prox, half_ok=True)
    else:
        dist = np.ascontiguousarray(dist_to_edge_px, dtype=np.float32)
        sh = _check(rel, keep, dist)
        prox = np.empty(rel.shape, np.float32)
        cv2.multiply(dist, -1.0 / float(edge_decay_px), dst=prox)
        cv2.exp(prox, dst=prox)  # exp(-d / decay), the edge-proximity factor in [0, 1]
    C = np.asarray(cov_2x2, dtype=np.float64)
    if not np.all(np.isfinite(C)):
        raise ContractError(f"scale/shift covariance must be finite, got {C.tolist()}")
    depth = np.empty(rel.shape, np.float32)
    sigma = np.empty(rel.shape, np.float32)
    valid = np.empty(rel.shape, np.bool_)
    _kernel(rel, keep, prox, sh, float(scale), float(shift), float(C[0, 0]), float(C[0, 1]), float(C[1, 1]),
                float(model_sigma_rel), float(edge_sigma_rel), float(min_range_m), float(max_range_m),
                depth, sigma, valid)
    return depth, sigma, valid


def metric_depth_arrays_reference(
    rel: NDArray, scale: float, shift: float, cov_2x2: NDArray, keep: NDArray, dist_to_edge_px: NDArray,
    model_sigma_rel: float, edge_sigma_rel: float, edge_decay_px: float, min_range_m: float, max_range_m: float,
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.bool_]]:
    """The same as :func:`metric_depth_arrays`, in plain numpy (float64)."""
    r = np.asarray(rel, dtype=np.float64)
    _check(r, np.asarray(keep), np.asarray(dist_to_edge_px))
    C = np.asarray(cov_2x2, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        rho = scale * r + shift
        z = 1.0 / rho
        valid = np.asarray(keep, bool) & np.isfinite(rho) & (rho > 0) & (z >= min_range_m) & (z <= max_range_m)
        jac_s = -r * z * z  # dz/ds
        jac_t = -z * z  # dz/dt
        v_fit = jac_s * jac_s * C[0, 0] + 2 * jac_s * jac_t * C[0, 1] + jac_t * jac_t * C[1, 1]
        sm = model_sigma_rel * z
        se = edge_sigma_rel * z * np.exp(-np.asarray(dist_to_edge_px, np.float64) / edge_decay_px)
        sig = np.sqrt(np.maximum(v_fit, 0) + sm * sm + se * se)
    depth = np.where(valid, z, np.nan).astype(np.float32)
    sigma = np.where(valid, sig, np.nan).astype(np.float32)
    return depth, sigma, valid


@numba.njit(cache=True, nogil=True)
def _overlay_kernel(depth, sigma, valid, uv, z_pt, s_pt, k_sigma, min_rel, max_sigma_rel, radius, zmin, zmax,
                    far_band_rel):  # pragma: no cover - numba
    H, W = depth.shape
    n_near = 0
    n_far = 0
    for k in range(z_pt.shape[0]):
        z, s = z_pt[k], s_pt[k]
        if not (z >= zmin and z <= zmax and s >= 0.0 and s <= max_sigma_rel * z):
            continue
        u = int(uv[k, 0] + 0.5)
        v = int(uv[k, 1] + 0.5)
        if u < 0 or v < 0 or u >= W or v >= H or not valid[v, u]:
            continue
        zd, sd = depth[v, u], sigma[v, u]
        apart = k_sigma * np.sqrt(s * s + sd * sd)
        if zd - z > apart and zd > (1.0 + min_rel) * z:
            n_near += 1
            for i in range(max(v - radius, 0), min(v + radius + 1, H)):
                for j in range(max(u - radius, 0), min(u + radius + 1, W)):
                    # a fronto-parallel patch at the point's depth, only where the dense depth is
                    # farther (invalid pixels, the edge mask's and the sky's, stay invalid)
                    if valid[i, j] and depth[i, j] > z:
                        depth[i, j] = z
                        sigma[i, j] = max(s, sigma[i, j])
        elif far_band_rel > 0.0 and z - zd > apart and z > (1.0 + min_rel) * zd:
            n_far += 1
            lo, hi = zd * (1.0 - far_band_rel), zd * (1.0 + far_band_rel)
            for i in range(max(v - radius, 0), min(v + radius + 1, H)):
                for j in range(max(u - radius, 0), min(u + radius + 1, W)):
                    # only the smooth surface the point sees through (within the band of the dense
                    # depth at its pixel): a nearer object beside it keeps its depth
                    d = depth[i, j]
                    if valid[i, j] and d >= lo and d <= hi:
                        depth[i, j] = z
                        sigma[i, j] = max(s, sigma[i, j])
    return n_near, n_far


def overlay_points(
    depth: NDArray[np.float32], sigma: NDArray[np.float32], valid: NDArray[np.bool_], uv_px: NDArray,
    depth_pt_m: NDArray, sigma_pt_m: NDArray, k_sigma: float, min_rel: float, max_sigma_rel: float,
    radius_px: int, min_range_m: float, max_range_m: float, far_band_rel: float = 0.0,
) -> tuple[int, int]:
    """Write metric points the dense depth contradicts into it, in place; returns how many (near, far).

    A sparse point (pixel ``uv_px``, z-depth ``depth_pt_m`` with 1-sigma ``sigma_pt_m``) whose own
    sigma is at most ``max_sigma_rel`` of its depth, at a valid pixel whose dense depth differs from
    it by more than ``k_sigma`` combined sigma and by ``min_rel`` of the nearer, is a measurement the
    dense map got wrong, and wins in the ``(2 radius + 1)`` square around it:

    - *near* (the dense depth farther: a network that runs the ground smoothly into a log's face puts
      the face at the ground behind it): every valid pixel whose depth is farther takes the point's;
      nearer depth is never pushed away, and a wrong near point costs a phantom patch, never a miss;
    - *far* (the dense depth nearer: a hole the network reads as level ground), with ``far_band_rel``
      > 0: the valid pixels whose depth lies within ``far_band_rel`` of the dense depth at the point's
      pixel, the smooth surface it sees through, take the point's; a nearer object beside it, outside
      the band, keeps its depth.

    Written pixels keep the larger of the two sigmas; invalid pixels (edges, sky) stay invalid.
    """
    shp = depth.shape
    if sigma.shape != shp or valid.shape != shp:
        raise ContractError(f"depth, sigma and valid must share one shape, got {shp}, {sigma.shape}, {valid.shape}")
    n = len(depth_pt_m)
    uv = np.ascontiguousarray(uv_px, dtype=np.float64).reshape(n, 2)
    n_near, n_far = _overlay_kernel(depth, sigma, valid, uv, np.ascontiguousarray(depth_pt_m, dtype=np.float64),
                                    np.ascontiguousarray(sigma_pt_m, dtype=np.float64), float(k_sigma),
                                    float(min_rel), float(max_sigma_rel), int(radius_px), float(min_range_m),
                                    float(max_range_m), float(far_band_rel))
    return int(n_near), int(n_far)
