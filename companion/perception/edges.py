"""Depth-edge mask and pixel validity, as pure array functions.

A network blurs inverse depth across occlusion boundaries; back-projected, the blurred pixels become
points floating between the foreground and the background ("phantom walls"). They are found with a
Sobel gradient of the inverse depth, thresholded *relative to the inverse depth itself*::

    edge  <=>  |grad rho| / rho > rel_threshold      [1/px]

which equals ``|grad z| / z``: invariant to the unknown scale of the network and independent of the
distance of the boundary. The raw edge pixels are then dilated by ``dilate_radius_px`` (the blur
reaches a few pixels beyond the strongest gradient).
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numba
import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError


_BLOCK2 = np.ones((2, 2), np.uint8)


@lru_cache(maxsize=8)
def _disk(radius_px: int) -> NDArray[np.uint8]:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))


@numba.njit(cache=True, nogil=True)
def _sobel_edges(rel, a, b, thr, raw):  # pragma: no cover - numba
    """raw = |Sobel(rho)| / 8 > thr * rho with rho = a rel + b, replicate borders; non-positive or
    non-finite rho read as 0."""
    H, W = rel.shape
    clean = np.empty((H, W), np.float32)
    a32, b32 = np.float32(a), np.float32(b)
    for i in range(H):
        for j in range(W):
            v = a32 * rel[i, j] + b32
            clean[i, j] = v if (v > 0.0 and v < np.inf) else np.float32(0.0)
    t2 = np.float32(thr * thr * 64.0)  # compare |Sobel|^2 with (8 thr rho)^2: no sqrt, no division
    two = np.float32(2.0)
    for i in range(H):
        a = clean[i - 1 if i > 0 else 0]
        b = clean[i]
        c = clean[i + 1 if i < H - 1 else H - 1]
        # interior columns: branch-free so LLVM vectorises it
        for j in range(1, W - 1):
            gx = (a[j + 1] - a[j - 1]) + two * (b[j + 1] - b[j - 1]) + (c[j + 1] - c[j - 1])
            gy = (c[j - 1] - a[j - 1]) + two * (c[j] - a[j]) + (c[j + 1] - a[j + 1])
            r = b[j]
            raw[i, j] = (r > 0.0) & (gx * gx + gy * gy > t2 * r * r)
        for j in (0, W - 1):
            jm = j - 1 if j > 0 else 0
            jp = j + 1 if j < W - 1 else W - 1
            gx = (a[jp] - a[jm]) + two * (b[jp] - b[jm]) + (c[jp] - c[jm])
            gy = (c[jm] - a[jm]) + two * (c[j] - a[j]) + (c[jp] - a[jp])
            r = b[j]
            raw[i, j] = (r > 0.0) and (gx * gx + gy * gy > t2 * r * r)


def edge_mask(
    inv_depth: NDArray, rel_threshold: float, dilate_radius_px: int, affine: tuple[float, float] = (1.0, 0.0)
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Edge pixels of an inverse-depth image ``[H, W]`` (any positive scale).

    ``affine`` = (a, b) evaluates the edges on ``a * inv_depth + b`` (e.g. the last metric scale and
    shift applied to a network's relative output, which makes the relative threshold shift-invariant)
    without materialising that image.

    Returns (raw ``[H, W]`` bool: the thresholded Sobel edges, dilated ``[H, W]`` bool: grown by a
    disk of ``dilate_radius_px``). The gradient is the 3x3 Sobel divided by 8 (a smoothed central
    difference per pixel), with replicated borders. Non-finite or non-positive pixels are read as
    very far (inverse depth 0), so the boundary of an invalid region is an edge; the invalid pixels
    themselves are not flagged here (see :func:`validity_mask`).
    """
    rho = np.asarray(inv_depth)
    if rho.ndim != 2:
        raise ContractError(f"inverse depth must be [H, W], got {rho.shape}")
    if rel_threshold <= 0 or dilate_radius_px < 0:
        raise ContractError(f"need rel_threshold > 0 and dilate_radius_px >= 0, got {rel_threshold}, {dilate_radius_px}")
    rho = np.ascontiguousarray(rho, dtype=np.float32)
    raw = np.empty(rho.shape, np.bool_)
    _sobel_edges(rho, float(affine[0]), float(affine[1]), float(rel_threshold), raw)
    if dilate_radius_px == 0:
        return raw, raw.copy()
    dil = cv2.dilate(raw.view(np.uint8), _disk(int(dilate_radius_px))).view(bool)
    return raw, dil


