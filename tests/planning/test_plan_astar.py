"""A* against a reference Dijkstra, blocked queries, smoothing safety, turning radius, planner behaviour."""

from __future__ import annotations

import heapq
import math
from dataclasses import replace

import numpy as np
import pytest

from companion.errors import PlanningError
from companion.mapping.costmap import Costmap
from companion.mapping.grid import GridSpec
from companion.planning.astar import astar, astar_to_beyond, check_turning_radius, corner_radii, shortcut
from companion.planning.config import PlanningConfig
from companion.planning.planner import Planner
from companion.vehicle import VehicleConfig


def dijkstra_reference(cost: np.ndarray, start, goal, res: float = 1.0) -> float:
    """Plain Dijkstra with the same move rules as the A* under test (mean cell cost x length, no corner cutting)."""
    n0, n1 = cost.shape
    dist = {start: 0.0}
    pq = [(0.0, start)]
    done = set()
    while pq:
        d, u = heapq.heappop(pq)
        if u in done:
            continue
        done.add(u)
        if u == goal:
            return d
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                if di == dj == 0:
                    continue
                v = (u[0] + di, u[1] + dj)
                if not (0 <= v[0] < n0 and 0 <= v[1] < n1) or not np.isfinite(cost[v]):
                    continue
                if di and dj and not (np.isfinite(cost[u[0], v[1]]) and np.isfinite(cost[v[0], u[1]])):
                    continue
                nd = d + (math.sqrt(2) if di and dj else 1.0) * res * 0.5 * (cost[u] + cost[v])
                if nd < dist.get(v, math.inf):
                    dist[v] = nd
                    heapq.heappush(pq, (nd, v))
    return math.inf


def _path_cost(cost: np.ndarray, cells: np.ndarray, res: float) -> float:
    total = 0.0
    for a, b in zip(cells[:-1], cells[1:]):
        d = np.abs(b - a)
        assert d.max() == 1, "consecutive cells must be neighbours"
        total += (math.sqrt(2) if d.sum() == 2 else 1.0) * res * 0.5 * (cost[tuple(a)] + cost[tuple(b)])
    return total


def test_open_grid_gives_the_octile_distance() -> None:
    cost = np.ones((20, 30))
    gp = astar(cost, (2, 3), (15, 25), 0.5)
    assert gp is not None
    di, dj = 13, 22
    assert gp.cost == pytest.approx((max(di, dj) + (math.sqrt(2) - 1) * min(di, dj)) * 0.5)
    assert tuple(gp.cells[0]) == (2, 3) and tuple(gp.cells[-1]) == (15, 25)


@pytest.mark.parametrize("seed", range(6))
def test_astar_agrees_with_reference_dijkstra_on_random_grids(seed: int) -> None:
    rng = np.random.default_rng(seed)
    cost = 1.0 + 3.0 * rng.random((25, 25))
    cost[rng.random((25, 25)) < 0.25] = np.inf
    cost[0, 0] = cost[24, 24] = 1.0
    ref = dijkstra_reference(cost, (0, 0), (24, 24), 0.2)
    gp = astar(cost, (0, 0), (24, 24), 0.2)
    if math.isinf(ref):
        assert gp is None
        return
    assert gp is not None
    assert gp.cost == pytest.approx(ref, rel=1e-9)
    assert _path_cost(cost, gp.cells, 0.2) == pytest.approx(gp.cost, rel=1e-9)
    assert np.all(np.isfinite(cost[gp.cells[:, 0], gp.cells[:, 1]]))


def test_no_path_when_a_wall_blocks_and_no_diagonal_squeeze() -> None:
    cost = np.ones((10, 10))
    cost[:, 5] = np.inf
    assert astar(cost, (0, 0), (9, 9)) is None
    # a diagonal-only gap is not passable
    cost = np.ones((10, 10))
    for k in range(10):
        cost[k, 9 - k] = np.inf
    assert astar(cost, (0, 0), (9, 9)) is None
    with pytest.raises(PlanningError, match="blocked"):
        astar(cost, (0, 9), (9, 9))
    with pytest.raises(PlanningError, match="outside"):
        astar(cost, (0, 0), (10, 0))


