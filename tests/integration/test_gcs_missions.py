"""Missions set from a ground station, end to end: the simulated vehicle, world and camera, the real
daemon (a separate process, no goal of its own), and a pymavlink ground station on the autopilot's
second port, scripted as an operator flies: upload a mission, switch to GUIDED, take over, hand back,
"fly here". Judged from the truth (sitl.harness.mission); short rover runs in an easy forest, real time.
"""

from __future__ import annotations

import math
import os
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
COPTER_GUIDED, COPTER_LOITER = 4, 5
# the simulator's pace (real time; GCS_TEST_SPEEDUP=0.5 on a starved machine: the daemon's clock follows)
SPEEDUP = float(os.environ.get("GCS_TEST_SPEEDUP", "1.0"))
WP_RADIUS_M = 0.8  # each item's acceptance radius (param2), inside the judge's 1 m


def _world(max_goal_m: float):
    return shorten_mission(generate_world("forest", "easy", 1), max_goal_m)


def _mission_items(ctx: GcsContext, points: list[tuple[float, float]], extra: list[tuple] = ()) -> list[tuple]:
    lat0, lon0 = ctx.lat_lon(0.0, 0.0)
    items = [(16, 0, 0, 0, 0, 0, lat0, lon0, 0.0)]  # item 0: home, as ArduPilot numbers it
    for n, e in points:
        lat, lon = ctx.lat_lon(n, e)
        items.append((16, 3, 0, WP_RADIUS_M, 0, 0, lat, lon, 0.0))
    return items + list(extra)


def _companion_setpoints_after(ctx: GcsContext, t_s: float) -> list[float]:
    return [t for t, _, comp in list(ctx.sim.server.received_setpoints) if comp == 191 and t > t_s]


def _start_then_take_over(ctx: GcsContext, c: MavClient, wps: list[tuple[float, float]], guided: int, other: int,
                          other_name: str, seen: dict[str, float]) -> float:
    """The operator uploads the waypoints, starts in GUIDED and, once WP 1 is reached, takes over
    with ``other``; ``seen["stopped_after_s"]``: the companion's last setpoint after that. Returns
    the autopilot's time of the switch."""
    assert c.upload(_mission_items(ctx, wps)) == 0
    ctx.wait_text(lambda t: t.startswith(f"mission: {len(wps)} WP from autopilot"), 60.0 / SPEEDUP)
    assert c.set_mode(guided) == 0  # the operator starts the mission
    ctx.wait_text(lambda t: t == f"WP 1/{len(wps)} reached", 90.0 / SPEEDUP)
    assert c.set_mode(other) == 0  # takes over
    t_over = ctx.sim.boot_s
    ctx.wait_text(lambda t: t.startswith(f"{other_name}: override"), 5.0 / SPEEDUP)
    time.sleep(2.0 / SPEEDUP)  # a stretch in which the companion must stay silent
    seen["stopped_after_s"] = max(_companion_setpoints_after(ctx, t_over) or [t_over]) - t_over
    return t_over


