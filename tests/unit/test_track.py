"""The daemon's recent track: kept by distance driven, not by time."""

from __future__ import annotations

from collections import deque

import pytest

from companion.app import note_track


def test_track_keeps_points_by_distance_and_survives_standing_still() -> None:
    track: deque[tuple[float, float]] = deque(maxlen=30)
    for k in range(101):  # 5 m north at 0.05 m per tick: a point every 0.25 m
        note_track(track, (0.05 * k, 0.0, 0.0), spacing_m=0.24)
    assert len(track) == 21 and track[-1] == pytest.approx((5.0, 0.0))
    for _ in range(1000):  # standing still (with position noise under the spacing) forgets nothing
        note_track(track, (5.01, 0.02, 0.0), spacing_m=0.24)
    assert len(track) == 21 and track[0] == (0.0, 0.0)
    for k in range(1, 41):  # 10 m further east: the oldest points go, the newest are the last metres driven
        note_track(track, (5.0, 0.25 * k, 0.0), spacing_m=0.24)
    assert len(track) == 30 and track[-1] == pytest.approx((5.0, 10.0)) and track[0] == pytest.approx((5.0, 2.75))
