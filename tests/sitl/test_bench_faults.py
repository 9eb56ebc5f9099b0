"""The fault matrix's judge: times from the truth track and the texts the autopilot heard."""

from __future__ import annotations

import numpy as np

from companion.config import Config
from sitl.harness.bench_faults import FAULTS, fault_spec, judge_fault


def _track(boot0_s: float = 10.0) -> np.ndarray:
    """A rover at 1 m/s for 5 s, stopped for 5 s, then 1 m/s again, sampled at 10 Hz."""
    t = np.arange(0.0, 15.0, 0.1)
    v = np.where((t >= 5.0) & (t < 10.0), 0.0, 1.0)
    north = np.concatenate([[0.0], np.cumsum(v[:-1] * 0.1)])
    return np.stack([boot0_s + t, north, np.zeros_like(t), np.zeros_like(t)], axis=1)


def _result(texts: list[tuple[float, str]], track_index: int, boot_s: float) -> dict:
    return {"outcome": "goal", "success": True, "collisions": 0, "unsafe_descents": 0,
            "statustexts": [{"boot_s": b, "severity": 6, "text": x} for b, x in texts],
            "faults_fired": [{"fault": {"camera": {"stream_loss": True}, "clear_after_s": 5.0,
                                        "clear": {"camera": {"stream_loss": False}}},
                              "boot_s": boot_s, "track_index": track_index, "text_index": 1}]}


def test_time_to_hold_and_to_stop_the_bound_and_the_recovery_come_from_the_truth_and_the_texts():
    # the fault fires 4.5 s in (index 45); the HOLD reaches the autopilot 0.4 s later; the truth stops at 5 s
    res = _result([(11.0, "PROCEED"), (14.9, "HOLD: fault camera: disconnected"), (20.2, "PROCEED")], 45, 14.5)
    row = judge_fault(res, _track(), FAULTS["camera_loss"], "rover", Config(), 10.0)
    assert row["time_to_hold_s"] == 0.4 and row["reason_sent"] == "HOLD: fault camera: disconnected"
    assert row["time_to_stop_s"] == 0.6  # the end of the first 0.1 s step the truth moved less than 0.1 m/s in
    assert row["bound_s"] == 0.5 + Config().safety.depth_max_age_s and row["within_bound"]
    assert row["recovered"]  # it moves again once the camera is back (5 s later)


def test_a_vehicle_that_never_stops_or_never_resumes_is_said_so_and_a_late_hold_is_out_of_bound():
    track = _track()
    track[:, 1] = np.arange(track.shape[0]) * 0.1  # never stops
    res = _result([(11.0, "PROCEED"), (16.5, "HOLD: late")], 45, 14.5)
    row = judge_fault(res, track, FAULTS["camera_loss"], "rover", Config(), 10.0)
    assert row["time_to_stop_s"] is None and row["within_bound"] is False
    stopped = _track()
    stopped[100:, 1] = stopped[99, 1]  # stops for good
    row = judge_fault(_result([], 45, 14.5), stopped, FAULTS["camera_loss"], "rover", Config(), 10.0)
    assert row["time_to_hold_s"] is None and row["recovered"] is False
    # freeze detection: five identical frames at the camera rate
    assert FAULTS["camera_freeze"].detection_s(Config(), 10.0) == Config().camera.frozen_after_frames / 10.0


def test_the_new_faults_bounds_come_from_the_configuration_and_a_flood_reports_the_daemons_counts():
    cfg = Config()
    assert FAULTS["timesync_jump"].detection_s(cfg, 10.0) == cfg.mavlink.timesync_period_s
    assert FAULTS["depth_exception"].detection_s(cfg, 10.0) == 0.1  # the next frame raises
    assert FAULTS["vio_divergence"].detection_s(cfg, 10.0) == cfg.depth.checks.vio_window_s
    assert FAULTS["vio_divergence"].metric == "vio" and FAULTS["link_flood"].detection_s is None
    spec = fault_spec("vio_divergence", "copter", "medium", 1, 8.0, 240.0, 1.0)
    assert spec.metric == "vio" and spec.vehicle == "copter" and spec.faults[0]["vehicle"]["fault"] == "imu_bias"
    res = _result([(11.0, "PROCEED")], 45, 14.5)
    res.update(link_flood_sent={"garbage": 300, "absurd": 200, "wrong_system": 100}, daemon_exit_code=0,
               daemon={"link": {"bad_data": 40_000, "rejected": {"LOCAL_POSITION_NED": 120, "GPS_RAW_INT": 80},
                                "foreign_messages": 103}, "control_period_ms": {"median": 100.0, "p99": 110.0, "max": 130.0}})
    row = judge_fault(res, _track(), FAULTS["link_flood"], "rover", cfg, 10.0)
    assert row["time_to_hold_s"] is None and row["bound_s"] is None
    assert row["flood"]["rejected"] == 200 and row["flood"]["foreign"] == 103 and row["flood"]["sent"]["absurd"] == 200
    assert row["flood"]["control_period_ms"]["max"] == 130.0