def test_rover_flies_a_gcs_mission_stops_at_once_on_hold_and_resumes_in_guided(tmp_path):
    world = _world(14.0)
    wps = path_waypoints(world, [4.0, 8.0, 12.0])
    seen: dict[str, float] = {}

    def gcs(ctx: GcsContext) -> None:
        c = MavClient(f"tcp:127.0.0.1:{ctx.port}")
        t_hold = _start_then_take_over(ctx, c, wps, ROVER_GUIDED, ROVER_HOLD, "HOLD", seen)
        late = _companion_setpoints_after(ctx, t_hold + 0.2)
        assert not late, f"{len(late)} setpoints after the override, the last {late[-1] - t_hold:.2f} s after it"
        assert c.set_mode(ROVER_GUIDED) == 0  # hands back
        ctx.wait_text(lambda t: t.startswith("GUIDED: companion flying WP 2/3"), 5.0 / SPEEDUP)
        ctx.wait_text(lambda t: t == "WP 3/3 reached", 90.0 / SPEEDUP)
        seen["mission_seq"] = ctx.sim.autopilot.mission_seq
        c.close()

    res = run_mission(MissionSpec(vehicle="rover", difficulty="easy", seed=1, max_goal_distance_m=14.0, timeout_s=200.0,
                                  gcs=gcs, waypoints_sim_ne_m=wps, speedup=SPEEDUP), tmp_path, progress=False)
    assert res["gcs_error"] is None, res["gcs_error"]
    assert res["success"], res["outcome"]
    assert res["collisions"] == 0
    assert seen["stopped_after_s"] <= 0.2
    # progress went back to the autopilot: MISSION_SET_CURRENT named each next item (the last, 3)
    assert seen["mission_seq"] == 3
    texts = [t["text"] for t in res["statustexts"]]
    assert texts.index("WP 1/3 reached") < texts.index("WP 2/3 reached") < texts.index("WP 3/3 reached")
    # what the GCS saw: STANDBY waiting, then ACTIVE (or CRITICAL while the gate held) flying, the
    # health values, and OBSTACLE_DISTANCE at about 10 Hz all along
    states = [s for _, s in res["companion_status"]]
    assert states[0] == 3 and 4 in states, states
    assert {"scale_sig", "obst_m", "depth_age", "spd_lim"} <= set(res["named_values"])
    assert res["obstacle_distance_received"] > 50, res["obstacle_distance_received"]


def test_copter_flies_a_three_waypoint_gcs_mission_and_loiter_stops_the_companion_at_once(tmp_path):
    """The copter's turn: the operator uploads three waypoints and switches to GUIDED; the companion
    takes off, flies them at its cruise height, and a switch to LOITER mid-mission stops its setpoints
    at once. It flies on the oracle depth, as the copter mission test does (a hovering copter's scale
    bootstrap fails from run to run on terrain relief: tests/integration/test_missions.py)."""
    world = _world(14.0)
    wps = path_waypoints(world, [4.0, 8.0, 12.0])
    seen: dict[str, float] = {}

    def gcs(ctx: GcsContext) -> None:
        c = MavClient(f"tcp:127.0.0.1:{ctx.port}")
        _start_then_take_over(ctx, c, wps, COPTER_GUIDED, COPTER_LOITER, "LOITER", seen)
        assert c.set_mode(COPTER_GUIDED) == 0
        ctx.wait_text(lambda t: t == "WP 3/3 reached", 120.0 / SPEEDUP)
        c.close()

    res = run_mission(MissionSpec(vehicle="copter", difficulty="easy", seed=1, max_goal_distance_m=14.0, timeout_s=240.0,
                                  depth="oracle", gcs=gcs, waypoints_sim_ne_m=wps, speedup=SPEEDUP), tmp_path, progress=False)
    assert res["gcs_error"] is None, res["gcs_error"]
    assert res["success"], res["outcome"]
    assert res["collisions"] == 0 and res["unsafe_descents"] == 0
    assert seen["stopped_after_s"] <= 0.2
    track = np.load(tmp_path / "truth_track.npy")
    assert (-track[-20:, 3]).min() > 1.5  # flying at the end: the mission has no landing


def _moved_since(ctx: GcsContext, t_s: float) -> float:
    with ctx.judge.lock:
        tr = np.array(ctx.judge.track)
    tr = tr[tr[:, 0] >= t_s]
    return float(np.linalg.norm(tr[:, 1:3] - tr[0, 1:3], axis=1).max()) if len(tr) else 0.0


