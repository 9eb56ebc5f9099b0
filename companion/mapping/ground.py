"""Ground segmentation of one frame's cloud: robust lowest surface per cell, slope-limited and smoothed.

Per map cell the frame's points give a robust lowest and highest elevation (second-lowest /
second-highest once a cell has three points, so one stray point does not move them; their mean when
their scatter is what their height sigmas explain, i.e. one surface seen through noise). The ground is
the lower envelope of the lowest surface under a slope limit: ``g(c) = min(low(c), min_n g(n) + d(c, n)
tan(slope_limit))``, computed with two chamfer passes. On the top of a box, where the ground itself is
not seen, this puts the ground at the neighbouring ground plus at most the slope limit, so the box
stands out; on real slopes below the limit it follows the terrain. Points more than
``obstacle_threshold_m`` above their cell's ground are obstacles.

Also here: *hidden ground*, the negative-obstacle cue from missing observations. Marching rays out
from the camera over the frame's observed cells, a run of unobserved cells that starts after observed
*ground* (not after an obstacle, which would explain it as a shadow) and ends at an observed cell is
ground that should have been visible but was not (a ditch, a drop-off, a hole) when it is longer than
both a minimum and a multiple of the spacing at which the camera samples the ground at that range.
How it was hidden says what it can be: the ray that grazed the last observed ground before the gap
descends at some angle, and ground that falls away no faster than that stays in view. Under a ray
steeper than the vehicle's slope limit (``hidden_steep_deg``) the hidden ground drops faster than the
vehicle can drive: ``HIDDEN_STEEP``, a negative obstacle. Under a shallower ray (a low camera looking
over a crest: at 4 m a 0.5 m high camera's ray falls 7 deg) it may as well be a valley it can drive
through: ``HIDDEN_SHALLOW``, a warning until the ground is seen or the ray over it turns steep.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from companion.mapping.cloud import PointCloud
from companion.mapping.grid import GridSpec

log = logging.getLogger(__name__)

LABEL_NONE = 0
LABEL_GROUND = 1
LABEL_OBSTACLE = 2
HIDDEN_SHALLOW = 1  # hidden ground under a grazing ray no steeper than the slope limit (see the module doc)
HIDDEN_STEEP = 2  # hidden under a steeper ray: a drop the vehicle cannot drive


@dataclass(frozen=True, eq=False)
class FrameCells:
    """One frame's cloud binned on a grid; arrays are ``[size, size]``; elevations [m] (= -down).

    ``count`` points per cell; ``low``/``high`` robust lowest/highest elevation (NaN where empty);
    ``sigma`` mean 1-sigma of the cell's points [m].
    """

    grid: GridSpec
    count: NDArray[np.int32]
    low: NDArray[np.float32]
    high: NDArray[np.float32]
    sigma: NDArray[np.float32]


@dataclass(frozen=True, eq=False)
class GroundSegmentation:
    """Ground elevation [m] per observed cell (NaN elsewhere), obstacle-height above it, and labels.

    ``label``: 0 unobserved, 1 ground, 2 obstacle (int8 ``[size, size]``); ``hidden``: uint8, ground
    that should have been visible in this frame but was not: 0, ``HIDDEN_SHALLOW`` or ``HIDDEN_STEEP``
    (see the module doc).
    """

    cells: FrameCells
    ground: NDArray[np.float32]
    obstacle_height: NDArray[np.float32]
    label: NDArray[np.int8]
    hidden: NDArray[np.bool_]
    camera_ned_m: NDArray[np.float64]  # the camera centre the frame was seen from (world NED) [m]


@numba.njit(cache=True, nogil=True)
def _bin_kernel(pts, sig, oi, oj, n, res, noise_k):  # pragma: no cover - numba
    count = np.zeros((n, n), dtype=np.int32)
    esum = np.zeros((n, n), dtype=np.float64)
    esq = np.zeros((n, n), dtype=np.float64)
    lo1 = np.full((n, n), np.inf, dtype=np.float32)
    lo2 = np.full((n, n), np.inf, dtype=np.float32)
    hi1 = np.full((n, n), -np.inf, dtype=np.float32)
    hi2 = np.full((n, n), -np.inf, dtype=np.float32)
    ssum = np.zeros((n, n), dtype=np.float32)
    inv = 1.0 / res
    for k in range(pts.shape[0]):
        i = int(math.floor(pts[k, 0] * inv)) - oi
        j = int(math.floor(pts[k, 1] * inv)) - oj
        if i < 0 or j < 0 or i >= n or j >= n:
            continue
        e = -pts[k, 2]
        count[i, j] += 1
        ssum[i, j] += sig[k]
        esum[i, j] += e
        esq[i, j] += e * e
        if e < lo1[i, j]:
            lo2[i, j] = lo1[i, j]
            lo1[i, j] = e
        elif e < lo2[i, j]:
            lo2[i, j] = e
        if e > hi1[i, j]:
            hi2[i, j] = hi1[i, j]
            hi1[i, j] = e
        elif e > hi2[i, j]:
            hi2[i, j] = e
    low = np.full((n, n), np.nan, dtype=np.float32)
    high = np.full((n, n), np.nan, dtype=np.float32)
    sigma = np.full((n, n), np.nan, dtype=np.float32)
    for i in range(n):
        for j in range(n):
            c = count[i, j]
            if c == 0:
                continue
            sigma[i, j] = ssum[i, j] / c
            if c >= 3:
                m = esum[i, j] / c
                sd = math.sqrt(max(esq[i, j] / c - m * m, 0.0))
                if sd <= noise_k * sigma[i, j]:
                    # one surface seen through its points' noise: its height is their mean (the
                    # extremes of noisy samples of flat ground would read as a low obstacle)
                    low[i, j] = m
                    high[i, j] = m
                else:
                    low[i, j] = lo2[i, j]
                    high[i, j] = hi2[i, j]
            else:
                low[i, j] = lo1[i, j]
                high[i, j] = hi1[i, j]
    return count, low, high, sigma


def bin_cloud(cloud: PointCloud, grid: GridSpec, surface_noise_k: float = 1.5) -> FrameCells:
    """Bin ``cloud`` on ``grid``; points outside the grid are dropped.

    A cell of three or more points whose elevations scatter no more than ``surface_noise_k`` times
    their mean height sigma is one surface: ``low`` and ``high`` are then the points' mean.
    """
    count, low, high, sigma = _bin_kernel(
        cloud.points_ned_m, cloud.sigma_m, grid.origin_i, grid.origin_j, grid.size, float(grid.resolution_m),
        float(surface_noise_k))
    return FrameCells(grid, count, low, high, sigma)


@numba.njit(cache=True, nogil=True)
def _envelope_kernel(low, count, d1, d2, smooth, obst_thr, high):  # pragma: no cover - numba
    n0, n1 = low.shape
    g = np.empty((n0, n1), dtype=np.float32)
    for i in range(n0):
        for j in range(n1):
            g[i, j] = low[i, j] if count[i, j] > 0 else np.inf
    # forward chamfer pass
    for i in range(n0):
        for j in range(n1):
            v = g[i, j]
            if i > 0:
                v = min(v, g[i - 1, j] + d1)
                if j > 0:
                    v = min(v, g[i - 1, j - 1] + d2)
                if j < n1 - 1:
                    v = min(v, g[i - 1, j + 1] + d2)
            if j > 0:
                v = min(v, g[i, j - 1] + d1)
            g[i, j] = v
    # backward chamfer pass
    for i in range(n0 - 1, -1, -1):
        for j in range(n1 - 1, -1, -1):
            v = g[i, j]
            if i < n0 - 1:
                v = min(v, g[i + 1, j] + d1)
                if j > 0:
                    v = min(v, g[i + 1, j - 1] + d2)
                if j < n1 - 1:
                    v = min(v, g[i + 1, j + 1] + d2)
            if j < n1 - 1:
                v = min(v, g[i, j + 1] + d1)
            g[i, j] = v
    ground = np.full((n0, n1), np.nan, dtype=np.float32)
    oh = np.full((n0, n1), np.nan, dtype=np.float32)
    label = np.zeros((n0, n1), dtype=np.int8)
    for i in range(n0):
        for j in range(n1):
            if count[i, j] == 0:
                continue
            v = g[i, j]
            if smooth:
                s = 0.0
                m = 0
                for a in range(max(i - 1, 0), min(i + 2, n0)):
                    for b in range(max(j - 1, 0), min(j + 2, n1)):
                        if count[a, b] > 0:
                            s += g[a, b]
                            m += 1
                # the ground never rises above the lowest point seen in the cell
                v = min(s / m, low[i, j])
            ground[i, j] = v
            h = high[i, j] - v
            oh[i, j] = h
            label[i, j] = 2 if h > obst_thr else 1
    return ground, oh, label


@numba.njit(cache=True, nogil=True)
def _hidden_kernel(label, ground, cam_e, ci, cj, cam_h, res, max_range, min_gap, factor, dtheta,
                   tan_steep):  # pragma: no cover - numba
    n0, n1 = label.shape
    hidden = np.zeros((n0, n1), dtype=np.uint8)
    max_cells = int(max_range / res) + 2
    n_rays = int(2.0 * math.pi * max_range / res * 1.5) + 8
    step = 0.5
    gap_i = np.empty(4 * max_cells, dtype=np.int32)
    gap_j = np.empty(4 * max_cells, dtype=np.int32)
    h = max(cam_h, 0.05)
    for r in range(n_rays):
        a = 2.0 * math.pi * r / n_rays
        di = math.cos(a)
        dj = math.sin(a)
        last_i = -1
        last_j = -1
        prev = 0
        ng = 0
        gap_start_m = 0.0
        crest_e = 0.0  # the last observed ground before the gap: elevation, distance
        crest_d = 0.0
        t = 0.0
        while t * res < max_range:
            fi = ci + di * t
            fj = cj + dj * t
            t += step
            i = int(math.floor(fi + 0.5))
            j = int(math.floor(fj + 0.5))
            if i == last_i and j == last_j:
                continue
            last_i = i
            last_j = j
            if i < 0 or j < 0 or i >= n0 or j >= n1:
                break
            lab = label[i, j]
            if lab == 0:
                if prev != 0:
                    if ng == 0:
                        gap_start_m = t * res
                    if ng < gap_i.shape[0]:
                        gap_i[ng] = i
                        gap_j[ng] = j
                        ng += 1
                continue
            if ng > 0 and prev == 1:
                gap_len = t * res - gap_start_m
                d = gap_start_m
                spacing = (d * d + h * h) / h * dtheta
                if gap_len > min_gap and gap_len > factor * spacing:
                    code = HIDDEN_STEEP if cam_e - crest_e > tan_steep * max(crest_d, 0.5 * res) else HIDDEN_SHALLOW
                    for k in range(ng):
                        if hidden[gap_i[k], gap_j[k]] < code:
                            hidden[gap_i[k], gap_j[k]] = code
            ng = 0
            prev = lab
            if lab == 1:
                crest_e = ground[i, j]
                crest_d = t * res
    return hidden


def hidden_ground_range_m(width_m: float, camera_height_m: float, row_step_rad: float, min_gap_m: float,
                          spacing_factor: float, edge_loss_rad: float = 0.0) -> float:
    """How far ahead [m] the hidden-ground rule first flags a ditch (or hole) ``width_m`` across.

    Seen from a horizontal distance ``d`` by a camera ``camera_height_m`` above the ground, a ditch
    deeper than ``width_m x h / d`` hides its whole width, an angle of about ``width_m h / (d^2 + h^2)``;
    the depth's edge blur and the edge mask take ``edge_loss_rad`` of it at the lip. The rule flags a
    gap longer than both ``min_gap_m`` and ``spacing_factor`` x the ground sample spacing
    ``(d^2 + h^2) / h x row_step_rad`` (``row_step_rad``: the angle between sampled pixel rows), i.e.
    an angle over ``spacing_factor x row_step_rad``. Solving for ``d``:
    ``sqrt(width h / (factor row_step + edge_loss) - h^2)``; 0 when the ditch is no wider than
    ``min_gap_m``.
    """
    if width_m <= min_gap_m or row_step_rad <= 0 or spacing_factor <= 0:
        return 0.0
    h = max(camera_height_m, 0.05)
    return math.sqrt(max(width_m * h / (spacing_factor * row_step_rad + max(edge_loss_rad, 0.0)) - h * h, 0.0))


@numba.njit(cache=True, nogil=True)
def _below_kernel(pts, ground, oi, oj, res, overhead):  # pragma: no cover - numba
    """Per cell: count and robust highest elevation of the points below ground + overhead."""
    n = ground.shape[0]
    cnt = np.zeros((n, n), dtype=np.int32)
    hi1 = np.full((n, n), -np.inf, dtype=np.float32)
    hi2 = np.full((n, n), -np.inf, dtype=np.float32)
    for k in range(pts.shape[0]):
        i = int(math.floor(pts[k, 0] / res)) - oi
        j = int(math.floor(pts[k, 1] / res)) - oj
        if i < 0 or j < 0 or i >= n or j >= n:
            continue
        g = ground[i, j]
        e = -pts[k, 2]
        if not (g == g) or e > g + overhead:
            continue
        cnt[i, j] += 1
        if e > hi1[i, j]:
            hi2[i, j] = hi1[i, j]
            hi1[i, j] = e
        elif e > hi2[i, j]:
            hi2[i, j] = e
    high = np.full((n, n), np.nan, dtype=np.float32)
    for i in range(n):
        for j in range(n):
            if cnt[i, j] >= 3:
                high[i, j] = hi2[i, j]
            elif cnt[i, j] > 0:
                high[i, j] = hi1[i, j]
    return cnt, high


def camera_height_above_ground(cloud: PointCloud, seg_ground: NDArray, label: NDArray, grid: GridSpec) -> float:
    """Camera elevation minus the median observed ground within 3 m of it [m]; NaN without ground."""
    cam_e = -float(cloud.camera_ned_m[2])
    ci, cj = grid.frac_cell_of(float(cloud.camera_ned_m[0]), float(cloud.camera_ned_m[1]))
    r = int(math.ceil(3.0 / grid.resolution_m))
    i0, i1 = max(int(ci) - r, 0), min(int(ci) + r + 1, grid.size)
    j0, j1 = max(int(cj) - r, 0), min(int(cj) + r + 1, grid.size)
    win = seg_ground[i0:i1, j0:j1][label[i0:i1, j0:j1] == LABEL_GROUND] if i1 > i0 and j1 > j0 else np.empty(0)
    if win.size == 0:
        allg = seg_ground[label == LABEL_GROUND]
        if allg.size == 0:
            return float("nan")
        return cam_e - float(np.median(allg))
    return cam_e - float(np.median(win))


def segment_ground(
    cloud: PointCloud,
    grid: GridSpec,
    slope_limit_deg: float = 35.0,
    obstacle_threshold_m: float = 0.12,
    smoothing: bool = True,
    hidden_range_m: float = 10.0,
    hidden_min_gap_m: float = 0.5,
    hidden_spacing_factor: float = 3.0,
    overhead_m: float = math.inf,
    hidden_steep_deg: float = 20.0,
) -> GroundSegmentation:
    """Split one frame's cloud into ground and obstacle cells on ``grid`` (see the module doc).

    Points more than ``overhead_m`` above their cell's ground (canopies over a rover) are dropped:
    a cell seen only overhead counts as unobserved in this frame. ``hidden_steep_deg``: the vehicle's
    slope limit, which tells a hidden drop it cannot drive from hidden ground it may.
    """
    cells = bin_cloud(cloud, grid)
    res = float(grid.resolution_m)
    tan_s = math.tan(math.radians(slope_limit_deg))
    ground, oh, label = _envelope_kernel(
        cells.low, cells.count, np.float32(res * tan_s), np.float32(res * math.sqrt(2.0) * tan_s),
        bool(smoothing), np.float32(obstacle_threshold_m), cells.high)
    if math.isfinite(overhead_m):
        cnt, high = _below_kernel(cloud.points_ned_m, ground, grid.origin_i, grid.origin_j, res, float(overhead_m))
        seen = cnt > 0
        ground = np.where(seen, ground, np.float32(np.nan)).astype(np.float32)
        oh = (high - ground).astype(np.float32)
        label = np.where(seen, np.where(oh > obstacle_threshold_m, LABEL_OBSTACLE, LABEL_GROUND), 0).astype(np.int8)
        cells = FrameCells(grid, cnt, cells.low, high, cells.sigma)
    if hidden_range_m > 0 and len(cloud) > 0:
        cam_h = camera_height_above_ground(cloud, ground, label, grid)
        ci, cj = grid.frac_cell_of(float(cloud.camera_ned_m[0]), float(cloud.camera_ned_m[1]))
        if np.isfinite(cam_h) and cam_h > 0:
            hidden = _hidden_kernel(label, ground, -float(cloud.camera_ned_m[2]), float(ci), float(cj),
                                    float(cam_h), res, float(hidden_range_m), float(hidden_min_gap_m),
                                    float(hidden_spacing_factor), float(cloud.stride_px / cloud.fy_px),
                                    math.tan(math.radians(hidden_steep_deg)))
        else:
            hidden = np.zeros(label.shape, dtype=np.uint8)
    else:
        hidden = np.zeros(label.shape, dtype=np.uint8)
    return GroundSegmentation(cells, ground, oh, label, hidden, np.asarray(cloud.camera_ned_m, dtype=np.float64))


@numba.njit(cache=True, nogil=True)
def _label_points_kernel(pts, ground, oi, oj, res, thr):  # pragma: no cover - numba
    n = ground.shape[0]
    out = np.zeros(pts.shape[0], dtype=np.bool_)
    for k in range(pts.shape[0]):
        i = int(math.floor(pts[k, 0] / res)) - oi
        j = int(math.floor(pts[k, 1] / res)) - oj
        if i < 0 or j < 0 or i >= n or j >= n:
            continue
        g = ground[i, j]
        if g == g and -pts[k, 2] - g > thr:
            out[k] = True
    return out


def obstacle_points(cloud: PointCloud, seg: GroundSegmentation, obstacle_threshold_m: float = 0.12) -> NDArray[np.bool_]:
    """Per point ``[N]``: True where the point is more than the threshold above its cell's ground."""
    g = seg.cells.grid
    return _label_points_kernel(cloud.points_ned_m, seg.ground, g.origin_i, g.origin_j, float(g.resolution_m),
                                float(obstacle_threshold_m))
