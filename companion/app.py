"""The daemon: ``companion run --config FILE [--goal NORTH_M,EAST_M [--land] | --mission FILE]``.

Goals come from ``--goal`` (the daemon takes control: GUIDED, arm, go), a mission file, or the
autopilot's own mission and a ground station's "fly here" (the operator switches to GUIDED to
start; :mod:`companion.ground_station`, docs/operator.md).

Stages run concurrently and exchange only their newest outputs (:class:`companion.runtime.Latest`),
each stamped with the *capture* time of the camera frame behind it:

- ``camera`` (every camera frame): the frame posed by the EKF's trajectory at its capture time,
  handed to perception (newest only) and queued for the odometry (every frame, in order);
- ``odometry`` (every queued frame): feature tracks -> sparse metric points (EKF triangulation or
  VIO) and the VIO health, kept by frame stamp (:class:`companion.runtime.Recent`); ODOMETRY to
  the autopilot;
- ``perception`` (the newest posed frame): relative depth (network, or the simulator's emulator)
  while the odometry stage tracks the same frame, then that frame's metric points (a bounded
  wait: without them in time it goes on with the flat-ground prior alone) -> scale fit + filter +
  edge mask -> :class:`DepthMap` ; scale checks -> :class:`ScaleConsensus`. So the network's
  latency never slows the tracking (KLT needs every frame), and a long VIO step (an
  initialisation attempt) delays only the VIO, never the depth;
- ``mapping`` (per depth map): elevation map -> traversability -> costmap -> plan (A*);
- ``mission`` (5 Hz): the executor state machine; mode changes, arming, takeoff, landing (the
  only blocking MAVLink commands, kept off the control loop); the ground station's side (mission
  downloads, progress, system status);
- the control loop (main thread, ``planning.setpoint_hz``): fills the safety gate's snapshot,
  sends its decision changes as STATUSTEXT, and streams the gate-filtered setpoint or the hold.

A slow or hung stage never blocks the control loop: its outputs go stale, the gate sees the stale
capture stamps (and the stage's own health) and holds the vehicle. On exit, on SIGTERM and on any
internal fault the vehicle is left holding (BRAKE / HOLD), never with a moving target.
"""

from __future__ import annotations

import argparse
from collections import deque
import logging
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from companion import clock
from companion.config import Config, dump_config, load_config
from companion.errors import CameraError, CompanionError, LinkError, ModelError
from companion.geometry import R_body_cam_forward, R_from_quat, make_T
from companion.geometry.estimate import EstimateJump, EstimateJumps, GroundTrack
from companion.geometry.trajectory import PoseHistory
from companion.io.autopilot_profile import profile_for
from companion.mapping.grid import CellHistory
from companion.planning.progress import ProgressWatch
from companion.planning.setpoints import COPTER_MASK_POS_VEL_YAW
from companion.record.recorder import Recorder
from companion.run_stats import Stats
from companion.runtime import Latest, Recent, Stage, SystemdWatchdog, sd_notify
from companion.stages import (
    EMULATOR_ATTACHMENT,
    MappingInputs,
    PerceptionInputs,
    RangefinderReading,
    build_mapper,
    build_stages,
    camera_height_on_ground_m,
    map_and_plan,
    perceive,
)
from companion.vio.baseline import VioEkfBaseline
from companion.vio.odometry import OdometryReporter
from companion.types import (
    Action,
    CameraIntrinsics,
    DepthMap,
    Frame,
    Path as PlanPath,
    Pose,
    RelativeDepth,
    ScaleConsensus,
    Setpoint,
    SparsePoints,
    Verdict,
    VioHealth,
)

log = logging.getLogger("companion.app")
PATH_RECORD_S = 2.0  # the report keeps a planned path this often [s]
# exit codes of ``companion run --exit-when-done``: 0 the mission is done, 1 it failed (or a fault;
# an operator's takeover only pauses it), 2 bad input, 3 a copter that ended at its goal without
# landing (refused safety.land_refused_timeout_s; handed over in safety.land_refused_mode)
EXIT_DONE, EXIT_FAILED, EXIT_NOT_LANDED = 0, 1, 3

# how long a frame may wait for the telemetry sample after its capture [s] (two periods at 20 Hz)
POSE_WAIT_S = 0.1
# how long perception waits, after the network, for its frame's metric points from the odometry
# stage [s]: the front end and back end take a few tens of ms, the IMU reaching the frame about as
# long; an initialisation takes longer, and the frame is then fitted without them
ODOMETRY_WAIT_S = 0.15
# frames the odometry may fall behind the camera before the oldest are dropped (2 s at 15 Hz)
ODOMETRY_QUEUE_FRAMES = 30
# the recent track handed to the setpoint generator: a point every 0.1 m, the last 30 m
TRACK_SPACING_M = 0.1
TRACK_POINTS = 300
# a copter waiting to land looks at the spot this far from the image centre towards the bottom edge
# (the band of ground a forward camera sees best: near enough for small sigmas, clear of the edge)
LAND_VIEW_ROW_FRACTION = 0.6


def landing_view_offset_m(camera_height_m: float, pitch_down_rad: float, K: CameraIntrinsics,
                          row_fraction: float = LAND_VIEW_ROW_FRACTION) -> float:
    """How far short of a landing spot a hovering copter must be for its forward camera to see the
    spot ``row_fraction`` of the way from the image centre to its bottom edge [m].

    ``camera_height_m`` above the spot, ``pitch_down_rad`` the camera's tilt below the horizontal.
    The result is at least 0.5 m; ValueError when that row does not look down at all.
    """
    depression = pitch_down_rad + math.atan(row_fraction * (K.height - K.cy) / K.fy)
    if depression <= math.radians(1.0):
        raise ValueError(f"the camera (tilt {math.degrees(pitch_down_rad):.0f} deg) does not see the ground ahead")
    return max(camera_height_m / math.tan(depression), 0.5)


def note_track(track: deque[tuple[float, float]], position_ned_m: Any, spacing_m: float = TRACK_SPACING_M) -> None:
    """Append the vehicle's north/east to ``track`` when it is ``spacing_m`` from the last point kept:
    where it has driven, which standing still does not wear away (the setpoint generator may back up
    over it)."""
    p = (float(position_ned_m[0]), float(position_ned_m[1]))
    if not track or math.hypot(p[0] - track[-1][0], p[1] - track[-1][1]) >= spacing_m:
        track.append(p)