def _costmap_from(cost: np.ndarray, res: float = 0.2) -> Costmap:
    n = cost.shape[0]
    grid = GridSpec.centred(0.0, 0.0, n, res)
    cost = cost.astype(np.float32)
    return Costmap(1.0, grid, cost, np.full_like(cost, 10.0), np.zeros_like(cost), np.zeros_like(cost),
                   np.zeros(cost.shape, bool), 0.65, np.full_like(cost, 10.0), np.zeros(cost.shape, bool))


def _forest(seed: int, n: int = 80) -> np.ndarray:
    rng = np.random.default_rng(seed)
    cost = np.ones((n, n))
    for _ in range(25):
        ci, cj = rng.integers(0, n, 2)
        r = rng.integers(2, 6)
        ii, jj = np.ogrid[:n, :n]
        cost[(ii - ci) ** 2 + (jj - cj) ** 2 <= r * r] = np.inf
    cost += rng.random((n, n)) * 0.2
    return cost


@pytest.mark.parametrize("seed", range(5))
def test_smoothed_path_never_crosses_a_blocked_cell(seed: int) -> None:
    cost = _forest(seed)
    n = cost.shape[0]
    cost[:3, :3] = 1.0
    cost[-3:, -3:] = 1.0
    gp = astar(cost, (1, 1), (n - 2, n - 2))
    assert gp is not None, f"seed {seed}: this seeded forest has a passage"
    sm = shortcut(cost, gp.cells)
    assert len(sm) < len(gp.cells)
    assert tuple(sm[0]) == (1, 1) and tuple(sm[-1]) == (n - 2, n - 2)
    for a, b in zip(sm[:-1], sm[1:]):
        for t in np.linspace(0.0, 1.0, 400):
            p = a + (b - a) * t
            # the swept line and its corners must stay on free cells
            for oi in (-0.25, 0.25):
                for oj in (-0.25, 0.25):
                    i, j = int(math.floor(p[0] + oi + 0.5)), int(math.floor(p[1] + oj + 0.5))
                    assert np.isfinite(cost[i, j]), f"segment {a}->{b} crosses blocked cell {(i, j)}"
    length = lambda c: np.hypot(*np.diff(c.astype(float), axis=0).T).sum()  # noqa: E731
    assert length(sm) <= length(gp.cells) + 1e-9


def test_turning_radius_check() -> None:
    # right angle with 2 m legs: the arc may use the whole first/last leg -> R = 2 / tan(45 deg) = 2
    wp = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    assert corner_radii(wp)[1] == pytest.approx(2.0)
    assert check_turning_radius(wp, 1.5).ok
    bad = check_turning_radius(wp, 2.5)
    assert not bad.ok and bad.worst_index == 1 and bad.min_radius_m == pytest.approx(2.0)
    # inner legs share their length between corners: zig-zag of 1 m legs, 90 deg turns -> R = 0.5
    zz = np.array([[0, 0], [1, 0], [1, 1], [2, 1], [2, 2]], float)
    assert check_turning_radius(zz, 0.5).ok and not check_turning_radius(zz, 0.6).ok
    assert check_turning_radius(np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]]), 100.0).ok


def test_planner_escapes_a_blocked_start_and_reaches_the_goal() -> None:
    cost = np.ones((60, 60))
    cost[28:33, 28:33] = np.inf  # the vehicle sits inside an inflated obstacle
    cm = _costmap_from(cost)
    p = Planner(PlanningConfig(), VehicleConfig(kind="rover", turning_radius_m=0.0))
    res = p.plan(cm, (0.1, 0.1, 0.0), (4.0, 4.0), 1.0)
    assert res.escaped and res.goal_reached_in_map
    wp = res.path.waypoints_ne_m
    assert np.allclose(wp[0], (0.1, 0.1)) and np.allclose(wp[-1], (4.0, 4.0))
    # after the escape segment, every waypoint is on a free cell
    for n, e in wp[1:]:
        assert np.isfinite(cm.cost_at(n, e))
    assert p.last is res and not p.due(1.1) and p.due(1.2 + 1e-9)