def edge_mask_reference(
    inv_depth: NDArray, rel_threshold: float, dilate_radius_px: int
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """:func:`edge_mask` with OpenCV's Sobel (the agreement test's reference)."""
    rho = np.asarray(inv_depth, dtype=np.float32)
    bad = ~(rho > 0) | ~np.isfinite(rho)
    rho = np.where(bad, np.float32(0.0), rho)
    gx = cv2.Sobel(rho, cv2.CV_32F, 1, 0, ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(rho, cv2.CV_32F, 0, 1, ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    raw = (cv2.magnitude(gx, gy) > np.float32(rel_threshold) * rho) & ~bad
    if dilate_radius_px == 0:
        return raw, raw.copy()
    return raw, cv2.dilate(raw.view(np.uint8), _disk(int(dilate_radius_px))).view(bool)


def distance_to_edges_px(raw_edges: NDArray[np.bool_], half_resolution: bool = True) -> NDArray[np.float32]:
    """Euclidean distance [px] of every pixel to the nearest raw edge pixel (large where there is none).

    ``half_resolution`` computes it on a 2x2 max-pooled edge map and upsamples (nearest, distances
    doubled): error within about 2 px, a quarter of the cost; it only feeds the sigma term.
    """
    e = np.asarray(raw_edges, dtype=bool)
    if not half_resolution or min(e.shape) < 4:
        return cv2.distanceTransform((~e).view(np.uint8), cv2.DIST_L2, 3)
    H, W = e.shape
    h2, w2 = (H + 1) // 2, (W + 1) // 2
    pad = np.zeros((2 * h2, 2 * w2), np.uint8)
    pad[:H, :W] = e.view(np.uint8)
    pooled = cv2.dilate(pad, np.ones((2, 2), np.uint8), anchor=(0, 0))[::2, ::2]  # any edge in the 2x2 block
    d = cv2.distanceTransform((pooled == 0).view(np.uint8), cv2.DIST_L2, 3)
    d *= 2.0
    return cv2.resize(d, (2 * w2, 2 * h2), interpolation=cv2.INTER_NEAREST)[:H, :W]


def edge_proximity(raw_edges: NDArray[np.bool_], decay_px: float, half: bool = False) -> NDArray[np.float32]:
    """``exp(-d / decay_px)`` ``[H, W]`` float32 in [0, 1], d the distance to the nearest raw edge [px].

    Computed on the 2x2 max-pooled edge map (distance, then the exponential, at half resolution) and
    upsampled (nearest): within about 2 px of the full-resolution distance, at a fraction of the cost.
    ``half``: the half-resolution map itself, ``[ceil(H/2), ceil(W/2)]`` (pixel (i, j) of the full
    map is its (i // 2, j // 2); :func:`~companion.perception.depth_map.metric_depth_arrays` reads it so).
    """
    if decay_px <= 0:
        raise ContractError(f"decay_px must be > 0, got {decay_px}")
    e = np.asarray(raw_edges, dtype=bool)
    H, W = e.shape
    if min(H, W) < 4:
        d = distance_to_edges_px(e, half_resolution=False)
        full = np.exp(-d / np.float32(decay_px)).astype(np.float32)
        return full[::2, ::2].copy() if half else full  # the top-left pixel of each block
    h2, w2 = (H + 1) // 2, (W + 1) // 2
    if H % 2 or W % 2:
        pad = np.zeros((2 * h2, 2 * w2), np.uint8)
        pad[:H, :W] = e.view(np.uint8)
    else:
        pad = e.view(np.uint8)
    # any edge in each 2x2 block: a 2x2 max (dilation anchored at the top-left), then every other pixel
    pooled = cv2.dilate(pad, _BLOCK2, anchor=(0, 0))[::2, ::2]
    d = cv2.distanceTransform((pooled == 0).view(np.uint8), cv2.DIST_L2, 3)
    cv2.multiply(d, -2.0 / float(decay_px), dst=d)  # half-resolution distances count double
    cv2.exp(d, dst=d)
    if half:
        return d
    return cv2.resize(d, (2 * w2, 2 * h2), interpolation=cv2.INTER_NEAREST)[:H, :W]


def validity_mask(
    depth_m: NDArray, min_range_m: float, max_range_m: float, sky: NDArray | None = None
) -> NDArray[np.bool_]:
    """Pixels whose metric depth ``[H, W]`` [m] is usable: finite, positive, within range, not sky."""
    z = np.asarray(depth_m)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(z) & (z > 0) & (z >= min_range_m) & (z <= max_range_m)
    if sky is not None:
        sk = np.asarray(sky, dtype=bool)
        if sk.shape != z.shape:
            raise ContractError(f"sky mask must be {z.shape}, got {sk.shape}")
        ok &= ~sk
    return ok
