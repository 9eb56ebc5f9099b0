"""MAVSDK 4 as the ground station: its mission_raw plugin uploads a mission that the companion's
mission client downloads and converts, and its action plugin's goto_location ("fly here") shows up
as the GUIDED target the companion watches (POSITION_TARGET_GLOBAL_INT), in the world frame."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from companion import clock
from companion.geometry.geodetic import GeoOrigin
from companion.io.config import MavlinkConfig
from companion.io.mavlink_link import MavlinkLink
from companion.io.mission_client import GuidedTargetWatch, MissionClient
from mission.items import MissionContext, plan_from_items
from mission.protocol import MissionSync
from sitl.vehicle.testing import running_simulator, tcp_port
from simproc import arm_when_ready

pytestmark = pytest.mark.timeout(120)
M_PER_DEG_LAT = 111_319.5


async def _gcs(port: int, done: threading.Event, home: tuple[float, float], goto: tuple[float, float]) -> None:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action.action import ActionAsync
    from mavsdk.asyncio.plugins.mission_raw.mission_raw import MissionItem, MissionRawAsync
    from mavsdk.asyncio.plugins.telemetry.telemetry import TelemetryAsync

    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"tcpout://127.0.0.1:{port}")
        system = await m.first_autopilot(timeout_s=10)
        lat0, lon0 = home
        items = [MissionItem(0, 0, 16, 1, 1, 0, 0, 0, 0, int(lat0 * 1e7), int(lon0 * 1e7), 0.0, 0)]
        for i in (1, 2, 3):
            items.append(MissionItem(i, 3, 16, 0, 1, 0, 0.8, 0, 0, int(round((lat0 + i * 5e-5) * 1e7)), int(round(lon0 * 1e7)), 0.0, 0))
        await MissionRawAsync(system).upload_mission(items)
        action, tel = ActionAsync(system), TelemetryAsync(system)
        await arm_when_ready(action)  # arming is refused until the EKF is ready
        here = await tel.position()
        await action.goto_location(goto[0], goto[1], here.absolute_altitude_m, 0.0)
        while not done.is_set():
            await asyncio.sleep(0.1)


def test_mavsdk_mission_raw_upload_and_goto_location_reach_the_companion():
    with running_simulator(vehicle="rover", endpoints=["tcpin:127.0.0.1:0", "tcpin:127.0.0.1:0"], speedup=1.0,
                           ekf_delay_s=1.0) as sim:
        home = (sim.autopilot.origin.lat_deg, sim.autopilot.origin.lon_deg)  # where the GCS's map shows the vehicle
        goto = (home[0] + 15.0 / M_PER_DEG_LAT, home[1])
        cfg = MavlinkConfig(connection=f"tcp:127.0.0.1:{tcp_port(sim, 0)}", imu_messages=("RAW_IMU",), imu_rate_hz=20.0)
        with MavlinkLink.open(cfg, vehicle_kind="rover") as link:
            link.wait_connected(10.0)
            link.wait_streams(15.0)
            st = link.wait_for(lambda s: s.origin is not None, 20.0)
            origin = GeoOrigin(st.origin.lat_deg, st.origin.lon_deg, st.origin.alt_m)
            targets: list[tuple[float, float]] = []
            GuidedTargetWatch(link, origin.to_ned, lambda n, e, d, t: targets.append((n, e)))
            client = MissionClient(link, MissionSync(types=(0,), retry_s=0.5))
            done = threading.Event()
            gcs = threading.Thread(target=lambda: asyncio.run(asyncio.wait_for(_gcs(tcp_port(sim, 1), done, home, goto), 60)),
                                   daemon=True)
            gcs.start()
            plan = None
            end = time.monotonic() + 40
            while time.monotonic() < end and (plan is None or not targets):
                client.poll(clock.now())
                for r in client.results():
                    if r.items is not None and len(r.items) > 1:
                        plan = plan_from_items(list(r.items), MissionContext(origin, "rover"), skip_home=True)
                time.sleep(0.05)
            done.set()
            gcs.join(10)
    assert plan is not None, "the companion never got MAVSDK's mission"
    # 5e-5 deg of latitude apart: 5.55 m in the daemon's WGS-84 plane (0.3 % short of the simulator's sphere)
    assert [g.north_m for g in plan.goals] == pytest.approx([5.55, 11.1, 16.65], abs=0.1)
    assert all(g.acceptance_radius_m == pytest.approx(0.8) for g in plan.goals)
    assert targets, "goto_location never showed up as a GUIDED target"
    n, e = targets[-1]
    assert n == pytest.approx(15.0, abs=0.1) and e == pytest.approx(0.0, abs=0.05)
