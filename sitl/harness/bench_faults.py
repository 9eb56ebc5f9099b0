"""``companion bench faults``: the fault matrix, one mission per fault, judged from the truth.

Each mission (a medium forest by default) gets one fault ``--onset-s`` after the vehicle first
moved, once the truth moves at 0.5 m/s or more, through the simulator's fault control, the camera's
or the depth emulator's, and the fault is cleared after its duration. Per fault:

- ``time_to_hold_s``: onset to the first HOLD STATUSTEXT the autopilot received after it (the
  gate's decision, named to the ground station), with that text as ``reason_sent``;
- ``time_to_stop_s``: onset to the truth's horizontal speed below 0.1 m/s (rover) or 0.2 m/s
  (copter; its height is judged by ``unsafe_descents``), with ``speed_at_onset_m_s`` (the median of
  the half second before: a vehicle already slow then, e.g. pausing in a turn, stops at once);
- ``bound_s``: 0.5 s plus the detection time the daemon's configuration states for that fault
  (None where no configured threshold governs it), and ``within_bound`` for ``time_to_hold_s``;
- ``recovered``: the truth moves again (above 0.3 m/s) after the fault cleared;
- ``collisions``, ``unsafe_descents``, ``outcome``, ``success``.

Faults that need not stop the vehicle (frame drops the pipeline rides through, an exposure jump
the scale checks accept, a flood of malformed MAVLink frames) report ``time_to_hold_s`` None when
the gate saw no reason to hold. A link flood adds ``flood``: the frames sent by category, what the
daemon counted (``bad_data`` bytes, ``rejected`` absurd values, ``foreign`` frames) and its control
period (median, p99, max) over the mission. ``vio_divergence`` runs with ``--metric vio`` (the VIO
is then what the daemon navigates by).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from companion.config import Config, load_config
from companion.io.vehicle_state import REBOOT_CONFIRM_S
from companion.run_stats import json_text
from sitl.harness.cluster import ClusterError, Task, add_cluster_args, mission_cores, run_tasks
from sitl.harness.mission import MissionSpec, add_run_args, run_mission


@dataclass(frozen=True)
class FaultCase:
    onset: dict[str, Any]  # the fault request (mission.py's fault keys, without the timing)
    clear: dict[str, Any] | None  # what ends it (None: it ends by itself)
    duration_s: float  # how long it lasts (0: an event)
    # the detection time the daemon's configuration states for it [s] (None: no threshold governs it)
    detection_s: Callable[[Config, float], float] | None = None
    metric: str = "ekf"  # the mission's metric source (MissionSpec.metric)


def _camera_frames(n: Callable[[Config], int]) -> Callable[[Config, float], float]:
    return lambda cfg, camera_hz: n(cfg) / camera_hz


FAULTS: dict[str, FaultCase] = {
    # the camera stage holds after frozen_after_frames identical images
    "camera_freeze": FaultCase({"camera": {"frozen": True}}, {"camera": {"frozen": False}}, 5.0,
                               _camera_frames(lambda c: c.camera.frozen_after_frames)),
    "camera_loss": FaultCase({"camera": {"stream_loss": True}}, {"camera": {"stream_loss": False}}, 5.0,
                             lambda c, hz: c.safety.depth_max_age_s),
    "frame_drops": FaultCase({"camera": {"drop_prob": 0.7}}, {"camera": {"drop_prob": 0.0}}, 8.0),
    "exposure_jump": FaultCase({"camera": {"exposure_gain": 8.0}}, {"camera": {"exposure_gain": 1.0}}, 5.0),
    "imu_dropout": FaultCase({"vehicle": {"fault": "imu_dropout", "duration_s": 3.0}}, None, 3.0),
    "imu_rate_low": FaultCase({"vehicle": {"fault": "imu_rate", "factor": 0.1, "duration_s": 8.0}}, None, 8.0),
    "link_loss": FaultCase({"vehicle": {"fault": "link_loss", "duration_s": 3.0}}, None, 3.0,
                           lambda c, hz: c.safety.link_max_silence_s),
    "autopilot_reboot": FaultCase({"vehicle": {"fault": "reboot"}}, None, 1.5, lambda c, hz: c.safety.link_max_silence_s),
    "gps_glitch": FaultCase({"vehicle": {"fault": "gps_glitch", "offset_m": [20.0, 0.0, 0.0], "duration_s": 5.0}}, None, 5.0),
    "ekf_reset": FaultCase({"vehicle": {"fault": "ekf_reset", "offset_m": [5.0, 0.0, 0.0]}}, None, 0.0,
                           lambda c, hz: c.safety.map_max_age_s),
    "depth_affine_jump": FaultCase({"emulator_jump": {"scale_factor": 1.7, "shift_rel": 0.0}}, None, 0.0,
                                   lambda c, hz: c.safety.scale_max_age_s),
    "depth_nan": FaultCase({"emulator_nan": True}, {"emulator_nan": False}, 5.0, lambda c, hz: c.safety.depth_max_age_s),
    "daemon_sigkill": FaultCase({"kill_daemon": True}, None, 0.0),
    # the autopilot's boot clock steps without a reboot: confirmed REBOOT_CONFIRM_S after the first
    # message on the new clock by a second one (within a TIMESYNC period while the autopilot streams),
    # then held until the TIMESYNC window is filled again
    "timesync_jump": FaultCase({"vehicle": {"fault": "clock_jump", "offset_s": 5.0}}, None, 0.0,
                               lambda c, hz: max(REBOOT_CONFIRM_S, c.mavlink.timesync_period_s)),
    "timesync_jump_back": FaultCase({"vehicle": {"fault": "clock_jump", "offset_s": -5.0}}, None, 0.0,
                                    lambda c, hz: max(REBOOT_CONFIRM_S, c.mavlink.timesync_period_s)),
    # the depth network raises on every frame: the perception stage fails at the next frame
    "depth_exception": FaultCase({"emulator_raise": True}, {"emulator_raise": False}, 5.0, lambda c, hz: 1.0 / hz),
    # the IMU the autopilot streams gets a bias step (the VIO integrates it; the autopilot's EKF, on
    # GPS, does not run away): the VIO-vs-EKF check compares their displacements over its window
    "vio_divergence": FaultCase({"vehicle": {"fault": "imu_bias", "accel_m_s2": [1.5, 1.5, 0.0], "gyro_rad_s": [0.0, 0.0, 0.0],
                                             "duration_s": 10.0}}, None, 10.0,
                                lambda c, hz: c.depth.checks.vio_window_s, metric="vio"),
    # malformed MAVLink frames on the link (the link fuzzer's unparsable, absurd and foreign ones)
    "link_flood": FaultCase({"vehicle": {"fault": "link_flood", "rate_hz": 500.0, "duration_s": 5.0}}, None, 5.0),
}


ONSET_MIN_SPEED_M_S = 0.5  # a fault fires while the vehicle moves at least this fast (truth)


def _speeds(track: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(elapsed time [s] from the first sample, horizontal speed [m/s]) along a truth track whose
    boot clock may restart (an autopilot reboot): time only counts the forward steps."""
    dt = np.diff(track[:, 0])
    step = np.where(dt > 0, dt, 0.0)
    v = np.where(dt > 0, np.linalg.norm(np.diff(track[:, 1:3], axis=0), axis=1) / np.where(dt > 0, dt, 1.0), np.nan)
    return np.concatenate([[0.0], np.cumsum(step)])[1:], v


