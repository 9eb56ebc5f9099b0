"""``companion preflight --config FILE [--json] [--timeout S]``: what an operator runs before a flight.

Opens the autopilot link, the camera and the depth model exactly as the daemon does (the same
:class:`~companion.io.mavlink_link.MavlinkLink`, :func:`~companion.io.camera.open_camera` and
:func:`~companion.io.onnx_model.load_depth_model`, with the same configuration), observes for
``preflight.observe_s``, and prints one row per check (:mod:`companion.preflight.checks`) with its
result and reason: link, imu, ekf, timesync, camera, depth_model, extrinsics, disk, clock.
Nothing is commanded: no mode change, no arming, no setpoint.

``--json`` prints ``{"ok": bool, "checks": [{"name", "status", "reason", "values"}, ...]}``.
Exit status: 0 when every check passes (or is skipped as not applicable, with its reason), 1 when
any fails, 2 on bad input (an unreadable or invalid configuration, naming the key).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import shutil
import sys
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from companion import clock
from companion.config import Config, load_config
from companion.errors import CameraError, CompanionError, ConfigError, LinkError
from companion.io.framestream import ATTACH_EMULATOR_INV_DEPTH, ATTACH_ORACLE_DEPTH
from companion.io.oak import ATTACH_OAK_STEREO_DEPTH
from companion.preflight import checks as pc
from companion.preflight.checks import FAIL, Check
from companion.types import DepthMap, Frame

log = logging.getLogger(__name__)

DEFAULT_STATE_DIR = "/var/lib/companion"  # systemd's StateDirectory=companion


def recording_dir(cfg: Config, env: dict[str, str] | None = None) -> str:
    """Where recordings go: ``preflight.recording_dir``, else the directory of ``mavlink.record_tlog``,
    else ``$STATE_DIRECTORY`` (systemd), else ``/var/lib/companion``."""
    env = dict(os.environ) if env is None else env
    if cfg.preflight.recording_dir:
        return cfg.preflight.recording_dir
    if cfg.mavlink.record_tlog:
        return str(Path(cfg.mavlink.record_tlog).resolve().parent)
    return env.get("STATE_DIRECTORY", "").split(":")[0] or DEFAULT_STATE_DIR


def measure_disk(path: str, floor_mb: float) -> Check:
    """Free space where ``path`` is, or will be created (its nearest existing parent)."""
    p = Path(path).absolute()
    probe = p
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        free = shutil.disk_usage(probe).free
    except OSError as e:
        return pc.check_disk(str(p), None, floor_mb, f"cannot read the free space of {probe}: {e}")
    c = pc.check_disk(str(p), free, floor_mb)
    if probe != p and c.ok:
        return Check(c.name, c.status, c.reason + f" (measured on {probe}: it does not exist yet)", c.values)
    return c


class _Observer:
    """What the link delivers during the observation: IMU samples as the daemon gets them (rate and
    longest step) and the latest SYSTEM_TIME with the system clock at its arrival."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.active = False
        self.imu_n = 0
        self.imu_first_s = self.imu_last_s = math.nan
        self.imu_max_step_s = 0.0
        self.system_time: tuple[int, float] | None = None  # (time_unix_usec, time.time() at arrival)

    def on_imu(self, sample: Any) -> None:
        with self.lock:
            if not self.active:
                return
            if self.imu_n:
                self.imu_max_step_s = max(self.imu_max_step_s, sample.stamp_s - self.imu_last_s)
            else:
                self.imu_first_s = sample.stamp_s
            self.imu_last_s = sample.stamp_s
            self.imu_n += 1

    def on_system_time(self, fields: dict[str, Any], _stamp_s: float) -> None:
        with self.lock:
            self.system_time = (int(fields.get("time_unix_usec", 0)), time.time())

    def imu_rate_hz(self) -> float:
        with self.lock:
            span = self.imu_last_s - self.imu_first_s
            return (self.imu_n - 1) / span if self.imu_n >= 2 and span > 0 else 0.0