def clock_rate_faults(ratio: float | None, mav: Any) -> tuple[str, ...]:
    """A fault while the autopilot's clock runs at another rate than the daemon's: every age the
    gate judges would be wrong (a simulator at a speedup ``mavlink.speedup`` does not say)."""
    if ratio is None or abs(ratio - 1.0) <= mav.clock_rate_tol:
        return ()
    return (f"autopilot clock runs at {ratio * mav.speedup:.2f}x real time, the daemon's at "
            f"{mav.speedup:g}x (mavlink.speedup)",)


def T_body_cam_from_config(cfg: Config) -> NDArray[np.float64]:
    """Camera mounting from ``camera.position_body_m`` and ``camera.pitch_down_deg``."""
    return make_T(R_body_cam_forward(math.radians(cfg.camera.pitch_down_deg)), cfg.camera.position_body_m)


# --------------------------------------------------------------------------------------------
# depth backends: all return either RelativeDepth (to be scaled) or, for the oracle, a DepthMap
# --------------------------------------------------------------------------------------------
class DepthBackend(Protocol):
    """Turns a camera frame into the network's relative inverse depth."""

    name: str

    def infer(self, frame: Frame) -> RelativeDepth: ...


class EmulatorBackend:
    """Simulation only: the relative inverse depth the simulator's *depth-network emulator* attached
    to the frame (the simulator degrades its truth the way a network would; the daemon never sees
    the truth through this backend)."""

    name = "emulator"

    def infer(self, frame: Frame) -> RelativeDepth:
        rel = frame.attachments.get(EMULATOR_ATTACHMENT)
        if rel is None:  # the emulated network failed on this frame, or the camera runs none
            raise ModelError(
                f"depth network gave no output for frame {frame.frame_no} (no '{EMULATOR_ATTACHMENT}': "
                "depth.backend 'emulator' needs the simulator's camera with its depth-network emulator)"
            )
        return RelativeDepth(frame.stamp_s, np.asarray(rel, dtype=np.float32), "emulator")


class OnnxBackend:
    """Depth Anything V2 (or any contract-conforming network) through onnxruntime."""

    name = "onnx"

    def __init__(self, model: Any) -> None:
        self.model = model  # an OnnxDepthModel (companion.io.onnx_model.load_depth_model)

    def infer(self, frame: Frame) -> RelativeDepth:
        image = frame.image if frame.image.ndim == 3 else np.repeat(frame.image[..., None], 3, axis=2)
        return self.model.predict(image, frame.stamp_s)


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PosedFrame:
    """A camera frame and the EKF's body pose interpolated at its capture time."""

    frame: Frame
    T_world_body: NDArray[np.float64]


@dataclass
class Outputs:
    """What the stages publish (newest only, but the metric odometry of the last few frames)."""

    frame: Latest[PosedFrame] = field(default_factory=Latest)
    odometry: Recent[Any] = field(default_factory=Recent)  # VioOutput by the stamp of the frame it came from
    depth: Latest[DepthMap] = field(default_factory=Latest)
    scale: Latest[ScaleConsensus] = field(default_factory=Latest)
    vio: Latest[VioHealth] = field(default_factory=Latest)
    costmap: Latest[Any] = field(default_factory=Latest)
    path: Latest[PlanPath] = field(default_factory=Latest)
    trusted_range_m: Latest[float] = field(default_factory=Latest)


