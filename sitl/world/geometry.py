"""Collision geometry of a world as packed float64 arrays and numba kernels over them.

The renderer (:mod:`sitl.camera.raycast`) intersects rays with exactly these arrays, so what the
camera sees and what the benchmark harness counts as a collision are the same surfaces.

World frame: local NED [m]. ``down`` is positive downwards, so a higher point has a smaller ``down``.

Packed layouts (one row per primitive):

- ``cyl``   ``[Nc, 5]``: north, east, radius, down_top, down_bottom (vertical trunk, down_top < down_bottom)
- ``sph``   ``[Ns, 6]``: north, east, down, radius_h, radius_v, label (axis-aligned spheroid: rock, canopy)
- ``cap``   ``[Nk, 7]``: north0, east0, down0, north1, east1, down1, radius (capsule: fallen log)
- ``hole``  ``[Nh, 4]``: north, east, rim_radius, depth (round pit carved into the terrain)
- ``ditch`` ``[Nd, 6]``: north0, east0, north1, east1, rim_half_width, depth (trench carved into the terrain)

Terrain is a heightfield ``down[i, j]`` at ``north = n0 + i * res``, ``east = e0 + j * res``,
bilinearly interpolated inside each cell (the same formula in numpy, in these kernels and in the ray
caster). Outside the grid the edge value is held.

Distances: cylinders, capsules, spheres and the 2-D footprints are exact Euclidean distances.
Spheroids with radius_h != radius_v use the first-order estimate ``k0 (k0 - 1) / k1`` (exact on
spheres, within the axis ratio elsewhere). The terrain distance is the vertical gap times the cosine
of the local slope (exact for planar ground).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

LABEL_SKY = 0
LABEL_GROUND = 1
LABEL_TRUNK = 2
LABEL_CANOPY = 3
LABEL_ROCK = 4
LABEL_LOG = 5
LABEL_GRASS = 6
LABEL_HOLE = 7

LABEL_NAMES = {
    LABEL_SKY: "sky",
    LABEL_GROUND: "ground",
    LABEL_TRUNK: "trunk",
    LABEL_CANOPY: "canopy",
    LABEL_ROCK: "rock",
    LABEL_LOG: "log",
    LABEL_GRASS: "grass",
    LABEL_HOLE: "hole",
}

BIG_M = 1.0e9


@nb.njit(cache=True, inline="always")
def terrain_down_at(n: float, e: float, grid: np.ndarray, n0: float, e0: float, res: float) -> float:
    """Bilinear terrain down [m] at (n, e); the edge value is held outside the grid."""
    ni, nj = grid.shape
    fu = (n - n0) / res
    fv = (e - e0) / res
    fu = min(max(fu, 0.0), ni - 1.000001)
    fv = min(max(fv, 0.0), nj - 1.000001)
    i = int(fu)
    j = int(fv)
    u = fu - i
    v = fv - j
    h00 = grid[i, j]
    h10 = grid[i + 1, j]
    h01 = grid[i, j + 1]
    h11 = grid[i + 1, j + 1]
    return h00 * (1 - u) * (1 - v) + h10 * u * (1 - v) + h01 * (1 - u) * v + h11 * u * v


@nb.njit(cache=True, inline="always")
def seg_dist_2d(pn: float, pe: float, an: float, ae: float, bn: float, be: float) -> float:
    """Distance [m] from point p to the segment a-b in the north/east plane."""
    dn = bn - an
    de = be - ae
    L2 = dn * dn + de * de
    s = 0.0
    if L2 > 0.0:
        s = ((pn - an) * dn + (pe - ae) * de) / L2
        s = min(max(s, 0.0), 1.0)
    qn = an + s * dn - pn
    qe = ae + s * de - pe
    return math.sqrt(qn * qn + qe * qe)


@nb.njit(cache=True, inline="always")
def sd_cylinder(pn: float, pe: float, pd: float, c: np.ndarray) -> float:
    """Signed distance [m] to a finite vertical cylinder row ``c`` (negative inside)."""
    dr = math.sqrt((pn - c[0]) ** 2 + (pe - c[1]) ** 2) - c[2]
    mid = 0.5 * (c[3] + c[4])
    half = 0.5 * (c[4] - c[3])
    dz = abs(pd - mid) - half
    out_r = max(dr, 0.0)
    out_z = max(dz, 0.0)
    return min(max(dr, dz), 0.0) + math.sqrt(out_r * out_r + out_z * out_z)


@nb.njit(cache=True, inline="always")
def sd_spheroid(pn: float, pe: float, pd: float, s: np.ndarray) -> float:
    """Signed distance estimate [m] to an axis-aligned spheroid row ``s`` (exact for spheres)."""
    rh = s[3]
    rv = s[4]
    qn = pn - s[0]
    qe = pe - s[1]
    qd = pd - s[2]
    if rh == rv:
        return math.sqrt(qn * qn + qe * qe + qd * qd) - rh
    k0 = math.sqrt((qn / rh) ** 2 + (qe / rh) ** 2 + (qd / rv) ** 2)
    k1 = math.sqrt((qn / (rh * rh)) ** 2 + (qe / (rh * rh)) ** 2 + (qd / (rv * rv)) ** 2)
    if k1 < 1e-12:
        return -min(rh, rv)
    return k0 * (k0 - 1.0) / k1


@nb.njit(cache=True, inline="always")
def sd_capsule(pn: float, pe: float, pd: float, k: np.ndarray) -> float:
    """Signed distance [m] to a capsule row ``k`` (negative inside)."""
    an, ae, ad = k[0], k[1], k[2]
    bn, be, bd = k[3], k[4], k[5]
    dn, de, dd = bn - an, be - ae, bd - ad
    L2 = dn * dn + de * de + dd * dd
    s = 0.0
    if L2 > 0.0:
        s = ((pn - an) * dn + (pe - ae) * de + (pd - ad) * dd) / L2
        s = min(max(s, 0.0), 1.0)
    qn = an + s * dn - pn
    qe = ae + s * de - pe
    qd = ad + s * dd - pd
    return math.sqrt(qn * qn + qe * qe + qd * qd) - k[6]


@nb.njit(cache=True, parallel=True)
def ground_clearance_kernel(
    pn: np.ndarray, pe: np.ndarray, cyl: np.ndarray, sph: np.ndarray, cap: np.ndarray,
    hole: np.ndarray, ditch: np.ndarray, ground_sph_max_label: int,
) -> np.ndarray:
    """Signed 2-D distance [m] from vertical axes at (pn, pe) ``[N]`` to the ground obstacles' footprints.

    Spheroids count only when their label is ROCK (canopies are overhead, not ground obstacles).
    """
    n = pn.shape[0]
    out = np.empty(n)
    for q in nb.prange(n):
        a = pn[q]
        b = pe[q]
        best = BIG_M
        for i in range(cyl.shape[0]):
            d = math.sqrt((a - cyl[i, 0]) ** 2 + (b - cyl[i, 1]) ** 2) - cyl[i, 2]
            best = min(best, d)
        for i in range(sph.shape[0]):
            if int(sph[i, 5]) == ground_sph_max_label:
                d = math.sqrt((a - sph[i, 0]) ** 2 + (b - sph[i, 1]) ** 2) - sph[i, 3]
                best = min(best, d)
        for i in range(cap.shape[0]):
            d = seg_dist_2d(a, b, cap[i, 0], cap[i, 1], cap[i, 3], cap[i, 4]) - cap[i, 6]
            best = min(best, d)
        for i in range(hole.shape[0]):
            d = math.sqrt((a - hole[i, 0]) ** 2 + (b - hole[i, 1]) ** 2) - hole[i, 2]
            best = min(best, d)
        for i in range(ditch.shape[0]):
            d = seg_dist_2d(a, b, ditch[i, 0], ditch[i, 1], ditch[i, 2], ditch[i, 3]) - ditch[i, 4]
            best = min(best, d)
        out[q] = best
    return out


@nb.njit(cache=True, inline="always")
def _terrain_sd(pn: float, pe: float, pd: float, grid: np.ndarray, n0: float, e0: float, res: float) -> float:
    """Signed distance estimate [m] to the terrain: vertical gap times cos(slope); > 0 above ground."""
    h = terrain_down_at(pn, pe, grid, n0, e0, res)
    eps = 0.5 * res
    gn = (terrain_down_at(pn + eps, pe, grid, n0, e0, res) - terrain_down_at(pn - eps, pe, grid, n0, e0, res)) / (2 * eps)
    ge = (terrain_down_at(pn, pe + eps, grid, n0, e0, res) - terrain_down_at(pn, pe - eps, grid, n0, e0, res)) / (2 * eps)
    return (h - pd) / math.sqrt(1.0 + gn * gn + ge * ge)


@nb.njit(cache=True, parallel=True)
def sdf_kernel(
    p: np.ndarray, cyl: np.ndarray, sph: np.ndarray, cap: np.ndarray,
    grid: np.ndarray, n0: float, e0: float, res: float, with_terrain: bool, unsigned: bool,
) -> np.ndarray:
    """Signed (or unsigned) distance [m] from points ``[N, 3]`` NED to the nearest solid surface.

    Signed: negative inside a solid or below the terrain. Unsigned: the smallest absolute distance to
    any primitive's surface (terrain included when ``with_terrain``).
    """
    n = p.shape[0]
    out = np.empty(n)
    for q in nb.prange(n):
        a = p[q, 0]
        b = p[q, 1]
        c = p[q, 2]
        best = BIG_M
        for i in range(cyl.shape[0]):
            d = sd_cylinder(a, b, c, cyl[i])
            best = min(best, abs(d)) if unsigned else min(best, d)
        for i in range(sph.shape[0]):
            d = sd_spheroid(a, b, c, sph[i])
            best = min(best, abs(d)) if unsigned else min(best, d)
        for i in range(cap.shape[0]):
            d = sd_capsule(a, b, c, cap[i])
            best = min(best, abs(d)) if unsigned else min(best, d)
        if with_terrain:
            d = _terrain_sd(a, b, c, grid, n0, e0, res)
            best = min(best, abs(d)) if unsigned else min(best, d)
        out[q] = best
    return out


def terrain_down_numpy(
    north: np.ndarray, east: np.ndarray, grid: np.ndarray, n0: float, e0: float, res: float
) -> np.ndarray:
    """Vectorised bilinear terrain down [m], same formula as :func:`terrain_down_at`."""
    ni, nj = grid.shape
    fu = np.clip((np.asarray(north, dtype=np.float64) - n0) / res, 0.0, ni - 1.000001)
    fv = np.clip((np.asarray(east, dtype=np.float64) - e0) / res, 0.0, nj - 1.000001)
    i = fu.astype(np.intp)
    j = fv.astype(np.intp)
    u = fu - i
    v = fv - j
    return (
        grid[i, j] * (1 - u) * (1 - v)
        + grid[i + 1, j] * u * (1 - v)
        + grid[i, j + 1] * (1 - u) * v
        + grid[i + 1, j + 1] * u * v
    )
