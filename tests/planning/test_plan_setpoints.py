"""Setpoint generation: the trusted-range speed limit, carrot following, type masks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.planning.config import PlanningConfig
from companion.planning.setpoints import (
    COPTER_MASK_POS_VEL_YAW,
    ROVER_MASK_VEL_YAW,
    ROVER_MASK_VELOCITY,
    SetpointGenerator,
    max_safe_speed,
    project_on_path,
    trusted_range_m,
)
from companion.safety.gate import filter_setpoint
from companion.types import Action, CameraIntrinsics, DepthMap, GateDecision, Path
from companion.vehicle import VehicleConfig


@pytest.mark.parametrize("R,L,a,m", [(10.0, 0.25, 1.5, 0.5), (3.0, 0.5, 2.0, 1.0), (50.0, 0.1, 3.0, 0.0)])
def test_speed_limit_meets_the_stopping_budget_exactly(R, L, a, m) -> None:
    v = max_safe_speed(R, L, a, m)
    # latency x v + v^2 / 2a == R - margin
    assert L * v + v * v / (2 * a) == pytest.approx(R - m, rel=1e-9)
    assert max_safe_speed(R, L, a, m) > max_safe_speed(R - 1.0, L, a, m)


def test_speed_limit_is_zero_without_room_and_unbounded_with_infinite_range() -> None:
    assert max_safe_speed(0.4, 0.2, 1.0, 0.5) == 0.0
    assert max_safe_speed(float("nan"), 0.2, 1.0, 0.5) == 0.0
    assert max_safe_speed(math.inf, 0.2, 1.0, 0.5) == math.inf


def test_trusted_range_is_where_sigma_stays_below_the_bound() -> None:
    K = CameraIntrinsics.from_fov(64, 48, 90)
    rows = np.linspace(1.0, 20.0, 48, dtype=np.float32)[:, None]
    depth = np.repeat(rows, 64, axis=1)
    sigma = 0.01 * depth**2  # sigma 0.3 at ~5.48 m
    dm = DepthMap(0.0, depth, sigma.astype(np.float32), np.ones((48, 64), bool), K, np.eye(4), "t")
    r = trusted_range_m(dm, 0.3, percentile=100.0)
    assert math.sqrt(0.3 / 0.01) - 0.5 < r <= math.sqrt(0.3 / 0.01)
    dm.valid[:] = False
    assert trusted_range_m(dm, 0.3) == 0.0


def _straight(n: float = 20.0) -> Path:
    wp = np.array([[0.0, 0.0], [n, 0.0]])
    return Path(0.0, wp, np.array([-3.0, -3.0]), n)


def test_setpoint_speed_obeys_trusted_range_and_cruise_speed() -> None:
    pc = PlanningConfig(latency_s=0.25, stop_margin_m=0.5, lookahead_m=1.5)
    gen = SetpointGenerator(pc, VehicleConfig(kind="rover", max_speed_m_s=3.0, max_accel_m_s2=1.5))
    for R in (1.4, 3.0, 6.0, 30.0):
        sp = gen.step(_straight(), (2.0, 0.2, 0.0), 1.0, R)
        v = math.hypot(*sp.velocity_ned_m_s[:2])
        # the stopping budget ends where the inflation begins: margin + footprint + clearance
        reserve = 0.5 + gen.vehicle.footprint_radius_m + pc.clearance_m
        assert v == pytest.approx(min(3.0, max_safe_speed(R, 0.25, 1.5, reserve)), rel=1e-6)
        # moving: velocity only; stopped: zero velocity with a yaw (see the setpoints module doc)
        assert sp.type_mask == (ROVER_MASK_VELOCITY if v > 0 else ROVER_MASK_VEL_YAW)
        assert sp.velocity_ned_m_s[2] == 0.0
    # an obstacle at the trusted range leaves no room once its inflation is counted: stop
    reserve = 0.5 + gen.vehicle.footprint_radius_m + pc.clearance_m
    assert gen.speed_limit(reserve - 0.01) == 0.0 and gen.speed_limit(reserve + 0.2) > 0.0
    # the carrot is lookahead ahead along the path, and the velocity points at it
    assert sp.position_ned_m[0] == pytest.approx(3.5, abs=0.05)
    assert abs(sp.yaw_rad) < 0.2


def test_setpoint_brakes_to_the_goal_and_stops_there() -> None:
    gen = SetpointGenerator(PlanningConfig(), VehicleConfig(kind="rover", max_speed_m_s=3.0, max_accel_m_s2=1.0))
    sp = gen.step(_straight(10.0), (8.0, 0.0, 0.0), 0.0, 100.0)
    assert math.hypot(*sp.velocity_ned_m_s[:2]) <= math.sqrt(2 * 1.0 * 2.0) + 1e-9
    sp = gen.step(_straight(10.0), (9.8, 0.0, 0.0), 0.0, 100.0)
    assert math.hypot(*sp.velocity_ned_m_s) == 0.0


def test_copter_setpoint_carries_height_and_its_mask() -> None:
    gen = SetpointGenerator(PlanningConfig(), VehicleConfig(kind="copter"))
    sp = gen.step(_straight(), (1.0, 0.0, -2.0), 0.0, 20.0)
    assert sp.type_mask == COPTER_MASK_POS_VEL_YAW
    # moving, the position is the copter's own: the feed-forward flies it (see the next test)
    assert sp.position_ned_m == pytest.approx((1.0, 0.0, -2.0))
    assert sp.velocity_ned_m_s[2] < 0.0  # climbing towards the path height
    assert sp.velocity_ned_m_s[0] > 0.5
    # at the end of the path it settles on the end
    sp = gen.step(_straight(10.0), (9.8, 0.1, -3.0), 0.0, 20.0)
    assert sp.velocity_ned_m_s == (0.0, 0.0, 0.0)
    assert sp.position_ned_m[:2] == pytest.approx((10.0, 0.0))


def test_a_copter_flies_no_faster_than_the_speed_limit_through_arduPilots_position_controller() -> None:
    """Generator -> gate -> the simulator's model of ArduPilot's GUIDED position+velocity control
    (the target advances with its velocity, velocity = feed-forward + sqrt controller on the position
    error): the speed flown stays at the limit the generator and the gate computed."""
    from sitl.vehicle.guidance import copter_accel_command

    vehicle = VehicleConfig(kind="copter", max_speed_m_s=2.0)
    gen = SetpointGenerator(PlanningConfig(), vehicle)
    gate_dec = GateDecision(0.0, Action.PROCEED, True, vehicle.max_speed_m_s, ())
    wp = np.array([[0.0, 0.0], [12.0, 0.0], [12.0, 8.0], [25.0, 8.0]])
    path = Path(0.0, wp, np.full(len(wp), -3.0), 0.0)
    p, v = np.array([0.0, 0.0, -3.0]), np.zeros(3)
    target = None
    dt, fastest = 0.01, 0.0
    for k in range(6000):
        if k % 10 == 0:  # 10 Hz setpoints
            sp = gen.step(path, tuple(p), k * dt, 100.0)
            out = filter_setpoint(sp, gate_dec, tuple(p), "copter")
            target = [np.array(out.position_ned_m), np.array(out.velocity_ned_m_s)]
        target[0] = target[0] + target[1] * dt
        a = copter_accel_command(tuple(p), tuple(v), tuple(target[0]), tuple(target[1]), None,
                                 10.0, 2.5, 1.5, 5.0, 2.5)
        v = v + np.array(a) * dt
        p = p + v * dt
        fastest = max(fastest, float(np.hypot(v[0], v[1])))
        if np.hypot(*(p[:2] - wp[-1])) < 0.3 and np.hypot(v[0], v[1]) < 0.05:
            break
    assert np.hypot(*(p[:2] - wp[-1])) < PlanningConfig().goal_tolerance_m, f"stopped at {p}"
    assert fastest <= vehicle.max_speed_m_s * 1.05, f"flew {fastest:.2f} m/s under a {vehicle.max_speed_m_s} m/s limit"


def test_corner_ahead_limits_speed() -> None:
    wp = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 0.5]])  # a sharp, tight corner at 5 m
    path = Path(0.0, wp, np.zeros(3), 0.0)
    pc = PlanningConfig(max_lateral_accel_m_s2=1.0)
    gen = SetpointGenerator(pc, VehicleConfig(max_speed_m_s=3.0, max_accel_m_s2=1.0))
    prog = project_on_path(wp, np.array([4.5, 0.0]))
    assert prog.index == 0 and prog.s_m == pytest.approx(4.5)
    v = gen.speed_limit(100.0, path, prog)
    # radius 0.5 / tan(45 deg) = 0.5 m at the corner: v^2 <= a_lat R + 2 a d = 0.5 + 1.0
    assert v == pytest.approx(math.sqrt(0.5 + 2 * 1.0 * 0.5), rel=1e-6)


def _block_costmap(blocked_ne_boxes: list[tuple[float, float, float, float]]):
    """A 10 m x 10 m costmap (0.1 m cells, origin at the corner) of free cells with blocked boxes
    (n0, n1, e0, e1) [m]."""
    from companion.mapping.costmap import Costmap
    from companion.mapping.grid import GridSpec

    g = GridSpec.centred(5.0, 5.0, 100, 0.1)
    cost = np.ones((100, 100), np.float32)
    cn = g.centres_ne(np.stack(np.meshgrid(np.arange(100), np.arange(100), indexing="ij"), -1).reshape(-1, 2))
    n, e = cn[:, 0].reshape(100, 100), cn[:, 1].reshape(100, 100)
    for n0, n1, e0, e1 in blocked_ne_boxes:
        cost[(n >= n0) & (n <= n1) & (e >= e0) & (e <= e1)] = np.inf
    z = np.zeros((100, 100), np.float32)
    return Costmap(0.0, g, cost, z, z, z, np.zeros((100, 100), bool), 0.65, z, np.zeros((100, 100), bool))


def test_carrot_comes_closer_where_the_chord_would_cut_an_inflated_obstacle() -> None:
    # the path turns left around a blocked block at its inside corner: a 1.5 m chord from the
    # vehicle cuts through the block, so the carrot moves in until the chord is clear
    wp = np.array([[1.0, 2.0], [5.0, 2.0], [5.0, 6.0]])
    path = Path(0.0, wp, np.zeros(3), 0.0)
    cm = _block_costmap([(4.0, 4.8, 2.2, 3.0)])
    gen = SetpointGenerator(PlanningConfig(lookahead_m=1.5, min_lookahead_m=0.3), VehicleConfig(max_speed_m_s=2.0))
    pos = (4.4, 2.0, 0.0)
    from companion.planning.setpoints import chord_is_clear

    far, _, _ = __import__("companion.planning.setpoints", fromlist=["point_at"]).point_at(wp, path.down_m, 0.6 + 3.4 + 1.5)
    assert not chord_is_clear(cm.cost, cm.grid, np.array(pos[:2]), far)
    sp_free = gen.step(path, pos, 0.0, 100.0)
    sp = gen.step(path, pos, 0.0, 100.0, costmap=cm)
    assert sp_free.position_ned_m[1] == pytest.approx(2.9, abs=0.05)  # 1.5 m ahead: past the corner
    carrot = np.array(sp.position_ned_m[:2])
    assert chord_is_clear(cm.cost, cm.grid, np.array(pos[:2]), carrot)
    assert float(np.hypot(*(carrot - np.array(pos[:2])))) < 1.0
    # with no obstacle near, the costmap changes nothing
    sp_open = gen.step(path, pos, 0.0, 100.0, costmap=_block_costmap([]))
    assert sp_open.position_ned_m == pytest.approx(sp_free.position_ned_m)


def test_chord_starting_inside_a_blocked_cell_is_judged_after_it_leaves() -> None:
    from companion.planning.setpoints import chord_is_clear

    cm = _block_costmap([(0.0, 2.0, 0.0, 2.0), (4.0, 5.0, 0.0, 10.0)])
    assert chord_is_clear(cm.cost, cm.grid, np.array([1.0, 1.0]), np.array([3.5, 1.0]))
    assert not chord_is_clear(cm.cost, cm.grid, np.array([1.0, 1.0]), np.array([6.0, 1.0]))


def test_rover_heading_south_gets_velocity_only_so_ardupilot_does_not_reverse_it() -> None:
    """ArduPilot Rover signs the speed of a velocity+yaw target with vx: south would mean reverse."""
    from sitl.vehicle.guidance import resolve_local_target

    gen = SetpointGenerator(PlanningConfig(), VehicleConfig(kind="rover"))
    south = Path(0.0, np.array([[0.0, 0.0], [-10.0, 1.0]]), np.zeros(2), 10.05)
    sp = gen.step(south, (0.0, 0.0, 0.0), 1.0, 30.0, math.pi)
    assert sp.type_mask == ROVER_MASK_VELOCITY and sp.velocity_ned_m_s[0] < -0.5
    # the simulated autopilot, which follows ArduPilot's rule, drives it forward heading south
    t = resolve_local_target("rover", 1, sp.type_mask, sp.position_ned_m, sp.velocity_ned_m_s, (0.0, 0.0, 0.0),
                             sp.yaw_rad, 0.0, (0.0, 0.0, 0.0), math.pi, 1.0)
    assert t.kind == "heading_speed" and t.speed_m_s > 0.5 and abs(abs(t.yaw_rad) - math.pi) < 0.2
    # the same velocity with a yaw would have reversed it
    t2 = resolve_local_target("rover", 1, ROVER_MASK_VEL_YAW, sp.position_ned_m, sp.velocity_ned_m_s,
                              (0.0, 0.0, 0.0), sp.yaw_rad, 0.0, (0.0, 0.0, 0.0), math.pi, 1.0)
    assert t2.speed_m_s < 0
    # at the goal: zero velocity, with the current yaw
    stop = gen.step(south, (-10.0, 1.0, 0.0), 2.0, 30.0, 3.0)
    assert stop.type_mask == ROVER_MASK_VEL_YAW and stop.velocity_ned_m_s[:2] == (0.0, 0.0)


def test_turn_arc_check_follows_the_car_circle() -> None:
    from companion.planning.setpoints import turn_arc_clear

    # heading north at (5, 5): a right turn circles about (5, 5.8) (radius 0.8) and reaches (5.8, 5.8)
    # after 90 deg and (5, 6.6) after 180 deg; a left turn mirrors it to the west
    east_block = _block_costmap([(5.6, 6.0, 5.6, 6.0)])
    assert not turn_arc_clear(east_block.cost, east_block.grid, np.array([5.0, 5.0]), 0.0, math.pi / 2, 0.8)
    assert turn_arc_clear(east_block.cost, east_block.grid, np.array([5.0, 5.0]), 0.0, -math.pi / 2, 0.8)
    # a block the 90 deg arc does not reach, but the 180 deg one does
    behind = _block_costmap([(4.8, 5.2, 6.4, 6.8)])
    assert turn_arc_clear(behind.cost, behind.grid, np.array([5.0, 5.0]), 0.0, math.pi / 2, 0.8)
    assert not turn_arc_clear(behind.cost, behind.grid, np.array([5.0, 5.0]), 0.0, math.pi, 0.8)


def test_rover_turning_back_takes_the_free_side_slowly_or_stops() -> None:
    gen = SetpointGenerator(PlanningConfig(sharp_turn_deg=45.0, sharp_turn_speed_m_s=0.5),
                            VehicleConfig(kind="rover", turning_radius_m=0.8, max_speed_m_s=2.0))
    # heading north at (5, 5); the path goes back south-east: the short way round is to the right
    back = Path(0.0, np.array([[5.0, 5.0], [2.0, 6.0]]), np.zeros(2), 3.2)
    free = _block_costmap([])
    sp = gen.step(back, (5.0, 5.0, 0.0), 0.0, 30.0, 0.0, costmap=free)
    v = np.array(sp.velocity_ned_m_s[:2])
    assert np.linalg.norm(v) == pytest.approx(0.5, rel=1e-6)  # slowed for the turn
    assert v[0] < 0 and v[1] > 0  # towards the carrot, the short (right) way
    # a block east of the vehicle closes the right-hand circle: turn the long way (left, west first)
    right_blocked = _block_costmap([(5.2, 6.2, 5.4, 6.8)])
    sp = gen.step(back, (5.0, 5.0, 0.0), 0.0, 30.0, 0.0, costmap=right_blocked)
    v = np.array(sp.velocity_ned_m_s[:2])
    assert v[1] < -0.4 and abs(v[0]) < 0.05  # heading west: the autopilot turns left
    # both circles blocked, the track behind clear: back up holding the heading; ArduPilot's encoding
    # of that is a negative north velocity with the current yaw (the simulated autopilot agrees)
    from sitl.vehicle.guidance import resolve_local_target

    both = _block_costmap([(5.2, 6.2, 5.4, 6.8), (5.2, 6.2, 3.2, 4.6)])
    sp = gen.step(back, (5.0, 5.0, 0.0), 0.0, 30.0, 0.0, costmap=both)
    assert sp.type_mask == ROVER_MASK_VEL_YAW and sp.yaw_rad == 0.0
    assert sp.velocity_ned_m_s == pytest.approx((-0.5, 0.0, 0.0))
    t = resolve_local_target("rover", 1, sp.type_mask, sp.position_ned_m, sp.velocity_ned_m_s, (0.0, 0.0, 0.0),
                             sp.yaw_rad, 0.0, (5.0, 5.0, 0.0), 0.0, 1.0)
    assert t.speed_m_s == pytest.approx(-0.5) and t.yaw_rad == 0.0
    # ... not into ground the map has never seen: stop
    from dataclasses import replace as _replace

    unseen = both.unknown.copy()
    unseen[:45, :] = True  # everything south of 4.5 m north
    sp = gen.step(back, (5.0, 5.0, 0.0), 0.0, 30.0, 0.0, costmap=_replace(both, unknown=unseen))
    assert sp.velocity_ned_m_s[:2] == (0.0, 0.0)
    # ... unless it came along that very track itself: it can back up where it has been
    came = np.column_stack([np.linspace(2.0, 5.0, 31), np.full(31, 5.0)])
    sp = gen.step(back, (5.0, 5.0, 0.0), 0.0, 30.0, 0.0, costmap=_replace(both, unknown=unseen), track_ne_m=came)
    assert sp.velocity_ned_m_s == pytest.approx((-0.5, 0.0, 0.0))
    sideways = np.column_stack([np.full(31, 5.0), np.linspace(2.0, 5.0, 31)])  # it came from the west
    sp = gen.step(back, (5.0, 5.0, 0.0), 0.0, 30.0, 0.0, costmap=_replace(both, unknown=unseen), track_ne_m=sideways)
    assert sp.velocity_ned_m_s[:2] == (0.0, 0.0)
    # ... and with the track behind blocked too: stop with the current yaw
    boxed = _block_costmap([(5.2, 6.2, 5.4, 6.8), (5.2, 6.2, 3.2, 4.6), (4.2, 4.6, 4.6, 5.4)])
    sp = gen.step(back, (5.0, 5.0, 0.0), 0.0, 30.0, 0.0, costmap=boxed)
    assert sp.velocity_ned_m_s[:2] == (0.0, 0.0) and sp.yaw_rad == 0.0
    # a gentle bend is not a sharp turn: full speed, no detour
    ahead = Path(0.0, np.array([[5.0, 5.0], [9.0, 6.0]]), np.zeros(2), 4.1)
    sp = gen.step(ahead, (5.0, 5.0, 0.0), 0.0, 30.0, 0.0, costmap=_block_costmap([(5.2, 6.2, 3.2, 4.6)]))
    assert np.linalg.norm(sp.velocity_ned_m_s[:2]) > 1.0


def test_turn_arc_inside_an_inflation_may_not_close_in_on_the_obstacle() -> None:
    from companion.planning.setpoints import turn_arc_clear

    # a wall east of x = 6 m; cells within 0.65 m of it are blocked; clearance = distance to it
    cm = _block_costmap([(0.0, 10.0, 6.0, 10.0)])
    g = cm.grid
    cn = g.centres_ne(np.stack(np.meshgrid(np.arange(100), np.arange(100), indexing="ij"), -1).reshape(-1, 2))
    clr = np.maximum(6.0 - cn[:, 1], 0.0).reshape(100, 100).astype(np.float32)
    cost = np.where(clr < 0.65, np.float32(np.inf), cm.cost).astype(np.float32)
    p = np.array([5.0, 5.5])  # 0.5 m from the wall: inside its inflation, heading north
    # turning right goes into the wall through blocked cells only: not clear (the old rule said clear)
    assert not turn_arc_clear(cost, g, p, 0.0, math.pi / 2, 0.8, clr)
    assert turn_arc_clear(cost, g, p, 0.0, math.pi / 2, 0.8)  # without the clearance: the old answer
    # turning left moves away from it: clear
    assert turn_arc_clear(cost, g, p, 0.0, -math.pi / 2, 0.8, clr)


def _lethal_costmap(lethal_ne_boxes: list[tuple[float, float, float, float]], robot_radius_m: float = 0.65):
    """A 10 m x 10 m costmap (0.1 m cells) built the costmap's way from lethal boxes (n0, n1, e0, e1) [m]:
    clearance = distance to the nearest lethal cell (less half a cell), blocked below ``robot_radius_m``."""
    from scipy.ndimage import distance_transform_edt

    from companion.mapping.costmap import Costmap
    from companion.mapping.grid import GridSpec

    g = GridSpec.centred(5.0, 5.0, 100, 0.1)
    cn = g.centres_ne(np.stack(np.meshgrid(np.arange(100), np.arange(100), indexing="ij"), -1).reshape(-1, 2))
    n, e = cn[:, 0].reshape(100, 100), cn[:, 1].reshape(100, 100)
    lethal = np.zeros((100, 100), bool)
    for n0, n1, e0, e1 in lethal_ne_boxes:
        lethal |= (n >= n0) & (n <= n1) & (e >= e0) & (e <= e1)
    clearance = (distance_transform_edt(~lethal) * 0.1 - 0.05).astype(np.float32)
    cost = np.where(clearance < robot_radius_m, np.float32(np.inf), np.float32(1.0)).astype(np.float32)
    z = np.zeros((100, 100), np.float32)
    return Costmap(0.0, g, cost, clearance, z, z, np.zeros((100, 100), bool), robot_radius_m, clearance,
                   np.zeros((100, 100), bool))


def _unseen_south_of(cm, north_m: float):
    """``cm`` with every cell south of ``north_m`` unknown: the ground behind a rover heading north that
    no camera has seen (it may not back up there, straight or on its turning circle)."""
    from dataclasses import replace as _replace

    unseen = cm.unknown.copy()
    unseen[: int(round(north_m / cm.grid.resolution_m)) - cm.grid.origin_i, :] = True
    return _replace(cm, unknown=unseen)


def test_a_rover_boxed_in_by_the_inflation_turns_with_its_recovery_clearance_after_a_pause() -> None:
    # heading north at (5, 5), the path goes back south-east (a 162 deg right turn). The right-hand
    # circle passes 0.45-0.55 m from a rock to the north (inside the 0.65 m inflation, clear of the 0.35 m
    # footprint); a wall 0.1 m from the left-hand circle and a rock behind close the other ways
    planning = PlanningConfig(sharp_turn_deg=45.0, sharp_turn_speed_m_s=0.5, stuck_relax_after_s=3.0)
    vehicle = VehicleConfig(kind="rover", turning_radius_m=0.9, max_speed_m_s=2.0, footprint_radius_m=0.35)
    back = Path(0.0, np.array([[5.0, 5.0], [2.0, 6.0]]), np.zeros(2), 3.2)
    rocks = [(6.4, 6.5, 5.8, 6.0), (3.0, 7.0, 3.0, 3.1), (3.4, 3.5, 4.9, 5.1)]
    cm = _unseen_south_of(_lethal_costmap(rocks), 4.8)
    gen = SetpointGenerator(planning, vehicle)
    for t in (0.0, 1.0, 2.9):  # the margin is kept for a while: the map may yet clear
        sp = gen.step(back, (5.0, 5.0, 0.0), t, 30.0, 0.0, costmap=cm)
        assert sp.velocity_ned_m_s[:2] == (0.0, 0.0)
    sp = gen.step(back, (5.0, 5.0, 0.0), 3.0, 30.0, 0.0, costmap=cm)
    v = np.array(sp.velocity_ned_m_s[:2])
    assert np.linalg.norm(v) == pytest.approx(0.5, rel=1e-6) and v[0] < 0 and v[1] > 0  # the right-hand turn
    # the turn done, the next boxed-in turn waits again
    gen.step(back, (5.0, 5.0, 0.0), 4.0, 30.0, math.atan2(1.0, -3.0), costmap=cm)
    assert gen.step(back, (5.0, 5.0, 0.0), 5.0, 30.0, 0.0, costmap=cm).velocity_ned_m_s[:2] == (0.0, 0.0)
    # a rock on the right-hand circle itself: the bare footprint does not pass either, so it stays put
    blocked = _unseen_south_of(_lethal_costmap(rocks + [(5.5, 5.6, 5.8, 6.0)]), 4.8)
    gen = SetpointGenerator(planning, vehicle)
    for t in (0.0, 3.0, 10.0):
        assert gen.step(back, (5.0, 5.0, 0.0), t, 30.0, 0.0, costmap=blocked).velocity_ned_m_s[:2] == (0.0, 0.0)


def test_the_boxed_in_turn_keeps_a_recovery_margin_beyond_the_bare_footprint() -> None:
    """The right-hand circle (centre (5, 5.9), 0.9 m) passes 0.35 m from a rock to its north (on this
    0.1 m grid): just clear of the 0.35 m footprint, inside footprint + the 0.1 m recovery margin. Without the margin
    the rover turned there (a map a few cm off let one graze a trunk); with it, it stays put."""
    vehicle = VehicleConfig(kind="rover", turning_radius_m=0.9, max_speed_m_s=2.0, footprint_radius_m=0.35)
    back = Path(0.0, np.array([[5.0, 5.0], [2.0, 6.0]]), np.zeros(2), 3.2)
    cm = _unseen_south_of(_lethal_costmap([(6.25, 6.35, 5.8, 6.0), (3.0, 7.0, 3.0, 3.1), (3.4, 3.5, 4.9, 5.1)]), 4.8)
    for margin, turns in ((0.0, True), (0.1, False)):
        planning = PlanningConfig(sharp_turn_deg=45.0, sharp_turn_speed_m_s=0.5, stuck_relax_after_s=3.0,
                                  recovery_clearance_m=margin)
        gen = SetpointGenerator(planning, vehicle)
        for t in (0.0, 3.0, 3.5):
            sp = gen.step(back, (5.0, 5.0, 0.0), t, 30.0, 0.0, costmap=cm)
        assert bool(np.linalg.norm(sp.velocity_ned_m_s[:2]) > 0.4) == turns, margin
    with pytest.raises(ValueError, match="recovery_clearance_m"):
        PlanningConfig(clearance_m=0.3, recovery_clearance_m=0.4).validate()


def test_a_rover_with_no_route_backs_out_along_its_track_for_a_while_then_stops() -> None:
    from dataclasses import replace as _replace

    planning = PlanningConfig(sharp_turn_speed_m_s=0.5, no_route_back_up_m=2.0)
    gen = SetpointGenerator(planning, VehicleConfig(kind="rover", footprint_radius_m=0.35))
    cm = _lethal_costmap([(6.0, 6.2, 4.0, 6.0)])  # something ahead; behind is clear
    unseen = cm.unknown.copy()
    unseen[:48, :] = True  # the map has never seen the ground behind (no camera looks back)
    blind = _replace(cm, unknown=unseen)
    came = np.column_stack([np.linspace(1.0, 5.0, 41), np.full(41, 5.0)])  # it drove north to (5, 5)
    north = Path(0.0, np.array([[5.0, 5.0], [9.0, 5.5]]), np.zeros(2), 4.0)
    sp = gen.step(north, (5.0, 5.0, 0.0), 0.0, 30.0, 0.0, costmap=cm)  # a route: it drives it
    assert sp.velocity_ned_m_s[0] >= 0
    # no route: back up along its own track, holding the heading (ArduPilot's reverse encoding)
    sp = gen.back_out((5.0, 5.0, 0.0), 1.0, 0.0, blind, came)
    assert sp.type_mask == ROVER_MASK_VEL_YAW and sp.velocity_ned_m_s == pytest.approx((-0.5, 0.0, 0.0))
    assert gen.back_out((4.0, 5.0, 0.0), 3.0, 0.0, blind, came).velocity_ned_m_s[0] == pytest.approx(-0.5)
    # ... 2 m back from where it began: enough, it stops and waits for the planner
    assert gen.back_out((2.9, 5.0, 0.0), 5.0, 0.0, blind, came).velocity_ned_m_s[:2] == (0.0, 0.0)
    # a route again resets it; next time, no track and no seen ground behind: it stays put
    gen.step(north, (2.9, 5.0, 0.0), 6.0, 30.0, 0.0, costmap=cm)
    assert gen.back_out((2.9, 5.0, 0.0), 7.0, 0.0, blind, None).velocity_ned_m_s[:2] == (0.0, 0.0)
    # ... while ground the map has seen clear behind it is enough without a track
    gen.step(north, (5.0, 5.0, 0.0), 8.0, 30.0, 0.0, costmap=cm)
    assert gen.back_out((5.0, 5.0, 0.0), 9.0, 0.0, cm, None).velocity_ned_m_s[0] == pytest.approx(-0.5)


def test_a_boxed_in_rover_that_came_in_on_a_curve_backs_out_along_it_steering() -> None:
    # it drove north and then curved 40 deg to the left into a dead end (trees ahead and on both
    # sides, 0.65 m inflation); the path doubles back. Straight back along its heading leaves its
    # track by more than the tolerance and the map has not seen that ground (no camera looks back):
    # the old rule stopped it there for good. Its rear can go back along the curve it came in on.
    planning = PlanningConfig(sharp_turn_deg=45.0, sharp_turn_speed_m_s=0.5, stuck_relax_after_s=3.0)
    vehicle = VehicleConfig(kind="rover", turning_radius_m=0.9, max_speed_m_s=2.0, footprint_radius_m=0.35)
    yaw_end = math.radians(-40.0)
    s = np.linspace(0.0, 1.0, 11)
    straight = np.column_stack([3.0 + 1.5 * s, np.full(11, 5.0)])  # north, (3, 5) -> (4.5, 5)
    arc_t = np.linspace(0.0, -yaw_end, 13)  # then a left curve of 1.5 m radius through 40 deg
    R = 1.5
    arc = np.column_stack([4.5 + R * np.sin(arc_t), 5.0 - R * (1.0 - np.cos(arc_t))])
    track = np.vstack([straight, arc[1:]])
    p = track[-1]
    walls = [(p[0] + 1.0, p[0] + 1.2, p[1] - 2.0, p[1] + 1.0),  # ahead
             (p[0] - 1.5, p[0] + 1.2, p[1] - 1.2, p[1] - 1.0),  # left
             (p[0] - 0.2, p[0] + 1.2, p[1] + 0.9, p[1] + 1.1)]  # right, up to beside the vehicle
    cm = _lethal_costmap(walls)
    unseen = cm.unknown.copy()
    gi, gj = cm.grid.cell_of(*p)
    unseen[: gi - 4, :] = True  # nothing behind the vehicle was ever seen
    from dataclasses import replace as _replace

    blind = _replace(cm, unknown=unseen)
    back = Path(0.0, np.array([p, [p[0] - 3.0, p[1] + 0.2]]), np.zeros(2), 3.0)
    gen = SetpointGenerator(planning, vehicle)
    # straight back leaves the track: the old own-track rule had nothing to offer
    h = np.array([math.cos(yaw_end), math.sin(yaw_end)])
    assert float(np.min(np.hypot(*(track - (p - h)).T))) > 0.25
    sp = gen.step(back, (p[0], p[1], 0.0), 0.0, 30.0, yaw_end, costmap=blind, track_ne_m=track)
    assert sp.type_mask == ROVER_MASK_VEL_YAW and sp.velocity_ned_m_s[0] == pytest.approx(-0.5)
    # the yaw it steers to points its rear back along the curve: between the end heading and north
    assert yaw_end < sp.yaw_rad < 0.0
    q = p - 1.0 * np.array([math.cos(sp.yaw_rad), math.sin(sp.yaw_rad)])
    assert float(np.min(np.hypot(*(track - q).T))) < 0.25
    # without the track it may not back into unseen ground: it stops
    gen = SetpointGenerator(planning, vehicle)
    sp = gen.step(back, (p[0], p[1], 0.0), 0.0, 30.0, yaw_end, costmap=blind, track_ne_m=None)
    assert sp.velocity_ned_m_s[:2] == (0.0, 0.0)
    # a track that ends in a hairpin (the chord behind leaves it) or that lies ahead is no way back
    hairpin = np.vstack([track, track[-1] + np.array([[0.05, 0.3], [0.1, 0.6]])])
    gen = SetpointGenerator(planning, vehicle)
    assert gen._reverse_along_track(track[:2] + np.array([2.0, 0.0]), p, yaw_end, math.radians(45)) is None
    assert gen._reverse_along_track(hairpin, hairpin[-1], yaw_end, math.radians(45)) is None


def test_a_rover_boxed_in_just_after_its_start_backs_along_the_short_track_it_has() -> None:
    # seed 1 of the medium forest: 0.8 m after the start a 96-134 deg turn was blocked both ways, the
    # ground behind never seen, and less than REVERSE_STEP_M of track: it waited 3 minutes
    from dataclasses import replace as _replace

    planning = PlanningConfig(sharp_turn_deg=45.0, sharp_turn_speed_m_s=0.5, stuck_relax_after_s=3.0)
    vehicle = VehicleConfig(kind="rover", turning_radius_m=0.9, max_speed_m_s=2.0, footprint_radius_m=0.35)
    track = np.column_stack([np.linspace(4.2, 5.0, 9), np.full(9, 5.0)])  # 0.8 m north from its start
    p = track[-1]
    walls = [(6.0, 6.2, 3.0, 7.0), (3.8, 6.2, 3.8, 4.0), (3.8, 6.2, 6.0, 6.2)]  # ahead, left, right
    cm = _lethal_costmap(walls)
    unseen = cm.unknown.copy()
    unseen[: cm.grid.cell_of(*p)[0] - 2, :] = True  # nothing behind the vehicle was ever seen
    blind = _replace(cm, unknown=unseen)
    back = Path(0.0, np.array([p, [p[0] - 3.0, p[1] + 0.2]]), np.zeros(2), 3.0)
    sp = SetpointGenerator(planning, vehicle).step(back, (p[0], p[1], 0.0), 0.0, 30.0, 0.0, costmap=blind,
                                                   track_ne_m=track)
    assert sp.type_mask == ROVER_MASK_VEL_YAW and sp.velocity_ned_m_s[0] == pytest.approx(-0.5)
    assert abs(sp.yaw_rad) < 0.05  # straight back along it
    # less than half a step of track is still no way back
    sp = SetpointGenerator(planning, vehicle).step(back, (p[0], p[1], 0.0), 0.0, 30.0, 0.0, costmap=blind,
                                                   track_ne_m=track[-4:])
    assert sp.velocity_ned_m_s[:2] == (0.0, 0.0)


def test_progress_watch_reports_a_stall_once_per_episode() -> None:
    from companion.planning.progress import ProgressWatch

    w = ProgressWatch(10.0, progress_m=0.5)
    assert w.update(0.0, (0.0, 0.0), True) is None
    assert w.update(9.9, (0.3, 0.0), True) is None  # creeping within 0.5 m is no progress, not yet 10 s
    assert w.update(10.0, (0.3, 0.1), True) == pytest.approx(10.0)
    assert w.update(30.0, (0.3, 0.1), True) is None  # told once
    assert w.update(31.0, (1.0, 0.0), True) is None  # it moved: a new episode
    assert w.update(40.0, (1.0, 0.0), False) is None  # held by the gate: not a stall of its own
    assert w.update(49.0, (1.0, 0.0), True) is None
    assert w.update(59.0, (1.0, 0.0), True) == pytest.approx(19.0)  # since the hold ended
    with pytest.raises(ValueError):
        ProgressWatch(0.0)


def test_the_setpoint_generator_says_why_it_stands_still() -> None:
    planning = PlanningConfig(sharp_turn_deg=45.0, sharp_turn_speed_m_s=0.5, stuck_relax_after_s=3.0)
    vehicle = VehicleConfig(kind="rover", turning_radius_m=0.9, max_speed_m_s=2.0, footprint_radius_m=0.35)
    gen = SetpointGenerator(planning, vehicle)
    ahead = Path(0.0, np.array([[5.0, 5.0], [9.0, 5.0]]), np.zeros(2), 4.0)
    gen.step(ahead, (5.0, 5.0, 0.0), 0.0, 30.0, 0.0)
    assert gen.stop_reason is None
    gen.step(ahead, (5.0, 5.0, 0.0), 0.1, 0.5, 0.0)  # 0.5 m of trusted depth: inside the stop reserve
    assert "trusted depth range 0.5 m" in gen.stop_reason
    back = Path(0.0, np.array([[5.0, 5.0], [2.0, 6.0]]), np.zeros(2), 3.2)
    boxed = _unseen_south_of(_lethal_costmap([(6.4, 6.5, 3.0, 7.0), (3.0, 7.0, 3.0, 3.1), (3.0, 7.0, 6.0, 6.1),
                                              (3.4, 3.5, 4.0, 6.0)]), 4.8)
    gen.step(back, (5.0, 5.0, 0.0), 0.2, 30.0, 0.0, costmap=boxed)
    assert gen.stop_reason is not None and gen.stop_reason.startswith("boxed in")
    gen.step(ahead, (5.0, 5.0, 0.0), 0.3, 30.0, 0.0)
    assert gen.stop_reason is None


def test_speed_is_limited_by_the_newest_maps_obstacle_straight_ahead() -> None:
    from companion.planning.setpoints import free_run_m, max_safe_speed

    planning = PlanningConfig(latency_s=0.25, stop_margin_m=0.5)
    vehicle = VehicleConfig(kind="rover", max_speed_m_s=2.0, max_accel_m_s2=1.0, footprint_radius_m=0.35)
    gen = SetpointGenerator(planning, vehicle)
    # a path straight north (planned before the ditch was seen); the newest map has it lethal from 7.0 m
    ahead = Path(0.0, np.array([[2.0, 5.0], [9.5, 5.0]]), np.zeros(2), 7.5)
    cm = _lethal_costmap([(7.0, 7.6, 3.0, 7.0)])
    run = free_run_m(cm.clearance_m, cm.grid, np.array([4.0, 5.0]), np.array([1.0, 0.0]), 0.35, 5.0)
    assert run == pytest.approx(7.0 - 0.35 - 4.0, abs=0.1)  # the body touches 0.35 m short of it
    sp = gen.step(ahead, (4.0, 5.0, 0.0), 0.0, 30.0, 0.0, costmap=cm)
    v = float(np.hypot(*sp.velocity_ned_m_s[:2]))
    assert v == pytest.approx(max_safe_speed(run, 0.25, 1.0, 0.5), rel=0.05) and v < 1.9
    # closer than the margin: it stops and says why; without the map it would not have
    sp = gen.step(ahead, (6.2, 5.0, 0.0), 0.1, 30.0, 0.0, costmap=cm)
    assert sp.velocity_ned_m_s[:2] == (0.0, 0.0) and "mapped obstacle" in gen.stop_reason
    assert float(np.hypot(*gen.step(ahead, (6.2, 5.0, 0.0), 0.2, 30.0, 0.0).velocity_ned_m_s[:2])) > 0.5
    # inside the inflation already, moving away is not limited
    run_away = free_run_m(cm.clearance_m, cm.grid, np.array([6.5, 5.0]), np.array([-1.0, 0.0]), 0.35, 3.0)
    assert run_away == pytest.approx(3.0)


def test_a_rover_keeps_able_to_stop_before_hidden_ground_it_may_drive_and_a_copter_flies_on() -> None:
    from dataclasses import replace as _replace

    from companion.planning.setpoints import max_safe_speed

    planning = PlanningConfig(latency_s=0.25, stop_margin_m=0.5)
    # a path straight north over a band of hidden ground from 7.0 m (behind a crest, maybe a ditch):
    # not lethal, so the plan crosses it, but the stopping clearance ends there
    ahead = Path(0.0, np.array([[2.0, 5.0], [9.5, 5.0]]), np.zeros(2), 7.5)
    free = _lethal_costmap([])
    cm = _replace(free, stop_clearance_m=_lethal_costmap([(7.0, 7.6, 3.0, 7.0)]).clearance_m)
    v = {}
    for kind in ("rover", "copter"):
        vehicle = VehicleConfig(kind=kind, max_speed_m_s=2.0, max_accel_m_s2=1.0, footprint_radius_m=0.35)
        sp = SetpointGenerator(planning, vehicle).step(ahead, (4.0, 5.0, 0.0), 0.0, 30.0, 0.0, costmap=cm)
        v[kind] = float(np.hypot(*sp.velocity_ned_m_s[:2]))
    assert v["rover"] == pytest.approx(max_safe_speed(7.0 - 0.35 - 4.0, 0.25, 1.0, 0.5), rel=0.05)
    assert v["copter"] == pytest.approx(2.0, rel=0.01)


def test_backing_up_for_blocked_turns_is_budgeted_until_the_vehicle_drives_on() -> None:
    # boxed in heading north with the path doubling back and its own straight track behind it: it
    # backs up, but not farther than no_route_back_up_m from where it began (the route may flip and
    # call it forward again), until it has driven on beyond that
    planning = PlanningConfig(sharp_turn_deg=45.0, sharp_turn_speed_m_s=0.5, stuck_relax_after_s=30.0,
                              no_route_back_up_m=2.0)
    vehicle = VehicleConfig(kind="rover", turning_radius_m=0.9, footprint_radius_m=0.35)
    gen = SetpointGenerator(planning, vehicle)
    walls = [(6.0, 6.2, 3.0, 7.0), (1.0, 6.2, 3.9, 4.0), (1.0, 6.2, 6.0, 6.1)]  # ahead, left, right
    cm = _lethal_costmap(walls)
    from dataclasses import replace as _replace

    unseen = cm.unknown.copy()
    unseen[:50, :] = True  # never seen behind
    cm = _replace(cm, unknown=unseen)
    track = np.column_stack([np.linspace(0.5, 5.5, 51), np.full(51, 5.0)])

    def back_path(n: float) -> Path:
        return Path(0.0, np.array([[n, 5.0], [n - 3.0, 5.3]]), np.zeros(2), 3.0)

    assert gen.step(back_path(5.5), (5.5, 5.0, 0.0), 0.0, 30.0, 0.0, cm, track).velocity_ned_m_s[0] < 0
    assert gen.step(back_path(4.0), (4.0, 5.0, 0.0), 3.0, 30.0, 0.0, cm, track).velocity_ned_m_s[0] < 0
    # 2 m from where it began: no more backing for this turn
    assert gen.step(back_path(3.4), (3.4, 5.0, 0.0), 5.0, 30.0, 0.0, cm, track).velocity_ned_m_s[:2] == (0.0, 0.0)
    # driving on forward elsewhere, more than 3 m from there, renews the budget
    far = Path(0.0, np.array([[0.5, 5.0], [0.0, 5.0]]), np.zeros(2), 0.5)
    gen.step(far, (0.5, 5.0, 0.0), 6.0, 30.0, math.pi, cm, track)
    assert gen.step(back_path(4.0), (4.0, 5.0, 0.0), 9.0, 30.0, 0.0, cm, track).velocity_ned_m_s[0] < 0


def test_a_car_steering_away_from_a_ditch_is_slowed_by_the_arc_it_sweeps_not_the_ray_it_aims_along() -> None:
    from companion.planning.setpoints import free_run_m

    # a ditch lethal from 1.6 m ahead (north), the carrot 40 deg to the right, along
    # its edge: the ray towards the carrot is clear, but a car with a 0.9 m turning radius sweeps
    # forward into the rim before it points there
    cm = _lethal_costmap([(6.6, 7.2, 0.0, 10.0)])
    p, yaw = np.array([5.0, 3.0]), 0.0
    d = np.array([math.cos(math.radians(40)), math.sin(math.radians(40))])
    ray = free_run_m(cm.clearance_m, cm.grid, p, d, 0.35, 3.0)
    arc = free_run_m(cm.clearance_m, cm.grid, p, d, 0.35, 3.0, yaw, 0.9)
    assert arc < ray - 0.1  # the swept arc meets the ditch sooner than the straight ray
    # straight ahead (no steering) the arc and the ray agree
    assert free_run_m(cm.clearance_m, cm.grid, p, np.array([1.0, 0.0]), 0.35, 3.0, yaw, 0.9) == pytest.approx(
        free_run_m(cm.clearance_m, cm.grid, p, np.array([1.0, 0.0]), 0.35, 3.0), abs=1e-9)
    planning = PlanningConfig(latency_s=0.25, stop_margin_m=0.5)
    vehicle = VehicleConfig(kind="rover", max_speed_m_s=2.0, max_accel_m_s2=1.0, footprint_radius_m=0.35,
                            turning_radius_m=0.9)
    gen = SetpointGenerator(planning, vehicle)
    along = Path(0.0, np.array([p, p + 6.0 * d]), np.zeros(2), 6.0)
    v_car = float(np.hypot(*gen.step(along, (5.0, 3.0, 0.0), 0.0, 30.0, yaw, costmap=cm).velocity_ned_m_s[:2]))
    v_aligned = float(np.hypot(*gen.step(along, (5.0, 3.0, 0.0), 0.1, 30.0, math.radians(40),
                                         costmap=cm).velocity_ned_m_s[:2]))
    assert v_car < v_aligned


def test_a_rover_boxed_in_at_the_end_of_a_narrow_corridor_backs_out_stretch_by_stretch() -> None:
    # seed 4 of the medium forest: it drove north up a corridor between trees too narrow to turn in,
    # to a ditch across its end; the route doubles back. One stretch of backing up (2 m) was all it
    # had: it waited there for the rest of its mission. Still boxed in after a stretch and a wait,
    # it gets another stretch back along its own track.
    from dataclasses import replace as _replace

    planning = PlanningConfig(sharp_turn_deg=45.0, sharp_turn_speed_m_s=0.5, stuck_relax_after_s=3.0,
                              no_route_back_up_m=2.0)
    vehicle = VehicleConfig(kind="rover", turning_radius_m=0.9, max_speed_m_s=2.0, footprint_radius_m=0.35)
    cm = _lethal_costmap([(0.0, 10.0, 4.0, 4.1), (0.0, 10.0, 5.9, 6.0), (7.0, 7.2, 4.0, 6.0)])
    unseen = cm.unknown.copy()
    unseen[:75, :] = True  # the ground behind it never seen: only its track says it can back up
    blind = _replace(cm, unknown=unseen)
    track = np.column_stack([np.linspace(0.5, 6.0, 56), np.full(56, 5.0)])
    back = Path(0.0, np.array([[6.0, 5.0], [0.5, 5.2]]), np.zeros(2), 5.5)
    gen = SetpointGenerator(planning, vehicle)

    def v_at(t: float, north: float) -> float:
        sp = gen.step(back, (north, 5.0, 0.0), t, 30.0, 0.0, costmap=blind, track_ne_m=track[track[:, 0] <= 6.0])
        return sp.velocity_ned_m_s[0]

    assert v_at(0.0, 6.0) == pytest.approx(-0.5) and v_at(2.0, 5.0) == pytest.approx(-0.5)
    assert v_at(4.0, 3.9) == 0.0  # its stretch backed up: boxed in again
    assert v_at(6.9, 3.9) == 0.0  # waiting (the map may yet change its mind)
    assert v_at(7.0, 3.9) == 0.0  # the wait is over: a new stretch, after one more stop
    assert v_at(7.1, 3.9) == pytest.approx(-0.5)
    assert v_at(9.0, 2.9) == pytest.approx(-0.5)
    assert v_at(11.0, 1.8) == 0.0  # that stretch done too


def test_a_boxed_in_rover_with_no_way_straight_back_backs_on_its_turning_circle_towards_the_turn() -> None:
    # heading north at (5, 5), the route doubles back to the south-east (a right turn of ~160 deg); a
    # wall ahead closes both forward arcs, a rock just behind and to the right closes straight back,
    # and it has no track behind. The ground behind to the left was seen clear: back up on the
    # turning circle, steering so that the nose swings right (the reverse leg of a three-point turn)
    from dataclasses import replace as _replace

    planning = PlanningConfig(sharp_turn_deg=45.0, sharp_turn_speed_m_s=0.5, stuck_relax_after_s=3.0)
    vehicle = VehicleConfig(kind="rover", turning_radius_m=0.9, max_speed_m_s=2.0, footprint_radius_m=0.35)
    cm = _lethal_costmap([(6.3, 6.5, 2.0, 8.0), (3.6, 3.7, 5.1, 5.2)])
    back = Path(0.0, np.array([[5.0, 5.0], [2.0, 6.0]]), np.zeros(2), 3.2)
    gen = SetpointGenerator(planning, vehicle)
    assert gen._reverse_heading(cm, cm.cost, np.array([5.0, 5.0]), 0.0, None) is None  # no way straight back
    sp = gen.step(back, (5.0, 5.0, 0.0), 0.0, 30.0, 0.0, costmap=cm)
    assert sp.type_mask == ROVER_MASK_VEL_YAW and sp.velocity_ned_m_s == pytest.approx((-0.5, 0.0, 0.0))
    assert sp.yaw_rad == pytest.approx(1.0 / 0.9)  # steering so its heading grows by a metre's worth of the circle
    # the ground behind to the left never seen: it may not back there, and the other circle passes the rock
    unseen = cm.unknown.copy()
    gi, gj = cm.grid.cell_of(5.0, 5.0)
    unseen[:gi, :gj] = True
    gen = SetpointGenerator(planning, vehicle)
    sp = gen.step(back, (5.0, 5.0, 0.0), 0.0, 30.0, 0.0, costmap=_replace(cm, unknown=unseen))
    assert sp.velocity_ned_m_s[:2] == (0.0, 0.0) and gen.stop_reason.startswith("boxed in")