class Daemon:
    def __init__(self, cfg: Config, goals: list[Any], report_dir: Path | None = None, exit_when_done: bool = False,
                 mission_file: Path | None = None, start_by_operator: bool | None = None):
        from companion.ground_station import GroundStation
        from mission.executor import MissionExecutor

        self.cfg = cfg
        self.kind = cfg.vehicle.kind
        self.report_dir = report_dir
        self.exit_when_done = exit_when_done
        # ArduPilot's until the HEARTBEAT names the autopilot
        self.profile = profile_for(None, self.kind)
        self.keepalive: Any = None  # PX4: HoldKeepalive, once the autopilot is known
        # a --goal is the daemon's to start; a mission (file or the autopilot's) the operator's
        by_operator = not goals if start_by_operator is None else start_by_operator
        self.executor = MissionExecutor(self.kind, goals, cruise_height_m=cfg.vehicle.cruise_height_m, profile=self.profile,
                                        land_refused_timeout_s=cfg.safety.land_refused_timeout_s,
                                        land_refused_mode=cfg.safety.land_refused_mode, start_by_operator=by_operator)
        self.gcs = GroundStation(cfg, self.executor, mission_file,
                                 autopilot_mission=cfg.mission.autopilot_mission and not goals and mission_file is None)
        self.T_body_cam = T_body_cam_from_config(cfg)
        self.out = Outputs()
        self.stats = Stats()
        self.poses = PoseHistory(maxlen=2000, max_extrapolation_s=0.15)
        # the EKF's jumps (yaw alignment, resets, the origin) and, on a rover, its height from the
        # ground it drives on rather than the barometer (companion.geometry.estimate)
        self._jumps = EstimateJumps()
        self._jump_seq = 0  # estimate jumps so far (receive thread); the stages compare their own copy
        self._last_jump: EstimateJump | None = None
        self._ground_track = GroundTrack() if self.kind == "rover" else None
        self._last_q: NDArray | None = None
        self._map_jump_seq = 0
        self._odometry_jump_seq = 0
        self._stop = threading.Event()
        self.stages: list[Stage] = []
        self.link: Any = None
        self.camera: Any = None
        self.recorder = Recorder.disabled()  # opened by run() when record.enabled
        self._last_frame: Frame | None = None
        self._last_path_seq = 0
        self._fault: str = ""
        self._last_hold: tuple[float, NDArray] | None = None
        self._last_out: Any = None
        self._landing_view_yaw: float | None = None
        self._track_ne_m: deque[tuple[float, float]] = deque(maxlen=TRACK_POINTS)
        self._progress = ProgressWatch(cfg.planning.no_progress_report_s)
        self._planner_failing = False  # the newest planning attempt found no route
        self._path_recorded_s = -math.inf

    # -- life cycle ------------------------------------------------------------------------------
    def stop(self, reason: str = "") -> None:
        if not self._stop.is_set():
            log.info("stopping%s", f": {reason}" if reason else "")
        self._stop.set()

    def run(self) -> int:
        from companion.io.camera import open_camera
        from companion.io.mavlink_link import MavlinkLink
        from companion.vio.threads import limit_blas_threads

        cfg = self.cfg
        clock.set_speedup(cfg.mavlink.speedup)
        if cfg.mavlink.speedup != 1.0:
            log.warning("the daemon's clock runs at %gx the wall clock (mavlink.speedup): a simulator's pace, "
                        "never a vehicle's", cfg.mavlink.speedup)
        # one BLAS thread: the stages already run concurrently, and multi-threaded BLAS on a few
        # shared cores is several times slower for the small solves of VIO and the scale fit
        limit_blas_threads(1)
        from companion.vio.warmup import warm_up_estimator, warm_up_frontend

        # compiled once per install (about 20 s on two cores), then loaded from numba's cache
        t0 = time.perf_counter()
        n_tracks = warm_up_frontend(cfg.vio)  # both metric sources track features
        ok = warm_up_estimator(cfg.vio) if cfg.vio.source == "vio" else True
        log.info("odometry kernels ready in %.1f s%s", time.perf_counter() - t0,
                 "" if ok and n_tracks else f" (warm-up: {n_tracks} tracks, VIO initialised {ok})")
        from companion.warmup import warm_up_pipeline

        t0 = time.perf_counter()
        warm_up_pipeline(cfg, CameraIntrinsics.from_fov(320, 240, 90.0), T_body_cam_from_config(cfg))
        log.info("depth, mapping and planning kernels ready in %.1f s", time.perf_counter() - t0)
        if self._stop.is_set():  # stopped while compiling: nothing to hold yet
            return 0
        self._open_recorder()
        self.link = MavlinkLink.open(cfg.mavlink, vehicle_kind=self.kind)
        self.link.add_pose_listener(self._on_pose_sample)
        self.link.add_frame_listener(self.recorder.mavlink)
        try:
            st = self.link.wait_connected(timeout_s=30.0)
            log.info("autopilot: %s %s, system %s, mode %s", st.autopilot, st.vehicle_type, st.system_id, st.mode)
            self.profile = self.link.profile  # modes, start-up order, setpoint rules (from the HEARTBEAT)
            self.executor.profile = self.profile
            report = self.link.wait_streams(timeout_s=15.0)
            log.info("streams: %s", report.as_dict() if hasattr(report, "as_dict") else report)
            self.gcs.start(self.link)
            self.camera = open_camera(cfg.camera, boot_to_local=self.link.timesync.boot_to_local_s)
            self._build_pipeline()
            self.stages = [
                Stage("camera", self._camera_step, hang_timeout_s=2.0).start(),
                Stage("odometry", self._odometry_step, hang_timeout_s=2.0).start(),
                Stage("perception", self._perception_step, hang_timeout_s=2.0).start(),
                Stage("mapping", self._mapping_step, hang_timeout_s=2.0).start(),
                Stage("mission", self._mission_step, period_s=0.2, hang_timeout_s=30.0).start(),
            ]
            hz = max(cfg.mission.obstacle_distance_hz, cfg.mission.health_hz)
            if hz > 0:
                self.stages.append(Stage("ground_station", self._ground_station_step, period_s=1.0 / hz,
                                         hang_timeout_s=5.0).start())
            self._start_keepalive()
            sd_notify("READY=1")
            self.link.statustext("companion: started", severity=6)
            return self._control_loop()
        except Exception as e:
            self._fault = f"{type(e).__name__}: {e}"
            log.exception("daemon fault")
            raise
        finally:
            self._shutdown()

    def _start_keepalive(self) -> None:
        """PX4: hold setpoints in the control loop's place while it is late (companion.safety.keepalive)."""
        if self.profile.stream_keepalive_s <= 0:
            return
        from companion.safety.gate import hold_command
        from companion.safety.keepalive import HoldKeepalive

        period = 1.0 / self.cfg.planning.setpoint_hz

        def hold(now_s: float) -> Any:
            st = self.link.state
            if st.position_ned_m is None or st.mode != self.profile.guided_mode:
                return None
            return hold_command(now_s, self.kind, st.position_ned_m, self._yaw(st), ("control loop late",), False).setpoint

        self.keepalive = HoldKeepalive(hold, self.link.send_setpoint, period, 3.0 * period,
                                       self.profile.stream_keepalive_s)
        self.keepalive.start()

    def _shutdown(self) -> None:
        sd_notify("STOPPING=1")
        if self.keepalive is not None:
            self.keepalive.stop()
        # all stages at once, within one bound: the hold must not wait for each of them in turn
        # (systemd kills the service TimeoutStopSec= after SIGTERM)
        for s in self.stages:
            s.request_stop()
        deadline = time.monotonic() + 2.0
        for s in self.stages:
            s.stop(max(0.0, deadline - time.monotonic()))
        link = self.link
        if link is not None:
            try:
                st = link.state
                # only a vehicle the companion was commanding: an operator's own mode is theirs
                if st.link_ok and st.armed and st.mode == self.profile.guided_mode:
                    cmd = self.gate.shutdown_command(self._yaw(st)) if hasattr(self, "gate") else None
                    if cmd is not None and cmd.setpoint is not None:
                        link.send_setpoint(cmd.setpoint, use_velocity=True)
                    link.hold()  # never left in OFFBOARD (PX4) with no stream, nor moving in GUIDED
                    log.info("left the vehicle holding (%s)", self.profile.hold_mode)
                why = f" ({self._fault})" if self._fault else ""
                link.statustext(f"companion: stopped{why}"[:50], severity=4 if self._fault else 6)
            except CompanionError as e:
                log.error("could not command the hold at shutdown: %s", e)
        if self.report_dir is not None:
            try:
                self._write_report(self.report_dir)
            except Exception:  # the report must never hide the shutdown's own outcome
                log.exception("writing the daemon report failed")
        if self.camera is not None:
            self.camera.close()
        if link is not None:
            link.close()
        self._close_recorder()

    def _open_recorder(self) -> None:
        """The recording of this run (``record.enabled``): what the stages consumed and decided."""
        if not self.cfg.record.enabled:
            return
        self.recorder = Recorder(self.cfg.record, dump_config(self.cfg))
        self._record_log = self.recorder.log_handler()
        logging.getLogger().addHandler(self._record_log)

    def _close_recorder(self) -> None:
        if not self.cfg.record.enabled:
            return
        logging.getLogger().removeHandler(self._record_log)
        self.recorder.close()
        log.info("recording: %s", self.recorder.summary())

    # -- pipeline construction --------------------------------------------------------------------
    def _build_pipeline(self) -> None:
        cfg = self.cfg
        backend: DepthBackend | None
        if cfg.depth.backend == "emulator":
            backend = EmulatorBackend()
        elif cfg.depth.backend == "onnx":
            from companion.io.onnx_model import load_depth_model

            backend = OnnxBackend(load_depth_model(cfg.depth))
        else:
            backend = None  # oracle
        # the gate commands motion in the autopilot's own guided mode too (PX4: OFFBOARD)
        own = tuple(dict.fromkeys((*cfg.safety.guided_mode_names, self.profile.guided_mode)))
        s = build_stages(replace(cfg, safety=replace(cfg.safety, guided_mode_names=own)), backend)  # as replay builds them
        self.backend, self.estimator, self.mapper, self.planner = s.backend, s.estimator, s.mapper, s.planner
        self.setpoints, self.gate = s.setpoints, s.gate
        self.blocked_history = CellHistory()  # every cell any costmap blocked (for the report)
        self.odometry: Any = None
        self.odometry_out = (OdometryReporter(cfg.vio.odometry.max_scale_rel_sigma, cfg.vio.odometry.jump_m,
                                              cfg.vio.odometry.settle_s)
                             if cfg.vio.odometry.send else None)
        # the VIO-vs-EKF scale check: the VIO's IMU-borne scale against the EKF's GPS-borne displacement;
        # not when the autopilot fuses our own ODOMETRY (its displacement would be the VIO's)
        self.vio_baseline = (VioEkfBaseline(cfg.depth.checks.vio_window_s)
                             if cfg.vio.source == "vio" and not cfg.vio.odometry.send else None)
        self._imu_queue: deque[Any] = deque(maxlen=10000)
        # posed frames waiting for the odometry (every frame, in order; about 2 s of them at most)
        self._odometry_queue: deque[PosedFrame] = deque(maxlen=ODOMETRY_QUEUE_FRAMES)
        self._odometry_ready = threading.Event()
        log.info("depth backend: %s; metric points: %s", cfg.depth.backend, cfg.vio.source)

    def _odometry_for(self, frame: Frame) -> Any:
        """The metric-odometry stage (EKF triangulation or VIO, per ``vio.source``), made on the first
        frame (it needs the frame's intrinsics and mounting); it gets every IMU sample from then on."""
        if self.odometry is None:
            from companion.vio.source import MetricOdometry

            self.odometry = MetricOdometry(self.cfg.vio, frame.intrinsics, frame.T_body_cam)
            # the link's reader thread only queues the samples (deque.append is atomic and never
            # blocks it); the perception thread hands them over before each frame, so the odometry
            # (not thread-safe: its IMU buffer was consolidated mid-append and raised) has one user
            self.link.add_imu_listener(self._imu_queue.append)
        while self._imu_queue:
            self.odometry.add_imu(self._imu_queue.popleft())
        return self.odometry

    @staticmethod
    def _fresh_rangefinder(st: Any, frame: Frame, max_age_s: float = 0.5) -> RangefinderReading | None:
        """The downward rangefinder's reading when it is within ``max_age_s`` of the frame's capture."""
        rf = st.rangefinder
        if rf is None or abs(frame.stamp_s - rf.stamp_s) > max_age_s:
            return None
        return RangefinderReading(rf.distance_m, rf.min_m, rf.max_m)

    def _send_odometry(self, vo: Any) -> None:
        """The VIO estimate to the autopilot as ODOMETRY (``vio.odometry.send``), stamped on the
        autopilot's boot clock through TIMESYNC (the daemon's clock until it is synchronised); its
        quality says "invalid" while the newest scale consensus fails (or before there is one)."""
        stamp = vo.pose.stamp_s if vo.pose is not None else 0.0
        boot_s = self.link.timesync.local_to_boot_s(stamp)
        scale = self.out.scale.get()
        m = self.odometry_out.message(vo.pose, vo.health, vo.scale_rel_sigma, self.odometry.vio.reset_counter,
                                      scale is not None and scale.value.verdict is not Verdict.FAILED,
                                      round(1e6 * (stamp if boot_s is None else boot_s)))
        if m is None:
            return
        try:
            self.link.send_odometry(m)
        except LinkError as e:
            log.warning("ODOMETRY not sent: %s", e)

    # -- stages -----------------------------------------------------------------------------------
    def _camera_step(self) -> None:
        try:
            frame = self.camera.read(timeout_s=0.5)
        except CameraError as e:
            log.debug("camera: %s", e)
            return
        if frame is None:
            return
        t0 = clock.now()
        self.stats.add_ms("frame_age_at_arrival", (t0 - frame.stamp_s) * 1e3)
        self.stats.frames += 1
        self.recorder.frame(frame)
        # interpolate the pose at the capture time: wait for the telemetry sample after it (it is
        # usually in flight while the frame arrives) rather than hold the one before
        self.poses.wait_covering(frame.stamp_s, timeout_s=POSE_WAIT_S)
        T_wb = self.poses.T_world_body_at(frame.stamp_s)
        if T_wb is None:
            log.debug("no EKF pose at frame %d (%.3f s): skipped", frame.frame_no, frame.stamp_s)
            return
        self._last_frame = frame
        posed = PosedFrame(frame, T_wb)
        self.out.frame.put(posed, frame.stamp_s)  # perception starts on it now
        if len(self._odometry_queue) == self._odometry_queue.maxlen:
            self.stats.frames_not_tracked += 1  # the oldest falls out: the odometry is that far behind
        self._odometry_queue.append(posed)
        self._odometry_ready.set()

    def _odometry_step(self) -> None:
        if not self._odometry_queue:
            clock.wait(self._odometry_ready, 0.5)
            self._odometry_ready.clear()
            return
        # behind (newer frames already wait): the front end tracks the older ones, so their tracks
        # live on, and the back end solves the newest only. Solving every frame of a backlog costs
        # more than a frame interval per frame, frames then fall out of the queue, the gaps make
        # every solved frame a keyframe and the next solve dearer: the odometry stayed a full queue
        # (3 s) behind for good, and the gate held the vehicle on "VIO stale".
        t1 = clock.now()
        for _ in range(len(self._odometry_queue) - 1):
            older = self._odometry_queue.popleft()
            self._odometry_for(older.frame).track(older.frame)
            self.stats.frames_tracked_only += 1
        posed = self._odometry_queue.popleft()
        frame, T_wb = posed.frame, posed.T_world_body
        odometry = self._odometry_for(frame)
        if self._odometry_jump_seq != self._jump_seq:
            self._odometry_jump_seq = self._jump_seq
            odometry.ekf.reset("the EKF estimate jumped")
            if self.vio_baseline is not None:
                self.vio_baseline.clear()  # the EKF's displacement across the jump is not the vehicle's
        with self.stats.cpu_share_of("odometry"):
            vo = odometry.add_frame(frame, Pose(frame.stamp_s, T_wb, np.eye(6) * 1e-4, source="ekf"),
                                    ekf_healthy=self.link.state.ekf_ok)
        # the output is that of the newest frame the IMU reached (its health's stamp), maybe not this one
        if self.vio_baseline is not None:
            own = vo.pose is not None and vo.pose.source == "vio"  # not the EKF triangulation standing in
            T_ekf = self.poses.T_world_body_at(vo.pose.stamp_s) if own else None
            if T_ekf is not None:
                self.vio_baseline.add(vo.pose.stamp_s, vo.pose.position_ned_m, T_ekf[:3, 3], odometry.vio.reset_counter)
        self.out.odometry.put(vo, vo.health.stamp_s)
        self.out.vio.put(vo.health, vo.health.stamp_s)
        self.stats.add_ms("odometry", (clock.now() - t1) * 1e3)
        if self.odometry_out is not None and (vo.pose is None or vo.pose.source == "vio"):
            self._send_odometry(vo)  # never the EKF's own pose back to it (the triangulation standing in)

    def _perception_step(self) -> None:
        cfg = self.cfg
        item = self.out.frame.wait_newer(getattr(self, "_frame_seq", 0), timeout_s=0.5)
        if item is None:
            return
        self._frame_seq = item.seq
        frame, T_wb = item.value.frame, item.value.T_world_body
        st = self.link.state
        ekf_ok = st.ekf_ok
        t0 = clock.now()
        # the network runs while the odometry stage tracks the same frame
        rel = self.backend.infer(frame) if self.backend is not None else None
        t1 = clock.now()
        # frames queued for the odometry are still ahead of this one's: it will not come in time
        behind = len(self._odometry_queue) > 1
        vo = self.out.odometry.wait_for(frame.stamp_s, timeout_s=0.0 if behind else ODOMETRY_WAIT_S)
        if vo is None:
            self.stats.depth_maps_without_odometry += 1
            log.debug("no metric points for frame %d in time: fitted without them", frame.frame_no)
            points = SparsePoints.empty(frame.stamp_s, "none")
        else:
            points = vo.points
        t2 = clock.now()
        cm = self._since_jump(self.out.costmap.get())
        inp = PerceptionInputs(frame, T_wb, rel, points, camera_height_on_ground_m(cfg, st.landed_state), ekf_ok,
                               self._fresh_rangefinder(st, frame), st.home_ned_m, cm.value if cm is not None else None,
                               self.vio_baseline.displacements(frame.stamp_s) if self.vio_baseline is not None else None)
        with self.stats.cpu_share_of("perception"):
            res = perceive(cfg, self.estimator, inp)
        dm, consensus = res.depth, res.consensus
        self.out.scale.put(consensus, frame.stamp_s)
        self.out.depth.put(dm, frame.stamp_s)
        self.recorder.perception(inp, res, vo is not None, cm.stamp_s if cm is not None else None,
                                 self.estimator.status)
        self.stats.depth_maps += 1
        est = self.estimator.status
        if est.near_points or est.far_points:
            self.stats.overlay_frames += 1
            self.stats.overlay_near_points += est.near_points
            self.stats.overlay_far_points += est.far_points
        self.stats.add_ms("network", (t1 - t0) * 1e3)
        self.stats.add_ms("odometry_wait", (t2 - t1) * 1e3)
        for name, ms in res.ms.items():
            self.stats.add_ms(name, ms)

    def _mapping_step(self) -> None:
        item = self.out.depth.wait_newer(getattr(self, "_depth_seq", 0), timeout_s=0.5)
        if item is None:
            return
        self._depth_seq = item.seq
        dm = item.value
        st = self.link.state
        if st.position_ned_m is None:
            return
        jump = self._last_jump
        if jump is not None and dm.stamp_s <= jump.stamp_s:
            return  # posed before the jump: in the old frame
        restarted = self._map_jump_seq != self._jump_seq
        if restarted:  # the first depth map after an estimate jump starts a new map (replay does the same)
            self._map_jump_seq = self._jump_seq
            self.mapper = build_mapper(self.cfg)
        scale = self.out.scale.get()
        goal = self.executor.goal
        inp = MappingInputs(dm, st.position_ned_m, scale.value if scale is not None else None,
                            (goal.north_m, goal.east_m) if goal is not None else None,
                            camera_height_on_ground_m(self.cfg, st.landed_state), self.gcs.fence)
        with self.stats.cpu_share_of("mapping"):
            res = map_and_plan(self.cfg, self.mapper, self.planner, inp)
        self.recorder.mapping(inp, res, restarted)
        cm = res.costmap
        if cm is None:
            self.stats.depth_maps_unmapped += 1
            return
        self.out.costmap.put(cm, dm.stamp_s)
        self.blocked_history.mark(cm.grid, ~np.isfinite(cm.cost))
        self.out.trusted_range_m.put(res.trusted_range_m, dm.stamp_s)
        if res.path is not None:
            self.out.path.put(res.path, dm.stamp_s)
            self.stats.plans += 1
            if dm.stamp_s - self._path_recorded_s >= PATH_RECORD_S:
                self._path_recorded_s = dm.stamp_s
                self.stats.paths_ne_m.append(np.asarray(res.path.waypoints_ne_m, dtype=np.float64))
            self._planner_failing = False
        elif res.plan_error is not None:
            self.stats.plan_failures += 1
            self._planner_failing = True
            log.warning("no path: %s", res.plan_error)
        for name, ms in res.ms.items():
            self.stats.add_ms(name, ms)

    def _mission_step(self) -> None:
        from mission.executor import LANDING_NEEDS, CommandKind, MissionInputs, Phase

        st = self.link.state
        home_down = st.home_ned_m[2] if st.home_ned_m is not None else 0.0
        inp = MissionInputs(clock.now(), st.link_ok, st.ekf_ok, st.mode, st.armed,
                            st.landed_state in (None, "on_ground"), st.position_ned_m, home_down,
                            self.gate.may_land())
        was_refused = self.executor.landing_refused
        was_phase = self.executor.phase
        cmd = self.executor.tick(inp)
        if self.executor.phase is Phase.HAND_OVER and was_phase is not Phase.HAND_OVER:
            self.link.statustext(LANDING_NEEDS, severity=4)
        self.gcs.tick(inp.now_s, st, self._planner_failing, self.gate.decision.action is Action.HOLD)
        if self.executor.landing_refused and not was_refused:
            # the ground station hears why the copter is not landing (the gate's reasons)
            why = ", ".join(self.gate.decision.reasons) or "descent not allowed"
            self.link.statustext(f"LAND refused: {why}", severity=4)
        if cmd is None:
            if self.exit_when_done and self.executor.finished:
                self.stop(f"mission {self.executor.phase.value}: {self.executor.reason}")
            return
        try:
            if cmd.kind is CommandKind.SET_MODE:
                self.link.set_mode(cmd.mode)
            elif cmd.kind is CommandKind.ARM:
                self.link.arm()
            elif cmd.kind is CommandKind.TAKEOFF:
                self.link.takeoff(cmd.altitude_m)
            elif cmd.kind is CommandKind.LAND:
                if not self.gate.may_land():  # the gate has the last word, even over the executor
                    return
                self.link.land()
            self.executor.report_result(cmd, True)
        except CompanionError as e:
            self.executor.report_result(cmd, False, str(e))

    def _ground_station_step(self) -> None:
        """OBSTACLE_DISTANCE and the health values for the ground station (companion.ground_station)."""
        st = self.link.state
        cm = self.out.costmap.get()
        depth = self.out.depth.get()
        es = self.estimator.status
        fit = es.fit
        sigma = (math.sqrt(max(fit.cov_2x2[0][0], 0.0)) / abs(fit.scale)
                 if fit is not None and fit.scale and math.isfinite(fit.cov_2x2[0][0]) else None)
        self.gcs.send_telemetry(clock.now(), st, self._yaw(st), cm.value if cm is not None else None,
                                depth.stamp_s if depth is not None else None, sigma, self.gate.decision.speed_limit_m_s)

    # -- the control loop ---------------------------------------------------------------------
    def _landing_hover(self, now: float, st: Any, decision: Any) -> Setpoint:
        """Where a copter waiting to land hovers (the goal's ground is what the gate judges then).

        The forward camera cannot see the ground under the vehicle, and the map there is not renewed:
        a copter held over the spot (while a scale failure is sorted out, say) could never have it
        confirmed or cleared. So it waits short of the goal, facing it, with the spot in the best-seen
        band of the image (:func:`landing_view_offset_m`), moves over it while the gate allows descent
        there, and goes back to look again whenever the gate stops allowing it; the executor lands
        when it is over it. The target is a position: the last carrot and its velocity feed-forward
        would carry the copter on past.
        """
        g = self.executor.goal
        if self._landing_view_yaw is None:
            self._landing_view_yaw = self._yaw(st)  # the approach direction
        yaw = self._landing_view_yaw
        n, e = g.north_m, g.east_m
        if decision.action is Action.HOLD or not decision.allow_descent:
            offset = self._landing_view_offset_m()
            if offset is None:  # no frame to place the spot in: stay
                n, e = float(st.position_ned_m[0]), float(st.position_ned_m[1])
                offset = 0.0
            n -= offset * math.cos(yaw)
            e -= offset * math.sin(yaw)
        return Setpoint(now, (n, e, float(st.position_ned_m[2])), (0.0, 0.0, 0.0), yaw, COPTER_MASK_POS_VEL_YAW)

    def _landing_view_offset_m(self) -> float | None:
        frame = self._last_frame
        cam = self.cfg.camera
        if frame is None:
            return None
        # the camera sits -position_body_m[2] above the body origin (FRD), which flies at cruise height
        h = self.cfg.vehicle.cruise_height_m - float(cam.position_body_m[2])
        try:
            return landing_view_offset_m(h, math.radians(cam.pitch_down_deg), frame.intrinsics)
        except ValueError as e:
            log.warning("landing: %s; waiting where it is", e)
            return None

    def _on_pose_sample(self, kind: str, stamp_s: float, value: tuple[float, ...]) -> None:
        """Every position and attitude sample goes into the trajectory (receive thread); a jump of the
        estimate first empties it (the map and the odometry start again at their next step), and a
        rover's height is its ground track's."""
        v = np.asarray(value, dtype=np.float64)
        if kind == "position":
            v, vel = v[:3], v[3:]
            jump = self._jumps.position(stamp_s, v, vel)
        else:
            jump = self._jumps.attitude(stamp_s, v)
            self._last_q = v
        if jump is not None:
            self._on_estimate_jump(jump)
        if kind == "position":
            if self._ground_track is not None:
                v = v.copy()
                v[2] = self._ground_track.update(v, self._last_q)
            self.poses.add_position(stamp_s, v)
        else:
            self.poses.add_attitude(stamp_s, v)

    def _since_jump(self, item: Any) -> Any:
        """A stage output (stamped) only if made from data after the last estimate jump (None otherwise:
        the map and paths from before are in another frame)."""
        jump = self._last_jump
        if item is None or (jump is not None and item.stamp_s <= jump.stamp_s):
            return None
        return item

    def _on_estimate_jump(self, jump: EstimateJump) -> None:
        log.warning("%s: the map and the pose history start again", jump.describe())
        self.poses.clear()
        if self._ground_track is not None:
            self._ground_track.reset()
        self._track_ne_m.clear()
        self._last_jump = jump
        self._jump_seq += 1
        self.stats.estimate_jumps += 1

    @staticmethod
    def _yaw(st: Any) -> float:
        if st.attitude_q_wxyz is None:
            return 0.0
        R = R_from_quat(np.asarray(st.attitude_q_wxyz))
        return math.atan2(R[1, 0], R[0, 0])

    def _ground_query(self, st: Any) -> tuple[float, float, float] | None:
        """Where the gate judges a descent: (north_m, east_m, radius_m) of the mapped ground, or None."""
        g = self.executor.goal
        if self.executor.hovering_at_goal and g is not None:
            # waiting to land: the descent the gate judges is the one at the goal, over every spot
            # the vehicle may touch down on (its footprint anywhere within the landing tolerance)
            return g.north_m, g.east_m, self.cfg.vehicle.footprint_radius_m + self.executor.land_tolerance_m
        if st.position_ned_m is not None:
            return st.position_ned_m[0], st.position_ned_m[1], self.cfg.vehicle.footprint_radius_m
        return None

    def _gate_inputs(self, now: float, st: Any, ground_query: tuple[float, float, float] | None) -> Any:
        from companion.safety.gate import GateInputs

        depth = self.out.depth.get()
        scale = self.out.scale.get()
        vio = self.out.vio.get()
        cm = self._since_jump(self.out.costmap.get())
        faults = tuple(r for ok, r in (s.healthy(now) for s in self.stages) if not ok)
        cam_health = self.camera.health()
        if not cam_health.ok:
            faults += ("camera: " + ("; ".join(cam_health.reasons) or "unhealthy"),)
        faults += clock_rate_faults(self.link.clock_rate_ratio(), self.cfg.mavlink)
        if st.clock_jump_fault is not None:  # stamps through the old offset would be off by the step
            faults += (st.clock_jump_fault,)
        # the ground below only from a map made since the last estimate jump (replay reads it so too)
        ground = self.mapper.ground_below(*ground_query) if ground_query is not None and cm is not None else None
        hb = now - st.heartbeat_age_s if st.heartbeat_age_s is not None else None
        return GateInputs(
            stamp_s=now,
            scale=scale.value if scale else None,
            depth_stamp_s=depth.stamp_s if depth else None,
            map_stamp_s=cm.stamp_s if cm else None,
            pose_stamp_s=st.position_stamp_s,
            vio=vio.value if vio else None,
            imu_rate_hz=st.imu_rate_hz,
            heartbeat_stamp_s=hb,
            ekf_flags=st.ekf.flags if st.ekf is not None else None,
            armed=st.armed,
            mode=st.mode,
            landed=None if st.landed_state is None else st.landed_state == "on_ground",
            position_ned_m=st.position_ned_m,
            ground_below=ground,
            faults=faults,
        )

    def _send(self, out: Any) -> None:
        from companion.safety.gate import HoldCommand

        self._last_out = out
        self.recorder.setpoint(out)
        if isinstance(out, HoldCommand):
            self.stats.holds += 1
            if out.setpoint is None:
                return
            # a position target is held by the autopilot: resend it only when it moved or once a second
            # (PX4: at every tick, as OFFBOARD needs a live stream)
            now = clock.now()
            p = np.asarray(out.setpoint.position_ned_m)
            last = self._last_hold
            if (last is not None and now - last[0] < self.profile.hold_resend_s
                    and float(np.linalg.norm(p - last[1])) < 0.05):
                return
            self._last_hold = (now, p)
            self.link.send_setpoint(out.setpoint)
            self.gcs.note_sent(now, out.setpoint.position_ned_m)
            self._note_sent(now)
            return
        self._last_hold = None
        self.link.send_setpoint(out)
        self.gcs.note_sent(clock.now(), out.position_ned_m)
        self._note_sent(clock.now())
        self.stats.setpoints += 1

    def _note_sent(self, now_s: float) -> None:
        if self.keepalive is not None:
            self.keepalive.sent(now_s)

    def _control_loop(self) -> int:
        period = 1.0 / self.cfg.planning.setpoint_hz
        next_t = clock.now()
        last_progress = 0.0
        last_tick: float | None = None
        watchdog = SystemdWatchdog()
        while not self._stop.is_set():
            now = clock.now()
            if last_tick is not None:
                self.stats.control_period_ms.append((now - last_tick) * 1e3)
            last_tick = now
            st = self.link.state
            query = self._ground_query(st)
            inputs = self._gate_inputs(now, st, query)
            decision = self.gate.update(inputs)
            events = self.gate.pop_events()
            self.recorder.gate_tick(inputs, query, decision, events)
            for ev in events:
                self.link.statustext(ev.text, severity=ev.severity)
                self.stats.gate_events.append({"t_s": now, "text": ev.text, "action": decision.action.value,
                                               "allow_descent": decision.allow_descent, "reasons": list(decision.reasons)})
            if st.position_ned_m is not None:
                self.stats.driven_ne_m.append((now, st.position_ned_m[0], st.position_ned_m[1]))
                note_track(self._track_ne_m, st.position_ned_m)
            cm_item = self.out.costmap.get()
            self.gcs.poll_targets(now, st, cm_item.value if cm_item is not None else None)
            # DO_CHANGE_SPEED of the mission, never above the gate's limit
            decision = replace(decision, speed_limit_m_s=self.gcs.operator.with_speed(self.executor.goal,
                                                                                     decision.speed_limit_m_s))
            if self.executor.navigating and st.position_ned_m is not None:
                path_item = self._since_jump(self.out.path.get())
                tr = self.out.trusted_range_m.get()
                if path_item is None or tr is None:
                    self._send(self.gate.hold(self._yaw(st)))
                else:
                    cm_item = self._since_jump(self.out.costmap.get())
                    track = np.array(self._track_ne_m)
                    cm_now = cm_item.value if cm_item is not None else None
                    # the planner itself says there is no route (not merely no new map: a scale hold
                    # stops the mapping, and the vehicle must not back out when it ends)
                    no_route = (self._planner_failing
                                and now - path_item.stamp_s > self.cfg.planning.no_route_back_up_after_s)
                    if self.kind == "rover" and no_route and cm_now is not None:
                        # the planner has found no route from here for a while: back out along the track
                        sp: Setpoint = self.setpoints.back_out(st.position_ned_m, now, self._yaw(st), cm_now,
                                                               track if len(track) else None)
                    else:
                        sp = self.setpoints.step(path_item.value, st.position_ned_m, now, tr.value, self._yaw(st),
                                                 costmap=cm_now, track_ne_m=track if len(track) else None)
                    out = self.gate.filter_setpoint(sp, self._with_excitation(decision, now))
                    if isinstance(out, Setpoint) and not self.gcs.setpoint_allowed(out.position_ned_m):
                        out = self.gate.hold(self._yaw(st))  # never a target outside the fence
                    self._send(out)
                    self._watch_progress(now, st, decision)
                    if path_item.seq != self._last_path_seq and isinstance(out, Setpoint) and decision.action is not Action.HOLD:
                        self._last_path_seq = path_item.seq
                        self.stats.latency_ms.append((clock.now() - path_item.stamp_s) * 1e3)
            elif self.executor.hovering_at_goal and st.position_ned_m is not None and self.executor.goal is not None:
                self._send(self.gate.filter_setpoint(self._landing_hover(now, st, decision)))
            elif self.executor.prestreaming and st.position_ned_m is not None:
                # PX4: a live stream before OFFBOARD is asked for; a hold where the vehicle is (no
                # motion), not yet through the gate, which commands only in the companion's modes
                from companion.safety.gate import hold_command

                self._send(hold_command(now, self.kind, st.position_ned_m, self._yaw(st), ("pre-stream",), False))
            elif self.executor.holding and st.position_ned_m is not None:
                self._send(self.gate.hold(self._yaw(st)))  # loitering at a reached goal
            else:
                self._landing_view_yaw = None
                if self.keepalive is not None:
                    self.keepalive.stand_down()  # not commanding: nothing to keep alive
            watchdog.pet()
            if now - last_progress > 5.0:
                last_progress = now
                self._log_progress(st, decision)
            next_t += period
            delay = next_t - clock.now()
            if delay < -period:
                next_t = clock.now()
            clock.wait(self._stop, delay)
        phase = self.executor.phase.value
        log.info("mission ended in phase %s (%s)", phase, self.executor.reason)
        return {"done": EXIT_DONE, "not_landed": EXIT_NOT_LANDED}.get(phase, EXIT_FAILED)

    def _with_excitation(self, decision: Any, now: float) -> Any:
        """The gate's decision, its speed limit swung stop-and-go (``vio.excitation``) while the VIO
        waits for the motion it initialises from: at one speed its scale stays unobservable."""
        from companion.vio.initialization import excitation_speed_factor

        ex = self.cfg.vio.excitation
        if (not ex.enabled or self.cfg.vio.source != "vio" or self.odometry is None
                or self.odometry.vio.initialised or decision.action is Action.HOLD):
            return decision
        return replace(decision, speed_limit_m_s=decision.speed_limit_m_s * excitation_speed_factor(now, ex.period_s, ex.depth))

    def _watch_progress(self, now: float, st: Any, decision: Any) -> None:
        """Tell the ground station, once per episode, that the vehicle is free to move yet stays put,
        and why as far as the setpoint generator knows (boxed in, no route, no trusted range)."""
        stalled = self._progress.update(now, st.position_ned_m[:2], decision.action is not Action.HOLD)
        if stalled is not None:
            why = self.setpoints.stop_reason or ("no route" if self._planner_failing else
                                                 "moving but not getting anywhere (turning, or to and fro)")
            text = f"STUCK {stalled:.0f}s: {why}"
            log.warning("%s", text)
            self.link.statustext(text, severity=4)

    def _log_progress(self, st: Any, decision: Any) -> None:
        g = self.executor.goal
        dist = g.distance_m(st.position_ned_m[0], st.position_ned_m[1]) if g and st.position_ned_m else float("nan")
        sp = getattr(self._last_out, "setpoint", self._last_out)
        v = math.hypot(*sp.velocity_ned_m_s[:2]) if isinstance(sp, Setpoint) else float("nan")
        tr = self.out.trusted_range_m.get()
        es = self.estimator.status if hasattr(self, "estimator") else None
        if es is not None and es.fit is not None:
            log.info("scale: used s=%.4f t=%.4f (fit s=%.4f t=%.4f%s, %d/%d inliers), verdict %s",
                     es.scale_used, es.shift_used, es.fit.scale, es.fit.shift, " held" if es.fit.shift_held else "",
                     es.fit.n_inliers, es.fit.n_points,
                     self.out.scale.get().value.verdict.value if self.out.scale.get() else "none")
        vio = self.out.vio.get()
        if vio is not None and self.cfg.vio.source == "vio":
            h = vio.value
            log.info("VIO: %s, %d tracks, report %.1f s old, %d frames queued%s",
                     "initialised" if h.initialised else "not initialised", h.tracked_features,
                     clock.now() - h.stamp_s, len(self._odometry_queue),
                     f" ({'; '.join(h.reasons)})" if h.reasons else "")
        log.info("phase %s, mode %s, armed %s, gate %s%s%s, %.1f m to goal, frames %d, plans %d, "
                 "setpoint %.2f m/s, trusted range %.1f m",
                 self.executor.phase.value, st.mode, st.armed, decision.action.value,
                 "" if decision.allow_descent else " (no descent)",
                 f" [{'; '.join(decision.reasons)}]" if decision.reasons else "", dist, self.stats.frames,
                 self.stats.plans, v, tr.value if tr else float("nan"))

    # -- report -------------------------------------------------------------------------------------
    def _write_report(self, d: Path) -> None:
        from companion.run_stats import write_report

        write_report(d, self.stats, self.executor, self._fault, self.out,
                     mapper=getattr(self, "mapper", None), blocked=getattr(self, "blocked_history", None),
                     last_frame=self._last_frame, link_state=self.link.state if hasattr(self, "link") else None,
                     keepalive=self.keepalive, latency_budget_ms=self.cfg.planning.latency_s * 1e3)


