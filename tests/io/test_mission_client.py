"""The companion's mission client against the simulated autopilot over real loopback TCP, with a
pymavlink ground station on a second port uploading missions and fences as a GCS does; and a
truncated transfer from a scripted peer."""

from __future__ import annotations

import time

import pytest
from mavpeer import ScriptedAutopilot, m2

from companion import clock
from companion.io.config import MavlinkConfig
from companion.io.mavlink_link import MavlinkLink
from companion.io.mission_client import MissionClient
from mission.protocol import MissionSync
from sitl.vehicle.testing import MavClient, running_simulator, tcp_port

pytestmark = pytest.mark.timeout(90)

LAT, LON = -35.363261, 149.165230  # the simulator's default home
D = 1e-4  # about 11 m of latitude


def _mission(n: int) -> list[tuple]:
    home = (16, 0, 0, 0, 0, 0, LAT, LON, 0.0)
    return [home] + [(16, 3, 0, 0, 0, 0, LAT + D * (i + 1), LON, 3.0) for i in range(n)]


FENCE = [(5001, 5, 4, 0, 0, 0, LAT + dl, LON + dn, 0.0) for dl, dn in ((-D, -D), (-D, D), (D, D), (D, -D))]


def _results(client: MissionClient, want: int, timeout_s: float = 15.0) -> list:
    out: list = []
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and len(out) < want:
        client.poll(clock.now())
        out += client.results()
        time.sleep(0.05)
    return out


@pytest.fixture()
def sim_gcs_link():
    with running_simulator(vehicle="rover", endpoints=["tcpin:127.0.0.1:0", "tcpin:127.0.0.1:0"], speedup=1.0) as sim:
        gcs = MavClient(f"tcp:127.0.0.1:{tcp_port(sim, 1)}")
        cfg = MavlinkConfig(connection=f"tcp:127.0.0.1:{tcp_port(sim, 0)}", imu_messages=("RAW_IMU",), imu_rate_hz=20.0)
        link = MavlinkLink.open(cfg, vehicle_kind="rover")
        link.wait_connected(10.0)
        link.wait_streams(15.0)
        try:
            yield sim, gcs, link
        finally:
            link.close()
            gcs.close()


def test_mission_and_fence_download_beside_a_gcs_and_again_after_each_upload(sim_gcs_link):
    sim, gcs, link = sim_gcs_link
    assert gcs.upload(_mission(3)) == 0
    assert gcs.upload(FENCE, mission_type=1) == 0
    client = MissionClient(link, MissionSync(retry_s=0.5))
    res = _results(client, 2)
    by_type = {r.mission_type: r for r in res}
    assert set(by_type) == {0, 1}, res
    mission = by_type[0].items
    assert mission is not None and len(mission) == 4  # home + 3 waypoints
    assert [round(it.x, 6) for it in mission[1:]] == [round(LAT + D * (i + 1), 6) for i in range(3)]
    # MISSION_CURRENT's mission_id, read off the wire (its MAVLink 2 extension)
    end = time.monotonic() + 5.0
    while "mission_id" not in client.mission_current and time.monotonic() < end:
        time.sleep(0.05)
    assert client.mission_current["mission_id"] == sim.server.mission.plan_ids[0] != 0
    assert client.mission_current["fence_id"] == sim.server.mission.plan_ids[1] != 0
    # the first MISSION_CURRENT came after the first downloads: each copy is checked against it once
    _results(client, 2, timeout_s=3.0)
    client.request_params(("WP_RADIUS", "NO_SUCH_PARAM"))
    while "WP_RADIUS" not in client.params and time.monotonic() < end:
        time.sleep(0.05)
    assert client.params["WP_RADIUS"] == 2.0 and "NO_SUCH_PARAM" not in client.params
    assert [it.command for it in by_type[1].items] == [5001] * 4
    # a new mission from the GCS: the id changes, the companion fetches it again (only the mission)
    assert gcs.upload(_mission(5)) == 0
    res = _results(client, 1)
    assert len(res) == 1 and res[0].mission_type == 0 and len(res[0].items) == 6
    assert _results(client, 1, timeout_s=2.0) == []  # the fence did not change: not fetched again


def test_a_download_while_the_gcs_uploads_is_refused_and_retried_once_the_upload_is_done(sim_gcs_link):
    sim, gcs, link = sim_gcs_link
    assert gcs.upload(_mission(2)) == 0
    client = MissionClient(link, MissionSync(types=(0,), retry_s=0.5, quiet_s=1.0))
    assert len(_results(client, 1)[0].items) == 3
    gcs.upload(_mission(4), finish=False)  # the GCS begins an upload and is slow to send its items
    gcs.wait("MISSION_REQUEST_INT", lambda m: m.target_system == 255, 5.0)
    client.sync.request(0)
    assert _results(client, 1, timeout_s=2.5) == []  # DENIED: no result, no failure, nothing replaced
    assert client.sync.failures == 0
    items = _mission(4)
    for seq in range(len(items)):  # the GCS finishes (the autopilot re-requests item 0 meanwhile)
        cmd, frame, p1, p2, p3, p4, x, y, z = items[seq]
        gcs.mav.mission_item_int_send(1, 1, seq, frame, cmd, 0, 1, p1, p2, p3, p4, int(x * 1e7), int(y * 1e7), z, 0)
        gcs.wait(["MISSION_REQUEST_INT", "MISSION_ACK"], lambda m: m.target_system == 255, 5.0)
    res = _results(client, 1, timeout_s=10.0)
    assert len(res) == 1 and res[0].items is not None and len(res[0].items) == 5


def test_a_truncated_transfer_ends_in_a_clear_failure_and_keeps_nothing():
    peer = ScriptedAutopilot(vehicle="rover")
    try:
        cfg = MavlinkConfig(connection=f"tcp:127.0.0.1:{peer.port}", request_streams=False)
        with MavlinkLink.open(cfg, vehicle_kind="rover") as link:
            link.wait_connected(10.0)
            client = MissionClient(link, MissionSync(types=(0,), retry_s=0.3, max_retries=3))
            client.poll(clock.now())
            peer.wait_received(lambda m: m.get_type() == "MISSION_REQUEST_LIST", 5.0)
            peer.send(m2.MAVLink_mission_count_message(1, 191, 3, 0))
            req = peer.wait_received(lambda m: m.get_type() == "MISSION_REQUEST_INT", 5.0)
            assert (req.target_system, req.target_component, req.seq) == (1, 1, 0)
            peer.send(m2.MAVLink_mission_item_int_message(1, 191, 0, 0, 16, 0, 1, 0, 0, 0, 0, 1, 2, 3.0, 0))
            # item 1 never comes: three requests, then a failure naming it
            res = _results(client, 1, timeout_s=5.0)
            assert len(res) == 1 and res[0].items is None
            assert "no item 1 of 3 after 3 requests" in res[0].error
            n_req1 = sum(1 for m in peer.received if m.get_type() == "MISSION_REQUEST_INT" and m.seq == 1)
            assert n_req1 == 3
    finally:
        peer.close()
