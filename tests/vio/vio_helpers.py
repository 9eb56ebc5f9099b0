"""Helpers of the VIO tests: feeding synthetic sequences through the estimator with IMU faults."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from companion.types import ImuSample
from companion.vio.config import VioConfig
from companion.vio.estimator import VioEstimator, VioOutput
from sitl.harness.vio_sequences import Sequence


def feed(
    seq: Sequence,
    cfg: VioConfig | None = None,
    imu_fault: Callable[[int, float, np.ndarray, np.ndarray], list[ImuSample]] | None = None,
    cam_time_shift: Callable[[float], float] = lambda t: t,
    until_s: float | None = None,
    imu_lead_s: float = 0.02,
) -> tuple[VioEstimator, list[VioOutput]]:
    """Run ``seq`` through a fresh estimator; ``imu_fault(k, t, gyro, accel)`` may replace sample k by others.

    Before each frame at t the IMU up to ``t + imu_lead_s`` is delivered (negative: the IMU lags the camera).
    """
    est = VioEstimator(cfg or VioConfig(), seq.intrinsics, seq.T_body_cam)
    outs: list[VioOutput] = []
    j = 0
    for f, t in enumerate(seq.cam_t):
        if until_s is not None and t > until_s:
            break
        while j < seq.imu_t.size and seq.imu_t[j] <= t + imu_lead_s:
            g, a = seq.imu_gyro[j], seq.imu_accel[j]
            samples = [ImuSample(float(seq.imu_t[j]), tuple(g), tuple(a))] if imu_fault is None else imu_fault(j, float(seq.imu_t[j]), g, a)
            for s in samples:
                est.add_imu(s)
            j += 1
        ids, uv = seq.tracks[f]
        outs.append(est.add_tracks(cam_time_shift(float(t)), ids, uv))
    return est, outs
