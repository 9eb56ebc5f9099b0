"""IMU stream monitor: anomalies are counted and the verdict is computed from the data."""

from __future__ import annotations

import numpy as np

from companion.types import ImuSample
from companion.vio.config import ImuMonitorConfig
from companion.vio.imu_buffer import ImuBuffer, ImuVerdict, PushResult, assess_stream, estimate_rate_hz

REST = (0.0, 0.0, -9.80665)


def _s(t: float, acc=REST, gyro=(0.0, 0.0, 0.0)) -> ImuSample:
    return ImuSample(t, gyro, acc)


def _feed(buf: ImuBuffer, t0: float, t1: float, rate: float) -> None:
    for t in np.arange(t0, t1, 1.0 / rate):
        buf.push(_s(float(t)))


def test_rates_40_and_200_hz_are_ok_and_estimated():
    for rate in (40.0, 200.0):
        b = ImuBuffer()
        _feed(b, 0.0, 3.0, rate)
        a = b.assess()
        assert a.verdict is ImuVerdict.OK, a.reasons
        assert abs(a.rate_hz - rate) < 0.01 * rate


def test_too_slow_is_reported_with_the_rate():
    b = ImuBuffer()
    _feed(b, 0.0, 3.0, 20.0)
    a = b.assess()
    assert a.verdict is ImuVerdict.TOO_SLOW
    assert "20.0 Hz" in a.reasons[0]


def test_gappy_stream_is_reported_then_recovers():
    b = ImuBuffer()
    _feed(b, 0.0, 1.0, 200.0)
    _feed(b, 1.3, 2.0, 200.0)  # 0.3 s hole in a 2 s window
    a = b.assess()
    assert a.verdict is ImuVerdict.TOO_GAPPY and a.max_gap_s > 0.29
    assert b.stats.gaps == 1
    _feed(b, 2.0, 4.5, 200.0)
    assert b.assess().verdict is ImuVerdict.OK


def test_stale_when_samples_stop():
    b = ImuBuffer()
    _feed(b, 0.0, 2.0, 200.0)
    assert b.assess(now_s=2.5).verdict is ImuVerdict.STALE
    assert b.assess(now_s=20.0).verdict is ImuVerdict.NO_DATA


def test_nan_duplicates_out_of_range_are_dropped_and_counted():
    b = ImuBuffer()
    assert b.push(_s(0.0)) is PushResult.ACCEPTED
    assert b.push(_s(0.005, acc=(np.nan, 0.0, -9.8))) is PushResult.NON_FINITE
    assert b.push(_s(0.005, acc=(1e4, 0.0, 0.0))) is PushResult.OUT_OF_RANGE
    assert b.push(_s(0.005)) is PushResult.ACCEPTED
    assert b.push(_s(0.005)) is PushResult.DUPLICATE
    t, g, a = b.arrays()
    assert t.tolist() == [0.0, 0.005] and np.all(np.isfinite(a))
    assert (b.stats.non_finite, b.stats.out_of_range, b.stats.duplicates) == (1, 1, 1)


def test_reordered_sample_is_inserted_in_place_unless_already_consumed():
    b = ImuBuffer()
    for t in (0.0, 0.01, 0.03, 0.02, 0.04):
        b.push(_s(t))
    t, _, _ = b.arrays()
    assert np.all(np.diff(t) > 0) and t.size == 5
    assert b.stats.inserted_late == 1
    b.mark_consumed(0.04)
    b.push(_s(0.05))
    assert b.push(_s(0.035)) is PushResult.TOO_LATE
    assert b.push(_s(0.02)) is PushResult.TOO_LATE


def test_reboot_time_reset_clears_buffer_and_bumps_reset_counter():
    b = ImuBuffer()
    _feed(b, 100.0, 102.0, 200.0)
    assert b.push(_s(0.5)) is PushResult.RESET
    assert b.reset_counter == 1
    t, _, _ = b.arrays()
    assert t.tolist() == [0.5]
    assert b.assess().verdict is ImuVerdict.NO_DATA
    _feed(b, 0.505, 3.0, 200.0)
    assert b.assess().verdict is ImuVerdict.OK


def test_window_brackets_interval():
    b = ImuBuffer()
    _feed(b, 0.0, 1.0, 100.0)
    t, g, a = b.window(0.105, 0.2)
    assert t[0] <= 0.105 and t[-1] >= 0.2 and t.size == 11
    assert not b.covers(0.5, 1.5)


def test_rate_estimate_edge_cases():
    assert estimate_rate_hz(np.array([0.0, 0.1])) == 0.0
    a = assess_stream(np.array([]), 1.0, ImuMonitorConfig())
    assert a.verdict is ImuVerdict.NO_DATA
