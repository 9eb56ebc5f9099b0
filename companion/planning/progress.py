"""Progress watch: a vehicle free to move that stays where it is should say so.

The setpoint generator's recoveries (turns with the recovery clearance, backing out) end in a stop when nothing
works, and a stop is the safe failure; but an operator watching a ground station sees a vehicle
standing still with every check passing. :class:`ProgressWatch` notices that once per episode.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray


class ProgressWatch:
    """``update`` returns the seconds without progress, once, when the vehicle has been free to move
    (``free``: navigating, the gate not holding it) yet no farther than ``progress_m`` from where it
    stood for ``report_after_s``; else None. Moving on, or a hold, starts a new episode."""

    def __init__(self, report_after_s: float, progress_m: float = 0.5):
        if not report_after_s > 0 or not progress_m > 0:
            raise ValueError(f"report_after_s and progress_m must be > 0, got {report_after_s}, {progress_m}")
        self.report_after_s = float(report_after_s)
        self.progress_m = float(progress_m)
        self._since_s: float | None = None
        self._where: NDArray[np.float64] | None = None
        self._told = False

    def update(self, now_s: float, position_ne_m: tuple[float, float] | NDArray, free: bool) -> float | None:
        p = np.asarray(position_ne_m, dtype=np.float64)[:2]
        if not free or self._where is None or math.hypot(*(p - self._where)) > self.progress_m:
            self._since_s, self._where, self._told = now_s, p, False
            return None
        stalled = now_s - float(self._since_s)  # type: ignore[arg-type]
        if self._told or stalled < self.report_after_s:
            return None
        self._told = True
        return stalled
