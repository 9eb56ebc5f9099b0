"""A* on an 8-connected costmap (numba), line-of-sight shortcutting and a turning-radius check.

Costs are per metre and >= 1 (``inf`` = blocked), as :class:`~companion.mapping.costmap.Costmap`
gives them. Moving between neighbouring cells a -> b costs ``|ab| x (cost[a] + cost[b]) / 2`` with
``|ab|`` = 1 or sqrt(2) cells x resolution; a diagonal move is allowed only when both cells it cuts
past are free (no squeezing between diagonal obstacles). The heuristic is the octile distance times
the smallest cost in the map, which keeps it admissible and consistent, so the path is optimal.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from companion.errors import PlanningError

log = logging.getLogger(__name__)

_SQRT2 = math.sqrt(2.0)


@numba.njit(cache=True, nogil=True)
def _heap_push(hf, hi, n, f, idx):  # pragma: no cover - numba
    k = n
    hf[k] = f
    hi[k] = idx
    while k > 0:
        p = (k - 1) >> 1
        if hf[p] <= hf[k]:
            break
        hf[p], hf[k] = hf[k], hf[p]
        hi[p], hi[k] = hi[k], hi[p]
        k = p
    return n + 1


@numba.njit(cache=True, nogil=True)
def _heap_pop(hf, hi, n):  # pragma: no cover - numba
    f = hf[0]
    idx = hi[0]
    n -= 1
    hf[0] = hf[n]
    hi[0] = hi[n]
    k = 0
    while True:
        l = 2 * k + 1
        if l >= n:
            break
        r = l + 1
        c = l
        if r < n and hf[r] < hf[l]:
            c = r
        if hf[k] <= hf[c]:
            break
        hf[c], hf[k] = hf[k], hf[c]
        hi[c], hi[k] = hi[k], hi[c]
        k = c
    return f, idx, n


@numba.njit(cache=True, nogil=True)
def _astar_kernel(cost, si, sj, gi, gj, res, exits):  # pragma: no cover - numba
    # exits: the goal (gi, gj: fractional cell coordinates) lies beyond the map; every free border
    # cell is an exit whose rest of the way is the straight line to the goal at the map's least cost
    n0, n1 = cost.shape
    # padded copy with a blocked border: neighbours need no bounds checks
    w = n1 + 2
    N = (n0 + 2) * w
    c = np.full(N, np.inf)
    cmin = np.inf
    for a in range(n0):
        for b in range(n1):
            v = cost[a, b]
            c[(a + 1) * w + b + 1] = v
            if v < cmin:
                cmin = v
    if not (cmin > 0.0) or cmin == np.inf:
        cmin = 0.0
    g = np.full(N, np.inf)
    parent = np.full(N, -1, dtype=np.int64)
    closed = np.zeros(N, dtype=np.bool_)
    # the open list grows on demand (at most 8 pushes per cell); most searches need far less
    cap = n0 * n1 + 16
    hf = np.empty(cap)
    hi = np.empty(cap, dtype=np.int64)
    # neighbour offsets: 4 straight then 4 diagonal; for a diagonal the two straight cells it passes
    off = np.array([-w, w, -1, 1, -w - 1, -w + 1, w - 1, w + 1])
    side_a = np.array([0, 0, 0, 0, -w, -w, w, w])
    side_b = np.array([0, 0, 0, 0, -1, 1, -1, 1])
    s = (si + 1) * w + sj + 1
    gi1 = gi + 1.0
    gj1 = gj + 1.0
    goal = -1 if exits else int(round(gi1)) * w + int(round(gj1))
    rs = res
    rd = 1.4142135623730951 * res
    hk = res * cmin
    best = np.inf  # exits: the cheapest way out found so far (in-map cost + straight rest)
    g[s] = 0.0
    n = 0
    n = _heap_push(hf, hi, n, 0.0, s)
    while n > 0:
        f, u, n = _heap_pop(hf, hi, n)
        if closed[u]:
            continue
        if exits and f >= best:
            break  # the heuristic is consistent: nothing still open can leave more cheaply
        closed[u] = True
        if u == goal:
            break
        if exits:
            ui = u // w
            uj = u - ui * w
            if ui == 1 or ui == n0 or uj == 1 or uj == n1:
                rest = math.sqrt((ui - gi1) ** 2 + (uj - gj1) ** 2) * hk
                if g[u] + rest < best:
                    best = g[u] + rest
                    goal = u
        cu = c[u]
        gu = g[u]
        for k in range(8):
            v = u + off[k]
            cv = c[v]
            if cv == np.inf or closed[v]:
                continue
            if k >= 4:
                if c[u + side_a[k]] == np.inf or c[u + side_b[k]] == np.inf:
                    continue
                nd = gu + rd * 0.5 * (cu + cv)
            else:
                nd = gu + rs * 0.5 * (cu + cv)
            if nd < g[v]:
                g[v] = nd
                parent[v] = u
                vi = v // w
                vj = v - vi * w
                ai = abs(vi - gi1)
                aj = abs(vj - gj1)
                if exits:  # straight line: the exits' rest is one, so octile would overestimate
                    h = math.sqrt(ai * ai + aj * aj) * hk
                elif ai > aj:
                    h = (ai + 0.41421356237309515 * aj) * hk
                else:
                    h = (aj + 0.41421356237309515 * ai) * hk
                if n >= cap:
                    cap *= 2
                    hf2 = np.empty(cap)
                    hi2 = np.empty(cap, dtype=np.int64)
                    hf2[:n] = hf[:n]
                    hi2[:n] = hi[:n]
                    hf = hf2
                    hi = hi2
                n = _heap_push(hf, hi, n, nd + h, v)
    if goal < 0 or not closed[goal]:
        return np.empty(0, dtype=np.int64), np.inf
    m = 0
    v = goal
    while v != -1:
        m += 1
        v = parent[v]
    out = np.empty(m, dtype=np.int64)
    v = goal
    for k in range(m - 1, -1, -1):
        vi = v // w
        out[k] = (vi - 1) * n1 + (v - vi * w - 1)
        v = parent[v]
    return out, g[goal]


@dataclass(frozen=True, eq=False)
class GridPath:
    """Cells ``[N, 2]`` (i, j) from start to goal inclusive, and the path's cost (cost x metres)."""

    cells: NDArray[np.int64]
    cost: float


