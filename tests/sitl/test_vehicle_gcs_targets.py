"""The simulated autopilot takes a ground station's GUIDED destinations the three ways GCSs send
them (MISSION_ITEM_INT current=2, SET_POSITION_TARGET_GLOBAL_INT, COMMAND_INT DO_REPOSITION),
streams POSITION_TARGET_GLOBAL_INT in GUIDED, and accepts a companion's OBSTACLE_DISTANCE and
NAMED_VALUE_FLOAT, as ArduPilot does."""

from __future__ import annotations

import math

import pytest
from pymavlink import mavutil

from sitl.vehicle.testing import MavClient, running_simulator, tcp_port

pytestmark = pytest.mark.timeout(60)
M = mavutil.mavlink
LAT, LON = -35.363261, 149.165230


@pytest.fixture(params=["rover", "copter"])
def guided(request):
    with running_simulator(vehicle=request.param, speedup=8.0, ekf_delay_s=1.0) as sim:
        c = MavClient(f"tcp:127.0.0.1:{tcp_port(sim)}")
        c.wait_ekf_ready()
        c.set_interval(87, 10)  # POSITION_TARGET_GLOBAL_INT
        assert c.set_mode(4 if request.param == "copter" else 15) == 0
        c.arm()
        if request.param == "copter":
            assert c.command(22, 0, 0, 0, 0, 0, 0, 3.0) == 0
            c.set_interval(33, 10)
            c.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 2500, 20.0)
        yield request.param, sim, c
        c.close()


def _target_near(c: MavClient, lat: float, lon: float) -> object:
    c.drain("POSITION_TARGET_GLOBAL_INT")
    return c.wait("POSITION_TARGET_GLOBAL_INT", lambda m: abs(m.lat_int * 1e-7 - lat) < 2e-6
                  and abs(m.lon_int * 1e-7 - lon) < 2e-6, 5.0)


def test_guided_destinations_from_the_three_gcs_messages_are_flown_and_reported(guided):
    kind, sim, c = guided
    # Mission Planner "fly to here" / MAVProxy guided: MISSION_ITEM_INT with current = 2
    lat1, lon1 = LAT + 5e-5, LON
    c.mav.mission_item_int_send(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 2, 1, 0, 0, 0, 0,
                                int(lat1 * 1e7), int(lon1 * 1e7), 3.0, 0)
    ack = c.wait("MISSION_ACK", lambda m: m.target_system == 255, 5.0)
    assert ack.type == 0
    t = _target_near(c, lat1, lon1)
    assert t.type_mask & 0b111 == 0  # a position target
    # SET_POSITION_TARGET_GLOBAL_INT
    lat2, lon2 = LAT, LON + 6e-5
    c.mav.set_position_target_global_int_send(0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0xDF8,
                                              int(lat2 * 1e7), int(lon2 * 1e7), 3.0, 0, 0, 0, 0, 0, 0, 0, 0)
    _target_near(c, lat2, lon2)
    # QGroundControl "go to location": COMMAND_INT DO_REPOSITION
    lat3, lon3 = LAT - 4e-5, LON
    alt = 584.0 + (3.0 if kind == "copter" else 0.0)
    assert c.command_int(192, M.MAV_FRAME_GLOBAL, -1, 1, 0, math.nan, int(lat3 * 1e7), int(lon3 * 1e7), alt) == 0
    _target_near(c, lat3, lon3)
    # outside GUIDED a guided item is refused (MISSION_ACK error) and nothing is streamed
    assert c.set_mode(5) == 0  # LOITER on both
    c.mav.mission_item_int_send(1, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 16, 2, 1, 0, 0, 0, 0,
                                int(lat1 * 1e7), int(lon1 * 1e7), 3.0, 0)
    assert c.wait("MISSION_ACK", lambda m: m.target_system == 255, 5.0).type == 1
    assert sim.server.mission.count(0) == 1  # a guided item is never stored in the mission


