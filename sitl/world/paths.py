"""Reference shortest paths on a fine occupancy grid (the denominator of the SPL metric)."""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

if TYPE_CHECKING:
    from sitl.world.model import World

log = logging.getLogger(__name__)

# 16-neighbourhood: (di, dj, cells that the move's segment crosses and that must be free)
_MOVES: list[tuple[int, int, tuple[tuple[int, int], ...]]] = []
for _di, _dj in [(1, 0), (0, 1), (-1, 0), (0, -1)]:
    _MOVES.append((_di, _dj, ()))
for _di, _dj in [(1, 1), (1, -1), (-1, 1), (-1, -1)]:
    _MOVES.append((_di, _dj, ((_di, 0), (0, _dj))))
for _di, _dj in [(1, 2), (2, 1), (-1, 2), (-2, 1), (1, -2), (2, -1), (-1, -2), (-2, -1)]:
    # a knight move crosses the two cells half-way along it
    a = (int(math.copysign(1, _di)) if abs(_di) == 2 else 0, int(math.copysign(1, _dj)) if abs(_dj) == 2 else 0)
    b = (_di if abs(_di) == 1 else a[0], _dj if abs(_dj) == 1 else a[1])
    _MOVES.append((_di, _dj, (a, b)))


def occupancy_free(world: "World", radius_m: float, resolution_m: float) -> tuple[NDArray[np.bool_], float, float]:
    """Free-cell mask ``[ni, nj]`` over the bounds (cell centres at n0 + i res, e0 + j res) and (n0, e0)."""
    (nmin, emin), (nmax, emax) = world.bounds_ne_m
    ni = int(math.floor((nmax - nmin) / resolution_m)) + 1
    nj = int(math.floor((emax - emin) / resolution_m)) + 1
    nn, ee = np.meshgrid(nmin + resolution_m * np.arange(ni), emin + resolution_m * np.arange(nj), indexing="ij")
    clear = world.clearance_m(nn.ravel(), ee.ravel()).reshape(ni, nj)
    return clear >= radius_m, float(nmin), float(emin)


def grid_shortest_path(world: "World", radius_m: float, resolution_m: float) -> tuple[float, NDArray[np.float64]]:
    """See :meth:`World.shortest_path`."""
    free, n0, e0 = occupancy_free(world, radius_m, resolution_m)
    ni, nj = free.shape
    idx = np.arange(ni * nj).reshape(ni, nj)
    rows, cols, w = [], [], []
    for di, dj, via in _MOVES:
        # source cells (i, j) with destination (i + di, j + dj) inside the grid
        i0, i1 = max(0, -di), ni - max(0, di)
        j0, j1 = max(0, -dj), nj - max(0, dj)
        ok = free[i0:i1, j0:j1] & free[i0 + di:i1 + di, j0 + dj:j1 + dj]
        for vi, vj in via:
            ok &= free[i0 + vi:i1 + vi, j0 + vj:j1 + vj]
        src = idx[i0:i1, j0:j1][ok]
        dst = idx[i0 + di:i1 + di, j0 + dj:j1 + dj][ok]
        rows.append(src)
        cols.append(dst)
        w.append(np.full(src.shape, resolution_m * math.hypot(di, dj)))
    graph = csr_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(ni * nj, ni * nj))

    def cell(p: NDArray[np.float64]) -> tuple[int, int]:
        return (int(np.clip(round((p[0] - n0) / resolution_m), 0, ni - 1)),
                int(np.clip(round((p[1] - e0) / resolution_m), 0, nj - 1)))

    s, t = cell(world.start_ne_m), cell(world.goal_ne_m)
    if not (free[s] and free[t]):
        log.info("no path: start free=%s goal free=%s at radius %.2f m", free[s], free[t], radius_m)
        return math.inf, np.zeros((0, 2))
    dist, pred = dijkstra(graph, directed=True, indices=int(idx[s]), return_predecessors=True)
    d = float(dist[idx[t]])
    if not math.isfinite(d):
        return math.inf, np.zeros((0, 2))
    chain = [int(idx[t])]
    while chain[-1] != int(idx[s]):
        chain.append(int(pred[chain[-1]]))
    ii, jj = np.divmod(np.array(chain[::-1]), nj)
    pts = np.stack([n0 + ii * resolution_m, e0 + jj * resolution_m], axis=1)
    # exact start and goal instead of their cell centres
    pts[0] = world.start_ne_m
    pts[-1] = world.goal_ne_m
    length = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
    return length, pts