def test_planner_raises_with_a_reason_when_boxed_in_or_blocked() -> None:
    cost = np.ones((60, 60))
    cost[20:40, 20:40] = np.inf
    p = Planner(PlanningConfig(escape_radius_m=1.0), VehicleConfig())
    with pytest.raises(PlanningError, match="boxed in"):
        p.plan(_costmap_from(cost), (0.0, 0.0, 0.0), (5.0, 5.0), 0.0)
    assert p.last is None
    cost = np.ones((60, 60))
    cost[:, 40] = np.inf
    with pytest.raises(PlanningError, match="no path"):
        p.plan(_costmap_from(cost), (0.0, 0.0, 0.0), (0.0, 4.0), 0.0)


@pytest.mark.parametrize("seed", range(4))
def test_a_goal_beyond_the_map_leaves_by_the_border_cell_with_the_least_cost_plus_straight_rest(seed: int) -> None:
    # brute force: the reference Dijkstra to every free border cell, plus the straight line from
    # there to the goal at the map's least cost per metre
    rng = np.random.default_rng(seed)
    n, res = 18, 0.5
    cost = 1.0 + 2.0 * rng.random((n, n))
    cost[rng.random((n, n)) < 0.2] = np.inf
    cost[9, 9] = 1.0
    goal = (40.0, 30.0) if seed % 2 else (-25.0, 4.0)  # fractional cells beyond the map
    cmin = float(cost[np.isfinite(cost)].min())
    best = math.inf
    for i in range(n):
        for j in range(n):
            if (i in (0, n - 1) or j in (0, n - 1)) and np.isfinite(cost[i, j]):
                best = min(best, dijkstra_reference(cost, (9, 9), (i, j), res)
                           + math.hypot(i - goal[0], j - goal[1]) * res * cmin)
    gp = astar_to_beyond(cost, (9, 9), goal, res)
    if math.isinf(best):
        assert gp is None
        return
    assert gp is not None
    e = gp.cells[-1]
    assert e[0] in (0, n - 1) or e[1] in (0, n - 1)
    assert gp.cost + math.hypot(e[0] - goal[0], e[1] - goal[1]) * res * cmin == pytest.approx(best, rel=1e-9)
    assert _path_cost(cost, gp.cells, res) == pytest.approx(gp.cost, rel=1e-9)
    with pytest.raises(PlanningError, match="inside the map"):
        astar_to_beyond(cost, (9, 9), (3.0, 4.0), res)


def test_a_goal_beyond_the_map_is_approached_round_the_side_that_leads_there() -> None:
    # a wall across the map with equal gaps at both ends, the start in the middle below it: the goal
    # far beyond the top right takes the path through the right-hand gap, the top left the left one
    n = 60
    cost = np.ones((n, n))
    cost[30, 5:55] = np.inf
    for goal, right in (((150.0, 90.0), True), ((150.0, -30.0), False)):
        gp = astar_to_beyond(cost, (10, 30), goal, 1.0)
        assert gp is not None
        crossing = gp.cells[np.argmin(np.abs(gp.cells[:, 0] - 30))]
        assert (crossing[1] >= 55) if right else (crossing[1] < 5)
        e = gp.cells[-1]
        assert e[0] == n - 1 or e[1] == (n - 1 if right else 0)  # by the top or the goal's side


def test_a_goal_just_beyond_the_edge_is_beyond_for_the_planner_too() -> None:
    # the goal 0.05 m past the map's last cell boundary: GridSpec.cell_of puts it outside, and its
    # fractional cell coordinate (centres at integers) is 0.25 cells inside the last centre + 0.5
    cm = _costmap_from(np.ones((60, 60)))
    g = cm.grid
    edge_n = (g.origin_i + g.size) * g.resolution_m
    res = Planner(PlanningConfig(), VehicleConfig()).plan(cm, (0.0, 0.0, 0.0), (edge_n + 0.05, 0.0), 0.0)
    assert not res.goal_reached_in_map
    assert res.cells[-1][0] == g.size - 1


def test_goal_outside_the_map_gives_an_intermediate_goal_at_the_edge() -> None:
    cm = _costmap_from(np.ones((60, 60)))
    res = Planner(PlanningConfig(), VehicleConfig()).plan(cm, (0.0, 0.0, 0.0), (100.0, 0.0), 0.0)
    assert not res.goal_reached_in_map
    end = res.path.waypoints_ne_m[-1]
    assert end[0] > 5.0 and abs(end[1]) < 0.3


