import json

import pytest

from companion.errors import MissionError
from companion.geometry.geodetic import GeoOrigin
from mission.executor import CommandKind, MissionExecutor, MissionInputs, Phase
from mission.goals import Goal, load_mission_file, parse_cli_goal
from mission.items import MissionContext


def inputs(t, **kw):
    base = dict(now_s=t, link_ok=True, ekf_ok=True, mode="MANUAL", armed=False, landed=True,
                position_ned_m=(0.0, 0.0, 0.0))
    base.update(kw)
    return MissionInputs(**base)


def test_rover_sequence_to_goal():
    ex = MissionExecutor("rover", [Goal(10.0, 0.0)])
    assert ex.tick(inputs(0.0, link_ok=False)) is None and ex.phase is Phase.WAIT_LINK
    ex.tick(inputs(0.1))
    assert ex.phase is Phase.WAIT_EKF
    ex.tick(inputs(0.2))
    cmd = ex.tick(inputs(0.3))
    assert cmd.kind is CommandKind.SET_MODE and cmd.mode == "GUIDED"
    assert ex.tick(inputs(0.4)) is None  # rate-limited retry
    ex.tick(inputs(0.5, mode="GUIDED"))
    assert ex.tick(inputs(0.6, mode="GUIDED")).kind is CommandKind.ARM
    ex.tick(inputs(0.7, mode="GUIDED", armed=True))
    assert ex.navigating
    ex.tick(inputs(5.0, mode="GUIDED", armed=True, position_ned_m=(5.0, 0.0, 0.0)))
    assert ex.navigating
    ex.tick(inputs(9.0, mode="GUIDED", armed=True, position_ned_m=(9.5, 0.2, 0.0)))
    assert ex.phase is Phase.DONE and ex.finished


def test_copter_takes_off_then_refuses_to_land_without_descent_permission():
    ex = MissionExecutor("copter", [Goal(5.0, 0.0, land_at_goal=True)], cruise_height_m=3.0)
    t = 0.0
    for _ in range(3):
        ex.tick(inputs(t))
        t += 0.1
    ex.tick(inputs(t, mode="GUIDED"))
    ex.tick(inputs(t + 0.1, mode="GUIDED", armed=True))
    assert ex.phase is Phase.TAKEOFF
    cmd = ex.tick(inputs(t + 0.2, mode="GUIDED", armed=True))
    assert cmd.kind is CommandKind.TAKEOFF and cmd.altitude_m == 3.0
    ex.tick(inputs(t + 3, mode="GUIDED", armed=True, landed=False, position_ned_m=(0, 0, -2.9)))
    assert ex.navigating
    at_goal = dict(mode="GUIDED", armed=True, landed=False, position_ned_m=(5.0, 0.0, -3.0))
    ex.tick(inputs(t + 6, **at_goal))
    assert ex.phase is Phase.LAND
    # the hover settles for land_settle_s (2 s) before any landing, even with descent allowed
    assert ex.tick(inputs(t + 7, allow_descent=True, **at_goal)) is None and not ex.landing_refused
    assert ex.tick(inputs(t + 8.5, allow_descent=False, **at_goal)) is None
    assert ex.landing_refused
    assert ex.hovering_at_goal  # the daemon holds it near the goal meanwhile
    # descent allowed, but the vehicle waits 2.5 m short of the goal (its camera on the spot): no landing there
    short = {**at_goal, "position_ned_m": (2.5, 0.0, -3.0)}
    assert ex.tick(inputs(t + 9, allow_descent=True, **short)) is None
    assert ex.tick(inputs(t + 9.5, allow_descent=True, **at_goal)).kind is CommandKind.LAND
    assert not ex.hovering_at_goal  # the autopilot's LAND mode has it now
    ex.tick(inputs(t + 12, **{**at_goal, "mode": "LAND", "landed": True}))
    assert ex.phase is Phase.DONE


def test_operator_override_stops_the_executor():
    ex = MissionExecutor("rover", [Goal(10.0, 0.0)])
    for i, mode in enumerate(["MANUAL", "MANUAL", "MANUAL", "GUIDED"]):
        ex.tick(inputs(i, mode=mode))
    assert ex.phase is Phase.ARM
    assert ex.tick(inputs(5, mode="HOLD")) is None
    assert ex.phase is Phase.OVERRIDDEN and "HOLD" in ex.reason


def test_arming_retries_are_bounded():
    ex = MissionExecutor("rover", [Goal(1.0, 1.0)], retry_interval_s=1.0, max_retries=3)
    for i in range(3):
        ex.tick(inputs(i * 0.01, mode="GUIDED"))
    assert ex.phase is Phase.ARM
    issued = [ex.tick(inputs(10 + i, mode="GUIDED")) for i in range(5)]
    assert sum(c is not None for c in issued) == 3
    assert ex.phase is Phase.FAILED and "arm" in ex.reason


