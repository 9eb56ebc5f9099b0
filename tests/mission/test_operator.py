"""The operator's convention as a state machine: GUIDED starts and resumes, any other mode is an
override; progress and refusals in STATUSTEXT; a "fly here" adopted or refused with its reason."""

from __future__ import annotations

from mission.executor import MissionExecutor, MissionInputs, Phase
from mission.goals import Goal
from mission.items import MissionPlan
from mission.operator import OperatorProtocol


def _inp(t, mode="GUIDED", pos=(0.0, 0.0, 0.0), armed=True):
    return MissionInputs(now_s=t, link_ok=True, ekf_ok=True, mode=mode, armed=armed, landed=False, position_ned_m=pos)


def _plan(*pts, **kw):
    return MissionPlan(tuple(Goal(n, e, item_seq=i + 1, **kw) for i, (n, e) in enumerate(pts)), item_count=len(pts))


def _texts(op):
    out = [t for _, t in op.texts]
    op.texts.clear()
    return out


def _link_up_in_manual(ex, op):
    """The link and the EKF come up while the operator has the vehicle in MANUAL."""
    for t in (0.0, 0.1, 0.2):
        ex.tick(_inp(t, mode="MANUAL", armed=False))
        op.tick(t, "MANUAL", False)


def test_guided_starts_any_other_mode_pauses_and_guided_resumes_from_the_current_waypoint():
    ex = MissionExecutor("rover", [], start_by_operator=True)
    op = OperatorProtocol(ex)
    _link_up_in_manual(ex, op)
    op.load(_plan((5.0, 0.0), (10.0, 0.0), (10.0, 5.0)), "autopilot")
    assert _texts(op) == ["mission: 3 WP from autopilot; GUIDED to start"]
    for t in (0.3, 0.4, 0.5):  # the companion never switches to GUIDED by itself
        assert ex.tick(_inp(t, mode="MANUAL", armed=False)) is None
    ex.tick(_inp(1.0))
    op.tick(1.0, "GUIDED", False)
    assert _texts(op) == ["GUIDED: companion flying WP 1/3"]
    ex.tick(_inp(1.1))
    assert ex.navigating
    ex.tick(_inp(2.0, pos=(5.0, 0.2, 0.0)))  # WP 1 reached
    op.tick(2.0, "GUIDED", False)
    assert _texts(op) == ["WP 1/3 reached"] and op.set_current == [2]
    ex.tick(_inp(3.0, mode="HOLD"))
    op.tick(3.0, "HOLD", False)
    assert ex.phase is Phase.OVERRIDDEN and not ex.navigating
    assert _texts(op) == ["HOLD: override, companion stopped commanding"]
    assert not op.may_command("HOLD") and op.may_command("GUIDED")
    ex.tick(_inp(5.0))
    op.tick(5.0, "GUIDED", False)
    assert ex.navigating and ex.goal_index == 1
    assert _texts(op) == ["GUIDED: companion flying WP 2/3"]


def test_an_autopilot_reboot_is_said_and_the_operators_guided_resumes():
    ex = MissionExecutor("rover", [], start_by_operator=True)
    op = OperatorProtocol(ex)
    _link_up_in_manual(ex, op)
    op.load(_plan((5.0, 0.0), (10.0, 0.0)), "autopilot")
    ex.tick(_inp(0.5))
    op.tick(0.5, "GUIDED", False)
    ex.tick(_inp(0.6))
    assert ex.navigating
    _texts(op)
    # the autopilot restarts: disarmed, in its default mode; the companion stops and says why
    ex.tick(_inp(1.0, mode="MANUAL", armed=False))
    op.tick(1.0, "MANUAL", False, reboots=1)
    assert ex.phase is Phase.OVERRIDDEN and not ex.navigating
    assert _texts(op) == ["autopilot rebooted: companion stopped; GUIDED resumes",
                          "MANUAL: override, companion stopped commanding"]
    op.tick(1.2, "MANUAL", False, reboots=1)
    assert _texts(op) == []  # said once per reboot
    assert ex.tick(_inp(1.3, mode="MANUAL", armed=False)) is None  # never re-arms by itself
    ex.tick(_inp(2.0, armed=False))  # the operator's GUIDED: arm, then on to WP 1
    assert ex.phase is Phase.ARM and ex.goal_index == 0