def _not_measured(name: str, why: str) -> Check:
    return Check(name, FAIL, f"not measured: {why}")


def _depth_source(cfg: Config, frame: Frame | None, checks_out: list[Check]) -> tuple[Any, Any]:
    """Run the configured depth backend on ``frame``; appends the depth_model check. Returns
    ``(relative inverse depth [H, W] or None, metric depth [H, W] [m] or None)``."""
    backend = cfg.depth.backend
    if backend == "emulator":
        rel = None if frame is None else frame.attachments.get(ATTACH_EMULATOR_INV_DEPTH)
        checks_out.append(pc.check_model(backend, None, [], cfg.preflight.depth_budget_ms,
                                         emulator_output=None if frame is None else rel is not None))
        return rel, None if frame is None else frame.attachments.get(ATTACH_OAK_STEREO_DEPTH)
    if backend == "oracle":
        metric = None if frame is None else frame.attachments.get(ATTACH_ORACLE_DEPTH)
        checks_out.append(pc.check_model(backend, None, [], cfg.preflight.depth_budget_ms))
        if metric is None:
            return None, None
        metric = np.asarray(metric, dtype=np.float64)
        with np.errstate(divide="ignore"):
            return np.where(metric > 0, 1.0 / metric, np.nan), metric
    from companion.io.onnx_model import load_depth_model

    try:
        model = load_depth_model(cfg.depth)
    except CompanionError as e:
        checks_out.append(pc.check_model(backend, str(e), [], cfg.preflight.depth_budget_ms))
        return None, None
    if frame is not None:
        image = frame.image if frame.image.ndim == 3 else np.repeat(frame.image[..., None], 3, axis=2)
    else:  # no camera: the latency is still measured, on a grey image of the network's input size
        h, w = cfg.depth.model.input_hw
        image = np.full((h, w, 3), 128, np.uint8)
    lat: list[float] = []
    rel = None
    try:
        model.predict(image, 0.0)  # untimed warm-up: the first run allocates and may compile kernels
        for _ in range(cfg.preflight.depth_runs):
            t0 = time.perf_counter()
            rel = model.predict(image, 0.0).inv_depth
            lat.append((time.perf_counter() - t0) * 1e3)
    except CompanionError as e:
        checks_out.append(pc.check_model(backend, str(e), lat, cfg.preflight.depth_budget_ms, model.provider))
        return None, None
    checks_out.append(pc.check_model(backend, None, lat, cfg.preflight.depth_budget_ms, model.provider))
    return (rel if frame is not None else None), None if frame is None else frame.attachments.get(ATTACH_OAK_STEREO_DEPTH)


