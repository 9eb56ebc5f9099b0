"""``companion bench ditch``: the rover's speed limit lets it stop before a ditch is first flagged."""

from __future__ import annotations

import dataclasses

from sitl.harness.bench_ditch import approach, rover_config


def test_a_rover_at_its_speed_limit_can_stop_before_the_range_a_ditch_is_first_flagged_at() -> None:
    """Straight at the design ditch (0.8 m wide) through the daemon's depth path on the depth
    emulator at the missions' 320x240: the map flags it (hidden ground, the rover stops before it)
    at a range the speed limit's stopping distance stays within; the range model without the edge
    loss (the lip's rows the blur and the edge mask take) assumed a range the ditch is not flagged at."""
    cfg = rover_config(1.0)
    row = approach(cfg, 320, 240, east_m=0.0, yaw_deg=0.0, depth="emulator", seed=1, step_m=0.12)
    print(row)
    assert row["hidden_at_m"] is not None and row["lethal_at_m"] is not None
    assert row["margin_m"] >= 0.0, row
    geometric = dataclasses.replace(cfg, mapping=dataclasses.replace(cfg.mapping, hidden_edge_loss_deg=0.0))
    old = approach(geometric, 320, 240, east_m=0.0, yaw_deg=0.0, depth="emulator", seed=1, step_m=0.12)
    print(old)
    assert old["hidden_at_m"] == row["hidden_at_m"]  # the map is the same; only the assumption differs
    assert old["assumed_m"] > row["hidden_at_m"] and old["margin_m"] < 0.0, old