def test_a_goal_with_loiter_time_is_held_then_the_next_follows():
    ex = MissionExecutor("rover", [Goal(5.0, 0.0, loiter_s=3.0), Goal(10.0, 0.0)])
    ex._took_control = True
    ex.phase = Phase.NAVIGATE
    ex.tick(_inp(0.0, pos=(5.0, 0.0, 0.0)))
    assert ex.holding and not ex.navigating
    ex.tick(_inp(2.5, pos=(5.0, 0.0, 0.0)))
    assert ex.holding
    ex.tick(_inp(3.1, pos=(5.0, 0.0, 0.0)))
    assert ex.navigating and ex.goal_index == 1 and ex.pop_reached() == [0]


def test_a_refused_mission_flies_nothing_and_says_which_item():
    ex = MissionExecutor("rover", [], start_by_operator=True)
    op = OperatorProtocol(ex)
    op.load(_plan((5.0, 0.0)), "autopilot")
    _texts(op)
    op.refuse("item 2: DO_SET_SERVO (183) not supported", "autopilot")
    assert ex.goals == [] and ex.goal is None
    assert _texts(op) == ["mission refused: item 2: DO_SET_SERVO (183) not supported; holding"]


def test_a_new_mission_mid_flight_replaces_the_old_one_from_the_autopilots_current_item():
    ex = MissionExecutor("rover", [])
    op = OperatorProtocol(ex)
    op.load(_plan((5.0, 0.0), (10.0, 0.0)), "autopilot")
    ex._took_control, ex.phase = True, Phase.NAVIGATE
    op.tick(0.0, "GUIDED", False)
    _texts(op)
    op.load(_plan((1.0, 1.0), (2.0, 2.0), (3.0, 3.0)), "autopilot", current_item=2)
    assert ex.navigating and ex.goal_index == 1 and ex.goal.item_seq == 2
    assert _texts(op) == ["new mission: 3 WP from autopilot, from WP 2"]


def test_fly_here_is_adopted_or_refused_with_the_reason_and_said_once():
    ex = MissionExecutor("rover", [Goal(5.0, 0.0)])
    ex._took_control, ex.phase = True, Phase.NAVIGATE
    op = OperatorProtocol(ex)
    assert not op.fly_here(3.0, 3.0, None, lambda n, e: "goal inside an obstacle")
    assert not op.fly_here(3.2, 3.0, None, lambda n, e: "goal inside an obstacle")
    assert _texts(op) == ["fly-here refused: goal inside an obstacle; holding"]
    assert ex.goal == Goal(5.0, 0.0)  # the refused target changed nothing
    assert op.fly_here(8.0, -2.0, None, lambda n, e: "")
    assert (ex.goal.north_m, ex.goal.east_m) == (8.0, -2.0) and ex.navigating
    assert op.is_fly_here(8.3, -2.0) and not op.is_fly_here(0.0, 0.0)
    assert _texts(op) == ["fly-here adopted: 8.0 N -2.0 E, planning around obstacles"]
    ex.tick(_inp(1.0, pos=(8.0, -2.0, 0.0)))
    op.tick(1.0, "GUIDED", False)
    assert _texts(op) == ["fly-here reached"] and ex.phase is Phase.DONE