def _check_query(cost: NDArray, start: tuple[int, int], goal: tuple[int, int]) -> None:
    if cost.ndim != 2 or cost.dtype.kind != "f":
        raise PlanningError(f"costmap must be a float [H, W] array, got {cost.dtype} {cost.shape}")
    if np.any(np.isnan(cost)):
        raise PlanningError("costmap contains NaN; blocked cells must be +inf")
    finite = cost[np.isfinite(cost)]
    if finite.size and finite.min() < 0:
        raise PlanningError(f"costs must be >= 0, found {finite.min()}")
    for name, (i, j) in (("start", start), ("goal", goal)):
        if not (0 <= i < cost.shape[0] and 0 <= j < cost.shape[1]):
            raise PlanningError(f"{name} cell ({i}, {j}) is outside the {cost.shape[0]}x{cost.shape[1]} costmap")
        if not np.isfinite(cost[i, j]):
            raise PlanningError(f"{name} cell ({i}, {j}) is blocked")


def astar(cost: NDArray, start: tuple[int, int], goal: tuple[int, int], resolution_m: float = 1.0) -> GridPath | None:
    """Optimal 8-connected path from ``start`` to ``goal`` cells, or None when none exists.

    Raises :class:`PlanningError` for an invalid query: a malformed costmap, or a start/goal cell that is
    outside it or blocked (the planner escapes such cells before calling this).
    """
    c = np.ascontiguousarray(cost, dtype=np.float64)
    _check_query(c, start, goal)
    idx, total = _astar_kernel(c, int(start[0]), int(start[1]), float(goal[0]), float(goal[1]), float(resolution_m),
                               False)
    if idx.size == 0:
        return None
    cells = np.stack(np.divmod(idx, c.shape[1]), axis=1)
    return GridPath(cells, float(total))


