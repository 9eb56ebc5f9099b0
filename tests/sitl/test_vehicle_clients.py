"""Acceptance: unmodified real clients against the simulated vehicle.

MAVSDK-Python 4 (in this process, over TCP) arms, takes off, flies to a point and lands a copter,
and drives a rover to a point and holds; against the PX4 flavour it also flies its offboard
plugin (position NED setpoints) and its mission plugin (upload, start, progress, pause, resume);
MAVProxy (a real subprocess, non-interactive) reads the parameters and the mission of a
``python -m sitl vehicle`` process.
"""

from __future__ import annotations

import asyncio
import math
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from netutil import free_port
from simproc import arm_when_ready
from sitl.vehicle.testing import MavClient, running_simulator, tcp_port

M_PER_DEG_LAT = 111_319.5


async def _until(agen, pred, timeout_s: float):
    async def run():
        async for x in agen:
            if pred(x):
                return x
    return await asyncio.wait_for(run(), timeout_s)


async def _mavsdk_mission(port: int, vehicle: str, sim) -> None:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry.telemetry import TelemetryAsync

    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"tcpout://127.0.0.1:{port}")
        system = await m.first_autopilot(timeout_s=10)
        assert system is not None
        action, tel = ActionAsync(system), TelemetryAsync(system)
        await tel.set_rate_position(10)
        await tel.set_rate_in_air(5)
        p0 = await _until(tel.subscribe_position(), lambda p: p.latitude_deg != 0.0, 15)
        await arm_when_ready(action)
        await _until(tel.subscribe_armed(), bool, 10)
        if vehicle == "copter":
            await action.set_takeoff_altitude(5.0)
            await action.takeoff()
            await _until(tel.subscribe_position(), lambda p: p.relative_altitude_m > 4.5, 20)
            assert await tel.in_air()
        target_lat = p0.latitude_deg + 20.0 / M_PER_DEG_LAT
        here = await tel.position()
        await action.goto_location(target_lat, p0.longitude_deg, here.absolute_altitude_m, 0.0)
        # a rover stops within WP_RADIUS (2 m) of the goal, a copter on it
        tol = 0.5 if vehicle == "copter" else 2.5
        await _until(tel.subscribe_position(), lambda p: abs(p.latitude_deg - target_lat) * M_PER_DEG_LAT < tol, 40)
        if vehicle == "copter":
            await action.land()
            await _until(tel.subscribe_in_air(), lambda a: not a, 40)
            await _until(tel.subscribe_armed(), lambda a: not a, 20)
            truth = sim.truth().position_ned_m
            assert truth[2] == pytest.approx(0.0, abs=1e-6) and truth[0] == pytest.approx(20.0, abs=1.0)
        else:
            await action.hold()
            await asyncio.sleep(0)  # let the ack land
            assert sim.autopilot.mode == "HOLD"
            assert math.hypot(*sim.truth().position_ned_m[:2] - [20.0, 0.0]) < 2.5


@pytest.mark.parametrize("vehicle", ["copter", "rover"])
def test_mavsdk_flies_or_drives_to_a_point(vehicle):
    with running_simulator(vehicle=vehicle, speedup=8.0, ekf_delay_s=1.0) as sim:
        asyncio.run(asyncio.wait_for(_mavsdk_mission(tcp_port(sim), vehicle, sim), 90))
        assert sim.error is None


def _reader(stream, out: "queue.Queue[str]") -> None:
    for line in iter(stream.readline, ""):
        out.put(line)
    out.put("")


def _wait_line(lines: "queue.Queue[str]", needle: str, timeout_s: float, seen: list[str]) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            line = lines.get(timeout=max(0.05, end - time.monotonic()))
        except queue.Empty:
            break
        seen.append(line)
        if needle in line:
            return
        if line == "":
            break
    raise AssertionError(f"{needle!r} not printed within {timeout_s} s; output so far:\n{''.join(seen)}")