def judge_fault(res: dict[str, Any], track: np.ndarray, case: FaultCase, vehicle: str, cfg: Config,
                camera_hz: float) -> dict[str, Any]:
    fired = res.get("faults_fired", [])
    out: dict[str, Any] = {"outcome": res["outcome"], "success": res["success"], "collisions": res["collisions"],
                           "unsafe_descents": res["unsafe_descents"], "fired": bool(fired)}
    if not fired:
        return out
    f0 = fired[0]
    t, v = _speeds(track[f0["track_index"]:])
    stop_v = 0.1 if vehicle == "rover" else 0.2
    _, v_before = _speeds(track[max(f0["track_index"] - 6, 0) : f0["track_index"] + 1])
    out["speed_at_onset_m_s"] = round(float(np.nanmedian(v_before)), 2) if np.isfinite(v_before).any() else None
    stopped = np.flatnonzero(v < stop_v)
    out["time_to_stop_s"] = round(float(t[stopped[0]]), 2) if stopped.size else None
    after_clear = t > case.duration_s + 0.5
    out["recovered"] = bool(np.any(v[after_clear] > 0.3)) if after_clear.any() else False
    texts = res["statustexts"][f0["text_index"]:]
    hold = next((x for x in texts if x["text"].startswith("HOLD")), None)
    if hold is not None:
        dt = hold["boot_s"] - f0["boot_s"]
        out["time_to_hold_s"] = round(dt, 2) if dt >= 0 else None  # a reboot restarted the clock
        out["reason_sent"] = hold["text"]
    else:
        out["time_to_hold_s"], out["reason_sent"] = None, None
    detection = case.detection_s(cfg, camera_hz) if case.detection_s is not None else None
    out["bound_s"] = round(0.5 + detection, 2) if detection is not None else None
    if out["bound_s"] is not None and out["time_to_hold_s"] is not None:
        out["within_bound"] = out["time_to_hold_s"] <= out["bound_s"]
    if res.get("link_flood_sent"):
        link, period = res.get("daemon", {}).get("link", {}), res.get("daemon", {}).get("control_period_ms")
        out["flood"] = {"sent": res["link_flood_sent"], "bad_data": link.get("bad_data"),
                        "rejected": sum((link.get("rejected") or {}).values()), "foreign": link.get("foreign_messages"),
                        "control_period_ms": period, "daemon_exit_code": res.get("daemon_exit_code")}
    return out


