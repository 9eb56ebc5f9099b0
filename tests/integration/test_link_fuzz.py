"""Fuzzed MAVLink (sitl.harness.link_fuzz) into the daemon's link state and into a whole mission.

Every category is checked for what the receiver must make of it: unparsable frames change
nothing, well-formed frames from other systems are counted as foreign, absurd values and
replayed stamps from the autopilot's own ids are rejected with a counted reason, and no replay is
ever taken for an autopilot reboot. The genuine stream between the fuzz arrives whole.
"""

from __future__ import annotations

import random

import pytest
from pymavlink.dialects.v20 import ardupilotmega as m2

from companion.io.vehicle_state import VehicleStateTracker
from sitl.harness.link_fuzz import CATEGORIES, UNPARSABLE, FrameFuzzer, resync_pad
from sitl.harness.mission import MissionSpec, run_mission

AP = m2.MAVLink(None, srcSystem=1, srcComponent=1)


def _genuine(t_s: float, k: int) -> bytes:
    ms = [m2.MAVLink_heartbeat_message(10, 3, 0, 0, 0, 3), m2.MAVLink_system_time_message(0, int(t_s * 1000)),
          m2.MAVLink_local_position_ned_message(int(t_s * 1000), 0.01 * k, 2.0, 3.0, 0, 0, 0),
          m2.MAVLink_attitude_quaternion_message(int(t_s * 1000), 1, 0, 0, 0, 0, 0, 0, [0] * 4),
          m2.MAVLink_highres_imu_message(int(t_s * 1e6), 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)]
    return b"".join(x.pack(AP) for x in ms)


def _run(category: str, n: int = 600) -> tuple[VehicleStateTracker, int, int]:
    """(tracker, fuzzed frames made, genuine position messages decoded) after ``n`` rounds of the
    genuine stream at 100 Hz with one fuzzed frame of ``category`` after each."""
    fz, tr = FrameFuzzer(random.Random(7), (category,)), VehicleStateTracker()
    parser = m2.MAVLink(None)
    parser.robust_parsing = True
    made = positions = 0
    for k in range(n):
        t = 10.0 + 0.01 * k
        for msg in parser.parse_buffer(_genuine(t, k)) or []:
            positions += msg.get_type() == "LOCAL_POSITION_NED"
            fz.observe(msg, t)
            tr.handle(msg, t)
        frame = fz.make(t)
        if frame is not None:
            made += 1
            for msg in parser.parse_buffer(frame[1]) or []:
                tr.handle(msg, t)
    return tr, made, positions


@pytest.mark.parametrize("category", CATEGORIES)
def test_each_fuzz_category_is_dropped_counted_or_rejected_and_the_genuine_stream_survives(category):
    tr, made, positions = _run(category)
    assert made > 200
    assert positions == 600  # no fuzzed frame swallowed a genuine one
    assert tr.m.position_ned_m[0] == pytest.approx(5.99)  # the newest genuine position, nothing fuzzed
    assert tr.m.reboot_count == 0
    if category in UNPARSABLE:
        assert sum(tr.rejected.values()) == 0 and tr.bad_data + tr.foreign >= made
    elif category == "wrong_system":
        assert tr.foreign == made and sum(tr.rejected.values()) == 0
    else:  # absurd values and replayed stamps from the autopilot's own ids
        assert sum(tr.rejected.values()) == made and tr.foreign == 0


def test_the_resync_pad_puts_a_parser_back_in_step_whatever_a_corrupt_header_claims():
    rng = random.Random(3)
    good = m2.MAVLink_system_time_message(0, 1234).pack(AP)
    for _ in range(300):
        junk = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 40)))
        junk += bytes([rng.choice([0xFD, 0xFE])]) + bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 3)))
        parser = m2.MAVLink(None)
        parser.robust_parsing = True
        out = parser.parse_buffer(junk + resync_pad(junk) + good) or []
        assert [x.get_type() for x in out if x.get_type() == "SYSTEM_TIME"] == ["SYSTEM_TIME"]


@pytest.mark.timeout(240)
def test_a_rover_mission_through_a_fuzzed_link_reaches_its_goal_and_rejects_every_absurd_or_replayed_frame(tmp_path):
    res = run_mission(MissionSpec(vehicle="rover", difficulty="easy", seed=1, max_goal_distance_m=12.0, timeout_s=150.0,
                                  link_fuzz={"rate_hz": 300.0, "to_server_rate_hz": 30.0, "seed": 2}),
                      tmp_path, progress=False)
    assert res["success"], res["outcome"]
    assert res["collisions"] == 0
    fuzz, link = res["link_fuzz"], res["daemon"]["link"]
    to_daemon = fuzz["injected"]["to_client"]
    assert set(to_daemon) == set(CATEGORIES) and sum(fuzz["injected"]["to_server"].values()) > 100
    must = to_daemon["absurd"] + to_daemon["replayed"]
    rejected = sum(link["rejected"].values())
    # every one the daemon read was rejected; the last ones were in flight when it stopped reading
    assert 0.95 * must <= rejected <= must, (rejected, must, link["rejected"])
    assert link["reboots"] == 0
    assert link["foreign_messages"] >= to_daemon["wrong_system"]