def test_obstacle_distance_and_named_values_are_taken_as_ardupilot_reads_them():
    with running_simulator(vehicle="rover", speedup=4.0, ekf_delay_s=1.0) as sim:
        c = MavClient(f"tcp:127.0.0.1:{tcp_port(sim)}", source_system=1, source_component=191)
        d = [65535] * 72
        d[0], d[10] = 250, 30  # 2.5 m ahead; 0.3 m at 50 deg is below min_distance: skipped
        c.mav.obstacle_distance_send(0, M.MAV_DISTANCE_SENSOR_UNKNOWN, d, 0, 50, 1500, 5.0, 0.0, M.MAV_FRAME_BODY_FRD)
        c.mav.obstacle_distance_send(0, 0, d, 0, 50, 1500, 0.0, 0.0, M.MAV_FRAME_BODY_FRD)  # no increment: dropped
        c.mav.named_value_float_send(0, b"scale_sig", 0.04)
        end = sim.boot_s + 3.0
        while sim.boot_s < end and not (sim.server.received_obstacle_distance and sim.server.received_named_values):
            c.conn.recv_match(blocking=True, timeout=0.1)
        c.close()
        assert len(sim.server.received_obstacle_distance) == 1
        _, nearest_m, n_valid, inc = sim.server.received_obstacle_distance[0]
        assert (nearest_m, n_valid, inc) == (2.5, 1, 5.0)
        assert sim.server.received_named_values["scale_sig"][1] == pytest.approx(0.04)


def test_long_statustexts_in_chunks_are_joined_as_a_ground_station_joins_them():
    with running_simulator(vehicle="rover", speedup=4.0, ekf_delay_s=1.0) as sim:
        c = MavClient(f"tcp:127.0.0.1:{tcp_port(sim)}", source_system=1, source_component=191)
        text = "mission refused: item 2: DO_SET_SERVO (183) not supported; holding"
        for seq, i in enumerate(range(0, len(text), 50)):
            c.mav.statustext_send(3, text[i:i + 50].encode(), 7, seq)
        c.mav.statustext_send(6, b"short", 0, 0)
        end = sim.boot_s + 3.0
        while sim.boot_s < end and len(sim.server.received_statustexts) < 2:
            c.conn.recv_match(blocking=True, timeout=0.1)
        c.close()
        assert [t for _, _, t in sim.server.received_statustexts] == [text, "short"]


def test_a_ground_station_script_sees_a_text_that_comes_after_the_bounded_list_is_full():
    # an hour's soak fills the simulator's list of the newest 500 texts; a script waiting for the
    # next "fly-here reached" must count from the total, not from that list
    from sitl.harness.mission import GcsContext

    with running_simulator(vehicle="rover", speedup=4.0, ekf_delay_s=1.0) as sim:
        ctx = GcsContext(tcp_port(sim), sim, None, None)
        c = MavClient(f"tcp:127.0.0.1:{tcp_port(sim)}", source_system=1, source_component=191)
        n = sim.server.received_statustexts.maxlen + 20
        for k in range(n):
            c.mav.statustext_send(6, f"gate {k}".encode() if k % 7 else b"fly-here reached", 0, 0)
        end = sim.boot_s + 10.0
        while sim.boot_s < end and ctx.texts_total() < n:
            c.conn.recv_match(blocking=True, timeout=0.1)
        assert ctx.texts_total() == n and len(ctx.texts()) == sim.server.received_statustexts.maxlen
        before = ctx.texts_total()
        assert ctx.texts_since(before) == []
        c.mav.statustext_send(6, b"fly-here reached", 0, 0)
        end = sim.boot_s + 5.0
        while sim.boot_s < end and ctx.texts_total() == before:
            c.conn.recv_match(blocking=True, timeout=0.1)
        c.close()
        assert ctx.texts_since(before) == ["fly-here reached"]
        assert (n - 1) % 7 and ctx.texts_since(before - 1) == [f"gate {n - 1}", "fly-here reached"]
        assert ctx.texts_since(0) == ctx.texts()  # no more than the list holds
