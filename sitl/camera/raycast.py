"""Numba ray caster over a world's analytic primitives and bilinear terrain.

Acceleration: a uniform 2-D grid of *blocks* over north/east (``block_cells`` terrain cells per
side). Each block lists the primitives whose horizontal bounding box overlaps it and stores the
highest point (smallest down) of those primitives and of its terrain. A ray walks the blocks along
its horizontal projection (Amanatides-Woo DDA); in each block it tests the listed primitives when it
passes low enough, then walks the block's terrain cells and intersects each bilinear patch exactly
(a quadratic along the ray). The walk stops at the first block whose exit lies beyond the nearest
hit, or when a rising ray is above everything.

Directions are unit vectors and ``t`` is the Euclidean distance along the ray [m]; the caller turns
it into z-depth. Hit kinds: 0 sky, 1 terrain, 2 cylinder, 3 spheroid, 4 capsule.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numpy.typing import NDArray

from sitl.world.geometry import LABEL_GRASS, LABEL_GROUND, LABEL_HOLE, LABEL_LOG, LABEL_SKY, LABEL_TRUNK

KIND_SKY = 0
KIND_TERRAIN = 1
KIND_CYL = 2
KIND_SPH = 3
KIND_CAP = 4

T_MIN = 1e-4  # nearest accepted hit along a ray [m]

# fast-math without the no-NaN / no-inf assumptions: misses are inf, sky depth is NaN
_FM = {"nsz", "arcp", "contract", "afn", "reassoc"}


class Accel:
    """Block grid over a world (see the module docstring). Plain arrays, built once per world."""

    def __init__(self, cyl: NDArray, sph: NDArray, cap: NDArray, grid: NDArray, n0: float, e0: float, res: float,
                 block_cells: int = 8) -> None:
        ni, nj = grid.shape
        bc = int(block_cells)
        self.bc = bc
        self.bs = bc * res
        self.nbi = int(math.ceil((ni - 1) / bc))
        self.nbj = int(math.ceil((nj - 1) / bc))
        ter_top = np.empty((self.nbi, self.nbj))
        for I in range(self.nbi):
            for J in range(self.nbj):
                ter_top[I, J] = grid[I * bc:min(I * bc + bc, ni - 1) + 1, J * bc:min(J * bc + bc, nj - 1) + 1].min()
        self.ter_top = ter_top
        # primitive footprints: (list, type, index, n_lo, n_hi, e_lo, e_hi, top_down, bottom_down);
        # list 0 holds what stands on the ground, list 1 the canopies overhead
        boxes = []
        for k, c in enumerate(cyl):
            boxes.append((0, 0, k, c[0] - c[2], c[0] + c[2], c[1] - c[2], c[1] + c[2], c[3], c[4]))
        for k, sp in enumerate(sph):
            lst = 1 if int(sp[5]) == 3 else 0
            boxes.append((lst, 1, k, sp[0] - sp[3], sp[0] + sp[3], sp[1] - sp[3], sp[1] + sp[3], sp[2] - sp[4],
                          sp[2] + sp[4]))
        for k, p in enumerate(cap):
            r = p[6]
            boxes.append((0, 2, k, min(p[0], p[3]) - r, max(p[0], p[3]) + r, min(p[1], p[4]) - r,
                          max(p[1], p[4]) + r, min(p[2], p[5]) - r, max(p[2], p[5]) + r))
        nb_ = self.nbi * self.nbj
        lists: list[list[list[int]]] = [[[] for _ in range(nb_)] for _ in range(2)]
        # per block and list: highest top (smallest down) and lowest bottom (largest down) of its items
        self.obj_top = np.full((2, self.nbi, self.nbj), 1e9)
        self.obj_bot = np.full((2, self.nbi, self.nbj), -1e9)
        pad = 1e-6
        for lst, typ, k, nlo, nhi, elo, ehi, top, bot in boxes:
            i0 = max(0, int(math.floor((nlo - pad - n0) / self.bs)))
            i1 = min(self.nbi - 1, int(math.floor((nhi + pad - n0) / self.bs)))
            j0 = max(0, int(math.floor((elo - pad - e0) / self.bs)))
            j1 = min(self.nbj - 1, int(math.floor((ehi + pad - e0) / self.bs)))
            for I in range(i0, i1 + 1):
                for J in range(j0, j1 + 1):
                    lists[lst][I * self.nbj + J].append(k * 4 + typ)
                    self.obj_top[lst, I, J] = min(self.obj_top[lst, I, J], top)
                    self.obj_bot[lst, I, J] = max(self.obj_bot[lst, I, J], bot)
        # CSR over (list, block): entries of block b of list l are items[start[l*nb + b] : start[l*nb + b + 1]]
        flat = lists[0] + lists[1]
        self.cell_start = np.zeros(2 * nb_ + 1, dtype=np.int64)
        self.cell_start[1:] = np.cumsum([len(x) for x in flat])
        self.items = np.array([v for x in flat for v in x], dtype=np.int64)
        if self.items.size == 0:
            self.items = np.zeros(1, dtype=np.int64)
        tops = [bx[7] for bx in boxes] + [float(grid.min())]
        self.global_top = float(min(tops))


# --------------------------------------------------------------------------- intersections
@nb.njit(cache=True, fastmath=_FM, inline="always")
def _hit_cyl(o0: float, o1: float, o2: float, d0: float, d1: float, d2: float, c: np.ndarray, tmax: float) -> float:
    """Nearest t in (T_MIN, tmax) where the ray meets a vertical finite cylinder (side or top cap); else inf."""
    ocn = o0 - c[0]
    oce = o1 - c[1]
    r2 = c[2] * c[2]
    a = d0 * d0 + d1 * d1
    best = math.inf
    if a > 1e-14:
        b = ocn * d0 + oce * d1
        cc = ocn * ocn + oce * oce - r2
        disc = b * b - a * cc
        if disc >= 0.0:
            t = (-b - math.sqrt(disc)) / a
            if T_MIN < t < tmax:
                z = o2 + d2 * t
                if c[3] <= z <= c[4]:
                    return t
    if d2 > 1e-12:  # top cap, seen from above
        t = (c[3] - o2) / d2
        if T_MIN < t < tmax:
            pn = ocn + d0 * t
            pe = oce + d1 * t
            if pn * pn + pe * pe <= r2:
                best = t
    return best


@nb.njit(cache=True, fastmath=_FM, inline="always")
def _hit_sph(o0: float, o1: float, o2: float, d0: float, d1: float, d2: float, s: np.ndarray, tmax: float) -> float:
    ih = 1.0 / s[3]
    iv = 1.0 / s[4]
    q0 = (o0 - s[0]) * ih
    q1 = (o1 - s[1]) * ih
    q2 = (o2 - s[2]) * iv
    e0 = d0 * ih
    e1 = d1 * ih
    e2 = d2 * iv
    a = e0 * e0 + e1 * e1 + e2 * e2
    b = q0 * e0 + q1 * e1 + q2 * e2
    c = q0 * q0 + q1 * q1 + q2 * q2 - 1.0
    disc = b * b - a * c
    if disc < 0.0:
        return math.inf
    t = (-b - math.sqrt(disc)) / a
    if T_MIN < t < tmax:
        return t
    return math.inf


@nb.njit(cache=True, fastmath=_FM, inline="always")
def _hit_cap(o0: float, o1: float, o2: float, d0: float, d1: float, d2: float, k: np.ndarray, tmax: float) -> float:
    """Ray (unit direction) against a capsule: the cylinder body, then the end sphere it reaches."""
    ba0 = k[3] - k[0]
    ba1 = k[4] - k[1]
    ba2 = k[5] - k[2]
    oa0 = o0 - k[0]
    oa1 = o1 - k[1]
    oa2 = o2 - k[2]
    r = k[6]
    baba = ba0 * ba0 + ba1 * ba1 + ba2 * ba2
    bard = ba0 * d0 + ba1 * d1 + ba2 * d2
    baoa = ba0 * oa0 + ba1 * oa1 + ba2 * oa2
    rdoa = d0 * oa0 + d1 * oa1 + d2 * oa2
    oaoa = oa0 * oa0 + oa1 * oa1 + oa2 * oa2
    a = baba - bard * bard
    b = baba * rdoa - baoa * bard
    c = baba * oaoa - baoa * baoa - r * r * baba
    h = b * b - a * c
    if h < 0.0:
        return math.inf
    if a > 1e-14:
        t = (-b - math.sqrt(h)) / a
        y = baoa + t * bard
        if 0.0 < y < baba:
            if T_MIN < t < tmax:
                return t
            return math.inf
    else:
        y = baoa
    # end caps
    if y <= 0.0:
        c0, c1, c2 = oa0, oa1, oa2
    else:
        c0, c1, c2 = o0 - k[3], o1 - k[4], o2 - k[5]
    bb = d0 * c0 + d1 * c1 + d2 * c2
    cc = c0 * c0 + c1 * c1 + c2 * c2 - r * r
    hh = bb * bb - cc
    if hh > 0.0:
        t = -bb - math.sqrt(hh)
        if T_MIN < t < tmax:
            return t
    return math.inf


@nb.njit(cache=True, fastmath=_FM, inline="always")
def _patch_root(h00: float, h10: float, h01: float, h11: float, u0: float, v0: float, du: float, dv: float,
                z0: float, dz: float, smax: float) -> float:
    """Smallest s in [0, smax] where the ray z0 + dz s reaches the bilinear patch (down >= terrain); else inf.

    f(s) = terrain(u0 + du s, v0 + dv s) - (z0 + dz s) = A s^2 + B s + C; the ray is above ground while f > 0.
    """
    a1 = h10 - h00
    a2 = h01 - h00
    k = h00 - h10 - h01 + h11
    A = k * du * dv
    B = a1 * du + a2 * dv + k * (u0 * dv + v0 * du) - dz
    C = h00 + a1 * u0 + a2 * v0 + k * u0 * v0 - z0
    if C <= 0.0:
        return 0.0
    if abs(A) < 1e-12:
        if B < 0.0:
            s = -C / B
            if s <= smax:
                return s
        return math.inf
    disc = B * B - 4.0 * A * C
    if disc < 0.0:
        return math.inf
    sq = math.sqrt(disc)
    q = -0.5 * (B + sq) if B >= 0.0 else -0.5 * (B - sq)
    s1 = q / A
    s2 = C / q if q != 0.0 else math.inf
    lo = min(s1, s2)
    hi = max(s1, s2)
    if 0.0 <= lo <= smax:
        return lo
    if 0.0 <= hi <= smax:
        return hi
    return math.inf


@nb.njit(cache=True, fastmath=_FM, inline="always")
def _terrain_in_block(o0: float, o1: float, o2: float, d0: float, d1: float, d2: float, id0: float, id1: float,
                      ta: float, tb: float, I: int, J: int, bc: int, grid: np.ndarray, n0: float, e0: float,
                      res: float) -> float:
    """Exact first terrain hit t in [ta, tb] within block (I, J), walking its cells; inf if none."""
    ni, nj = grid.shape
    i_lo = I * bc
    i_hi = min(I * bc + bc, ni - 1) - 1
    j_lo = J * bc
    j_hi = min(J * bc + bc, nj - 1) - 1
    pn = o0 + d0 * ta
    pe = o1 + d1 * ta
    inv = 1.0 / res
    i = min(max(int(math.floor((pn - n0) * inv)), i_lo), i_hi)
    j = min(max(int(math.floor((pe - e0) * inv)), j_lo), j_hi)
    if d0 > 0:
        si = 1
        tmi = (n0 + (i + 1) * res - o0) * id0
        tdi = res * id0
    elif d0 < 0:
        si = -1
        tmi = (n0 + i * res - o0) * id0
        tdi = -res * id0
    else:
        si = 0
        tmi = math.inf
        tdi = math.inf
    if d1 > 0:
        sj = 1
        tmj = (e0 + (j + 1) * res - o1) * id1
        tdj = res * id1
    elif d1 < 0:
        sj = -1
        tmj = (e0 + j * res - o1) * id1
        tdj = -res * id1
    else:
        sj = 0
        tmj = math.inf
        tdj = math.inf
    t = ta
    while True:
        te = min(tmi, tmj, tb)
        h00 = grid[i, j]
        h10 = grid[i + 1, j]
        h01 = grid[i, j + 1]
        h11 = grid[i + 1, j + 1]
        # the patch lies within its corners' range: skip it when the ray stays above the highest corner
        if max(o2 + d2 * t, o2 + d2 * te) >= min(min(h00, h10), min(h01, h11)):
            u0 = (o0 + d0 * t - (n0 + i * res)) * inv
            v0 = (o1 + d1 * t - (e0 + j * res)) * inv
            s = _patch_root(h00, h10, h01, h11, u0, v0, d0 * inv, d1 * inv, o2 + d2 * t, d2, max(te - t, 0.0))
            if s < math.inf:
                return t + s
        if te >= tb:
            return math.inf
        if tmi < tmj:
            i += si
            t = tmi
            tmi += tdi
            if i < i_lo or i > i_hi:
                return math.inf
        else:
            j += sj
            t = tmj
            tmj += tdj
            if j < j_lo or j > j_hi:
                return math.inf


@nb.njit(cache=True, fastmath=_FM, inline="always")
def trace(o0: float, o1: float, o2: float, d0: float, d1: float, d2: float, tmax: float,
          cyl: np.ndarray, sph: np.ndarray, cap: np.ndarray, grid: np.ndarray, n0: float, e0: float, res: float,
          bc: int, bs: float, nbi: int, nbj: int, ter_top: np.ndarray, obj_top: np.ndarray, obj_bot: np.ndarray,
          cell_start: np.ndarray, items: np.ndarray, global_top: float) -> tuple[float, int, int]:
    """(t [m], kind, index) of the nearest hit of the unit ray o + t d; kind 0 (sky) when nothing is hit."""
    # clip to the block grid's horizontal box
    t0 = T_MIN
    t1 = tmax
    n_hi = n0 + (grid.shape[0] - 1) * res
    e_hi = e0 + (grid.shape[1] - 1) * res
    id0 = 1.0 / d0 if d0 != 0.0 else math.inf
    id1 = 1.0 / d1 if d1 != 0.0 else math.inf
    if abs(d0) < 1e-12:
        if o0 < n0 or o0 > n_hi:
            return math.inf, KIND_SKY, -1
        d0 = 0.0
    else:
        ta = (n0 - o0) * id0
        tb = (n_hi - o0) * id0
        t0 = max(t0, min(ta, tb))
        t1 = min(t1, max(ta, tb))
    if abs(d1) < 1e-12:
        if o1 < e0 or o1 > e_hi:
            return math.inf, KIND_SKY, -1
        d1 = 0.0
    else:
        ta = (e0 - o1) * id1
        tb = (e_hi - o1) * id1
        t0 = max(t0, min(ta, tb))
        t1 = min(t1, max(ta, tb))
    if t0 >= t1:
        return math.inf, KIND_SKY, -1
    ibs = 1.0 / bs
    pn = o0 + d0 * t0
    pe = o1 + d1 * t0
    I = min(max(int(math.floor((pn - n0) * ibs)), 0), nbi - 1)
    J = min(max(int(math.floor((pe - e0) * ibs)), 0), nbj - 1)
    if d0 > 0:
        si = 1
        tmi = (n0 + (I + 1) * bs - o0) * id0
        tdi = bs * id0
    elif d0 < 0:
        si = -1
        tmi = (n0 + I * bs - o0) * id0
        tdi = -bs * id0
    else:
        si = 0
        tmi = math.inf
        tdi = math.inf
    if d1 > 0:
        sj = 1
        tmj = (e0 + (J + 1) * bs - o1) * id1
        tdj = bs * id1
    elif d1 < 0:
        sj = -1
        tmj = (e0 + J * bs - o1) * id1
        tdj = -bs * id1
    else:
        sj = 0
        tmj = math.inf
        tdj = math.inf
    best = t1
    kind = KIND_SKY
    index = -1
    t = t0
    while True:
        te = min(tmi, tmj, t1)
        zin = o2 + d2 * t
        zout = o2 + d2 * te
        zlow = max(zin, zout)  # lowest point of the segment (largest down)
        zhigh = min(zin, zout)
        for lst in range(2):
            if zlow < obj_top[lst, I, J] or zhigh > obj_bot[lst, I, J]:
                continue  # the segment passes above or below everything listed here
            b = lst * nbi * nbj + I * nbj + J
            for q in range(cell_start[b], cell_start[b + 1]):
                code = items[q]
                typ = code & 3
                k = code >> 2
                if typ == 0:
                    th = _hit_cyl(o0, o1, o2, d0, d1, d2, cyl[k], best)
                    if th < best:
                        best = th
                        kind = KIND_CYL
                        index = k
                elif typ == 1:
                    th = _hit_sph(o0, o1, o2, d0, d1, d2, sph[k], best)
                    if th < best:
                        best = th
                        kind = KIND_SPH
                        index = k
                else:
                    th = _hit_cap(o0, o1, o2, d0, d1, d2, cap[k], best)
                    if th < best:
                        best = th
                        kind = KIND_CAP
                        index = k
        tend = min(te, best)
        if tend > t:
            zl = max(zin, o2 + d2 * tend)
            if zl >= ter_top[I, J]:
                th = _terrain_in_block(o0, o1, o2, d0, d1, d2, id0, id1, t, tend, I, J, bc, grid, n0, e0, res)
                if th < best:
                    best = th
                    kind = KIND_TERRAIN
                    index = -1
        if best <= te or te >= t1:
            break
        if d2 < 0.0 and zout < global_top:
            break  # rising and above everything
        if tmi < tmj:
            I += si
            t = tmi
            tmi += tdi
            if I < 0 or I >= nbi:
                break
        else:
            J += sj
            t = tmj
            tmj += tdj
            if J < 0 or J >= nbj:
                break
    if kind == KIND_SKY:
        return math.inf, KIND_SKY, -1
    return best, kind, index


# --------------------------------------------------------------------------- textures
@nb.njit(cache=True, fastmath=_FM, inline="always")
def _hash(ix: int, iy: int, iz: int, seed: int) -> float:
    h = (ix * 374761393 + iy * 668265263 + iz * 1274126177 + seed * 1013904223) & 0xFFFFFFFF
    h = ((h ^ (h >> 13)) * 1274126177) & 0xFFFFFFFF
    h = h ^ (h >> 16)
    return h * 2.3283064365386963e-10


TEX_SIZE = 256  # texels per side of the periodic texture tile
TEX_LEVELS = 6  # blur levels (level l is blurred to about 2^l texels)


def make_texture_stack(seed: int, size: int = TEX_SIZE, levels: int = TEX_LEVELS) -> NDArray[np.float32]:
    """Periodic pink-noise tile in [0, 1], ``[levels, size, size]`` float32, level l low-passed to ~2^l texels.

    Sampled at world coordinates by the shader, so texture is fixed to surfaces; the blurred levels
    stand in for mip-maps (far surfaces pick a level matching their pixel footprint, no aliasing).
    """
    if size < 2 or size & (size - 1):
        raise ValueError(f"texture size must be a power of two, got {size}")
    rng = np.random.default_rng(seed)
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size)
    fr = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
    fr[0, 0] = 1.0
    spec = np.fft.fft2(white) / fr ** 0.6  # between white and 1/f: contrast at every scale
    spec[0, 0] = 0.0
    out = np.empty((levels, size, size), dtype=np.float32)
    for lv in range(levels):
        sigma = 0.0 if lv == 0 else 0.5 * 2.0 ** lv  # texels
        img = np.real(np.fft.ifft2(spec * np.exp(-2.0 * (np.pi * sigma * fr) ** 2)))
        if lv == 0:
            scale = 1.0 / (4.0 * img.std())
        out[lv] = np.clip(0.5 + img * scale, 0.0, 1.0)
    return out


@nb.njit(cache=True, fastmath=_FM, inline="always")
def tex(stack: np.ndarray, x: float, y: float, footprint_texels: float) -> float:
    """Bilinear sample of the periodic tile at texel coordinates (x, y), level chosen by the footprint."""
    lv = 0
    f = footprint_texels
    while f > 1.0 and lv < stack.shape[0] - 1:
        f *= 0.5
        lv += 1
    S = stack.shape[1]
    fx = math.floor(x)
    fy = math.floor(y)
    u = x - fx
    v = y - fy
    msk = S - 1  # S is a power of two, so & wraps negative coordinates too
    ix = int(fx) & msk
    iy = int(fy) & msk
    ix1 = (ix + 1) & msk
    iy1 = (iy + 1) & msk
    a = stack[lv, iy, ix]
    b = stack[lv, iy, ix1]
    c = stack[lv, iy1, ix]
    d = stack[lv, iy1, ix1]
    return (a + (b - a) * u) * (1.0 - v) + (c + (d - c) * u) * v


# --------------------------------------------------------------------------- shading


@nb.njit(cache=True, fastmath=_FM, inline="always")
def _seg_d2(pn: float, pe: float, an: float, ae: float, bn: float, be: float) -> float:
    dn = bn - an
    de = be - ae
    L2 = dn * dn + de * de
    s = 0.0
    if L2 > 0.0:
        s = min(max(((pn - an) * dn + (pe - ae) * de) / L2, 0.0), 1.0)
    qn = an + s * dn - pn
    qe = ae + s * de - pe
    return math.sqrt(qn * qn + qe * qe)


@nb.njit(cache=True, fastmath=_FM, inline="always")
def _sky(d2: float, horizon: np.ndarray, zenith: np.ndarray) -> tuple[float, float, float]:
    el = -d2
    if el < 0.0:
        return horizon[0] * 0.9, horizon[1] * 0.9, horizon[2] * 0.9
    s = math.sqrt(el)
    return (horizon[0] + (zenith[0] - horizon[0]) * s, horizon[1] + (zenith[1] - horizon[1]) * s,
            horizon[2] + (zenith[2] - horizon[2]) * s)


@nb.njit(cache=True, fastmath=_FM)
def shade(kind: int, k: int, p0: float, p1: float, p2: float, d0: float, d1: float, d2: float,
          footprint_m: float, cyl: np.ndarray,
          sph: np.ndarray, cap: np.ndarray, grid_normals: np.ndarray, n0: float, e0: float, res: float,
          grass: np.ndarray, hole: np.ndarray, ditch: np.ndarray, sun: np.ndarray,
          texs: np.ndarray) -> tuple[float, float, float, int]:
    """Lit RGB in [0, 1] (before exposure) and the label of a hit at p, textures fixed to the surface.

    ``footprint_m``: size of one pixel at the hit's depth [m]; divided by the square root of the
    incidence cosine (the geometric mean of the footprint's axes) it selects the texture level.
    """
    if kind == KIND_TERRAIN:
        ni, nj = grid_normals.shape[0], grid_normals.shape[1]
        fu = min(max((p0 - n0) / res, 0.0), ni - 1.000001)
        fv = min(max((p1 - e0) / res, 0.0), nj - 1.000001)
        i = int(fu)
        j = int(fv)
        u = fu - i
        v = fv - j
        w00 = (1 - u) * (1 - v)
        w10 = u * (1 - v)
        w01 = (1 - u) * v
        w11 = u * v
        nx = (w00 * grid_normals[i, j, 0] + w10 * grid_normals[i + 1, j, 0] + w01 * grid_normals[i, j + 1, 0]
              + w11 * grid_normals[i + 1, j + 1, 0])
        ny = (w00 * grid_normals[i, j, 1] + w10 * grid_normals[i + 1, j, 1] + w01 * grid_normals[i, j + 1, 1]
              + w11 * grid_normals[i + 1, j + 1, 1])
        nz = (w00 * grid_normals[i, j, 2] + w10 * grid_normals[i + 1, j, 2] + w01 * grid_normals[i, j + 1, 2]
              + w11 * grid_normals[i + 1, j + 1, 2])
        fp = footprint_m / math.sqrt(max(abs(nx * d0 + ny * d1 + nz * d2), 0.02))
        label = LABEL_GROUND
        for q in range(grass.shape[0]):
            if (p0 - grass[q, 0]) ** 2 + (p1 - grass[q, 1]) ** 2 <= grass[q, 2] ** 2:
                label = LABEL_GRASS
        for q in range(hole.shape[0]):
            if (p0 - hole[q, 0]) ** 2 + (p1 - hole[q, 1]) ** 2 < hole[q, 2] ** 2:
                label = LABEL_HOLE
        for q in range(ditch.shape[0]):
            if _seg_d2(p0, p1, ditch[q, 0], ditch[q, 1], ditch[q, 2], ditch[q, 3]) < ditch[q, 4]:
                label = LABEL_HOLE
        # soil / litter patches (texel 0.25 m) and detail (texel 0.025 m) on (north, east)
        m = tex(texs, p0 * 4.0 + 91.0, p1 * 4.0 + 17.0, fp * 4.0)
        if label == LABEL_GRASS:
            dt = tex(texs, p0 * 60.0, p1 * 15.0, fp * 60.0)
            det = 0.3 + 1.4 * dt
            r, gg, b = 0.30 * det, 0.45 * det, 0.16 * det
        else:
            dt = tex(texs, p0 * 40.0, p1 * 40.0, fp * 40.0)
            det = 0.25 + 1.5 * dt
            if label == LABEL_HOLE:
                r, gg, b = 0.24 * det, 0.19 * det, 0.14 * det
            else:
                mm = min(max(2.0 * m - 0.5, 0.0), 1.0)
                r = (0.44 * (1 - mm) + 0.30 * mm) * det
                gg = (0.36 * (1 - mm) + 0.35 * mm) * det
                b = (0.25 * (1 - mm) + 0.17 * mm) * det
    elif kind == KIND_CYL:
        c = cyl[k]
        nx = (p0 - c[0]) / c[2]
        ny = (p1 - c[1]) / c[2]
        nz = 0.0
        if p2 < c[3] + 1e-6 and nx * nx + ny * ny < 0.98:
            nx, ny, nz = 0.0, 0.0, -1.0
        fp = footprint_m / math.sqrt(max(abs(nx * d0 + ny * d1 + nz * d2), 0.02))
        # bark: ridges along the trunk, on (arc length around the axis, height), fixed to the trunk
        arc = math.atan2(ny, nx) * c[2]
        dt = tex(texs, arc * 80.0 + 37.0 * k, p2 * 8.0, fp * 80.0)
        det = 0.2 + 1.6 * dt
        r, gg, b = 0.30 * det, 0.22 * det, 0.15 * det
        label = LABEL_TRUNK
    elif kind == KIND_SPH:
        sp = sph[k]
        nx = (p0 - sp[0]) / (sp[3] * sp[3])
        ny = (p1 - sp[1]) / (sp[3] * sp[3])
        nz = (p2 - sp[2]) / (sp[4] * sp[4])
        ln = math.sqrt(nx * nx + ny * ny + nz * nz)
        nx /= ln
        ny /= ln
        nz /= ln
        fp = footprint_m / math.sqrt(max(abs(nx * d0 + ny * d1 + nz * d2), 0.02))
        label = int(sp[5])
        # project on the plane facing the dominant normal axis
        ax, ay, az = abs(nx), abs(ny), abs(nz)
        if az >= ax and az >= ay:
            s0, s1 = p0, p1
        elif ax >= ay:
            s0, s1 = p1, p2
        else:
            s0, s1 = p0, p2
        if label == 3:  # canopy: leafy clumps
            dt = tex(texs, s0 * 20.0 + 5.0, s1 * 20.0 + 71.0, fp * 20.0)
            det = 0.2 + 1.6 * dt
            r, gg, b = 0.15 * det, 0.30 * det, 0.11 * det
        else:  # rock
            dt = tex(texs, s0 * 30.0 + 53.0, s1 * 30.0 + 11.0, fp * 30.0)
            det = 0.35 + 1.3 * dt
            r, gg, b = 0.50 * det, 0.49 * det, 0.46 * det
    else:
        c = cap[k]
        ba0 = c[3] - c[0]
        ba1 = c[4] - c[1]
        ba2 = c[5] - c[2]
        L2 = ba0 * ba0 + ba1 * ba1 + ba2 * ba2
        sp_ = min(max(((p0 - c[0]) * ba0 + (p1 - c[1]) * ba1 + (p2 - c[2]) * ba2) / L2, 0.0), 1.0)
        nx = (p0 - c[0] - sp_ * ba0) / c[6]
        ny = (p1 - c[1] - sp_ * ba1) / c[6]
        nz = (p2 - c[2] - sp_ * ba2) / c[6]
        fp = footprint_m / math.sqrt(max(abs(nx * d0 + ny * d1 + nz * d2), 0.02))
        # along the log x around it (the angle proxied by the normal's down component)
        dt = tex(texs, sp_ * math.sqrt(L2) * 10.0 + 13.0 * k, (nz + nx * 0.5) * c[6] * 60.0, fp * 60.0)
        det = 0.25 + 1.5 * dt
        r, gg, b = 0.36 * det, 0.29 * det, 0.21 * det
        label = LABEL_LOG
    # Lambert with a sun and a sky-dome ambient that is brighter on upward-facing surfaces
    ndl = max(nx * sun[0] + ny * sun[1] + nz * sun[2], 0.0)
    amb = 0.30 + 0.15 * (-nz)
    light = amb + 0.85 * ndl
    return r * light, gg * light, b * light, label


@nb.njit(cache=True, parallel=True, fastmath=_FM)
def render_kernel(rays: np.ndarray, R: np.ndarray, o: np.ndarray, tmax: float, inv_fx: float,
                  cyl: np.ndarray, sph: np.ndarray, cap: np.ndarray, grid: np.ndarray, grid_normals: np.ndarray,
                  n0: float, e0: float, res: float, grass: np.ndarray, hole: np.ndarray, ditch: np.ndarray,
                  bc: int, bs: float, nbi: int, nbj: int, ter_top: np.ndarray, obj_top: np.ndarray,
                  obj_bot: np.ndarray, cell_start: np.ndarray, items: np.ndarray, global_top: float,
                  sun: np.ndarray, horizon: np.ndarray, zenith: np.ndarray, fog_m: float, texs: np.ndarray,
                  weight: float, accumulate: bool, write_geometry: bool, row_order: np.ndarray,
                  out_rgb: np.ndarray, out_depth: np.ndarray, out_label: np.ndarray,
                  write_final: bool, gain: float, noise_sigma: float, noise_seed: int, out_bgr: np.ndarray) -> None:
    """Trace every pixel: radiance into ``out_rgb`` (RGB, [H, W, 3], += weight * value when ``accumulate``),
    z-depth [m] (NaN for sky) and labels when ``write_geometry``; with ``write_final`` also the sensor
    image ``out_bgr`` (BGR uint8) from the (accumulated) radiance through :func:`_to_dn`.

    ``rays`` ``[H, W, 2]``: normalised camera coordinates (x/z, y/z) of each pixel (distortion removed).
    ``row_order`` ``[H]``: a permutation of the rows; interleaving them balances the threads' work
    (rays above the horizon cost more than rays into the ground).
    """
    H = rays.shape[0]
    W = rays.shape[1]
    nan = np.float32(np.nan)
    for ir in nb.prange(H):
        row = row_order[ir]
        for col in range(W):
            x = rays[row, col, 0]
            y = rays[row, col, 1]
            # world direction of the camera ray (x, y, 1)
            w0 = R[0, 0] * x + R[0, 1] * y + R[0, 2]
            w1 = R[1, 0] * x + R[1, 1] * y + R[1, 2]
            w2 = R[2, 0] * x + R[2, 1] * y + R[2, 2]
            nrm = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
            inrm = 1.0 / nrm
            d0 = w0 * inrm
            d1 = w1 * inrm
            d2 = w2 * inrm
            t, kind, k = trace(o[0], o[1], o[2], d0, d1, d2, tmax, cyl, sph, cap, grid, n0, e0, res, bc, bs,
                               nbi, nbj, ter_top, obj_top, obj_bot, cell_start, items, global_top)
            if kind == KIND_SKY:
                r, g, b = _sky(d2, horizon, zenith)
                lab = LABEL_SKY
                z = nan
            else:
                z = t * inrm
                p0 = o[0] + d0 * t
                p1 = o[1] + d1 * t
                p2 = o[2] + d2 * t
                r, g, b, lab = shade(kind, k, p0, p1, p2, d0, d1, d2, z * inv_fx, cyl, sph, cap, grid_normals,
                                     n0, e0, res,
                                     grass, hole, ditch, sun, texs)
                # aerial perspective towards the horizon colour
                f = 1.0 - math.exp(-t / fog_m)
                r += (horizon[0] - r) * f
                g += (horizon[1] - g) * f
                b += (horizon[2] - b) * f
            if accumulate:
                r = out_rgb[row, col, 0] + weight * r
                g = out_rgb[row, col, 1] + weight * g
                b = out_rgb[row, col, 2] + weight * b
            out_rgb[row, col, 0] = r
            out_rgb[row, col, 1] = g
            out_rgb[row, col, 2] = b
            if write_geometry:
                out_depth[row, col] = z
                out_label[row, col] = lab
            if write_final:
                out_bgr[row, col, 0] = _to_dn(b, gain, noise_sigma, (row * W + col) * 3, noise_seed)
                out_bgr[row, col, 1] = _to_dn(g, gain, noise_sigma, (row * W + col) * 3 + 1, noise_seed)
                out_bgr[row, col, 2] = _to_dn(r, gain, noise_sigma, (row * W + col) * 3 + 2, noise_seed)


_NOISE_NORM = 1.0 / math.sqrt(4.0 * 65535.0 / 12.0)  # 1 / std of a sum of four uniform bytes


@nb.njit(cache=True, fastmath=_FM, inline="always")
def _to_dn(v: float, gain: float, noise_sigma: float, index: int, seed: int) -> np.uint8:
    """Digital number of radiance ``v``: clip(255 gain v + noise); noise ~ N(0, sigma^2) approximately.

    The four bytes of one hash are four U(0, 256) draws; their sum minus 510 has variance 4 * 65535 / 12.
    """
    x = 255.0 * gain * v
    if noise_sigma > 0.0:
        hb = int(_hash(index, 1, 0, seed) * 4294967296.0)
        nsum = (hb & 255) + ((hb >> 8) & 255) + ((hb >> 16) & 255) + ((hb >> 24) & 255) - 510.0
        x += noise_sigma * nsum * _NOISE_NORM
    x = min(max(x + 0.5, 0.0), 255.0)
    return np.uint8(x)