def test_a_fly_here_mid_mission_is_a_detour_and_the_next_guided_resumes_the_mission_where_it_left():
    ex = MissionExecutor("rover", [], start_by_operator=True)
    op = OperatorProtocol(ex)
    ex.tick(_inp(0.0, mode="MANUAL", armed=False))
    op.tick(0.0, "MANUAL", False)
    op.load(_plan((5.0, 0.0), (10.0, 0.0), (10.0, 5.0)), "autopilot")
    ex.tick(_inp(1.0))
    op.tick(1.0, "GUIDED", False)
    ex.tick(_inp(1.1))
    ex.tick(_inp(1.2))
    assert ex.navigating
    ex.tick(_inp(2.0, pos=(5.0, 0.0, 0.0)))  # WP 1 reached: flying to WP 2
    op.tick(2.0, "GUIDED", False)
    _texts(op)
    assert op.fly_here(3.0, 4.0, None, lambda n, e: "")
    ex.tick(_inp(3.0, pos=(3.0, 4.0, 0.0)))
    op.tick(3.0, "GUIDED", False)
    assert _texts(op) == ["fly-here adopted: 3.0 N 4.0 E, planning around obstacles", "fly-here reached",
                          "holding; another mode, then GUIDED, resumes WP 2/3"]
    assert ex.goal is None and not ex.navigating
    for t, mode in ((4.0, "HOLD"), (5.0, "GUIDED")):  # the operator toggles the mode
        ex.tick(_inp(t, mode=mode, pos=(3.0, 4.0, 0.0)))
        op.tick(t, mode, False)
    ex.tick(_inp(5.1, pos=(3.0, 4.0, 0.0)))
    assert ex.navigating and (ex.goal.north_m, ex.goal.east_m) == (10.0, 0.0)
    assert _texts(op) == ["HOLD: override, companion stopped commanding", "GUIDED: mission resumed, companion flying WP 2/3"]
    ex.tick(_inp(6.0, pos=(10.0, 0.0, 0.0)))
    op.tick(6.0, "GUIDED", False)
    assert _texts(op) == ["WP 2/3 reached"] and op.set_current[-1] == 3


def test_blocked_is_told_once_per_episode():
    ex = MissionExecutor("rover", [Goal(5.0, 0.0), Goal(9.0, 0.0)])
    ex._took_control, ex.phase = True, Phase.NAVIGATE
    op = OperatorProtocol(ex, blocked_after_s=3.0)
    op._mode = "GUIDED"
    for t in (0.0, 1.0, 2.0, 3.5, 4.0, 5.0):
        op.tick(t, "GUIDED", True)
    assert _texts(op) == ["WP 1/2 blocked: no route, holding"]
    op.tick(6.0, "GUIDED", False)
    for t in (7.0, 10.5):
        op.tick(t, "GUIDED", True)
    assert _texts(op) == ["WP 1/2 blocked: no route, holding"]


def test_speed_of_a_waypoint_never_exceeds_the_gate():
    op = OperatorProtocol(MissionExecutor("rover", []))
    assert op.with_speed(Goal(1.0, 1.0, speed_m_s=0.8), 1.5) == 0.8
    assert op.with_speed(Goal(1.0, 1.0, speed_m_s=3.0), 1.5) == 1.5
    assert op.with_speed(Goal(1.0, 1.0), 1.5) == 1.5


def test_companion_run_rejects_a_bad_mission_file_with_exit_code_2(tmp_path, caplog):
    from companion.app import main

    bad = tmp_path / "m.waypoints"
    bad.write_text("QGC WPL 110\n0\t1\t0\t16\n")
    assert main(["--mission", str(bad)]) == 2
    assert "line 2: 12 fields expected" in caplog.text
    assert main(["--mission", str(tmp_path / "m.kml")]) == 2
    assert "mission files are .plan (QGroundControl) or .waypoints" in caplog.text
    assert main(["--mission", str(tmp_path / "missing.plan")]) == 2
    assert "cannot read plan file" in caplog.text
    assert main(["--goal", "1,2", "--mission", str(bad)]) == 2
