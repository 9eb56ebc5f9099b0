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