def test_copter_path_height_follows_ground_plus_cruise_height() -> None:
    cost = np.ones((60, 60))
    cm = _costmap_from(cost)
    ground = np.zeros((60, 60), np.float32)
    ground[35:, :] = 1.0  # a 1 m terrace north of 1 m
    cm = replace(cm, ground=ground)
    res = Planner(PlanningConfig(), VehicleConfig(kind="copter", cruise_height_m=3.0)).plan(
        cm, (-4.0, 0.0, -3.0), (4.0, 0.0), 0.0)
    wp, down = res.path.waypoints_ne_m, res.path.down_m
    assert np.all(down[wp[:, 0] < 0.0] == pytest.approx(-3.0))
    assert np.all(down[wp[:, 0] > 1.6] == pytest.approx(-4.0))


def test_a_copter_passing_a_trunk_does_not_climb_on_the_ground_guessed_under_it() -> None:
    # the ground split's envelope climbs a trunk: its blocked cells carry a ground a metre up. A path
    # past them must keep the free ground's height (it climbed into the canopy above: medium seed 1)
    from companion.planning.planner import copter_down_profile

    cost = np.ones((60, 60), np.float32)
    cost[28:32, 28:32] = np.inf  # the trunk and its inflation
    ground = np.zeros((60, 60), np.float32)
    ground[29:31, 29:31] = 1.1  # the guessed ground under the trunk
    cm = replace(_costmap_from(cost), ground=ground)
    g = cm.grid
    # waypoints along the blocked cells' edge, within a footprint of them
    n0, e0 = g.centre_ne(27, 26)
    wp = np.array([[n0, e0 + k * g.resolution_m] for k in range(8)])
    down = copter_down_profile(cm, wp, 3.0, 0.35, 0.0)
    assert np.all(down == pytest.approx(-3.0))
    # the same ground in free cells is real ground: the copter climbs over it
    down_free = copter_down_profile(replace(cm, cost=np.ones((60, 60), np.float32)), wp, 3.0, 0.35, 0.0)
    assert down_free.min() == pytest.approx(-4.1)


def test_replanning_keeps_its_side_of_an_obstacle_unless_the_other_is_clearly_cheaper() -> None:
    # a block in the middle of a corridor: round it on the left (east) or the right (west) costs
    # the same; the first plan picks a side, then the other side becomes 10 % cheaper (the map's
    # noise): the planner stays on its side; once the other side is much cheaper, it switches
    cost = np.ones((60, 60), np.float32)
    cost[20:40, 25:36] = np.inf
    cm = _costmap_from(cost)
    p = Planner(PlanningConfig(path_hysteresis=0.3), VehicleConfig(kind="rover", turning_radius_m=0.0))
    start, goal = cm.grid.centres_ne(np.array([[5, 30]]))[0], cm.grid.centres_ne(np.array([[55, 30]]))[0]

    def side(res) -> float:
        j = np.array([cm.grid.cell_of(n, e)[1] for n, e in res.path.waypoints_ne_m])
        return float(np.mean(j[(j < 25) | (j >= 36)]) - 30.0)

    first = side(p.plan(cm, (*start, 0.0), tuple(goal), 0.0))
    mine = slice(36, 60) if first > 0 else slice(0, 25)
    slightly = cost.copy()
    slightly[:, mine] = 1.1  # the planned side is now 10 % dearer than the other
    slightly[20:40, 25:36] = np.inf
    cm2 = _costmap_from(slightly)
    assert np.sign(side(p.plan(cm2, (*start, 0.0), tuple(goal), 0.2))) == np.sign(first)
    # without hysteresis the cheaper side wins at once
    q = Planner(PlanningConfig(path_hysteresis=0.0), VehicleConfig(kind="rover", turning_radius_m=0.0))
    assert np.sign(side(q.plan(cm2, (*start, 0.0), tuple(goal), 0.2))) == -np.sign(first)
    # a much cheaper other side (the planned side is costly now) wins even with hysteresis
    costly = cost.copy()
    costly[:, mine] = 3.0
    costly[20:40, 25:36] = np.inf
    assert np.sign(side(p.plan(_costmap_from(costly), (*start, 0.0), tuple(goal), 0.4))) == -np.sign(first)