def astar_to_beyond(cost: NDArray, start: tuple[int, int], goal_ij: tuple[float, float],
                    resolution_m: float = 1.0) -> GridPath | None:
    """Optimal path from ``start`` towards a goal *beyond* the map (fractional cell coordinates
    ``goal_ij`` outside it), or None when no border cell can be reached.

    Every free border cell is an exit, whose rest of the way is the straight line to the goal at the
    map's least cost per metre (what is beyond the map is unknown: the cheapest it could be). The
    path ends at the exit minimising in-map cost + rest, so the route round an obstacle is chosen by
    where it leads, not by which side is shorter to one fixed point on the edge. ``cost`` of the
    result is the in-map part. The heuristic (straight line at the least cost) stays consistent, so
    the result is optimal for that objective.
    """
    c = np.ascontiguousarray(cost, dtype=np.float64)
    gi, gj = float(goal_ij[0]), float(goal_ij[1])
    # cell k spans fractional coordinates [k - 0.5, k + 0.5) (GridSpec.frac_cell_of: centres at integers)
    if -0.5 <= gi < c.shape[0] - 0.5 and -0.5 <= gj < c.shape[1] - 0.5:
        raise PlanningError(f"goal cell ({gi:.1f}, {gj:.1f}) lies inside the map: use astar")
    i, j = int(start[0]), int(start[1])
    _check_query(c, (i, j), (i, j))
    idx, total = _astar_kernel(c, i, j, gi, gj, float(resolution_m), True)
    if idx.size == 0:
        return None
    cells = np.stack(np.divmod(idx, c.shape[1]), axis=1)
    return GridPath(cells, float(total))


@numba.njit(cache=True, nogil=True)
def _segment_ok(cost, ai, aj, bi, bj, bound):  # pragma: no cover - numba
    n0, n1 = cost.shape
    L = math.hypot(bi - ai, bj - aj)
    # samples every <= 0.1 cell; a 0.7-cell square around each covers every cell within 0.3 cell of
    # the segment (the square is smaller than a cell, so its four corners name all cells it touches)
    m = int(math.ceil(L / 0.1)) + 1
    for k in range(m + 1):
        t = k / m
        pi = ai + (bi - ai) * t
        pj = aj + (bj - aj) * t
        # the four cells around a small square at the sample: no slipping between diagonal cells
        for oi in (-0.35, 0.35):
            for oj in (-0.35, 0.35):
                i = int(math.floor(pi + oi + 0.5))
                j = int(math.floor(pj + oj + 0.5))
                if i < 0 or j < 0 or i >= n0 or j >= n1:
                    return False
                c = cost[i, j]
                if not (c <= bound):
                    return False
    return True


@numba.njit(cache=True, nogil=True)
def _shortcut_kernel(cost, cells, tol):  # pragma: no cover - numba
    n = cells.shape[0]
    keep = np.zeros(n, dtype=np.int64)
    m = 0
    a = 0
    keep[m] = 0
    m += 1
    pm = np.empty(n)
    while a < n - 1:
        nxt = a + 1
        # running maximum of the path's cell costs from the anchor on
        run = 0.0
        for k in range(a, n):
            c = cost[cells[k, 0], cells[k, 1]]
            if c > run:
                run = c
            pm[k] = run
        b = n - 1
        while b > a + 1:
            if _segment_ok(cost, cells[a, 0], cells[a, 1], cells[b, 0], cells[b, 1], pm[b] + tol):
                nxt = b
                break
            b -= 1
        keep[m] = nxt
        m += 1
        a = nxt
    return keep[:m]


