"""Missions set from a ground station, end to end: the simulated vehicle, world and camera, the real
daemon (a separate process, no goal of its own), and a pymavlink ground station on the autopilot's
second port, scripted as an operator flies: upload a mission, switch to GUIDED, take over, hand back,
"fly here". Judged from the truth (sitl.harness.mission); short rover runs in an easy forest, real time.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from pymavlink import mavutil

from sitl.harness.mission import GcsContext, MissionSpec, path_waypoints, run_mission, shorten_mission
from sitl.vehicle.testing import MavClient
from sitl.world import generate_world

pytestmark = pytest.mark.timeout(300)
M = mavutil.mavlink
ROVER_GUIDED, ROVER_HOLD = 15, 4


def _world(max_goal_m: float):
    return shorten_mission(generate_world("forest", "easy", 1), max_goal_m)


def _mission_items(ctx: GcsContext, points: list[tuple[float, float]], extra: list[tuple] = ()) -> list[tuple]:
    lat0, lon0 = ctx.lat_lon(0.0, 0.0)
    items = [(16, 0, 0, 0, 0, 0, lat0, lon0, 0.0)]  # item 0: home, as ArduPilot numbers it
    for n, e in points:
        lat, lon = ctx.lat_lon(n, e)
        items.append((16, 3, 0, 0, 0, 0, lat, lon, 0.0))
    return items + list(extra)


def _companion_setpoints_after(ctx: GcsContext, t_s: float) -> list[float]:
    return [t for t, _, comp in list(ctx.sim.server.received_setpoints) if comp == 191 and t > t_s]


def test_rover_flies_a_gcs_mission_stops_at_once_on_hold_and_resumes_in_guided(tmp_path):
    world = _world(14.0)
    wps = path_waypoints(world, [4.0, 8.0, 12.0])
    seen: dict[str, float] = {}

    def gcs(ctx: GcsContext) -> None:
        c = MavClient(f"tcp:127.0.0.1:{ctx.port}")
        assert c.upload(_mission_items(ctx, wps)) == 0
        ctx.wait_text(lambda t: t.startswith("mission: 3 WP from autopilot"), 60.0)
        assert c.set_mode(ROVER_GUIDED) == 0  # the operator starts the mission
        ctx.wait_text(lambda t: t == "WP 1/3 reached", 60.0)
        assert c.set_mode(ROVER_HOLD) == 0  # takes over
        t_hold = ctx.sim.boot_s
        ctx.wait_text(lambda t: t.startswith("HOLD: override"), 5.0)
        time.sleep(2.0)
        late = _companion_setpoints_after(ctx, t_hold + 0.2)
        assert not late, f"{len(late)} setpoints after the override, the last {late[-1] - t_hold:.2f} s after it"
        seen["stopped_after_s"] = max(_companion_setpoints_after(ctx, t_hold) or [t_hold]) - t_hold
        assert c.set_mode(ROVER_GUIDED) == 0  # hands back
        ctx.wait_text(lambda t: t.startswith("GUIDED: companion flying WP 2/3"), 5.0)
        ctx.wait_text(lambda t: t == "WP 3/3 reached", 90.0)
        seen["mission_seq"] = ctx.sim.autopilot.mission_seq
        c.close()

    res = run_mission(MissionSpec(vehicle="rover", difficulty="easy", seed=1, max_goal_distance_m=14.0, timeout_s=200.0,
                                  gcs=gcs, waypoints_sim_ne_m=wps), tmp_path, progress=False)
    assert res["gcs_error"] is None, res["gcs_error"]
    assert res["success"], res["outcome"]
    assert res["collisions"] == 0
    assert seen["stopped_after_s"] <= 0.2
    # progress went back to the autopilot: MISSION_SET_CURRENT named each next item (the last, 3)
    assert seen["mission_seq"] == 3
    texts = [t["text"] for t in res["statustexts"]]
    assert texts.index("WP 1/3 reached") < texts.index("WP 2/3 reached") < texts.index("WP 3/3 reached")
