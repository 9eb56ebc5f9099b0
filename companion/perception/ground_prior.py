"""Sparse metric points from the flat-ground prior: the bootstrap scale of a vehicle on the ground.

A camera at a known height ``h`` above locally flat ground sees the ground along pixel ray ``r``
(camera frame, unit z) at z-depth ``z = h / (n . r)``, where ``n`` is the ground's downward normal in
the camera frame. A ground vehicle rests on the ground, so near it the ground's normal is the body's
down axis: ``n = R_body_cam^T e_z`` (on a slope this is better than gravity); airborne, gravity
(``R_world_cam``) with the height above the home point's level is a weaker version. Sampled in the
lower image, those points give a metric scale before the vehicle has moved (EKF triangulation and
VIO need parallax, i.e. motion). Obstacle pixels in the sample are outliers for the robust fit.

The prior is not an independent reference: while the daemon scales depth with it, the ground-plane
scale check compares the prior with itself, so the daemon reports the scale as *degraded* (slow
motion only) until sparse points from motion take over.

Where the map already knows better, the plane is not assumed: :func:`level_ground_mask` marks the
pixels whose flat-ground hit lands where the map holds an obstacle, a ditch or ground at another
height (a rover stopped in front of a ditch sees mostly ditch in its lower image). The prior and
the ground-plane check use only the other pixels; the mask comes from geometry and the map (built
from depth the checks passed), never from the depth being checked, so a scale failure still shows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError
from companion.types import CameraIntrinsics, SparsePoints

PRIOR_SOURCE = "ground_prior"  # SparsePoints.source of the flat-ground prior's points (not measurements)


def flat_ground_points(
    K: CameraIntrinsics,
    R_ground_cam: NDArray[np.float64],
    height_m: float,
    stamp_s: float,
    *,
    lower_fraction: float = 0.4,
    stride_px: int = 16,
    min_ray_dot: float = 0.08,
    max_depth_m: float = 6.0,
    slope_sigma_rad: float = 0.05,
    pixel_mask: NDArray | None = None,
) -> SparsePoints:
    """Flat-ground depths on a ``stride_px`` grid over the lower ``lower_fraction`` of the image.

    ``R_ground_cam`` rotates camera vectors into a frame whose +z is the ground's downward normal:
    ``R_body_cam`` for a vehicle standing on the ground, ``R_world_cam`` (gravity) otherwise.

    Rays closer to the horizon than ``min_ray_dot`` (n . r, about 4.6 deg) or giving a depth beyond
    ``max_depth_m`` are skipped. 1-sigma: a ground tilt of ``slope_sigma_rad`` changes n . r by about
    ``slope_sigma_rad * |r_perp|``, so sigma_z = z * slope_sigma_rad * |r_perp| / (n . r) [m].
    ``pixel_mask`` (``[H, W]`` bool, optional): only pixels where it is True (see :func:`level_ground_mask`).
    """
    if not (np.isfinite(height_m) and height_m > 0):
        raise ContractError(f"camera height above ground must be > 0 m, got {height_m}")
    if np.shape(R_ground_cam) != (3, 3):
        raise ContractError(f"R_ground_cam must be 3x3, got {np.shape(R_ground_cam)}")
    n_cam = np.asarray(R_ground_cam, dtype=np.float64).T @ np.array([0.0, 0.0, 1.0])
    v0 = int(K.height * (1.0 - lower_fraction))
    vs = np.arange(v0 + stride_px // 2, K.height, stride_px, dtype=np.float64)
    us = np.arange(stride_px // 2, K.width, stride_px, dtype=np.float64)
    uu, vv = np.meshgrid(us, vs)
    u, v = uu.ravel(), vv.ravel()
    r = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=1)
    dot = r @ n_cam
    ok = dot > min_ray_dot
    z = np.full_like(dot, np.inf)
    z[ok] = height_m / dot[ok]
    ok &= z <= max_depth_m
    if pixel_mask is not None:
        ok &= np.asarray(pixel_mask, dtype=bool)[v.astype(int), u.astype(int)]
    r_perp = np.linalg.norm(r - dot[:, None] * n_cam[None, :], axis=1)
    sigma = z * slope_sigma_rad * r_perp / np.maximum(dot, 1e-9)
    sel = np.flatnonzero(ok)
    return SparsePoints(stamp_s, np.stack([u[sel], v[sel]], axis=1), z[sel], np.maximum(sigma[sel], 0.01 * z[sel]),
                        source=PRIOR_SOURCE)


def _flat_hits(
    K: CameraIntrinsics, R_ground_cam: NDArray[np.float64], height_m: float, T_world_cam: NDArray[np.float64],
    lower_fraction: float, stride_px: int, min_ray_dot: float,
) -> tuple[int, NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_], NDArray[np.float64]]:
    """Block-centre rays of the lower image (every ``stride_px`` pixels from row ``v0``) and their hits
    on the plane ``height_m`` below the camera along ``R_ground_cam``'s z: ``(v0, us, vs, hit,
    p_world [hit.sum(), 3])``, ``hit`` flat over the ``len(vs) x len(us)`` blocks."""
    if not (np.isfinite(height_m) and height_m > 0):
        raise ContractError(f"camera height above ground must be > 0 m, got {height_m}")
    v0 = int(K.height * (1.0 - lower_fraction))
    vs = np.arange(v0, K.height, stride_px, dtype=np.float64)
    us = np.arange(0, K.width, stride_px, dtype=np.float64)
    uu, vv = np.meshgrid(us + 0.5 * (stride_px - 1), vs + 0.5 * (stride_px - 1))
    r = np.stack([(uu.ravel() - K.cx) / K.fx, (vv.ravel() - K.cy) / K.fy, np.ones(uu.size)], axis=1)
    n_cam = np.asarray(R_ground_cam, dtype=np.float64).T @ np.array([0.0, 0.0, 1.0])
    dot = r @ n_cam
    hit = dot > min_ray_dot
    T = np.asarray(T_world_cam, dtype=np.float64)
    p_cam = r[hit] * (height_m / dot[hit])[:, None]
    return v0, us, vs, hit, p_cam @ T[:3, :3].T + T[:3, 3]


def level_ground_mask(
    K: CameraIntrinsics,
    R_ground_cam: NDArray[np.float64],
    height_m: float,
    T_world_cam: NDArray[np.float64],
    level_at: Callable[[NDArray[np.float64]], NDArray[np.bool_]],
    *,
    lower_fraction: float = 0.4,
    stride_px: int = 4,
    min_ray_dot: float = 0.08,
) -> NDArray[np.bool_]:
    """``[H, W]`` bool: False where the flat-ground hit of a lower-image pixel (the ground plane
    ``height_m`` below the camera along ``R_ground_cam``'s z, as in :func:`flat_ground_points`) lands
    where ``level_at`` says the ground is not level with the vehicle; ``level_at`` takes world NED
    points ``[N, 3]`` and returns ``[N]`` bool (True: level, or not known). Pixels above the lower
    region, and rays that miss the plane, stay True (nothing is assumed there). Evaluated every
    ``stride_px`` pixels, each answer covering its block.
    """
    out = np.ones((K.height, K.width), dtype=bool)
    v0, us, vs, hit, p_world = _flat_hits(K, R_ground_cam, height_m, T_world_cam, lower_fraction, stride_px,
                                          min_ray_dot)
    if not hit.any():
        return out
    level = np.ones(hit.shape, dtype=bool)
    level[hit] = np.asarray(level_at(p_world), dtype=bool)
    _blocks_to_pixels(out, level.reshape(len(vs), len(us)), v0, stride_px)
    return out


def _blocks_to_pixels(out: NDArray[np.bool_], blocks: NDArray[np.bool_], v0: int, stride_px: int) -> None:
    """Write ``blocks`` (one answer per ``stride_px`` block of the rows from ``v0``, as
    :func:`_flat_hits` samples them) into the pixel mask ``out [H, W]`` in place."""
    H, W = out.shape
    full = np.repeat(np.repeat(blocks, stride_px, axis=0), stride_px, axis=1)
    out[v0:, :] = full[: H - v0, :W]


@dataclass(frozen=True)
class MappedGround:
    """What the ground-plane check would see if the depth were right (:func:`mapped_ground_points`):
    ``blocks`` (one per ``stride_px`` block of the lower image from row ``v0``) True where the block's
    ray meets usable mapped ground, and where, ``points_cam [N, 3]`` (camera frame, one per True
    block); ``known_fraction`` the share of the region's rays that do."""

    blocks: NDArray[np.bool_]
    v0: int
    stride_px: int
    points_cam: NDArray[np.float64]
    known_fraction: float

    def pixel_mask(self, height: int, width: int) -> NDArray[np.bool_]:
        """``[height, width]`` bool: the pixels of those blocks (the ones the check may fit)."""
        m = np.zeros((height, width), dtype=bool)
        _blocks_to_pixels(m, self.blocks, self.v0, self.stride_px)
        return m


def mapped_ground_points(
    K: CameraIntrinsics,
    R_ground_cam: NDArray[np.float64],
    height_m: float,
    T_world_cam: NDArray[np.float64],
    ground_up_at: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    contact_ned_m: NDArray[np.float64],
    *,
    usable_at: Callable[[NDArray[np.float64]], NDArray[np.bool_]] | None = None,
    lower_fraction: float = 0.4,
    stride_px: int = 8,
    min_ray_dot: float = 0.08,
    anchor_radius_m: float = 0.5,
    t_max: float = 3.0,
    steps: int = 40,
) -> MappedGround | None:
    """Where the lower image's rays meet the *mapped* ground: what the ground-plane check would see
    if the depth were right, wherever the ground is not level with the vehicle (in a dip, before a
    rise, at the edge of a hole), for the rays that meet mapped ground ``usable_at`` (world NED points
    -> bool; e.g. not an obstacle, not hidden) accepts. None when nothing is mapped within
    ``anchor_radius_m`` of the vehicle's wheels (then level ground is assumed: the start).

    The map gives its *relief*, not its level: ``ground_up_at`` (world NED points ``[N, 3]`` ->
    ground height up [m], NaN unknown) is taken relative to the median mapped ground around
    ``contact_ned_m`` (where the wheels touch the ground, world NED) and hung from that point. A map
    built while the scale was off (on flat ground: a uniformly lowered or raised surface) so predicts
    the level plane, and the error still shows; the current depth is never used.

    Each ray is marched from a quarter to ``t_max`` times the distance of its flat-ground hit in
    ``steps`` steps; the first crossing of the ground is bisected between the two steps that bracket
    it (the first known) and put on the mapped surface there (a mapped step is a step, not a slope).
    """
    contact = np.asarray(contact_ned_m, dtype=np.float64)
    ang = np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False)
    unit = np.vstack([np.zeros((1, 2)), 0.5 * np.stack([np.cos(ang), np.sin(ang)], 1),
                      np.stack([np.cos(ang), np.sin(ang)], 1)])  # the centre and two rings
    around = np.column_stack([contact[:2] + anchor_radius_m * unit, np.full(len(unit), contact[2])])
    g_here = np.asarray(ground_up_at(around), dtype=np.float64)
    if not np.isfinite(g_here).any():
        return None
    offset = -contact[2] - float(np.nanmedian(g_here))  # hang the map's relief from the wheels
    v0, us, vs, hit, p = _flat_hits(K, R_ground_cam, height_m, T_world_cam, lower_fraction, stride_px, min_ray_dot)
    blocks = np.zeros(hit.shape, dtype=bool)
    n = len(p)
    if n == 0:
        return MappedGround(blocks.reshape(len(vs), len(us)), v0, stride_px, np.zeros((0, 3)), 0.0)
    T = np.asarray(T_world_cam, dtype=np.float64)
    c = T[:3, 3]
    d = p - c  # t = 1 is the flat-ground hit
    t = np.linspace(0.25, t_max, steps)
    q = c[None, None, :] + t[None, :, None] * d[:, None, :]  # [n, steps, 3]

    def height_above(pts: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        g = np.asarray(ground_up_at(pts.reshape(-1, 3)), dtype=np.float64).reshape(pts.shape[:-1]) + offset
        return -pts[..., 2] - g, g

    above, _ = height_above(q)
    below = above <= 0.0  # NaN (unknown) compares False
    first = np.argmax(below, axis=1)
    ok = below[np.arange(n), first] & (first > 0)
    ok[ok] = np.isfinite(above[ok, first[ok] - 1])  # known just before the crossing too
    rows = np.flatnonzero(ok)
    lo, hi = t[first[ok] - 1], t[first[ok]]
    for _ in range(5):  # bisect the crossing
        mid = 0.5 * (lo + hi)
        a, _ = height_above(c + mid[:, None] * d[rows])
        down = ~(a > 0.0)
        hi = np.where(down, mid, hi)
        lo = np.where(down, lo, mid)
    pw = c + hi[:, None] * d[rows]
    _, g = height_above(pw)
    good = np.isfinite(g)
    if usable_at is not None:
        good &= np.asarray(usable_at(pw), dtype=bool)
    pw, rows = pw[good], rows[good]
    pw[:, 2] = -g[good]  # on the mapped surface where the ray meets it
    blocks[np.flatnonzero(hit)[rows]] = True
    return MappedGround(blocks.reshape(len(vs), len(us)), v0, stride_px,
                        (pw - c) @ T[:3, :3],  # world -> camera: R^T (p - c), row-wise
                        float(len(rows)) / n)
