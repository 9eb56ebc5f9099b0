"""Known-answer tests of the pure parts of the MAVLink layer: time sync, modes, EKF flags, units,
type masks, STATUSTEXT chunking, the DENIED fallback ladder."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as m2  # noqa: E402

from companion.errors import ContractError
from companion.io.mavlink_link import fallback_rates_hz, statustext_chunks, type_mask_for
from companion.io.timesync import TimeSync, round_offset_ns
from companion.io.vehicle_state import (
    GRAVITY_M_S2,
    StatusTextJoiner,
    decode_mode,
    ekf_ok_for_guided,
    encode_mode,
    imu_to_si,
    quat_from_euler,
)

AP, PX4 = 3, 12


def test_round_offset_symmetric_delay_is_exact():
    # companion sends at 1000 ns, autopilot clock reads 5_000_500 when the request arrives 500 ns later
    off, rtt = round_offset_ns(1000, 5_000_000 + 1500, 2000)
    assert off == 5_000_000 and rtt == 1000


def test_round_offset_rejects_answer_before_request():
    with pytest.raises(ContractError, match="before its request"):
        round_offset_ns(2000, 5, 1000)


def test_min_rtt_filter_beats_asymmetric_queueing(rng):
    true_off = 7_000_000_000
    ts = TimeSync(window=16, max_rtt_s=0.5)
    t = 1_000_000_000
    errs_single = []
    for _ in range(16):
        up = int(rng.exponential(20e6)) + 200_000  # queueing on the uplink, 0.2 ms minimum
        down = int(rng.exponential(2e6)) + 200_000
        ts1 = ts.make_request(t)
        tc1 = t + up + true_off
        t4 = t + up + down
        errs_single.append(abs(round_offset_ns(ts1, tc1, t4)[0] - true_off))
        assert ts.handle_reply(tc1, ts1, t4)
        t += 100_000_000
    st = ts.status()
    assert st.source == "timesync" and st.rounds == 16
    err = abs(st.offset_s * 1e9 - true_off)
    # the min-RTT round's error is bounded by half its RTT, and is far better than a typical round
    assert err <= st.rtt_s * 1e9 / 2
    assert err < np.median(errs_single)


@pytest.mark.parametrize("ratio", [1.0, 1.00002, 2.0, 0.5])
def test_timesync_measures_the_rate_of_the_autopilot_clock_against_ours(rng, ratio):
    # the autopilot's boot clock runs at ``ratio`` x ours (a simulator at a speedup, or a crystal
    # 20 ppm fast), with a few ms of queueing on each leg of every round
    ts = TimeSync(window=16, max_rtt_s=0.5)
    t = 3_000_000_000
    for k in range(16):
        if k == 4:
            assert ts.rate_ratio() is None  # four rounds: not enough to tell
        up, down = (int(rng.exponential(2e6)) + 200_000 for _ in range(2))
        ts1 = ts.make_request(t)
        assert ts.handle_reply(int((t + up) * ratio) + 50_000_000_000, ts1, t + up + down)
        t += 1_000_000_000
    assert ts.rate_ratio() == pytest.approx(ratio, abs=1e-3)
    ts.reset()
    assert ts.rate_ratio() is None


def test_timesync_does_not_judge_the_clock_rate_from_rounds_too_slow_for_their_span():
    # a slow radio link: 200 ms round trips, all the delay on the uplink one round and on the
    # downlink the next (offsets 100 ms apart); 16 rounds over 15 s cannot tell 1 % apart, so no ratio
    ts = TimeSync(window=16, max_rtt_s=0.5)
    t = 0
    for k in range(16):
        up = 190_000_000 if k % 2 else 10_000_000
        ts1 = ts.make_request(t)
        assert ts.handle_reply(t + up + 9_000_000_000, ts1, t + 200_000_000)
        t += 1_000_000_000
    assert ts.rate_ratio() is None


def test_timesync_ignores_foreign_and_stale_replies():
    ts = TimeSync(max_rtt_s=0.1)
    assert not ts.handle_reply(123, 999, 1000)  # never requested
    ts1 = ts.make_request(0)
    assert not ts.handle_reply(10**9, ts1, 200_000_000)  # rtt 0.2 s > 0.1 s
    assert ts.status().source == "none" and ts.offset_s() is None


def test_arrival_fallback_and_conversion_round_trip():
    ts = TimeSync()
    ts.observe_arrival(boot_ns=50_000_000_000, now_ns=10_030_000_000)
    ts.observe_arrival(boot_ns=50_100_000_000, now_ns=10_110_000_000)  # 10 ms latency: the minimum
    st = ts.status()
    assert st.source == "arrival" and not st.ok
    assert st.offset_s == pytest.approx(40.0 - 0.01)
    assert ts.boot_to_local_s(ts.local_to_boot_s(3.25)) == pytest.approx(3.25)
    ts.reset()
    assert ts.offset_s() is None


def test_ardupilot_mode_tables_depend_on_vehicle_type():
    assert decode_mode(AP, m2.MAV_TYPE_QUADROTOR, 1, 6) == "RTL"
    assert decode_mode(AP, m2.MAV_TYPE_GROUND_ROVER, 1, 6) == "FOLLOW"
    assert decode_mode(AP, m2.MAV_TYPE_QUADROTOR, 1, 17) == "BRAKE"
    assert decode_mode(AP, m2.MAV_TYPE_GROUND_ROVER, 1, 15) == "GUIDED"
    assert decode_mode(AP, m2.MAV_TYPE_GROUND_ROVER, 1, 999) == "UNKNOWN(999)"
    assert encode_mode(AP, "copter", "guided") == (4, 0)
    assert encode_mode(AP, "rover", "HOLD") == (4, 0)
    with pytest.raises(KeyError, match="unknown rover mode 'BRAKE'"):
        encode_mode(AP, "rover", "BRAKE")


def test_px4_custom_mode_decoding_and_encoding():
    assert decode_mode(PX4, 2, 1, 6 << 16) == "OFFBOARD"
    assert decode_mode(PX4, 2, 1, (4 << 16) | (3 << 24)) == "AUTO.LOITER"
    main, sub = encode_mode(PX4, "copter", "AUTO.LAND")
    assert decode_mode(PX4, 2, 1, (main << 16) | (sub << 24)) == "AUTO.LAND"
    with pytest.raises(KeyError):
        encode_mode(PX4, "copter", "GUIDED")


def test_ekf_flags():
    assert ekf_ok_for_guided(0x33F)  # ArduPilot healthy with GPS
    assert not ekf_ok_for_guided(0x33F | 128)  # constant position mode
    assert not ekf_ok_for_guided(0x1)  # attitude only


def test_imu_unit_conversion():
    raw = m2.MAVLink_raw_imu_message(12_345_678, 10, -20, -1000, 10, 20, -30, 0, 0, 0)
    gyro, acc, boot_s = imu_to_si("RAW_IMU", raw)
    assert acc == pytest.approx((0.01 * GRAVITY_M_S2, -0.02 * GRAVITY_M_S2, -GRAVITY_M_S2))
    assert gyro == pytest.approx((0.01, 0.02, -0.03))
    assert boot_s == pytest.approx(12.345678)
    sc = m2.MAVLink_scaled_imu_message(4321, 0, 0, 1000, 0, 0, 5, 0, 0, 0)
    assert imu_to_si("SCALED_IMU", sc)[2] == pytest.approx(4.321)
    hi = m2.MAVLink_highres_imu_message(1, float("nan"), 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 20.0, 0x3F)
    assert imu_to_si("HIGHRES_IMU", hi) is None


def test_quat_from_euler_known_answers():
    assert quat_from_euler(0, 0, math.pi / 2) == pytest.approx((math.sqrt(0.5), 0, 0, math.sqrt(0.5)))
    assert quat_from_euler(math.pi, 0, 0) == pytest.approx((0, 1, 0, 0), abs=1e-12)


def test_type_masks_match_ardupilot_documentation():
    assert type_mask_for("copter", True, False, False) == 3576
    assert type_mask_for("copter", True, True, True) == 2496
    assert type_mask_for("copter", False, True, True) == 2503
    assert type_mask_for("rover", True, True, True) == 3580  # rover ignores vel/yaw with a position
    assert type_mask_for("rover", False, True, False) == 3559
    assert type_mask_for("rover", False, True, True) == 2535
    with pytest.raises(ContractError, match="needs a position or a velocity"):
        type_mask_for("rover", False, False, True)
    # bit semantics: 3576 ignores velocity (bits 3-5), acceleration (6-8), yaw (10) and yaw rate (11)
    assert 3576 == sum(1 << b for b in (3, 4, 5, 6, 7, 8, 10, 11))


def test_statustext_chunks():
    assert statustext_chunks("short") == ["short"]
    c = statustext_chunks("x" * 120)
    assert [len(s) for s in c] == [50, 50, 20]
    c = statustext_chunks("y" * 100)
    assert [len(s) for s in c] == [50, 50, 0]  # terminating empty chunk


def test_statustext_joiner_joins_and_flushes():
    j = StatusTextJoiner(timeout_s=1.0)
    assert j.add(4, "a" * 50, 7, 0, 0.0) == []
    out = j.add(4, "tail", 7, 1, 0.1)
    assert [s.text for s in out] == ["a" * 50 + "tail"] and out[0].severity == 4
    assert j.add(6, "b" * 50, 8, 0, 0.2) == []
    assert j.add(6, "c" * 50, 8, 2, 0.3) == []  # chunk 1 lost
    out = j.flush_stale(2.0)
    assert [s.text for s in out] == ["b" * 50 + "..." + "c" * 50]


def test_fallback_ladder_reaches_rover_cap():
    ladder = fallback_rates_hz(200.0)
    assert ladder[0] == 160.0 and 40.0 in ladder and all(r < 200 for r in ladder)
    assert ladder == sorted(ladder, reverse=True)


def test_reboot_seen_from_any_boot_clock_evidence():
    from companion.io.vehicle_state import VehicleStateTracker

    seen = []
    tr = VehicleStateTracker(on_reboot=seen.append)
    tr.observe_boot_clock(100.0, 10.0)
    tr.observe_boot_clock(100.9, 11.0)  # 0.1 s behind prediction: latency, not a reboot
    tr.observe_boot_clock(105.0, 15.0)
    assert seen == []
    assert not tr.observe_boot_clock(2.0, 16.0)  # restarted, or a stray message: not yet told apart
    assert seen == []
    assert tr.observe_boot_clock(3.0, 17.0)  # the new clock goes on, the old one said nothing since
    assert seen == [1] and tr.m.reboot_count == 1
    assert tr.observe_boot_clock(4.0, 18.0)  # the new clock advances normally
    assert seen == [1]


def test_a_replayed_or_duplicated_old_stamp_is_rejected_not_taken_for_a_reboot():
    """A single message whose boot time strays from the clock (a router's duplicate, a replay)
    while the stream goes on is rejected and counted; the clock and the state are kept."""
    from companion.io.vehicle_state import VehicleStateTracker

    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = m2.MAVLink(None)
    seen = []
    tr = VehicleStateTracker(on_reboot=seen.append)
    tr.handle(parser.parse_buffer(m2.MAVLink_heartbeat_message(10, 3, 1, 0, 3, 3).pack(mav))[0], 0.0)
    old = None
    for k in range(100):  # 10 s of position and system time at 10 Hz
        t = 10.0 + 0.1 * k
        pos = m2.MAVLink_local_position_ned_message(int(t * 1000), k * 0.1, 0.0, 0.0, 0, 0, 0).pack(mav)
        for b in (pos, m2.MAVLink_system_time_message(0, int(t * 1000)).pack(mav)):
            tr.handle(parser.parse_buffer(b)[0], t)
        if k == 20:
            old = pos
        if k > 50 and k % 5 == 0:  # the frame of 2 s+ ago, again and again between genuine ones
            tr.handle(parser.parse_buffer(old)[0], t + 0.05)
            tr.handle(parser.parse_buffer(old)[0], t + 0.06)
    assert seen == [] and tr.m.reboot_count == 0
    assert tr.rejected["LOCAL_POSITION_NED"] == 2 * 9
    assert tr.m.position_ned_m[0] == pytest.approx(9.9)  # the newest genuine one, never the replayed 2.0


def test_imu_gaps_duplicates_and_reordering_are_counted():
    from companion.io.vehicle_state import VehicleStateTracker

    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = m2.MAVLink(None)
    out = []
    tr = VehicleStateTracker(on_imu=out.append)
    hb = m2.MAVLink_heartbeat_message(10, 3, 1, 0, 3, 3)
    tr.handle(parser.parse_buffer(hb.pack(mav))[0], 0.0)
    stamps_us = [i * 25_000 for i in range(1, 21)]  # 40 Hz
    stamps_us += [stamps_us[-1]]  # duplicate
    stamps_us += [stamps_us[-1] - 25_000]  # going back
    stamps_us += [stamps_us[-3] + 200_000]  # 0.2 s gap
    stamps_us += [stamps_us[-1] + 25_000]
    for k, t_us in enumerate(stamps_us):
        msg = m2.MAVLink_raw_imu_message(t_us, 0, 0, -1000, 0, 0, 0, 0, 0, 0)
        tr.handle(parser.parse_buffer(msg.pack(mav))[0], 1.0 + 0.025 * k)
    st = tr.snapshot(2.0)
    assert len(out) == 22 and st.imu_count == 22
    assert st.rejected["RAW_IMU"] == 2
    assert st.imu_gaps == 1 and st.imu_max_gap_s == pytest.approx(0.2)
    assert all(b.stamp_s > a.stamp_s for a, b in zip(out, out[1:]))


def test_origin_from_home_position_until_gps_global_origin_arrives():
    from companion.geometry.geodetic import GeoOrigin
    from companion.io.vehicle_state import VehicleStateTracker

    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = m2.MAVLink(None)
    tr = VehicleStateTracker()

    def feed(msg, t):
        tr.handle(parser.parse_buffer(msg.pack(mav))[0], t)

    feed(m2.MAVLink_heartbeat_message(10, 3, 1, 0, 3, 3), 0.0)
    # home 10 m north, 5 m east, 1 m below the origin (-35.0, 149.0, 500 m)
    o = GeoOrigin(-35.0, 149.0, 500.0)
    lat, lon, alt = o.to_geodetic(10.0, 5.0, 1.0)
    feed(m2.MAVLink_home_position_message(round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), 10.0, 5.0, 1.0,
                                          (1, 0, 0, 0), 0, 0, 0), 1.0)
    st = tr.snapshot(1.0)
    assert st.origin_source == "HOME_POSITION"
    assert o.to_ned(st.origin.lat_deg, st.origin.lon_deg, st.origin.alt_m) == pytest.approx((0, 0, 0), abs=0.02)
    feed(m2.MAVLink_gps_global_origin_message(-350000000, 1490000000, 500000), 2.0)
    st = tr.snapshot(2.0)
    assert st.origin_source == "GPS_GLOBAL_ORIGIN" and st.origin.lat_deg == pytest.approx(-35.0)


def test_downward_rangefinder_only():
    from companion.io.vehicle_state import VehicleStateTracker

    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = m2.MAVLink(None)
    tr = VehicleStateTracker()

    def feed(msg, t):
        tr.handle(parser.parse_buffer(msg.pack(mav))[0], t)

    feed(m2.MAVLink_heartbeat_message(2, 3, 1, 0, 3, 3), 0.0)
    feed(m2.MAVLink_distance_sensor_message(1, 20, 700, 150, 0, 0, 25, 0), 1.0)  # down, 1.5 m
    feed(m2.MAVLink_distance_sensor_message(1, 20, 700, 300, 0, 1, 0, 0), 1.1)  # forward: not ours
    r = tr.snapshot(1.2).rangefinder
    assert r is not None and r.stamp_s == 1.0
    assert (r.distance_m, r.min_m, r.max_m, r.in_range) == (1.5, 0.2, 7.0, True)
    feed(m2.MAVLink_distance_sensor_message(2, 20, 700, 900, 0, 0, 25, 0), 2.0)  # beyond max
    assert tr.snapshot(2.0).rangefinder.in_range is False


def test_every_pose_sample_reaches_the_pose_listener_and_bad_ones_do_not():
    from companion.io.vehicle_state import VehicleStateTracker

    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = m2.MAVLink(None)
    seen = []
    tr = VehicleStateTracker(on_pose=lambda kind, t, v: seen.append((kind, t, v)))

    def feed(msg, t):
        tr.handle(parser.parse_buffer(msg.pack(mav))[0], t)

    feed(m2.MAVLink_heartbeat_message(10, 3, 1, 0, 3, 3), 0.0)
    for k in range(3):  # three samples between two snapshots: a trajectory needs all three
        feed(m2.MAVLink_local_position_ned_message(1000 + 50 * k, 1.0 * k, 0.0, 0.0, 0, 0, 0), 1.0 + 0.05 * k)
        feed(m2.MAVLink_attitude_quaternion_message(1000 + 50 * k, 1.0, 0.0, 0.0, 0.0, 0, 0, 0), 1.0 + 0.05 * k)
    feed(m2.MAVLink_attitude_quaternion_message(1200, float("nan"), 0.0, 0.0, 0.0, 0, 0, 0), 1.2)  # rejected
    assert [s[0] for s in seen] == ["position", "attitude"] * 3
    assert [s[2][0] for s in seen if s[0] == "position"] == [0.0, 1.0, 2.0]
    assert [s[1] for s in seen if s[0] == "position"] == pytest.approx([1.0, 1.05, 1.1])  # no TIMESYNC yet: arrival