def test_unflyable_and_out_of_range_missions_are_refused_before_the_start_and_a_new_mission_replaces_one_mid_flight(tmp_path):
    world = _world(12.0)
    wp_a, wp_b = path_waypoints(world, [7.0, 11.0])

    def gcs(ctx: GcsContext) -> None:
        c = MavClient(f"tcp:127.0.0.1:{ctx.port}")
        lat, lon = ctx.lat_lon(*wp_a)
        servo = (183, 0, 9, 1500, 0, 0, 0.0, 0.0, 0.0)  # DO_SET_SERVO: not something the companion flies
        assert c.upload(_mission_items(ctx, [wp_a], [servo])) == 0
        ctx.wait_text(lambda t: t.startswith("mission refused: item 2: DO_SET_SERVO (183) not supported"), 60.0 / SPEEDUP)
        assert c.set_mode(ROVER_GUIDED) == 0
        t0 = ctx.sim.boot_s
        time.sleep(3.0 / SPEEDUP)
        assert _moved_since(ctx, t0) < 0.2, "the rover moved on a refused mission"
        assert not _companion_setpoints_after(ctx, t0 + 0.5)
        # a latitude out of range (a corrupt upload): refused, named
        assert c.upload([(16, 0, 0, 0, 0, 0, lat, lon, 0.0), (16, 3, 0, 0, 0, 0, 95.0, lon, 0.0)]) == 0
        ctx.wait_text(lambda t: "item 1: WAYPOINT: latitude/longitude out of range" in t, 10.0 / SPEEDUP)
        # a good mission: flown at once (already in GUIDED); a new one uploaded mid-flight replaces it
        assert c.upload(_mission_items(ctx, [wp_a])) == 0
        ctx.wait_text(lambda t: t.startswith("mission: 1 WP from autopilot"), 10.0 / SPEEDUP)
        t1 = ctx.sim.boot_s
        while _moved_since(ctx, t1) < 1.5:
            time.sleep(0.2)
        assert c.upload(_mission_items(ctx, [wp_b])) == 0
        ctx.wait_text(lambda t: t.startswith("new mission: 1 WP from autopilot"), 10.0 / SPEEDUP)
        ctx.wait_text(lambda t: t == "WP 1/1 reached", 90.0 / SPEEDUP)
        c.close()

    res = run_mission(MissionSpec(vehicle="rover", difficulty="easy", seed=1, max_goal_distance_m=12.0, timeout_s=200.0,
                                  gcs=gcs, waypoints_sim_ne_m=[wp_b], speedup=SPEEDUP), tmp_path, progress=False)
    assert res["gcs_error"] is None, res["gcs_error"]
    assert res["success"] and res["collisions"] == 0, res["outcome"]


def _segment_blocked(world, a_sim, b_sim, radius_m: float) -> bool:
    s = np.linspace(0.0, 1.0, 60)[:, None]
    p = np.asarray(a_sim) + s * (np.asarray(b_sim) - np.asarray(a_sim)) + np.asarray(world.start_ne_m)
    return bool((world.clearance_m(p[:, 0], p[:, 1]) < radius_m).any())