def shortcut(cost: NDArray, cells: NDArray, cost_tolerance: float = 0.05) -> NDArray[np.int64]:
    """Greedy line-of-sight shortcutting of a grid path ``[N, 2]`` -> kept vertices ``[M, 2]`` (M <= N).

    A straight segment replaces a stretch of the path only if every cell within 0.3 cell of it (a
    0.7-cell square swept along it) is free and no costlier than the costliest cell of that stretch
    plus ``cost_tolerance``: the shortcut never enters worse terrain than the path it replaces.
    """
    cells = np.ascontiguousarray(cells, dtype=np.int64)
    if cells.shape[0] <= 2:
        return cells.copy()
    keep = _shortcut_kernel(np.ascontiguousarray(cost, dtype=np.float64), cells, float(cost_tolerance))
    return cells[keep]


@dataclass(frozen=True)
class TurnCheck:
    """``ok`` when every corner admits an arc of at least ``required_m``; ``min_radius_m`` of the worst
    corner (inf for a straight path) at waypoint ``worst_index`` (-1 if none)."""

    ok: bool
    min_radius_m: float
    worst_index: int
    required_m: float


def corner_radii(waypoints: NDArray) -> NDArray[np.float64]:
    """Largest arc radius [m] that fits each vertex of a polyline ``[N, 2]`` -> ``[N]`` (ends: inf).

    At a vertex with turn angle theta the arc tangent to both segments may use at most half of an
    inner segment (the neighbouring corner needs the other half) and all of the first/last one:
    ``R = min(l_in, l_out) / tan(theta / 2)``.
    """
    p = np.asarray(waypoints, dtype=np.float64)
    n = p.shape[0]
    out = np.full(n, np.inf)
    if n < 3:
        return out
    a = p[1:-1] - p[:-2]
    b = p[2:] - p[1:-1]
    la = np.hypot(a[:, 0], a[:, 1])
    lb = np.hypot(b[:, 0], b[:, 1])
    ok = (la > 1e-9) & (lb > 1e-9)
    cos_t = np.clip(np.einsum("ij,ij->i", a, b) / np.maximum(la * lb, 1e-18), -1.0, 1.0)
    theta = np.arccos(cos_t)
    ok &= theta >= 1e-6
    # inner legs are shared between two corners; the first and last belong to one corner only
    la_use = la * 0.5
    la_use[0] = la[0]
    lb_use = lb * 0.5
    lb_use[-1] = lb[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.minimum(la_use, lb_use) / np.tan(0.5 * theta)
    out[1:-1] = np.where(ok, r, np.inf)
    return out


def check_turning_radius(waypoints: NDArray, min_radius_m: float) -> TurnCheck:
    """Whether the polyline ``[N, 2]`` [m] can be driven with turning radius ``min_radius_m``."""
    r = corner_radii(waypoints)
    if r.size == 0 or not np.isfinite(r).any():
        return TurnCheck(True, math.inf, -1, min_radius_m)
    k = int(np.argmin(r))
    return TurnCheck(bool(r[k] >= min_radius_m), float(r[k]), k, min_radius_m)


@numba.njit(cache=True, nogil=True)
def _nearest_free_kernel(cost, ci, cj, max_r):  # pragma: no cover - numba
    n0, n1 = cost.shape
    best = np.inf
    bi = -1
    bj = -1
    for i in range(max(ci - max_r, 0), min(ci + max_r + 1, n0)):
        for j in range(max(cj - max_r, 0), min(cj + max_r + 1, n1)):
            if cost[i, j] < np.inf:
                d = (i - ci) ** 2 + (j - cj) ** 2
                if d < best and d <= max_r * max_r:
                    best = d
                    bi = i
                    bj = j
    return bi, bj


def nearest_free_cell(cost: NDArray, cell: tuple[int, int], max_radius_cells: int) -> tuple[int, int] | None:
    """The free cell nearest to ``cell`` (Euclidean) within ``max_radius_cells``, or None."""
    bi, bj = _nearest_free_kernel(np.ascontiguousarray(cost, dtype=np.float64), int(cell[0]), int(cell[1]),
                                  int(max_radius_cells))
    if bi < 0:
        return None
    return int(bi), int(bj)