def test_cli_goal_parsing():
    g = parse_cli_goal("12.5,-3")
    assert (g.north_m, g.east_m, g.down_m) == (12.5, -3.0, None)
    with pytest.raises(MissionError, match="NORTH_M,EAST_M"):
        parse_cli_goal("12.5")
    with pytest.raises(MissionError, match="numbers"):
        parse_cli_goal("north,3")
    with pytest.raises(MissionError, match="finite"):
        parse_cli_goal("nan,3")


def _plan(items):
    return {"fileType": "Plan", "version": 1, "mission": {"items": items}}


def test_plan_file_waypoints_and_errors(tmp_path):
    o = GeoOrigin(-35.0, 149.0, 600.0)
    lat, lon, _ = o.to_geodetic(20.0, 10.0, 0.0)
    wp = {"type": "SimpleItem", "command": 16, "frame": 3, "params": [0, 0, 0, 0, lat, lon, 4.0]}
    land = {"type": "SimpleItem", "command": 21, "frame": 3, "params": [0, 0, 0, 0, lat, lon, 0]}
    p = tmp_path / "m.plan"
    p.write_text(json.dumps(_plan([{"type": "SimpleItem", "command": 22, "frame": 3, "params": [0] * 7}, wp, land])))
    ctx = MissionContext(o, "copter")
    wp_goal, land_goal = load_mission_file(p, ctx).goals
    assert abs(wp_goal.north_m - 20.0) < 1e-6 and abs(wp_goal.east_m - 10.0) < 1e-6 and wp_goal.down_m == -4.0
    assert not wp_goal.land_at_goal and land_goal.land_at_goal and land_goal.item_seq == 3
    p.write_text(json.dumps(_plan([{**wp, "command": 183}])))
    with pytest.raises(MissionError, match=r"item 1: DO_SET_SERVO \(183\) not supported"):
        load_mission_file(p, ctx)
    p.write_text("{not json")
    with pytest.raises(MissionError, match="not valid JSON"):
        load_mission_file(p, ctx)
    p.write_text(json.dumps({"fileType": "KML"}))
    with pytest.raises(MissionError, match="fileType"):
        load_mission_file(p, ctx)


def test_without_a_goal_nothing_is_commanded_until_one_arrives():
    ex = MissionExecutor("rover", [])
    cmds = [ex.tick(inputs(t * 0.1)) for t in range(50)]
    assert all(c is None for c in cmds) and ex.phase is Phase.IDLE and not ex.navigating
    ex.add_goal(Goal(3.0, 4.0))
    ex.tick(inputs(6.0))
    assert ex.tick(inputs(6.1)).kind is CommandKind.SET_MODE


def test_px4_copter_arms_and_takes_off_in_hold_then_prestreams_before_offboard():
    from companion.io.autopilot_profile import PX4_COPTER

    ex = MissionExecutor("copter", [Goal(5.0, 0.0, land_at_goal=True)], cruise_height_m=3.0, profile=PX4_COPTER)
    hold = dict(mode="AUTO.LOITER")
    ex.tick(inputs(0.0, **hold))
    ex.tick(inputs(0.1, **hold))
    assert ex.phase is Phase.ARM  # no mode change first: PX4 arms in Hold
    assert ex.tick(inputs(0.2, **hold)).kind is CommandKind.ARM
    ex.tick(inputs(0.3, armed=True, **hold))
    cmd = ex.tick(inputs(0.4, armed=True, **hold))
    assert cmd.kind is CommandKind.TAKEOFF and cmd.altitude_m == 3.0
    flying = dict(armed=True, landed=False, position_ned_m=(0.0, 0.0, -2.9))
    ex.tick(inputs(3.0, mode="AUTO.TAKEOFF", **flying))
    assert ex.phase is Phase.GUIDED and ex.prestreaming and not ex.navigating
    # setpoints stream for prestream_s (1 s) before OFFBOARD is asked for
    assert ex.tick(inputs(3.2, **hold, **flying)) is None
    assert ex.tick(inputs(3.9, **hold, **flying)) is None
    cmd = ex.tick(inputs(4.1, **hold, **flying))
    assert cmd.kind is CommandKind.SET_MODE and cmd.mode == "OFFBOARD"
    ex.tick(inputs(4.3, mode="OFFBOARD", **flying))
    assert ex.navigating and not ex.prestreaming
    # AUTO.LAND is the companion's own landing; any other mode is the operator (or a failsafe)
    ex.tick(inputs(5.0, mode="AUTO.LOITER", **flying))
    assert ex.phase is Phase.OVERRIDDEN and "AUTO.LOITER" in ex.reason


