"""Seeded synthetic scenes for the perception tests: a ground plane, a box in front of a far wall."""

from __future__ import annotations

import numpy as np

from companion.types import CameraIntrinsics, SparsePoints

H, W = 240, 320
K = CameraIntrinsics.from_fov(W, H, 90.0)
CAM_HEIGHT_M = 1.0


def scene_depth(h: int = H, w: int = W) -> np.ndarray:
    """z-depth [m]: a level camera 1 m above flat ground, a wall at 12 m, a box at 3 m."""
    k = K if (h, w) == (H, W) else CameraIntrinsics.from_fov(w, h, 90.0)
    v = np.arange(h, dtype=np.float64)[:, None] * np.ones((1, w))
    z = np.full((h, w), 12.0)
    dv = v - k.cy
    with np.errstate(divide="ignore"):
        ground = np.where(dv > 0, k.fy * CAM_HEIGHT_M / dv, np.inf)
    z = np.minimum(z, ground)
    z[int(0.3 * h):int(0.7 * h), int(0.4 * w):int(0.6 * w)] = 3.0
    return z


def relative_from_depth(z: np.ndarray, s: float, t: float) -> np.ndarray:
    """Relative inverse depth r with 1/z = s r + t."""
    return ((1.0 / z - t) / s).astype(np.float32)


def sparse_points(z: np.ndarray, rng: np.random.Generator, n: int = 300, noise_rel: float = 0.02,
                  outlier_share: float = 0.3, margin: int = 2) -> tuple[SparsePoints, np.ndarray]:
    """Points at integer pixels, multiplicative depth noise, a share of gross outliers. Returns (points, outlier mask)."""
    h, w = z.shape
    u = rng.integers(margin, w - margin, n).astype(np.float64)
    v = rng.integers(margin, h - margin, n).astype(np.float64)
    zt = z[v.astype(int), u.astype(int)]
    zm = zt * (1.0 + noise_rel * rng.standard_normal(n))
    out = rng.random(n) < outlier_share
    zm[out] = zt[out] * rng.uniform(1.6, 4.0, out.sum()) ** rng.choice([-1.0, 1.0], out.sum())
    return SparsePoints(0.0, np.stack([u, v], 1), zm, noise_rel * zt), out
