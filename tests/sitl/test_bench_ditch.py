"""``companion bench ditch``: where a rover's map first flags a ditch, against its speed limit."""

from __future__ import annotations

from sitl.harness.bench_ditch import approach, rover_config


def test_the_range_a_ditch_is_flagged_at_against_the_range_the_speed_limit_assumes() -> None:
    """Straight at the design ditch (0.8 m wide) through the daemon's depth path on the depth
    emulator at the missions' 320x240. With the geometric range model (no edge loss, the default)
    the rover at its speed limit still stands before the ditch, but the limit plans with a range the
    ditch is not flagged at, so part of its stop reserve is spent; with the measured edge loss the
    assumed range is within the flagged one and the whole reserve is kept."""
    geometric = approach(rover_config(1.0, 0.0), 320, 240, east_m=0.0, yaw_deg=0.0, depth="emulator", seed=1,
                         step_m=0.12)
    print(geometric)
    assert geometric["hidden_at_m"] is not None and geometric["lethal_at_m"] is not None
    assert geometric["margin_m"] >= 0.0, geometric  # stands before the ditch
    assert geometric["assumed_m"] > geometric["hidden_at_m"], geometric
    measured = approach(rover_config(1.0, 6.0), 320, 240, east_m=0.0, yaw_deg=0.0, depth="emulator", seed=1,
                        step_m=0.12)
    print(measured)
    assert measured["hidden_at_m"] == geometric["hidden_at_m"]  # the same map; only the assumption differs
    assert measured["assumed_m"] <= measured["hidden_at_m"], measured
    assert measured["speed_m_s"] < geometric["speed_m_s"]
    assert measured["reserve_kept_m"] > geometric["reserve_kept_m"] and measured["margin_m"] > geometric["margin_m"]
