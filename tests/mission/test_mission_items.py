"""Mission items -> goals (one conversion for the autopilot's mission and for files), mission files
(.plan, .waypoints), the fence's geometry and the download state machine."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from companion.errors import MissionError
from companion.geometry.geodetic import GeoOrigin
from mission.fence import fence_from_items
from mission.goals import load_mission_file, read_waypoints_items
from mission.items import MissionContext, MissionItem, plan_from_items
from mission.protocol import MAV_MISSION_DENIED, MissionDownload, MissionSync

ORIGIN = GeoOrigin(-35.363261, 149.165230, 584.0)


def _ll(north_m: float, east_m: float) -> tuple[float, float]:
    lat, lon, _ = ORIGIN.to_geodetic(north_m, east_m, 0.0)
    return lat, lon


def _wp(seq: int, north_m: float, east_m: float, alt_m: float = 3.0, radius_m: float = 0.0, frame: int = 3,
        command: int = 16, p1: float = 0.0) -> MissionItem:
    lat, lon = _ll(north_m, east_m)
    return MissionItem(seq, command, frame, p1, radius_m, 0.0, 0.0, lat, lon, alt_m)


def _ctx(kind: str = "copter", **kw) -> MissionContext:
    return MissionContext(ORIGIN, kind, home_ned_m=(1.0, 2.0, -0.5), default_radius_m=1.5, max_speed_m_s=2.0, **kw)


def test_waypoints_in_every_supported_frame_land_where_they_are_meant():
    items = [
        _wp(1, 10.0, 0.0, alt_m=4.0, radius_m=0.7),  # relative to home (down of home -0.5)
        MissionItem(2, 16, 1, x=5.0, y=-3.0, z=-2.5),  # local NED from the EKF origin
        _wp(3, 0.0, 8.0, alt_m=590.0, frame=0),  # AMSL
    ]
    plan = plan_from_items(items, _ctx())
    g = plan.goals
    assert [x.item_seq for x in g] == [1, 2, 3]
    assert g[0].north_m == pytest.approx(10.0, abs=0.01) and g[0].east_m == pytest.approx(0.0, abs=0.01)
    assert g[0].down_m == pytest.approx(-4.5) and g[0].acceptance_radius_m == 0.7
    assert (g[1].north_m, g[1].east_m, g[1].down_m) == (5.0, -3.0, -2.5)
    assert g[1].acceptance_radius_m == 1.5  # no radius in the item: WP_RADIUS / WPNAV_RADIUS
    assert g[2].down_m == pytest.approx(584.0 - 590.0)
    # a rover keeps to the ground: no heights
    assert all(x.down_m is None for x in plan_from_items(items, _ctx("rover")).goals)
    # the copter flies its cruise height above the mapped ground, and says so for altitudes off it
    assert plan.notes == ("WP altitudes 2-6 m above home not flown: the companion flies 3.0 m above the mapped ground",)
    assert plan_from_items([_wp(1, 10.0, 0.0, alt_m=3.3)], _ctx()).notes == ()


def test_takeoff_land_loiter_rtl_and_speed_become_what_the_executor_does():
    items = [
        MissionItem(1, 22, 3, z=5.0),  # takeoff to 5 m
        MissionItem(2, 178, 2, 1.0, 9.0),  # DO_CHANGE_SPEED 9 m/s: capped at 2 m/s
        _wp(3, 10.0, 0.0),
        MissionItem(4, 19, 3, 4.0),  # loiter 4 s at the previous waypoint
        MissionItem(5, 178, 2, 1.0, 1.0),
        _wp(6, 10.0, 10.0),
        MissionItem(7, 20, 2),  # home
    ]
    plan = plan_from_items(items, _ctx())
    assert plan.takeoff_height_m == 5.0
    g = plan.goals
    assert len(g) == 3
    assert g[0].speed_m_s == 2.0 and g[0].loiter_s == 4.0
    assert g[1].speed_m_s == 1.0
    assert (g[2].north_m, g[2].east_m, g[2].item_seq) == (1.0, 2.0, 7) and g[2].land_at_goal
    assert any("capped" in n for n in plan.notes)
    land = plan_from_items([_wp(1, 3.0, 3.0), MissionItem(2, 21, 3)], _ctx()).goals
    assert len(land) == 1 and land[0].land_at_goal


@pytest.mark.parametrize("item, words", [
    (MissionItem(1, 183, 2, 9, 1500), "item 1: DO_SET_SERVO (183) not supported"),
    (MissionItem(1, 16, 3, x=math.nan, y=149.0, z=3.0), "item 1: WAYPOINT: coordinates are not finite"),
    (MissionItem(1, 16, 3, x=95.0, y=149.0, z=3.0), "latitude/longitude out of range"),
    (MissionItem(1, 16, 10, x=-35.36, y=149.16, z=3.0), "frame 10 not supported"),
    (MissionItem(1, 16, 3, x=0.0, y=0.0, z=3.0), "0, 0"),
    (MissionItem(1, 19, 3, -5.0), "loiter time"),
])
def test_an_item_that_cannot_be_flown_is_refused_with_its_number(item, words):
    with pytest.raises(MissionError, match=words.replace("(", r"\(").replace(")", r"\)")):
        plan_from_items([_wp(0, 0, 0), item] if item.seq != 0 else [item], _ctx(), skip_home=True)


def test_a_waypoint_beyond_reach_and_a_rover_landing_are_refused():
    with pytest.raises(MissionError, match="item 2: WAYPOINT: 2000 m from home"):
        plan_from_items([_wp(1, 5.0, 0.0), _wp(2, 2001.0, 2.0)], _ctx())
    with pytest.raises(MissionError, match="a rover cannot land"):
        plan_from_items([_wp(1, 5.0, 0.0), MissionItem(2, 21, 3)], _ctx("rover"))
    with pytest.raises(MissionError, match="no waypoint"):
        plan_from_items([MissionItem(1, 22, 3, z=3.0)], _ctx())


def test_plan_and_waypoints_files_give_the_same_goals(tmp_path):
    pts = [(8.0, 0.0), (8.0, 6.0), (0.0, 6.0)]
    plan_items = [{"type": "SimpleItem", "command": 22, "frame": 3, "params": [0, 0, 0, None, 0, 0, 3],
                   "autoContinue": True}]
    lines = ["QGC WPL 110", "0\t1\t0\t16\t0\t0\t0\t0\t%.8f\t%.8f\t584.0\t1" % (ORIGIN.lat_deg, ORIGIN.lon_deg),
             "1\t0\t3\t22\t0\t0\t0\t0\t0\t0\t3\t1"]
    for i, (n, e) in enumerate(pts):
        lat, lon = _ll(n, e)
        plan_items.append({"type": "SimpleItem", "command": 16, "frame": 3, "params": [0, 0.8, 0, None, lat, lon, 3]})
        lines.append(f"{i + 2}\t0\t3\t16\t0\t0.8\t0\t0\t{lat:.8f}\t{lon:.8f}\t3\t1")
    (tmp_path / "m.plan").write_text(json.dumps({"fileType": "Plan", "mission": {"items": plan_items}}))
    (tmp_path / "m.waypoints").write_text("\n".join(lines) + "\n")
    a = load_mission_file(tmp_path / "m.plan", _ctx()).goals
    b = load_mission_file(tmp_path / "m.waypoints", _ctx()).goals
    assert len(a) == len(b) == 3
    for ga, gb, (n, e) in zip(a, b, pts):
        assert (ga.north_m, ga.east_m) == pytest.approx((gb.north_m, gb.east_m), abs=1e-3)
        assert (ga.north_m, ga.east_m) == pytest.approx((n, e), abs=0.01)
        assert ga.acceptance_radius_m == gb.acceptance_radius_m == 0.8


def test_bad_mission_files_name_the_line_or_the_item(tmp_path):
    p = tmp_path / "bad.waypoints"
    p.write_text("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t1\t2\t3\t1\n1\t0\t3\t16\t0\t0\n")
    with pytest.raises(MissionError, match="line 3: 12 fields expected"):
        read_waypoints_items(p)
    p.write_text("QGC WPL 120\n")
    with pytest.raises(MissionError, match="line 1 must be 'QGC WPL 110'"):
        read_waypoints_items(p)
    q = tmp_path / "bad.plan"
    q.write_text(json.dumps({"fileType": "Plan", "mission": {"items": [{"type": "ComplexItem", "complexItemType": "survey"}]}}))
    with pytest.raises(MissionError, match="item 1: only SimpleItem is supported, got 'survey'"):
        load_mission_file(q, _ctx())
    with pytest.raises(MissionError, match=r"\.plan .* or \.waypoints"):
        load_mission_file(tmp_path / "m.kml", _ctx())


def test_fence_polygons_and_circles_include_and_exclude():
    sq = [(0.0, 0.0), (0.0, 20.0), (20.0, 20.0), (20.0, 0.0)]
    items = [MissionItem(i, 5001, 5, 4.0, x=_ll(*p)[0], y=_ll(*p)[1], mission_type=1) for i, p in enumerate(sq)]
    c = _ll(10.0, 10.0)
    items.append(MissionItem(4, 5004, 5, 3.0, x=c[0], y=c[1], mission_type=1))
    fence = fence_from_items(items, ORIGIN)
    assert fence.allows(5.0, 5.0)
    assert not fence.allows(-1.0, 5.0) and fence.why_not(-1.0, 5.0) == "outside the fence"
    assert not fence.allows(10.0, 11.0) and fence.why_not(10.0, 11.0) == "inside a fence exclusion zone"
    n, e = np.meshgrid(np.arange(-5, 25, 1.0), np.arange(-5, 25, 1.0), indexing="ij")
    mask = fence.allowed_mask(n, e)
    loop = np.array([[fence.allows(a, b) for b in np.arange(-5, 25, 1.0)] for a in np.arange(-5, 25, 1.0)])
    assert (mask == loop).all() and mask.sum() > 0
    with pytest.raises(MissionError, match="last polygon has 3 of 4"):
        fence_from_items(items[:3], ORIGIN)


def test_download_runs_the_protocol_retries_and_reports_a_truncated_transfer():
    d = MissionDownload(0, now_s=0.0, retry_s=1.0, max_retries=3)
    assert d.first.kind == "request_list"
    out = d.on_count(3, 0.1)
    assert [(o.kind, o.seq) for o in out] == [("request_int", 0)]
    out = d.on_item(MissionItem(0, 16, 0), 0.2)
    assert [(o.kind, o.seq) for o in out] == [("request_int", 1)]
    assert d.on_item(MissionItem(0, 16, 0), 0.25) == []  # a duplicate: ignored
    assert d.poll(0.9) == []
    assert [(o.kind, o.seq) for o in d.poll(1.3)] == [("request_int", 1)]  # retried
    assert [(o.kind, o.seq) for o in d.poll(2.4)] == [("request_int", 1)]
    assert d.poll(3.5) == [] and d.state == "failed"
    assert "no item 1 of 3 after 3 requests" in d.error and d.items == []


def test_sync_downloads_again_when_the_plan_id_changes_and_backs_off_while_another_client_uploads():
    s = MissionSync(types=(0,), retry_s=1.0, quiet_s=2.0)
    s.on_mission_current(111, 0, 2, 0.0)
    out = s.poll(0.0)
    assert [o.kind for o in out] == ["request_list"]
    s.on_count(0, 1, 0.1)
    s.on_item(MissionItem(0, 16, 0), 0.2)
    assert s.pop_results()[0].items is not None and s.poll(0.3) == []
    s.on_mission_current(111, 0, 2, 1.0)
    assert s.poll(1.1) == []  # same id: nothing to do
    s.on_mission_current(222, 0, 2, 2.0)  # a GCS uploaded a new mission
    assert [o.kind for o in s.poll(2.1)] == ["request_list"]
    s.on_ack(0, MAV_MISSION_DENIED, 2.2)  # ... or is still uploading one: back off, quietly
    assert s.pop_results() == []
    assert s.poll(3.0) == [] and [o.kind for o in s.poll(4.3)] == ["request_list"]


def test_the_harness_writes_a_waypoints_file_the_daemon_reads_back_to_the_same_points(tmp_path):
    from sitl.harness.mission import mission_file_waypoints, write_waypoints_file
    from sitl.vehicle.geo import GeoOrigin as SimOrigin

    o = SimOrigin(ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_m)
    pts = [(4.0, 0.5), (8.0, -1.0), (12.0, 2.0)]
    p = write_waypoints_file(tmp_path / "m.waypoints", pts, o)
    assert np.allclose(mission_file_waypoints(p, o), pts, atol=0.01)
    goals = load_mission_file(p, _ctx("rover")).goals
    # the daemon's WGS-84 tangent plane and the simulator's sphere differ by 0.3 % northwards
    assert np.allclose([(g.north_m, g.east_m) for g in goals], pts, rtol=0.005, atol=0.01)


def test_a_download_done_before_the_first_mission_current_is_checked_once_against_it():
    """Regression: a GCS upload finishing before the companion's first MISSION_CURRENT left the
    companion with the empty mission it had fetched at start-up."""
    s = MissionSync(types=(0,))
    s.poll(0.0)
    s.on_count(0, 1, 0.1)
    s.on_item(MissionItem(0, 16, 0), 0.2)  # home only: the GCS had not uploaded yet
    assert len(s.pop_results()) == 1
    s.on_mission_current(555, 0, 4, 1.0)  # the first id seen, already the GCS's new mission
    assert [o.kind for o in s.poll(1.1)] == ["request_list"]
    s.on_count(0, 1, 1.2)
    s.on_item(MissionItem(0, 16, 0), 1.3)
    assert s.pop_results()[0].plan_id == 555
    s.on_mission_current(555, 0, 4, 2.0)
    assert s.poll(2.1) == []  # known version: nothing more
