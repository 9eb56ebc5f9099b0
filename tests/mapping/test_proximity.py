"""OBSTACLE_DISTANCE from the costmap: body-frame sectors, clockwise from the front, and the field
conventions (max_distance + 1 free, UINT16_MAX unknown); the fence made lethal in the costmap."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from companion.errors import ContractError
from companion.ground_station import fence_costmap
from companion.io.telemetry_out import UINT16_MAX, obstacle_distance_fields
from companion.mapping.grid import GridSpec
from companion.mapping.proximity import sector_distances_m
from mission.fence import Fence


@dataclass
class _Cm:
    grid: GridSpec
    cost: np.ndarray
    clearance_m: np.ndarray
    unknown: np.ndarray
    stop_clearance_m: np.ndarray


def _costmap(obstacles_ne, known_radius_m=8.0):
    g = GridSpec.centred(0.0, 0.0, 100, 0.2)
    idx = np.arange(g.size)
    n = (g.origin_i + idx + 0.5)[:, None] * 0.2
    e = (g.origin_j + idx + 0.5)[None, :] * 0.2
    clearance = np.full((g.size, g.size), 5.0, dtype=np.float32)
    for on, oe in obstacles_ne:
        clearance = np.minimum(clearance, np.hypot(n - on, e - oe).astype(np.float32) - 0.3)  # 0.3 m trunks
    clearance = np.maximum(clearance, 0.0)
    unknown = np.hypot(n, e) > known_radius_m
    return _Cm(g, np.where(clearance < 0.3, np.inf, 1.0).astype(np.float32), clearance, unknown, clearance.copy())


def test_sectors_are_body_frame_clockwise_from_the_front():
    cm = _costmap([(3.0, 0.0), (0.0, -2.0)])  # 3 m north, 2 m west
    # a sector is 5 deg wide: a trunk's nearest cells fall in the sector on its bearing or the next
    d = sector_distances_m(cm, (0.0, 0.0), yaw_rad=0.0, max_range_m=6.0)
    assert min(d[71], d[0], d[1]) == pytest.approx(2.7, abs=0.05)  # ahead (heading north)
    assert min(d[53:56]) == pytest.approx(1.7, abs=0.05)  # 270 deg clockwise: left
    assert np.isinf(d[18]) and np.isinf(d[36])  # right and behind: known, free
    d = sector_distances_m(cm, (0.0, 0.0), yaw_rad=math.pi / 2, max_range_m=6.0)  # facing east
    assert min(d[53:56]) == pytest.approx(2.7, abs=0.05)  # north is now on the left
    assert min(d[35:38]) == pytest.approx(1.7, abs=0.05)  # west is behind
    assert np.isinf(d[0])
    assert np.isnan(sector_distances_m(_costmap([], known_radius_m=0.1), (0.0, 0.0), 0.0, 6.0)).all()


def test_obstacle_distance_fields_follow_the_mavlink_conventions():
    d = np.full(72, np.inf)
    d[0], d[1], d[2] = 2.5, 0.05, 99.0
    d[40:] = np.nan
    f = obstacle_distance_fields(d, 0.2, 15.0, 123)
    cm = f["distances"]
    assert cm[0] == 250 and cm[1] == 20 and cm[2] == 1500  # clipped into min..max
    assert cm[3] == 1501  # free: max_distance + 1
    assert cm[40] == UINT16_MAX  # unknown
    assert (f["increment_f"], f["angle_offset"], f["frame"], f["min_distance"], f["max_distance"]) == (5.0, 0.0, 12, 20, 1500)
    with pytest.raises(ContractError, match="72 sectors"):
        obstacle_distance_fields(np.zeros(10), 0.2, 15.0, 0)


def test_the_fence_is_lethal_in_the_costmap_inflated_by_the_vehicle():
    cm = _costmap([])
    excl = np.array([[2.0, -1.0], [2.0, 1.0], [4.0, 1.0], [4.0, -1.0]])
    out = fence_costmap(cm, Fence(exclusion_polygons=(excl,)), radius_m=0.4)
    i, j = cm.grid.cell_of(3.0, 0.0)
    assert np.isinf(out.cost[i, j]) and out.clearance_m[i, j] == 0.0
    i, j = cm.grid.cell_of(1.7, 0.0)  # 0.3 m outside the zone: within the vehicle's radius
    assert np.isinf(out.cost[i, j])
    i, j = cm.grid.cell_of(1.0, 0.0)
    assert out.cost[i, j] == 1.0
    assert np.isfinite(cm.cost).all()  # the input is not modified


def test_health_values_and_obstacle_distance_go_out_on_a_real_link():
    """The senders against the simulator's MAVLink server (NAMED_VALUE_FLOAT's own field is called
    ``name``, as is the message argument of the link's sender)."""
    import time

    from companion.io.config import MavlinkConfig
    from companion.io.mavlink_link import MavlinkLink
    from companion.io.telemetry_out import send_named_value, send_obstacle_distance
    from sitl.vehicle.testing import running_simulator, tcp_port

    with running_simulator(vehicle="rover", speedup=1.0, ekf_delay_s=1.0) as sim:
        cfg = MavlinkConfig(connection=f"tcp:127.0.0.1:{tcp_port(sim)}", request_streams=False)
        with MavlinkLink.open(cfg, vehicle_kind="rover") as link:
            link.wait_connected(10.0)
            d = np.full(72, np.inf)
            d[3] = 4.0
            send_obstacle_distance(link, d, 0.2, 15.0, 1000)
            send_named_value(link, "obst_m", 4.0, 1)
            with pytest.raises(ContractError, match="1-10 ASCII"):
                send_named_value(link, "a_much_too_long_name", 1.0, 1)
            end = time.monotonic() + 5.0
            while time.monotonic() < end and not (sim.server.received_obstacle_distance and sim.server.received_named_values):
                time.sleep(0.05)
    assert sim.server.received_obstacle_distance[0][1:] == (4.0, 1, 5.0)
    assert sim.server.received_named_values["obst_m"][1] == 4.0
