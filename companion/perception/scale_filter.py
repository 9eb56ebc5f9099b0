"""Temporal filters on the network's (scale, shift): a Kalman filter on (log s, t) and an EMA baseline.

The network's affine parameters drift slowly (exposure, scene content); the per-frame fit is noisy and
occasionally wrong. :class:`ScaleKalmanFilter` models ``x = (log s, t)`` as a random walk (filterpy's
linear Kalman filter with F = H = I; the gate is computed on its prior):

    predict:  P <- P + Q dt,          Q = diag(q_logs^2, q_t^2)
    measure:  z = (log s_fit, t_fit), R = J C J^T + diag(floor^2),  J = diag(1/s_fit, 1)
    gate:     d^2 = y^T S^-1 y,  y = z - x,  S = P + R;  reject when d^2 > gate_chi2 (counted)
    update:   K = P S^-1,  x <- x + K y,  P <- (I - K) P

After ``reset_after_rejections`` consecutive rejections the filter re-initialises on the new
measurement and says so (state ``RESET``). The scale is never kept silently: every output carries its
age since the last accepted measurement and a state; beyond ``max_age_s`` the state is ``STALE`` and
``usable`` is False.

:class:`EmaScaleFilter` is the reference method's smoother (``s <- (1 - a) s + a s_new``, a = 0.2) with
the same outputs, no gate and a plain age/stale rule, kept as the baseline for the benchmark.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from filterpy.stats import mahalanobis
from numpy.typing import NDArray

from companion.perception.config import ScaleFilterConfig
from companion.types import ScaleEstimate

log = logging.getLogger(__name__)


class FilterState(enum.Enum):
    UNINITIALISED = "uninitialised"  # no accepted measurement yet
    TRACKING = "tracking"  # the last measurement was accepted
    COASTING = "coasting"  # the last measurement was rejected/unhealthy; prediction only, still fresh
    RESET = "reset"  # re-initialised on this frame after persistent gate rejections
    STALE = "stale"  # no accepted measurement for longer than max_age_s: do not use


@dataclass(frozen=True)
class FilteredScale:
    """Output of a scale filter at ``stamp_s``: metric 1/z = scale * rel + shift, with (s, t) covariance."""

    stamp_s: float
    scale: float
    shift: float
    cov_2x2: NDArray[np.float64]  # covariance of (scale [-], shift [1/m])
    state: FilterState
    age_s: float  # time since the last accepted measurement [s] (inf before the first)
    accepted: bool  # this frame's measurement entered the filter
    mahalanobis2: float  # this frame's gate statistic (NaN when there was no measurement)
    n_rejected: int  # gate rejections since start
    n_resets: int  # resets since start
    consecutive_rejections: int
    reasons: tuple[str, ...] = ()

    @property
    def usable(self) -> bool:
        return self.state in (FilterState.TRACKING, FilterState.COASTING, FilterState.RESET)


def _meas_from_estimate(est: ScaleEstimate, cfg: ScaleFilterConfig) -> tuple[NDArray, NDArray]:
    """(z, R) in (log s, t) coordinates from a fit."""
    C = np.array(est.cov_2x2, dtype=np.float64)
    J = np.diag([1.0 / est.scale, 1.0])
    R = J @ C @ J.T + np.diag([cfg.meas_floor_logs**2, cfg.meas_floor_shift**2])
    return np.array([math.log(est.scale), est.shift]), R


def _cov_st(x: NDArray, P: NDArray) -> NDArray:
    """Covariance of (s, t) from that of (log s, t): J = diag(s, 1)."""
    J = np.diag([math.exp(x[0]), 1.0])
    return J @ P @ J.T


class ScaleKalmanFilter:
    """Kalman filter on (log scale, shift) with a Mahalanobis gate. See the module docstring."""

    def __init__(self, cfg: ScaleFilterConfig | None = None, scale_only: bool = False) -> None:
        self.cfg = cfg or ScaleFilterConfig()
        self.scale_only = scale_only
        self._kf: KalmanFilter | None = None  # F = H = I; None before the first measurement
        self.stamp_s: float | None = None
        self.last_accept_s: float | None = None
        self.n_rejected = 0
        self.n_resets = 0
        self.consecutive = 0

    @property
    def x(self) -> NDArray | None:
        """State (log s, t), or None before the first accepted measurement."""
        return None if self._kf is None else self._kf.x[:, 0]

    @property
    def P(self) -> NDArray | None:
        """Covariance of (log s, t), or None before the first accepted measurement."""
        return None if self._kf is None else self._kf.P

    def reset(self) -> None:
        """Forget everything (e.g. after a camera or model change)."""
        self.__init__(self.cfg, self.scale_only)  # type: ignore[misc]

    def _predict(self, stamp_s: float) -> None:
        assert self._kf is not None and self.stamp_s is not None
        dt = stamp_s - self.stamp_s
        if not dt > 0:
            dt = self.cfg.default_dt_s
        q = np.diag([self.cfg.process_logs_per_sqrt_s**2, self.cfg.process_shift_per_sqrt_s**2])
        if self.scale_only:
            q[1, 1] = 0.0
        self._kf.predict(Q=q * dt)
        self.stamp_s = stamp_s

    def _out(self, stamp_s: float, accepted: bool, d2: float, reasons: list[str], state: FilterState | None = None
             ) -> FilteredScale:
        age = math.inf if self.last_accept_s is None else stamp_s - self.last_accept_s
        x, P = self.x, self.P
        if x is None or P is None:
            st = FilterState.UNINITIALISED
            return FilteredScale(stamp_s, math.nan, math.nan, np.full((2, 2), np.nan), st, age, accepted, d2,
                                 self.n_rejected, self.n_resets, self.consecutive, tuple(reasons))
        if state is None:
            state = FilterState.TRACKING if accepted else FilterState.COASTING
        if age > self.cfg.max_age_s:
            state = FilterState.STALE
            reasons = reasons + [f"scale stale: last accepted measurement {age:.2f} s ago > {self.cfg.max_age_s} s"]
        return FilteredScale(stamp_s, math.exp(x[0]), float(x[1]), _cov_st(x, P), state, age,
                             accepted, d2, self.n_rejected, self.n_resets, self.consecutive, tuple(reasons))

    def _init(self, z: NDArray, R: NDArray, stamp_s: float) -> None:
        kf = KalmanFilter(dim_x=2, dim_z=2)  # F = I by default
        kf.H = np.eye(2)
        kf.x = z.reshape(2, 1).copy()
        kf.P = R.copy()
        self._kf = kf
        self.stamp_s = stamp_s
        self.last_accept_s = stamp_s
        self.consecutive = 0

    def update(self, est: ScaleEstimate | None, stamp_s: float) -> FilteredScale:
        """Advance to ``stamp_s`` and fuse ``est`` when it is healthy (``None``: prediction only)."""
        reasons: list[str] = []
        if self._kf is not None:
            self._predict(stamp_s)
        if est is None or not est.healthy:
            why = "no scale measurement" if est is None else "fit unhealthy: " + "; ".join(est.reasons)
            reasons.append(why)
            return self._out(stamp_s, False, math.nan, reasons)
        z, R = _meas_from_estimate(est, self.cfg)
        kf = self._kf
        if kf is None:
            self._init(z, R, stamp_s)
            return self._out(stamp_s, True, 0.0, ["initialised"], FilterState.TRACKING)
        # the gate on the prior: d^2 = y^T S^-1 y with S = H P H^T + R
        d2 = mahalanobis(z, (kf.H @ kf.x)[:, 0], kf.H @ kf.P @ kf.H.T + R) ** 2
        if d2 > self.cfg.gate_chi2:
            self.n_rejected += 1
            self.consecutive += 1
            if self.consecutive >= self.cfg.reset_after_rejections:
                n = self.consecutive
                self.n_resets += 1
                self._init(z, R, stamp_s)
                log.warning("scale filter reset after %d consecutive gate rejections: scale %.4g shift %.4g",
                            n, est.scale, est.shift)
                return self._out(stamp_s, True, d2, [f"reset after {n} consecutive rejections"], FilterState.RESET)
            reasons.append(f"measurement gated: Mahalanobis^2 {d2:.1f} > {self.cfg.gate_chi2:.1f} "
                           f"(scale {est.scale:.4g} vs {math.exp(kf.x[0, 0]):.4g})")
            return self._out(stamp_s, False, d2, reasons)
        kf.update(z, R=R)  # K = P S^-1 ; x += K y ; P in Joseph form
        self.last_accept_s = stamp_s
        self.consecutive = 0
        return self._out(stamp_s, True, d2, reasons)


class EmaScaleFilter:
    """Exponential moving average of (scale, shift) with new-value weight ``alpha`` (baseline)."""

    def __init__(self, cfg: ScaleFilterConfig | None = None) -> None:
        self.cfg = cfg or ScaleFilterConfig()
        self.s: float | None = None
        self.t = 0.0
        self.cov = np.full((2, 2), np.nan)
        self.last_accept_s: float | None = None

    def reset(self) -> None:
        self.__init__(self.cfg)  # type: ignore[misc]

    def update(self, est: ScaleEstimate | None, stamp_s: float) -> FilteredScale:
        a = self.cfg.ema_alpha
        accepted = est is not None and est.healthy
        reasons: list[str] = []
        if accepted:
            assert est is not None
            C = np.array(est.cov_2x2, dtype=np.float64)
            if self.s is None:
                self.s, self.t, self.cov = est.scale, est.shift, C
            else:
                # s <- (1 - a) s + a s_new ; the covariance of the average of independent terms
                self.s = (1.0 - a) * self.s + a * est.scale
                self.t = (1.0 - a) * self.t + a * est.shift
                self.cov = (1.0 - a) ** 2 * self.cov + a**2 * C
            self.last_accept_s = stamp_s
        else:
            reasons.append("no scale measurement" if est is None else "fit unhealthy: " + "; ".join(est.reasons))
        age = math.inf if self.last_accept_s is None else stamp_s - self.last_accept_s
        if self.s is None:
            state = FilterState.UNINITIALISED
        elif age > self.cfg.max_age_s:
            state = FilterState.STALE
            reasons.append(f"scale stale: last accepted measurement {age:.2f} s ago > {self.cfg.max_age_s} s")
        else:
            state = FilterState.TRACKING if accepted else FilterState.COASTING
        return FilteredScale(stamp_s, math.nan if self.s is None else self.s, math.nan if self.s is None else self.t,
                             self.cov.copy(), state, age, accepted, math.nan, 0, 0, 0, tuple(reasons))