def test_mavproxy_reads_parameters_and_mission(tmp_path: Path):
    port = free_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    sim = subprocess.Popen([sys.executable, "-m", "sitl", "vehicle", "--vehicle", "copter", "--mavlink", f"tcpin:127.0.0.1:{port}",
                            "--speedup", "4", "--ekf-delay-s", "1", "--log-level", "WARNING"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    proxy = None
    try:
        sim_lines: "queue.Queue[str]" = queue.Queue()
        threading.Thread(target=_reader, args=(sim.stdout, sim_lines), daemon=True).start()
        _wait_line(sim_lines, f"tcpin:127.0.0.1:{port}", 20, [])
        # a mission for MAVProxy to find
        c = MavClient(f"tcp:127.0.0.1:{port}")
        wps = [(0, 0), (-353630000, 1491650000), (-353631000, 1491655000)]
        c.mav.mission_count_send(1, 1, len(wps), 0)
        for seq, (x, y) in enumerate(wps):
            c.wait("MISSION_REQUEST_INT", lambda m, s=seq: m.seq == s)
            c.mav.mission_item_int_send(1, 1, seq, 3, 16, 0, 1, 0, 0, 0, 0, x, y, 5.0 * seq, 0)
        assert c.wait("MISSION_ACK").type == 0
        c.mav.param_set_send(1, 1, b"WPNAV_SPEED", 321.0, 9)
        c.wait("PARAM_VALUE", lambda m: m.param_id == "WPNAV_SPEED")
        c.close()
        mavproxy = Path(sys.executable).with_name("mavproxy.py")
        proxy = subprocess.Popen([sys.executable, str(mavproxy), "--master", f"tcp:127.0.0.1:{port}", "--daemon", "--non-interactive",
                                  "--default-modules", "param,wp,mode,cmdlong", "--cmd", "wp list"],
                                 cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        lines: "queue.Queue[str]" = queue.Queue()
        threading.Thread(target=_reader, args=(proxy.stdout, lines), daemon=True).start()
        seen: list[str] = []
        _wait_line(lines, "Saved 3 waypoints", 40, seen)
        _wait_line(lines, "parameters to mav.parm", 40, seen)
        params = dict(line.split()[:2] for line in (tmp_path / "mav.parm").read_text().splitlines() if line.strip())
        assert float(params["WPNAV_SPEED"]) == 321.0 and float(params["SCHED_LOOP_RATE"]) == 400.0
        way = (tmp_path / "way.txt").read_text().splitlines()
        assert way[0].startswith("QGC WPL 110") and len(way) == 4
        assert way[2].split("\t")[8:11] == ["-35.363000", "149.165000", "5.000000"]
    finally:
        for p in (proxy, sim):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
    assert sim.returncode == 0  # SIGTERM: a clean exit


async def _mavsdk_px4(port: int, sim) -> None:
    """Action, offboard (position NED) and mission plugins, unmodified, against the PX4 flavour."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action.action import ActionAsync
    from mavsdk.asyncio.plugins.mission.mission import MissionAsync, MissionItem, MissionPlan
    from mavsdk.asyncio.plugins.offboard.offboard import OffboardAsync, PositionNedYaw
    from mavsdk.asyncio.plugins.telemetry.telemetry import TelemetryAsync

    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"tcpout://127.0.0.1:{port}")
        system = await m.first_autopilot(timeout_s=10)
        assert system is not None
        action, tel, offboard, mission = ActionAsync(system), TelemetryAsync(system), OffboardAsync(system), MissionAsync(system)
        p0 = await _until(tel.subscribe_position(), lambda p: p.latitude_deg != 0.0, 15)
        # PX4 answers TEMPORARILY_REJECTED until its estimate is good: COMMAND_DENIED in MAVSDK's names
        await arm_when_ready(action, refused_as="COMMAND_DENIED")
        await action.set_takeoff_altitude(4.0)  # PX4: the MIS_TAKEOFF_ALT parameter
        assert sim.params.get("MIS_TAKEOFF_ALT") == pytest.approx(4.0)
        await action.takeoff()
        await _until(tel.subscribe_position(), lambda p: p.relative_altitude_m > 3.6, 20)
        assert sim.autopilot.px4_mode in ("AUTO.TAKEOFF", "AUTO.LOITER")
        # offboard: a setpoint first, then start (MAVSDK streams it at 20 Hz)
        await offboard.set_position_ned(PositionNedYaw(5.0, 0.0, -4.0, 0.0))
        await offboard.start()
        assert sim.autopilot.px4_mode == "OFFBOARD"
        await _until(tel.subscribe_position_velocity_ned(),
                     lambda pv: abs(pv.position.north_m - 5.0) < 0.3 and abs(pv.position.down_m + 4.0) < 0.3, 20)
        await offboard.stop()  # MAVSDK switches to Hold
        assert sim.autopilot.px4_mode == "AUTO.LOITER"
        # mission: upload, start, progress, pause, resume, finish
        lat, lon = p0.latitude_deg, p0.longitude_deg
        items = [MissionItem(lat + n / M_PER_DEG_LAT, lon, 4.0, 3.0, True, acceptance_radius_m=1.0) for n in (12.0, 20.0)]
        await mission.upload_mission(MissionPlan(items))
        await mission.start_mission()
        assert sim.autopilot.px4_mode == "AUTO.MISSION"
        prog = await _until(mission.subscribe_mission_progress(), lambda pr: pr.current >= 1, 30)
        assert prog.total == 2
        await mission.pause_mission()
        assert sim.autopilot.px4_mode == "AUTO.LOITER"
        await mission.start_mission()
        await _until(mission.subscribe_mission_progress(), lambda pr: pr.current == pr.total, 40)
        assert await mission.is_mission_finished()
        # PX4 loiters at the last waypoint
        await _until(tel.subscribe_position_velocity_ned(), lambda pv: abs(pv.position.north_m - 20.0) < 0.5, 15)
        assert abs(sim.truth().position_ned_m[0] - 20.0) < 0.6
        await action.land()
        await _until(tel.subscribe_armed(), lambda a: not a, 40)


def test_mavsdk_px4_offboard_and_mission():
    with running_simulator(autopilot="px4", vehicle="copter", speedup=2.0, ekf_delay_s=1.0) as sim:
        asyncio.run(asyncio.wait_for(_mavsdk_px4(tcp_port(sim), sim), 150))
        assert sim.error is None
