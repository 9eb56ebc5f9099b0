"""The map grid: square cells aligned to the world's north/east axes.

Cell ``(i, j)`` of a grid covers north in ``[(origin_i + i) * res, (origin_i + i + 1) * res)`` and east in
``[(origin_j + j) * res, ...)``: grid indices are world cell indices minus the grid's origin, so every
grid of the same resolution lines up with every other and re-centring is an integer shift.
Heights are elevations (= -down) [m], in the world frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class GridSpec:
    """``size`` x ``size`` cells of ``resolution_m``; ``origin_i/j`` = world cell index of cell (0, 0)."""

    origin_i: int
    origin_j: int
    size: int
    resolution_m: float

    @staticmethod
    def centred(north_m: float, east_m: float, size: int, resolution_m: float) -> "GridSpec":
        """The grid of ``size`` cells whose centre cell holds (north_m, east_m)."""
        ci = math.floor(north_m / resolution_m)
        cj = math.floor(east_m / resolution_m)
        return GridSpec(ci - size // 2, cj - size // 2, size, resolution_m)

    def cell_of(self, north_m: float, east_m: float) -> tuple[int, int]:
        """Grid indices of the cell holding the point; may lie outside ``[0, size)``."""
        return (math.floor(north_m / self.resolution_m) - self.origin_i,
                math.floor(east_m / self.resolution_m) - self.origin_j)

    def contains(self, i: int, j: int) -> bool:
        return 0 <= i < self.size and 0 <= j < self.size

    def centre_ne(self, i: float, j: float) -> tuple[float, float]:
        """World north/east [m] of the centre of cell (i, j) (fractional indices allowed)."""
        return ((self.origin_i + i + 0.5) * self.resolution_m, (self.origin_j + j + 0.5) * self.resolution_m)

    def centres_ne(self, ij: NDArray) -> NDArray[np.float64]:
        """World north/east [m] ``[N, 2]`` of cell centres ``[N, 2]``."""
        ij = np.asarray(ij, dtype=np.float64).reshape(-1, 2)
        return (ij + np.array([self.origin_i, self.origin_j]) + 0.5) * self.resolution_m

    def frac_cell_of(self, north_m: float, east_m: float) -> tuple[float, float]:
        """Fractional grid coordinates (cell centres at integers)."""
        return (north_m / self.resolution_m - self.origin_i - 0.5, east_m / self.resolution_m - self.origin_j - 0.5)


class CellHistory:
    """Which world cells were ever flagged (e.g. blocked in a costmap), over a fixed square of
    ``2 * half_size`` cells around the first grid seen: the record a mission report draws to show
    what the vehicle believed along the way, not only at the end. Cells outside the square are
    dropped. ``mark`` costs one OR over the grid's window.
    """

    def __init__(self, half_size: int = 1024):
        self.half_size = int(half_size)
        self.flags: NDArray[np.bool_] | None = None
        self.origin_i = self.origin_j = 0
        self.resolution_m = 0.0

    def mark(self, grid: GridSpec, flags: NDArray) -> None:
        f = np.asarray(flags, dtype=bool)
        if f.shape != (grid.size, grid.size):
            raise ValueError(f"flags must be [{grid.size}, {grid.size}], got {f.shape}")
        if self.flags is None:
            n = 2 * self.half_size
            self.flags = np.zeros((n, n), bool)
            self.origin_i = grid.origin_i + grid.size // 2 - self.half_size
            self.origin_j = grid.origin_j + grid.size // 2 - self.half_size
            self.resolution_m = grid.resolution_m
        elif grid.resolution_m != self.resolution_m:
            raise ValueError(f"grid resolution {grid.resolution_m} m differs from the history's {self.resolution_m} m")
        n = self.flags.shape[0]
        i0, j0 = grid.origin_i - self.origin_i, grid.origin_j - self.origin_j
        a0, b0 = max(i0, 0), max(j0, 0)
        a1, b1 = min(i0 + grid.size, n), min(j0 + grid.size, n)
        if a1 <= a0 or b1 <= b0:
            return
        self.flags[a0:a1, b0:b1] |= f[a0 - i0:a1 - i0, b0 - j0:b1 - j0]

    def flagged_ne(self) -> NDArray[np.float64]:
        """World north/east [m] ``[N, 2]`` of the centres of every flagged cell."""
        if self.flags is None:
            return np.zeros((0, 2))
        ij = np.argwhere(self.flags).astype(np.float64)
        return (ij + np.array([self.origin_i, self.origin_j]) + 0.5) * self.resolution_m
