"""The VIO's and the autopilot EKF's positions at the same frames: the baseline of the VIO-vs-EKF
scale check (:func:`companion.perception.checks.vio_ekf_check`).

The VIO's metric scale comes from its IMU, the EKF's displacement from its absolute aiding (GPS):
two independent measures of how far the vehicle went. Their lengths are compared (the VIO's world
has its own yaw and origin; a length does not care). Samples of one VIO world only: a
re-initialisation (its ``reset_counter``) or an EKF jump starts the history afresh.
"""

from __future__ import annotations

import threading
from collections import deque

import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError


def window_displacements(t_s: NDArray, p_vio: NDArray, p_ekf: NDArray, stamp_s: float, window_s: float,
                         max_gap_s: float) -> tuple[NDArray, NDArray] | None:
    """(VIO, EKF) displacement [m] from the sample nearest ``window_s`` before the newest sample at or
    before ``stamp_s`` to that sample; None when there is no such pair or samples are more than
    ``max_gap_s`` apart anywhere in between (the odometry fell behind: no continuous baseline)."""
    k1 = int(np.searchsorted(t_s, stamp_s, side="right")) - 1
    if k1 < 1:
        return None
    k0 = int(np.argmin(np.abs(t_s[: k1 + 1] - (t_s[k1] - window_s))))
    if k0 >= k1 or (np.diff(t_s[k0 : k1 + 1]) > max_gap_s).any():
        return None
    return p_vio[k1] - p_vio[k0], p_ekf[k1] - p_ekf[k0]


class VioEkfBaseline:
    """Fed by the odometry stage (``add`` per solved frame), read by the perception stage."""

    def __init__(self, window_s: float = 3.0, max_gap_s: float = 1.0, keep: int = 400):
        if not (window_s > 0 and max_gap_s > 0):
            raise ContractError(f"window_s and max_gap_s must be > 0, got {window_s}, {max_gap_s}")
        self.window_s, self.max_gap_s = float(window_s), float(max_gap_s)
        self._lock = threading.Lock()
        self._samples: deque[tuple[float, NDArray, NDArray]] = deque(maxlen=keep)
        self._reset_counter: int | None = None

    def add(self, stamp_s: float, p_vio_m: NDArray, p_ekf_ned_m: NDArray, reset_counter: int) -> None:
        with self._lock:
            if reset_counter != self._reset_counter or (self._samples and stamp_s <= self._samples[-1][0]):
                self._samples.clear()  # a new VIO world (or time went back): its positions do not compare
                self._reset_counter = reset_counter
            self._samples.append((float(stamp_s), np.array(p_vio_m[:3], dtype=np.float64),
                                  np.array(p_ekf_ned_m[:3], dtype=np.float64)))

    def clear(self) -> None:
        """The EKF's estimate jumped: its displacement across the jump is not the vehicle's."""
        with self._lock:
            self._samples.clear()

    def displacements(self, stamp_s: float) -> tuple[NDArray, NDArray] | None:
        with self._lock:
            if len(self._samples) < 2:
                return None
            t = np.array([s[0] for s in self._samples])
            pv = np.stack([s[1] for s in self._samples])
            pe = np.stack([s[2] for s in self._samples])
        return window_displacements(t, pv, pe, stamp_s, self.window_s, self.max_gap_s)
