"""IMU stream monitor and buffer.

The autopilot streams IMU samples over MAVLink; on the way they can be late, duplicated, reordered,
corrupt (NaN, absurd values) or restart from zero when the autopilot reboots. :class:`ImuBuffer`
keeps a time-ordered buffer of the good samples on the daemon's clock and counts every anomaly, and
:func:`assess_stream` turns the recent history into a verdict (ok / too slow / too gappy / stale /
no data) computed from the data, never guessed.

Conventions: samples are body FRD, gyro [rad/s], specific force [m/s^2]; stamps on the daemon's
monotonic clock [s].
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError
from companion.types import ImuSample
from companion.vio.config import ImuMonitorConfig

log = logging.getLogger(__name__)


class ImuVerdict(enum.Enum):
    OK = "ok"
    NO_DATA = "no data"
    TOO_SLOW = "too slow for VIO"
    TOO_GAPPY = "too gappy for VIO"
    STALE = "stale"


class PushResult(enum.Enum):
    ACCEPTED = "accepted"
    INSERTED = "inserted late"  # out of order but still inside the buffer: put in its place
    DUPLICATE = "duplicate"
    NON_FINITE = "non-finite"
    OUT_OF_RANGE = "out of range"
    TOO_LATE = "too late"  # older than what has already been consumed
    RESET = "reset"  # time jumped back: autopilot reboot; buffer cleared, sample kept


@dataclass
class ImuStats:
    """Counters since start (``resets`` also counts the reboots seen)."""

    accepted: int = 0
    inserted_late: int = 0
    duplicates: int = 0
    non_finite: int = 0
    out_of_range: int = 0
    too_late: int = 0
    resets: int = 0
    gaps: int = 0


@dataclass(frozen=True)
class ImuAssessment:
    """Verdict of the recent stream: rate [Hz] (median of inter-sample intervals), gap share, reasons."""

    verdict: ImuVerdict
    rate_hz: float
    gap_fraction: float
    max_gap_s: float
    reasons: tuple[str, ...] = field(default_factory=tuple)

    @property
    def ok(self) -> bool:
        return self.verdict is ImuVerdict.OK


def estimate_rate_hz(stamps_s: NDArray) -> float:
    """Sample rate [Hz] as 1 / median interval of sorted stamps ``[N]``; 0 for fewer than 3 samples."""
    t = np.asarray(stamps_s, dtype=np.float64)
    if t.size < 3:
        return 0.0
    dt = np.diff(t)
    dt = dt[dt > 0]
    if dt.size == 0:
        return 0.0
    return float(1.0 / np.median(dt))


def assess_stream(
    stamps_s: NDArray, now_s: float, cfg: ImuMonitorConfig
) -> ImuAssessment:
    """Judge the samples with stamps ``[N]`` (sorted, daemon clock [s]) in ``[now_s - window_s, now_s]``.

    - NO_DATA: fewer than 3 samples in the window;
    - STALE: the newest sample is older than ``max_gap_s`` at ``now_s``;
    - TOO_SLOW: median rate below ``min_rate_hz``;
    - TOO_GAPPY: the time covered by intervals longer than ``max_gap_s`` exceeds ``max_gap_fraction``
      of the window.
    """
    t = np.asarray(stamps_s, dtype=np.float64)
    t = t[(t >= now_s - cfg.window_s) & (t <= now_s + 1e-9)]
    if t.size < 3:
        return ImuAssessment(ImuVerdict.NO_DATA, 0.0, 1.0, cfg.window_s, (f"{t.size} IMU samples in the last {cfg.window_s:.1f} s",))
    rate = estimate_rate_hz(t)
    # intervals, plus the open interval from the newest sample to now and from window start
    edges = np.concatenate([[max(now_s - cfg.window_s, t[0] - 0.0)], t, [now_s]])
    dts = np.diff(edges)
    gap_mask = dts > cfg.max_gap_s
    gap_time = float(np.sum(dts[gap_mask]))
    span = max(float(edges[-1] - edges[0]), 1e-9)
    gap_fraction = gap_time / span
    max_gap = float(np.max(np.diff(t))) if t.size > 1 else cfg.window_s
    reasons: list[str] = []
    if now_s - t[-1] > cfg.max_gap_s:
        reasons.append(f"newest IMU sample is {now_s - t[-1]:.3f} s old > {cfg.max_gap_s:.3f} s")
        return ImuAssessment(ImuVerdict.STALE, rate, gap_fraction, max_gap, tuple(reasons))
    if rate < cfg.min_rate_hz:
        reasons.append(f"IMU rate {rate:.1f} Hz < {cfg.min_rate_hz:.1f} Hz")
        return ImuAssessment(ImuVerdict.TOO_SLOW, rate, gap_fraction, max_gap, tuple(reasons))
    if gap_fraction > cfg.max_gap_fraction:
        reasons.append(
            f"IMU gaps cover {100 * gap_fraction:.1f} % of the last {span:.1f} s > {100 * cfg.max_gap_fraction:.1f} %"
            f" (longest {max_gap:.3f} s)"
        )
        return ImuAssessment(ImuVerdict.TOO_GAPPY, rate, gap_fraction, max_gap, tuple(reasons))
    return ImuAssessment(ImuVerdict.OK, rate, gap_fraction, max_gap, ())


class ImuBuffer:
    """Time-ordered buffer of good IMU samples with anomaly counters.

    ``push`` never raises on bad data from the link (that is counted and reported); it raises
    :class:`ContractError` only for a malformed call (wrong shapes). ``reset_counter`` increments on
    every detected reboot; consumers compare it with the value they last saw and re-initialise.
    """

    def __init__(self, cfg: ImuMonitorConfig | None = None):
        self.cfg = cfg or ImuMonitorConfig()
        self._t = np.empty(0)
        self._g = np.empty((0, 3))
        self._a = np.empty((0, 3))
        # python lists for cheap appends; consolidated lazily
        self._pend_t: list[float] = []
        self._pend_g: list[tuple[float, float, float]] = []
        self._pend_a: list[tuple[float, float, float]] = []
        self.stats = ImuStats()
        self.reset_counter = 0
        self.consumed_until_s = -np.inf  # samples at or before this were handed out; late ones are refused
        self._last_t = -np.inf

    # -- input ---------------------------------------------------------------------------------
    def push(self, s: ImuSample) -> PushResult:
        """Add one sample; returns what was done with it."""
        g, a = s.gyro_rad_s, s.accel_m_s2
        if len(g) != 3 or len(a) != 3:
            raise ContractError(f"ImuSample needs 3-vectors, got gyro {len(g)} accel {len(a)}")
        t = float(s.stamp_s)
        vals = (t, *g, *a)
        if not all(np.isfinite(vals)):
            self.stats.non_finite += 1
            return PushResult.NON_FINITE
        if np.linalg.norm(a) > self.cfg.max_accel_m_s2 or np.linalg.norm(g) > self.cfg.max_gyro_rad_s:
            self.stats.out_of_range += 1
            return PushResult.OUT_OF_RANGE
        if t < self._last_t - self.cfg.reboot_backjump_s:
            log.warning("IMU time went back %.3f s -> %.3f s: autopilot reboot, buffer cleared", self._last_t, t)
            self._clear()
            self.stats.resets += 1
            self.reset_counter += 1
            self._append(t, g, a)
            return PushResult.RESET
        if t == self._last_t:
            self.stats.duplicates += 1
            return PushResult.DUPLICATE
        if t < self._last_t:
            if t <= self.consumed_until_s:
                self.stats.too_late += 1
                return PushResult.TOO_LATE
            self._consolidate()
            i = int(np.searchsorted(self._t, t))
            if i < self._t.size and self._t[i] == t:
                self.stats.duplicates += 1
                return PushResult.DUPLICATE
            self._t = np.insert(self._t, i, t)
            self._g = np.insert(self._g, i, np.asarray(g, dtype=np.float64), axis=0)
            self._a = np.insert(self._a, i, np.asarray(a, dtype=np.float64), axis=0)
            self.stats.inserted_late += 1
            return PushResult.INSERTED
        if t - self._last_t > self.cfg.max_gap_s and np.isfinite(self._last_t):
            self.stats.gaps += 1
        self._append(t, g, a)
        return PushResult.ACCEPTED

    def _append(self, t: float, g, a) -> None:
        self._pend_t.append(t)
        self._pend_g.append(tuple(g))
        self._pend_a.append(tuple(a))
        self._last_t = t
        self.stats.accepted += 1

    def _clear(self) -> None:
        self._t = np.empty(0)
        self._g = np.empty((0, 3))
        self._a = np.empty((0, 3))
        self._pend_t.clear()
        self._pend_g.clear()
        self._pend_a.clear()
        self._last_t = -np.inf
        self.consumed_until_s = -np.inf

    def _consolidate(self) -> None:
        if not self._pend_t:
            return
        self._t = np.concatenate([self._t, np.asarray(self._pend_t)])
        self._g = np.concatenate([self._g, np.asarray(self._pend_g, dtype=np.float64)])
        self._a = np.concatenate([self._a, np.asarray(self._pend_a, dtype=np.float64)])
        self._pend_t.clear()
        self._pend_g.clear()
        self._pend_a.clear()
        keep = self._t >= self._t[-1] - self.cfg.buffer_s
        if not keep.all():
            self._t, self._g, self._a = self._t[keep], self._g[keep], self._a[keep]

    # -- output --------------------------------------------------------------------------------
    @property
    def newest_s(self) -> float:
        """Stamp of the newest sample [s], -inf when empty."""
        return self._last_t

    @property
    def oldest_s(self) -> float:
        """Stamp of the oldest sample kept [s], -inf when empty."""
        t, _, _ = self.arrays()
        return float(t[0]) if t.size else -np.inf

    def arrays(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """All buffered samples: stamps ``[N]`` [s], gyro ``[N, 3]`` [rad/s], accel ``[N, 3]`` [m/s^2]."""
        self._consolidate()
        return self._t, self._g, self._a

    def covers(self, t0_s: float, t1_s: float) -> bool:
        """Whether samples bracket ``[t0_s, t1_s]`` (one at or before t0, one at or after t1)."""
        t, _, _ = self.arrays()
        return t.size >= 2 and t[0] <= t0_s and t[-1] >= t1_s

    def window(self, t0_s: float, t1_s: float) -> tuple[NDArray, NDArray, NDArray]:
        """Samples from the last one at or before ``t0_s`` to the first at or after ``t1_s``.

        Raises :class:`ContractError` if the buffer does not cover the interval (call ``covers``).
        """
        t, g, a = self.arrays()
        if not (t.size >= 2 and t[0] <= t0_s and t[-1] >= t1_s):
            span = f"[{t[0]:.3f}, {t[-1]:.3f}]" if t.size else "empty"
            raise ContractError(f"IMU buffer {span} does not cover [{t0_s:.3f}, {t1_s:.3f}] s")
        i0 = max(int(np.searchsorted(t, t0_s, side="right")) - 1, 0)
        i1 = int(np.searchsorted(t, t1_s, side="left"))
        return t[i0 : i1 + 1], g[i0 : i1 + 1], a[i0 : i1 + 1]

    def mark_consumed(self, t_s: float) -> None:
        """Samples at or before ``t_s`` are used; later arrivals older than that are refused."""
        self.consumed_until_s = max(self.consumed_until_s, t_s)

    def assess(self, now_s: float | None = None) -> ImuAssessment:
        """Verdict over the last ``window_s`` up to ``now_s`` (default: the newest sample)."""
        t, _, _ = self.arrays()
        if now_s is None:
            now_s = float(t[-1]) if t.size else 0.0
        return assess_stream(t, now_s, self.cfg)