def _extrinsics(cfg: Config, frame: Frame | None, rel: Any, metric: Any, landed_state: str | None) -> Check:
    """The mounting check on ``frame``'s depth (``rel``: relative inverse depth; ``metric``: metric depth
    [m] or None); a copter's ``landed_state`` (EXTENDED_SYS_STATE) says whether the ground is under it."""
    from companion.perception.checks import ground_plane_check

    if cfg.vehicle.kind == "rover":
        on_ground: bool | None = True
    else:
        on_ground = {"on_ground": True, "in_air": False, "takeoff": False, "landing": False}.get(landed_state or "")
    pre = cfg.preflight
    if on_ground is not True or frame is None or rel is None:
        why = "no frame (see camera)" if frame is None else "no depth of the ground (see depth_model)"
        return pc.check_extrinsics(on_ground, why, None, None, pre.extrinsics_max_roll_deg, pre.extrinsics_min_ground_fraction)
    K = frame.intrinsics
    cc = cfg.depth.checks
    measured = pc.fit_ground_direction(np.asarray(rel), K, cc.ground_region_rows, max(1, cc.ground_stride_px // 2))
    predicted = pc.predicted_ground_direction(frame.T_body_cam[:3, :3])
    metric_check = None
    height_m = -float(cfg.camera.position_body_m[2])  # the body origin is the ground contact (as the daemon takes it)
    if metric is not None and height_m > 0.05:
        d = np.asarray(metric, dtype=np.float32)
        valid = np.isfinite(d) & (d > cfg.depth.min_range_m) & (d < cfg.depth.max_range_m)
        # world = body: gravity is the body's down axis for a vehicle standing on the ground
        dm = DepthMap(frame.stamp_s, np.where(valid, d, np.nan).astype(np.float32),
                      np.where(valid, 0.01 * d, np.nan).astype(np.float32), valid, K, frame.T_body_cam, "preflight")
        metric_check = ground_plane_check(dm, cc, height_m)
    return pc.check_extrinsics(on_ground, None, measured, predicted, pre.extrinsics_max_roll_deg,
                               pre.extrinsics_min_ground_fraction, metric_check)


def run_preflight(cfg: Config, timeout_s: float = 10.0) -> list[Check]:
    """Gather every measurement and return the checks in table order (never raises for what it measures)."""
    from companion.app import clock_rate_faults
    from companion.io.camera import open_camera
    from companion.io.calibration import load_calibration
    from companion.io.mavlink_link import MavlinkLink

    clock.set_speedup(cfg.mavlink.speedup)
    pre = cfg.preflight
    obs = _Observer()
    link: Any = None
    camera: Any = None
    link_error: str | None = None
    camera_error: str | None = None
    out: list[Check] = []
    try:
        try:
            # pymavlink prints its connection retries on stdout: keep stdout for the table / JSON
            with contextlib.redirect_stdout(sys.stderr):
                link = MavlinkLink.open(cfg.mavlink, vehicle_kind=cfg.vehicle.kind)
            link.add_imu_listener(obs.on_imu)
            link.add_message_listener("SYSTEM_TIME", obs.on_system_time)
            link.wait_connected(timeout_s=timeout_s, check_kind=False)
            if cfg.mavlink.request_streams:
                try:
                    link.wait_streams(timeout_s=timeout_s + 10.0)
                except LinkError as e:
                    log.warning("%s", e)
        except CompanionError as e:
            link_error = str(e)
        try:
            camera = open_camera(cfg.camera, boot_to_local=None if link is None else link.timesync.boot_to_local_s)
        except CompanionError as e:
            camera_error = f"cannot open the camera ({cfg.camera.source} {cfg.camera.uri}): {e}"
        # -- the observation: camera frames read as the daemon reads them, the link in its own threads
        mono0, wall0, t_obs0 = time.monotonic(), time.time(), clock.now()
        c0 = link.history()["message_counts"] if link is not None else {}
        with obs.lock:
            obs.active = True
        # nothing to watch when neither the link nor the camera opened
        t_end = clock.now() + (pre.observe_s if link_error is None or camera_error is None else 0.0)
        frames, first_s, last_frame = 0, math.nan, None
        while clock.now() < t_end:
            if camera is None or camera_error is not None:
                time.sleep(clock.wall_s(min(0.2, t_end - clock.now())))
                continue
            try:
                f = camera.read(timeout_s=min(0.5, max(0.01, t_end - clock.now())))
            except CameraError as e:
                camera_error = str(e)
                continue
            if f is None:
                continue
            if frames == 0:
                first_s = f.stamp_s
            frames += 1
            last_frame = f
        with obs.lock:
            obs.active = False
        mono1, wall1 = time.monotonic(), time.time()
        # -- link, imu, ekf, timesync
        st = link.state if link is not None and link_error is None else None
        if st is None:
            why = "no autopilot link (see link)"
            out.append(pc.check_link(link_error, None, "unknown", "unknown", cfg.vehicle.kind))
            out += [_not_measured(n, why) for n in ("imu", "ekf", "timesync")]
        else:
            out.append(pc.check_link(None if st.link_ok else "autopilot HEARTBEAT lost during the check",
                                     st.system_id, st.vehicle_type, st.autopilot, cfg.vehicle.kind))
            counts = link.history()["message_counts"]
            dt = max(clock.now() - t_obs0, 1e-6)
            src_rate = (counts.get(st.imu_source, 0) - c0.get(st.imu_source, 0)) / dt if st.imu_source else 0.0
            rate = obs.imu_rate_hz()
            c = pc.check_imu(st.imu_source if obs.imu_n else None, rate, cfg.vio.imu.min_rate_hz,
                             cfg.safety.imu_min_rate_hz, obs.imu_max_step_s, cfg.vio.imu.max_gap_s)
            c.values["messages_hz"] = round(src_rate, 1)
            out.append(c)
            out.append(pc.check_ekf(None if st.ekf is None else st.ekf.flags, cfg.safety.ekf_required_flags,
                                    cfg.safety.ekf_bad_flags, () if st.ekf is None else st.ekf.flag_names))
            out.append(pc.check_timesync(st.timesync.rtt_s, st.timesync.rounds if st.timesync.ok else 0,
                                         pre.timesync_max_rtt_ms * 1e-3))
        # -- camera
        size = None if last_frame is None else (last_frame.image.shape[1], last_frame.image.shape[0])
        fps = (frames - 1) / (last_frame.stamp_s - first_s) if frames >= 2 and last_frame.stamp_s > first_s else 0.0
        need = pre.camera_min_fps if cfg.camera.fps <= 0 else cfg.mavlink.rate_ok_fraction * cfg.camera.fps
        expected, expected_from = None, "intrinsics from the source"
        if cfg.camera.calibration:
            try:
                K = load_calibration(cfg.camera.calibration)
                expected, expected_from = (K.width, K.height), f"the calibration {Path(cfg.camera.calibration).name}"
            except CompanionError as e:
                camera_error = camera_error or str(e)
        elif cfg.camera.width and cfg.camera.height:
            expected, expected_from = (cfg.camera.width, cfg.camera.height), "camera.width x camera.height"
        out.append(pc.check_camera(camera_error, frames, fps, need, size, expected, expected_from))
        # -- depth model, extrinsics (on the last frame)
        rel, metric = _depth_source(cfg, last_frame, out)
        out.append(_extrinsics(cfg, last_frame, rel, metric, None if st is None else st.landed_state))
        # -- disk, clock
        out.append(measure_disk(recording_dir(cfg), pre.min_free_disk_mb))
        if st is None:
            out.append(_not_measured("clock", "no autopilot link (see link)"))
        else:
            with obs.lock:
                sys_time = obs.system_time
            ap_unix = None
            sys_unix = wall1
            if sys_time is not None and sys_time[0] > 0:
                ap_unix, sys_unix = sys_time[0] * 1e-6, sys_time[1]
            ratio = link.clock_rate_ratio()
            out.append(pc.check_clock(sys_unix, ap_unix, pre.clock_max_offset_s, (wall1 - wall0) - (mono1 - mono0),
                                      pre.clock_max_step_s, clock_rate_faults(ratio, cfg.mavlink), ratio))
    finally:
        if camera is not None:
            camera.close()
        if link is not None:
            link.close()
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="companion preflight", description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True, help="the daemon's YAML configuration")
    ap.add_argument("--json", action="store_true", help="print the checks as JSON")
    ap.add_argument("--timeout", type=float, default=10.0, help="wait this long for the autopilot's HEARTBEAT [s]")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not args.timeout > 0:
        print(f"companion preflight: --timeout must be > 0 s, got {args.timeout}", file=sys.stderr)
        return 2
    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        print(f"companion preflight: {e}", file=sys.stderr)
        return 2
    results = run_preflight(cfg, args.timeout)
    ok = pc.all_ok(results)
    if args.json:
        print(json.dumps({"ok": ok, "checks": [asdict(c) for c in results]}, indent=2))
    else:
        print(pc.format_table(results))
    return 0 if ok else 1