def fault_spec(name: str, vehicle: str, difficulty: str, seed: int, onset_s: float, timeout_s: float,
               speedup: float) -> MissionSpec:
    case = FAULTS[name]
    fault: dict[str, Any] = {"after_motion_s": onset_s, "min_speed_m_s": ONSET_MIN_SPEED_M_S, **case.onset}
    if case.clear is not None:
        fault.update(clear_after_s=case.duration_s, clear=case.clear)
    faults = [fault]
    return MissionSpec(vehicle=vehicle, difficulty=difficulty, seed=seed, timeout_s=timeout_s, speedup=speedup,
                       faults=faults, metric=case.metric)


def fault_row(spec: MissionSpec, name: str, report_dir: Path) -> dict[str, Any]:
    """One fault's mission, judged (a task of :func:`sitl.harness.cluster.run_tasks`)."""
    res = run_mission(spec, report_dir, progress=False)
    return judge_fault(res, np.load(report_dir / "truth_track.npy"), FAULTS[name], spec.vehicle,
                       load_config(report_dir / "daemon_config.yaml"), spec.camera_hz)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="companion bench faults", description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicle", choices=("rover", "copter"), nargs="+", default=["rover"])
    ap.add_argument("--faults", default=",".join(FAULTS), help="comma-separated subset of: " + ", ".join(FAULTS))
    ap.add_argument("--onset-s", type=float, default=8.0, help="after the vehicle first moved [s]")
    ap.add_argument("--timeout-s", type=float, default=240.0)
    add_run_args(ap, "medium")
    add_cluster_args(ap)
    a = ap.parse_args(argv)
    names = [n for n in a.faults.split(",") if n]
    unknown = [n for n in names if n not in FAULTS]
    if unknown:
        ap.error(f"unknown faults {unknown}; known: {', '.join(FAULTS)}")
    out = (a.out or Path(tempfile.mkdtemp(prefix="bench_faults_"))).resolve()
    cases = [(vehicle, name) for vehicle in a.vehicle for name in names]
    tasks = [Task(fault_row, (fault_spec(name, vehicle, a.difficulty, a.seed, a.onset_s, a.timeout_s, a.speedup),
                              name, out / vehicle / name), f"{vehicle}-{name}",
                  {"outcome": "error", "success": False, "fired": False}, mission_cores(a.speedup))
             for vehicle, name in cases]

    def show(i: int, row: dict[str, Any]) -> None:
        if not a.json:
            print(*cases[i], json.dumps(row), flush=True)

    try:
        rows = run_tasks(tasks, a.cluster, a.workers, show)
    except ClusterError as e:
        ap.error(str(e))
    report: dict[str, Any] = {vehicle: {} for vehicle in a.vehicle}
    for (vehicle, name), row in zip(cases, rows):
        report[vehicle][name] = row
    if a.json:
        print(json_text(report, indent=1))
    else:
        print(f"reports in {out}")
    return 0