# --------------------------------------------------------------------------------------------
def setup_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s %(levelname).1s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def main(argv: list[str]) -> int:
    from companion.errors import MissionError
    from mission.goals import parse_cli_goal, read_mission_items

    ap = argparse.ArgumentParser(prog="companion run", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", help="YAML configuration file (defaults for every missing key)")
    ap.add_argument("--goal", help="goal NORTH_M,EAST_M in local NED metres from the EKF origin")
    ap.add_argument("--land", action="store_true",
                    help="copter: land at the goal (only once the safety gate allows descent there)")
    ap.add_argument("--mission", type=Path,
                    help="fly this mission file (.plan from QGroundControl, .waypoints from Mission Planner) "
                         "instead of the autopilot's mission")
    ap.add_argument("--start", choices=("operator", "companion"), default=None,
                    help="who switches to GUIDED to start: the operator (default with a mission) or the "
                         "companion itself (default with --goal)")
    ap.add_argument("--report", type=Path, help="write the daemon's map, path and summary here at exit")
    ap.add_argument("--exit-when-done", action="store_true",
                    help="exit once the mission has ended: 0 done, 1 failed (an operator's takeover only pauses "
                         "it: GUIDED resumes), 3 a copter that ended at its goal without landing "
                         "(safety.land_refused_timeout_s)")
    ap.add_argument("--log-level", default="INFO")
    args = ap.parse_args(argv)
    setup_logging(args.log_level)
    try:
        cfg = load_config(args.config)
        goals = [replace(parse_cli_goal(args.goal), land_at_goal=args.land)] if args.goal else []
        if args.land and not args.goal:
            raise MissionError("--land needs a --goal to land at")
        if args.goal and args.mission:
            raise MissionError("give a --goal or a --mission, not both")
        if args.mission is not None:
            # the file's syntax now (exit 2); its waypoints are checked once the EKF origin is known
            read_mission_items(args.mission)
    except (CompanionError, MissionError) as e:
        log.error("%s", e)
        return 2
    log.info("configuration:\n%s", dump_config(cfg))
    if not goals and args.mission is None:
        log.warning("no goal given: the daemon waits for the autopilot's mission%s and for GUIDED",
                    "" if cfg.mission.autopilot_mission else " (mission.autopilot_mission is off: a fly-here only)")
    start = None if args.start is None else args.start == "operator"
    daemon = Daemon(cfg, goals, args.report, args.exit_when_done, args.mission, start)

    signalled: list[str] = []

    def on_signal(signum: int, _frame: Any) -> None:
        signalled.append(signal.Signals(signum).name)
        daemon.stop(f"signal {signalled[-1]}")

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        rc = daemon.run()
        # a stop asked for (systemctl stop, Ctrl-C) that left the vehicle holding is a success
        return 0 if signalled else rc
    except CompanionError as e:
        log.error("daemon stopped: %s", e)
        return 1