def test_ardupilot_profile_is_the_default_and_px4_rovers_are_refused():
    from companion.io.autopilot_profile import ARDUCOPTER, ARDUROVER, PX4_COPTER, profile_for

    assert profile_for(None, "copter") is ARDUCOPTER and profile_for(3, "rover") is ARDUROVER
    assert profile_for(12, "copter") is PX4_COPTER
    assert PX4_COPTER.guided_mode == "OFFBOARD" and PX4_COPTER.hold_mode == "AUTO.LOITER"
    assert PX4_COPTER.hold_resend_s < 0.5  # inside PX4's COM_OF_LOSS_T (1 s) with margin
    with pytest.raises(ValueError, match="copter only"):
        profile_for(12, "rover")
    assert MissionExecutor("rover", []).profile is ARDUROVER
def _copter_at_goal(ex: MissionExecutor) -> tuple[float, dict]:
    """Drive a landing copter's executor to its goal; returns the time and the at-goal inputs."""
    t = 0.0
    for _ in range(3):
        ex.tick(inputs(t))
        t += 0.1
    ex.tick(inputs(t, mode="GUIDED"))
    ex.tick(inputs(t + 0.1, mode="GUIDED", armed=True))
    ex.tick(inputs(t + 0.2, mode="GUIDED", armed=True))
    ex.tick(inputs(t + 3, mode="GUIDED", armed=True, landed=False, position_ned_m=(0, 0, -2.9)))
    at_goal = dict(mode="GUIDED", armed=True, landed=False, position_ned_m=(5.0, 0.0, -3.0))
    ex.tick(inputs(t + 6, **at_goal))
    assert ex.phase is Phase.LAND
    return t + 6, at_goal


@pytest.mark.parametrize("mode", ["LOITER", "RTL"])
def test_a_landing_refused_too_long_ends_the_mission_handed_over(mode):
    """Refused at the goal for land_refused_timeout_s, the copter stops waiting: it switches to the
    configured mode (retried until the vehicle is in it) and ends NOT_LANDED, saying what it needs."""
    from mission.executor import LANDING_NEEDS

    ex = MissionExecutor("copter", [Goal(5.0, 0.0, land_at_goal=True)], land_refused_timeout_s=30.0,
                         land_refused_mode=mode)
    t0, at_goal = _copter_at_goal(ex)
    for dt in (3.0, 10.0, 29.5):
        assert ex.tick(inputs(t0 + dt, allow_descent=False, **at_goal)) is None
        assert ex.phase is Phase.LAND and ex.landing_refused and not ex.finished
    cmd = ex.tick(inputs(t0 + 30.1, allow_descent=False, **at_goal))
    assert cmd is not None and cmd.kind is CommandKind.SET_MODE and cmd.mode == mode
    assert ex.phase is Phase.HAND_OVER and ex.reason == LANDING_NEEDS and not ex.finished
    assert not ex.hovering_at_goal
    # still GUIDED (the mode change not confirmed yet): asked again, rate-limited; not an override
    assert ex.tick(inputs(t0 + 30.6, allow_descent=False, **at_goal)) is None
    again = ex.tick(inputs(t0 + 32.6, allow_descent=False, **at_goal))
    assert again is not None and again.mode == mode and ex.phase is Phase.HAND_OVER
    ex.tick(inputs(t0 + 33.0, **{**at_goal, "mode": mode}))
    assert ex.phase is Phase.NOT_LANDED and ex.finished
    assert LANDING_NEEDS in ex.reason and mode in ex.reason
    assert ex.tick(inputs(t0 + 40.0, **{**at_goal, "mode": mode})) is None  # ended: nothing more


def test_without_a_landing_timeout_the_copter_waits_at_the_goal():
    ex = MissionExecutor("copter", [Goal(5.0, 0.0, land_at_goal=True)], land_refused_timeout_s=0.0)
    t0, at_goal = _copter_at_goal(ex)
    assert ex.tick(inputs(t0 + 3600.0, allow_descent=False, **at_goal)) is None
    assert ex.phase is Phase.LAND and ex.landing_refused and ex.hovering_at_goal


def test_the_landing_timeout_and_mode_are_checked_config():
    from companion.safety.config import SafetyConfig

    SafetyConfig().validate()
    with pytest.raises(ValueError, match="land_refused_mode"):
        SafetyConfig(land_refused_mode="LAND").validate()
    with pytest.raises(ValueError, match="land_refused_timeout_s"):
        SafetyConfig(land_refused_timeout_s=-1.0).validate()
