"""Depth -> map -> costmap -> plan -> setpoints -> gate in a kinematic loop on analytic scenes.

The vehicle moves exactly as its (gate-filtered) velocity setpoints say; the scene's depth is exact
(an oracle, named as such). The loop must reach the goal without touching a box or entering a ditch.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.errors import PlanningError
from companion.mapping.config import MappingConfig
from companion.mapping.costmap import build_costmap
from companion.mapping.elevation_map import ElevationMap
from companion.mapping.traversability import assess
from companion.planning.config import PlanningConfig
from companion.planning.planner import Planner
from companion.planning.setpoints import SetpointGenerator, trusted_range_m
from companion.safety.config import SafetyConfig
from companion.safety.gate import GateInputs, HoldCommand, SafetyGate
from companion.types import CameraIntrinsics, ScaleConsensus, Setpoint, Verdict, VioHealth
from companion.vehicle import VehicleConfig
from sitl.harness.bench_pipeline import AnalyticScene, camera_pose

K = CameraIntrinsics.from_fov(320, 240, 90.0)


def _gate_inputs(now: float, pos, ground_below=None) -> GateInputs:
    return GateInputs(now, ScaleConsensus(now, Verdict.HEALTHY, (), ()), now - 0.05, now - 0.05, now, 
                      VioHealth(now, True, 100, 5.0, True, 200.0), 200.0, now, 0x033F, True, "GUIDED", False,
                      tuple(pos), ground_below)


def _box_distance(p_ne, box) -> float:
    n0, n1, e0, e1, _ = box
    dn = max(n0 - p_ne[0], 0.0, p_ne[0] - n1)
    de = max(e0 - p_ne[1], 0.0, p_ne[1] - e1)
    return math.hypot(dn, de)


@pytest.mark.parametrize("layout", ["boxes", "ditch"])
def test_rover_reaches_goal_around_obstacles_and_ditches(layout: str) -> None:
    if layout == "boxes":
        boxes = [(3.0, 4.0, -1.5, 1.0, 1.0), (7.0, 7.8, -0.2, 2.5, 0.8)]
        ditches: list = []
    else:
        boxes = []
        ditches = [(4.0, 5.5, -1.5, 1.5, 0.8)]
    scene = AnalyticScene(boxes=boxes, ditches=ditches, sigma_k=0.004)
    vehicle = VehicleConfig(kind="rover", max_speed_m_s=1.5, turning_radius_m=0.0)
    mcfg = MappingConfig(resolution_m=0.2, size_m=24.0)
    pcfg = PlanningConfig()
    emap = ElevationMap(mcfg)
    planner = Planner(pcfg, vehicle)
    gen = SetpointGenerator(pcfg, vehicle)
    gate = SafetyGate(SafetyConfig(min_hold_s=0.0, good_ticks_to_release=1), vehicle)
    goal = (10.0, 0.3)
    pos = np.array([0.0, 0.0, 0.0])
    yaw = 0.0
    dt = 0.1
    path = None
    min_box = math.inf
    for k in range(400):
        now = k * dt
        T = camera_pose(pos[0], pos[1], 0.8, yaw, math.radians(20))
        dm = scene.depth_map(K, T, now)
        emap.integrate(dm, (pos[0], pos[1]))
        cm = build_costmap(assess(emap, vehicle, (pos[0], pos[1])), now, vehicle.footprint_radius_m,
                           pcfg.clearance_m, mcfg.sigma_inflation_k)
        if planner.due(now) or path is None:
            try:
                path = planner.plan(cm, tuple(pos), goal, now).path
            except PlanningError:
                path = None
        gate.update(_gate_inputs(now, pos))
        if path is None:
            continue
        sp = gen.step(path, tuple(pos), now, trusted_range_m(dm, pcfg.trusted_sigma_m), yaw)
        out = gate.filter_setpoint(sp)
        assert isinstance(out, Setpoint)
        v = np.array(out.velocity_ned_m_s)
        assert np.hypot(*v[:2]) <= vehicle.max_speed_m_s + 1e-9
        if np.hypot(*v[:2]) > 1e-3:
            yaw = math.atan2(v[1], v[0])
        pos = pos + v * dt
        for b in boxes:
            min_box = min(min_box, _box_distance(pos, b))
        for n0, n1, e0, e1, _ in ditches:
            assert not (n0 - vehicle.footprint_radius_m < pos[0] < n1 + vehicle.footprint_radius_m
                        and e0 - vehicle.footprint_radius_m < pos[1] < e1 + vehicle.footprint_radius_m), \
                f"rover entered the ditch at {pos[:2]}"
        if math.hypot(pos[0] - goal[0], pos[1] - goal[1]) < pcfg.goal_tolerance_m:
            break
    assert math.hypot(pos[0] - goal[0], pos[1] - goal[1]) < pcfg.goal_tolerance_m, f"stopped at {pos[:2]}"
    if boxes:
        assert min_box > vehicle.footprint_radius_m, f"came within {min_box:.2f} m of a box"


def test_gate_hold_stops_the_loop() -> None:
    vehicle = VehicleConfig(kind="rover")
    gate = SafetyGate(SafetyConfig(), vehicle)
    now = 0.0
    gate.update(GateInputs(now, ScaleConsensus(now, Verdict.FAILED, (), ("affine jump",)), now, now, now,
                           VioHealth(now, True, 100, 5.0, True, 200.0), 200.0, now, 0x033F, True, "GUIDED",
                           False, (1.0, 2.0, 0.0)))
    sp = Setpoint(now, (3.0, 2.0, 0.0), (1.0, 0.0, 0.0), 0.0, 2535)
    out = gate.filter_setpoint(sp)
    assert isinstance(out, HoldCommand)
    assert out.setpoint is not None and out.setpoint.velocity_ned_m_s == (0.0, 0.0, 0.0)
    assert out.setpoint.position_ned_m == (1.0, 2.0, 0.0)
    assert "scale failed" in out.reasons


def test_copter_flies_over_low_obstacles_and_around_tall_ones() -> None:
    low = (4.0, 5.0, -4.0, 4.0, 1.0)  # too wide to go around cheaply
    tall = (9.0, 10.0, -1.5, 1.5, 6.0)
    scene = AnalyticScene(boxes=[low, tall], sigma_k=0.002)
    vehicle = VehicleConfig(kind="copter", cruise_height_m=3.0)
    mcfg = MappingConfig(resolution_m=0.2, size_m=30.0)
    emap = ElevationMap(mcfg)
    for north in (0.0, 0.5, 1.0):
        for yaw in (-0.3, 0.0, 0.3):
            emap.integrate(scene.depth_map(K, camera_pose(north, 0.0, 3.0, yaw, math.radians(25)), 0.0), (0.0, 0.0))
    cm = build_costmap(assess(emap, vehicle, (0.0, 0.0)), 0.0, vehicle.footprint_radius_m, 0.3,
                       mcfg.sigma_inflation_k)
    res = Planner(PlanningConfig(), vehicle).plan(cm, (0.0, 0.0, -3.0), (13.0, 0.0), 0.0)
    wp, down = res.path.waypoints_ne_m, res.path.down_m
    dense = np.array([wp[k] + (wp[k + 1] - wp[k]) * t for k in range(len(wp) - 1) for t in np.linspace(0, 1, 50)])
    # around the tall box: never over it, and off the straight line beside it
    over_tall = (dense[:, 0] > tall[0] - 0.3) & (dense[:, 0] < tall[1] + 0.3)
    assert np.all(np.abs(dense[over_tall, 1]) > tall[3] + vehicle.footprint_radius_m)
    # over the low box (not around it), and high enough above its top
    near_low = (dense[:, 0] > low[0]) & (dense[:, 0] < low[1])
    assert near_low.any() and np.all(np.abs(dense[near_low, 1]) < low[3])
    over_low = (wp[:, 0] >= low[0] - 0.5) & (wp[:, 0] <= low[1] + 0.5)
    assert over_low.any()
    assert np.all(-down[over_low] >= low[4] + mcfg.copter_vertical_clearance_m)
    # and at cruise height above the flat ground where nothing is below
    clear_ground = wp[:, 0] < low[0] - 1.0
    assert np.allclose(down[clear_ground], -3.0, atol=0.1)
