"""The preflight's pure checks on known inputs, and the ground-direction fit on analytic ground planes."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.config import Config
from companion.geometry import R_body_cam_forward, R_from_euler
from companion.preflight import checks as pc
from companion.preflight.checks import FAIL, PASS, SKIP
from companion.preflight.cli import _extrinsics, measure_disk, recording_dir
from companion.types import CameraIntrinsics, Frame

K = CameraIntrinsics.from_fov(160, 120, 90.0)


def test_link_needs_a_heartbeat_and_the_configured_kind():
    assert pc.check_link("no autopilot HEARTBEAT on tcp:127.0.0.1:9 within 2.0 s", None, "unknown", "unknown",
                         "rover").reason.startswith("no autopilot HEARTBEAT")
    c = pc.check_link(None, 1, "copter", "ardupilot", "rover")
    assert c.status == FAIL and "copter" in c.reason and "vehicle.kind" in c.reason
    assert pc.check_link(None, 1, "boat", "ardupilot", "rover").status == PASS  # ArduPilot Rover as a boat
    c = pc.check_link(None, 7, "rover", "px4", "rover")
    assert c.status == PASS and "system id 7" in c.reason and "px4" in c.reason


def test_imu_rate_against_the_vio_and_the_gate():
    c = pc.check_imu("RAW_IMU", 20.0, 30.0, 25.0, 0.06, 0.1)
    assert c.status == FAIL and "20.0 Hz < 30 Hz (vio.imu.min_rate_hz)" in c.reason
    c = pc.check_imu("RAW_IMU", 35.0, 30.0, 40.0, 0.03, 0.1)
    assert c.status == FAIL and "(safety.imu_min_rate_hz)" in c.reason
    c = pc.check_imu("HIGHRES_IMU", 40.0, 30.0, 30.0, 0.25, 0.1)
    assert c.status == FAIL and "0.250 s gap" in c.reason
    assert pc.check_imu(None, 0.0, 30.0, 30.0, 0.0, 0.1).status == FAIL
    assert pc.check_imu("HIGHRES_IMU", 40.0, 30.0, 30.0, 0.03, 0.1).status == PASS


def test_ekf_flags_as_the_gate_judges_them():
    cfg = Config().safety
    assert pc.check_ekf(0x33F, cfg.ekf_required_flags, cfg.ekf_bad_flags).status == PASS
    c = pc.check_ekf(0x01, cfg.ekf_required_flags, cfg.ekf_bad_flags)  # attitude only (before GPS)
    assert c.status == FAIL and f"lacks 0x{cfg.ekf_required_flags & ~1:X}" in c.reason
    c = pc.check_ekf(0x33F | 0x400, cfg.ekf_required_flags, cfg.ekf_bad_flags)  # GPS glitch
    assert c.status == FAIL and "reports 0x400" in c.reason
    assert pc.check_ekf(None, cfg.ekf_required_flags, cfg.ekf_bad_flags).reason == "no EKF_STATUS_REPORT"


def test_timesync_round_trip_bound():
    assert pc.check_timesync(0.001, 12, 0.02).status == PASS
    c = pc.check_timesync(0.035, 12, 0.02)
    assert c.status == FAIL and "35.0 ms > 20 ms" in c.reason
    assert pc.check_timesync(math.nan, 0, 0.02).status == FAIL


def test_camera_rate_and_the_calibration_size():
    c = pc.check_camera(None, 40, 10.0, 8.0, (640, 480), (320, 240), "the calibration cam.yaml")
    assert c.status == FAIL and "640x480 images, the calibration cam.yaml is for 320x240" in c.reason
    c = pc.check_camera(None, 20, 5.0, 8.0, (320, 240), (320, 240), "the calibration cam.yaml")
    assert c.status == FAIL and "5.0 Hz < 8 Hz" in c.reason
    assert pc.check_camera("cannot open the camera", 0, 0.0, 8.0, None, None, "").reason == "cannot open the camera"
    assert pc.check_camera(None, 0, 0.0, 8.0, None, None, "").reason == "no frame"
    assert pc.check_camera(None, 80, 10.0, 8.0, (320, 240), (320, 240), "the calibration cam.yaml").status == PASS


def test_model_latency_budget_and_the_simulation_backends():
    c = pc.check_model("onnx", None, [12.0, 10.0, 11.0], 15.0, "CPUExecutionProvider")
    assert c.status == PASS and c.values["median_ms"] == 11.0
    c = pc.check_model("onnx", None, [12.0, 10.0, 11.0], 0.001, "CPUExecutionProvider")
    assert c.status == FAIL and "median 11.0 ms on CPUExecutionProvider > 0.001 ms" in c.reason
    assert pc.check_model("onnx", "depth model file /x.onnx does not exist", [], 15.0).status == FAIL
    assert pc.check_model("onnx", None, [], 15.0).status == FAIL
    # the emulator is no network: skipped with its reason, but only while the frames carry its output
    c = pc.check_model("emulator", None, [], 15.0, emulator_output=True)
    assert c.status == SKIP and c.ok and "emulator" in c.reason and "simulation only" in c.reason
    assert pc.check_model("emulator", None, [], 15.0, emulator_output=False).status == FAIL


def test_disk_floor():
    assert pc.check_disk("/rec", 3_000_000_000, 2048.0).status == PASS
    c = pc.check_disk("/rec", 1_000_000_000, 2048.0)
    assert c.status == FAIL and "1000 MB free in /rec < 2048 MB" in c.reason


def test_disk_floor_larger_than_the_disk(tmp_path):
    import shutil

    total_mb = shutil.disk_usage(tmp_path).total / 1e6
    c = measure_disk(str(tmp_path / "recordings"), total_mb + 1.0)
    assert c.status == FAIL and "preflight.min_free_disk_mb" in c.reason
    c = measure_disk(str(tmp_path / "recordings"), 0.0)
    assert c.status == PASS and "does not exist yet" in c.reason


def test_recording_dir_resolution(tmp_path):
    cfg = Config()
    assert recording_dir(cfg, {}) == "/var/lib/companion"
    assert recording_dir(cfg, {"STATE_DIRECTORY": "/var/lib/x:/var/lib/y"}) == "/var/lib/x"
    cfg.mavlink.record_tlog = str(tmp_path / "logs" / "f.tlog")
    assert recording_dir(cfg, {"STATE_DIRECTORY": "/var/lib/x"}) == str(tmp_path / "logs")
    cfg.preflight.recording_dir = "/data"
    assert recording_dir(cfg, {}) == "/data"


def test_clock():
    now = 1.8e9
    assert pc.check_clock(now, now - 0.3, 2.0, 0.0, 0.5).status == PASS
    c = pc.check_clock(now, now - 30.0, 2.0, 0.0, 0.5)
    assert c.status == FAIL and "+30.0 s from the autopilot's UTC" in c.reason
    c = pc.check_clock(1.0e9, None, 2.0, 0.0, 0.5)  # 2001: never set
    assert c.status == FAIL and "never set" in c.reason
    c = pc.check_clock(now, None, 2.0, 0.0, 0.5)
    assert c.status == PASS and "not compared" in c.reason
    assert "stepped +1.00 s" in pc.check_clock(now, now, 2.0, 1.0, 0.5).reason
    c = pc.check_clock(now, now, 2.0, 0.0, 0.5, ("autopilot clock runs at 3.00x real time, the daemon's at 1x",), 3.0)
    assert c.status == FAIL and "3.00x" in c.reason


# ------------------------------------------------------------------------------------ extrinsics
def ground_inv_depth(K: CameraIntrinsics, R_ground_cam: np.ndarray, height_m: float, scale: float = 7.0,
                     shift: float = 0.3) -> np.ndarray:
    """A network's relative inverse depth of flat ground ``height_m`` below a camera whose rotation into
    a ground-down frame is ``R_ground_cam``: ``scale / z + shift`` where the ray meets the ground, NaN above
    the horizon (the unknown affine of a real network)."""
    n = np.asarray(R_ground_cam).T @ np.array([0.0, 0.0, 1.0])
    vv, uu = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    inv_z = (n[0] * (uu - K.cx) / K.fx + n[1] * (vv - K.cy) / K.fy + n[2]) / height_m
    return np.where(inv_z > 0, scale * inv_z + shift, np.nan)


@pytest.mark.parametrize("pitch_deg", [0.0, 10.0, 25.0])
def test_ground_direction_of_a_correct_mounting_is_the_predicted_one(pitch_deg):
    R_bc = R_body_cam_forward(math.radians(pitch_deg))
    rel = ground_inv_depth(K, R_bc, 0.5)
    g = pc.fit_ground_direction(rel, K, 0.35, 4)
    assert g is not None and g.inlier_fraction == pytest.approx(1.0)
    pred = pc.predicted_ground_direction(R_bc)
    assert math.degrees(math.acos(min(1.0, float(g.direction_xy @ pred)))) < 0.1
    c = pc.check_extrinsics(True, None, g, pred, 5.0, 0.5)
    assert c.status == PASS and "height and pitch not observable" in c.reason


def test_a_pitch_error_is_invisible_in_relative_depth_but_a_roll_or_a_flip_is_not():
    R_cfg = R_body_cam_forward(math.radians(10.0))
    pred = pc.predicted_ground_direction(R_cfg)
    # the real camera looks 20 deg down where the configuration says 10: the affine absorbs it
    g = pc.fit_ground_direction(ground_inv_depth(K, R_body_cam_forward(math.radians(20.0)), 0.5), K, 0.35, 4)
    assert pc.check_extrinsics(True, None, g, pred, 5.0, 0.5).status == PASS
    # rolled 12 deg about its optical axis
    R_roll = R_cfg @ R_from_euler(0.0, 0.0, math.radians(12.0))
    g = pc.fit_ground_direction(ground_inv_depth(K, R_roll, 0.5), K, 0.35, 4)
    c = pc.check_extrinsics(True, None, g, pred, 5.0, 0.5)
    assert c.status == FAIL and c.values["angle_deg"] == pytest.approx(12.0, abs=0.5)
    # mounted upside down (a camera looking steeply down, so the ground fills the image either way):
    # the ground's inverse depth grows upwards in the image
    R_steep = R_body_cam_forward(math.radians(70.0))
    g = pc.fit_ground_direction(ground_inv_depth(K, R_steep @ R_from_euler(0.0, 0.0, math.pi), 0.5), K, 0.35, 4)
    c = pc.check_extrinsics(True, None, g, pc.predicted_ground_direction(R_steep), 5.0, 0.5)
    assert c.status == FAIL and c.values["angle_deg"] == pytest.approx(180.0, abs=0.5)


def test_an_obstacle_filling_the_lower_image_fails_the_mounting_check():
    R_bc = R_body_cam_forward(math.radians(10.0))
    rel = ground_inv_depth(K, R_bc, 0.5)
    rel[:, : int(K.width * 0.7)] = 9.0  # a wall close in front over 70 % of the width
    g = pc.fit_ground_direction(rel, K, 0.35, 4)
    c = pc.check_extrinsics(True, None, g, pc.predicted_ground_direction(R_bc), 5.0, 0.5)
    assert c.status == FAIL and "clear the camera's view" in c.reason


def test_extrinsics_in_the_air_and_without_a_landed_state():
    c = pc.check_extrinsics(False, None, None, None, 5.0, 0.5)
    assert c.status == SKIP and c.ok and "in the air" in c.reason
    assert pc.check_extrinsics(None, None, None, None, 5.0, 0.5).status == FAIL
    copter = Config()
    copter.vehicle.kind = "copter"
    assert _extrinsics(copter, None, None, None, "in_air").status == SKIP  # no frame needed in the air
    assert "landed state unknown" in _extrinsics(copter, None, None, None, None).reason
    assert _extrinsics(copter, None, None, None, "on_ground").reason == "no frame (see camera)"


def _metric_frame(cfg: Config, true_height_m: float) -> Frame:
    T_bc = cfg.camera.T_body_cam()
    rel = ground_inv_depth(K, T_bc[:3, :3], true_height_m, scale=1.0, shift=0.0)  # metric inverse depth
    with np.errstate(divide="ignore"):
        depth = np.where(rel > 0, 1.0 / rel, np.nan).astype(np.float32)
    return Frame(0.0, 0, np.zeros((K.height, K.width, 3), np.uint8), K, T_bc, attachments={"oak_stereo_depth_m": depth})


def test_with_metric_depth_the_ground_must_be_at_the_mounting_height():
    """A stereo camera's metric depth (or the simulator's oracle) checks the height too, through the
    daemon's own ground-plane check."""
    cfg = Config()
    cfg.camera = replace(cfg.camera, position_body_m=(0.2, 0.0, -0.5), pitch_down_deg=20.0)
    good = _metric_frame(cfg, 0.5)
    depth = good.attachments["oak_stereo_depth_m"]
    c = _extrinsics(cfg, good, 1.0 / depth, depth, None)
    assert c.status == PASS and "mounting height 0.500 m" in c.reason
    bad = _metric_frame(cfg, 0.8)  # the camera sits 0.8 m up, the configuration says 0.5
    depth = bad.attachments["oak_stereo_depth_m"]
    c = _extrinsics(cfg, bad, 1.0 / depth, depth, None)
    assert c.status == FAIL and "ground plane 0.800 m below the camera" in c.reason


def test_table_names_every_failure():
    checks = [pc.Check("link", PASS, "ardupilot rover, system id 1"), pc.Check("disk", FAIL, "10 MB free"),
              pc.Check("depth_model", SKIP, "emulator")]
    text = pc.format_table(checks)
    assert "FAIL    10 MB free" in text and "SKIP    emulator" in text
    assert text.splitlines()[-1] == "PREFLIGHT FAILED (1 of 3 checks)"
    assert not pc.all_ok(checks) and pc.all_ok([checks[0], checks[2]])