def test_fly_here_mid_mission_is_adopted_reached_around_the_obstacle_between_and_the_mission_resumes(tmp_path):
    world = _world(16.0)
    (wp1,) = path_waypoints(world, [5.0])
    # the fly-here point: the nearest open spot 4-9 m on with a tree on the straight line to it from WP 1
    start = np.asarray(world.start_ne_m)
    cands = sorted((math.hypot(n - wp1[0], e - wp1[1]), (float(n), float(e)))
                   for n in np.arange(wp1[0], wp1[0] + 9.0, 0.5) for e in np.arange(-6.0, 6.5, 0.5)
                   if 4.0 <= math.hypot(n - wp1[0], e - wp1[1]) <= 9.0
                   and world.clearance_m(n + start[0], e + start[1]) > 1.5
                   and _segment_blocked(world, wp1, (n, e), world.vehicle_radius_m))
    assert cands, "no open spot with an obstacle between in this world: pick another"
    here = cands[0][1]

    wp2 = (wp1[0] - 4.0, wp1[1])
    clicks: list[int] = []

    def gcs(ctx: GcsContext) -> None:
        c = MavClient(f"tcp:127.0.0.1:{ctx.port}")
        assert c.upload(_mission_items(ctx, [wp1, wp2])) == 0
        ctx.wait_text(lambda t: t.startswith("mission: 2 WP"), 60.0 / SPEEDUP)
        assert c.set_mode(ROVER_GUIDED) == 0
        ctx.wait_text(lambda t: t == "WP 1/2 reached", 60.0 / SPEEDUP)
        clicks.append(ctx.fly_here(c, *here, answer_s=1.0 / SPEEDUP))
        assert not any(t.startswith("fly-here refused") for t in ctx.texts()), ctx.texts()[-3:]
        ctx.wait_text(lambda t: t == "fly-here reached", 90.0 / SPEEDUP)
        # a detour: the mission resumes at WP 2 once the operator toggles out of GUIDED and back
        ctx.wait_text(lambda t: t == "holding; another mode, then GUIDED, resumes WP 2/2", 2.0 / SPEEDUP)
        assert c.set_mode(ROVER_HOLD) == 0
        ctx.wait_text(lambda t: t.startswith("HOLD: override"), 5.0 / SPEEDUP)
        assert c.set_mode(ROVER_GUIDED) == 0
        ctx.wait_text(lambda t: t == "GUIDED: mission resumed, companion flying WP 2/2", 5.0 / SPEEDUP)
        ctx.wait_text(lambda t: t == "WP 2/2 reached", 90.0 / SPEEDUP)
        c.close()

    res = run_mission(MissionSpec(vehicle="rover", difficulty="easy", seed=1, max_goal_distance_m=16.0, timeout_s=240.0,
                                  gcs=gcs, waypoints_sim_ne_m=[wp1, here, wp2], speedup=SPEEDUP), tmp_path, progress=False)
    assert res["gcs_error"] is None, res["gcs_error"]
    assert res["success"] and res["collisions"] == 0, res["outcome"]
    print(f"fly-here adopted on click {clicks[0]}")


def test_a_fence_excluding_the_shortcut_is_respected_by_the_path(tmp_path):
    world = _world(9.0)
    (wp,) = path_waypoints(world, [8.0])
    mid = (wp[0] / 2.0, wp[1] / 2.0)
    u = np.array(wp) / np.linalg.norm(wp)
    v = np.array([-u[1], u[0]])
    # a 1.6 m x 1.6 m exclusion zone across the straight line, half way
    box = [tuple(np.array(mid) + a * 0.8 * u + b * 0.8 * v) for a, b in ((-1, -1), (-1, 1), (1, 1), (1, -1))]

    def gcs(ctx: GcsContext) -> None:
        c = MavClient(f"tcp:127.0.0.1:{ctx.port}")
        fence = [(5002, 5, 4, 0, 0, 0, *ctx.lat_lon(*p), 0.0) for p in box]
        assert c.upload(fence, mission_type=1) == 0
        assert c.upload(_mission_items(ctx, [wp])) == 0
        ctx.wait_text(lambda t: t.startswith("fence: 4 items"), 60.0 / SPEEDUP)
        ctx.wait_text(lambda t: t.startswith("mission: 1 WP"), 60.0 / SPEEDUP)
        assert c.set_mode(ROVER_GUIDED) == 0
        ctx.wait_text(lambda t: t == "WP 1/1 reached", 90.0 / SPEEDUP)
        c.close()

    res = run_mission(MissionSpec(vehicle="rover", difficulty="easy", seed=1, max_goal_distance_m=9.0, timeout_s=150.0,
                                  gcs=gcs, waypoints_sim_ne_m=[wp], speedup=SPEEDUP), tmp_path, progress=False)
    assert res["gcs_error"] is None, res["gcs_error"]
    assert res["success"] and res["collisions"] == 0, res["outcome"]
    from mission.fence import points_in_polygon

    track = np.load(tmp_path / "truth_track.npy")
    start = np.asarray(world.start_ne_m)
    ne = track[:, 1:3] - start
    inside = points_in_polygon(ne[:, 0], ne[:, 1], np.array(box))
    assert not inside.any(), f"{inside.sum()} truth samples inside the exclusion zone"
