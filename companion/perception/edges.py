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
import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError


@lru_cache(maxsize=8)
def _disk(radius_px: int) -> NDArray[np.uint8]:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))


def edge_mask(
    inv_depth: NDArray, rel_threshold: float, dilate_radius_px: int
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Edge pixels of an inverse-depth image ``[H, W]`` (any positive scale).

    Returns (raw ``[H, W]`` bool: the thresholded Sobel edges, dilated ``[H, W]`` bool: grown by
    ``dilate_radius_px``). Non-finite or non-positive pixels are treated as very far (inverse depth 0),
    so the boundary of an invalid region is an edge; the invalid pixels themselves are not flagged
    here (see :func:`validity_mask`).
    """
    rho = np.asarray(inv_depth)
    if rho.ndim != 2:
        raise ContractError(f"inverse depth must be [H, W], got {rho.shape}")
    if rel_threshold <= 0 or dilate_radius_px < 0:
        raise ContractError(f"need rel_threshold > 0 and dilate_radius_px >= 0, got {rel_threshold}, {dilate_radius_px}")
    rho = rho.astype(np.float32, copy=False)
    bad = ~(rho > 0) | ~np.isfinite(rho)  # NaN compares False
    if bad.any():
        rho = np.where(bad, np.float32(0.0), rho)
    # Sobel 3x3 / 8 = central-difference derivative per pixel, smoothed across
    gx = cv2.Sobel(rho, cv2.CV_32F, 1, 0, ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(rho, cv2.CV_32F, 0, 1, ksize=3, scale=0.125, borderType=cv2.BORDER_REPLICATE)
    mag = cv2.magnitude(gx, gy)
    raw = mag > np.float32(rel_threshold) * rho
    raw &= ~bad
    if dilate_radius_px == 0:
        return raw, raw.copy()
    dil = cv2.dilate(raw.view(np.uint8), _disk(int(dilate_radius_px))).view(bool)
    return raw, dil


def distance_to_edges_px(raw_edges: NDArray[np.bool_]) -> NDArray[np.float32]:
    """Euclidean distance [px] of every pixel to the nearest raw edge pixel (large where there is none)."""
    src = (~np.asarray(raw_edges, dtype=bool)).view(np.uint8)
    return cv2.distanceTransform(src, cv2.DIST_L2, 3)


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
