"""A whole simulated mission, judged from the truth: ``companion sim`` / ``python -m sitl mission``.

This process hosts the simulated vehicle (MAVLink on loopback TCP), the world and the camera
(rendering from the vehicle's true pose, with the depth-network emulator's output attached unless the
daemon runs its own network, ``depth: onnx``), and a
truth judge. The daemon runs as a *separate process* (``companion run``) that sees only what a real
vehicle would give it: MAVLink telemetry and camera frames. The harness gives it a goal in local
NED metres from the EKF origin, exactly as an operator would, and judges the run from the truth:
success, collisions, SPL, path length, time, minimum clearance, unsafe descents.

Frames: the simulator's local NED has its origin at the vehicle's start (its home and EKF origin);
the world's frame is offset from it by ``T_world_sim`` (the world's start point on its terrain).

Missions from a ground station: with ``MissionSpec.gcs`` the simulator opens a second MAVLink port
and the callable runs in a thread as the ground station (a pymavlink client uploading missions,
switching modes, sending "fly here"), the daemon gets no goal and follows the autopilot's mission;
with ``mission_file`` the daemon flies that file. ``waypoints_sim_ne_m`` are judged one by one
from the truth (each reached within ``goal_radius_m``, in any order), and success then means every
waypoint reached without a collision.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from companion.app import T_body_cam_from_config
from companion.config import Config, from_dict, to_dict
from companion.errors import ConfigError
from companion.geometry import make_T
from companion.types import CameraIntrinsics
from companion.vio.config import vio_config_for
from sitl.truth import VehicleTruth

log = logging.getLogger("sitl.mission")


FIT_MODES = {"rover": "scale_only", "copter": "scale_shift"}  # see MissionSpec.fit_mode


@dataclass
class MissionSpec:
    vehicle: str = "rover"
    autopilot: str = "ardupilot"  # ardupilot | px4 (the simulator's PX4 flavour, a copter only)
    scenario: str = "forest"
    difficulty: str = "medium"
    seed: int = 1
    # emulator | oracle | onnx (the daemon runs its depth network on the rendered image: the shipped
    # model unless depth.model_path is set; the frames then carry no emulator output)
    depth: str = "emulator"
    metric: str = "ekf"  # ekf | vio: the daemon's sparse metric points
    # None: per vehicle. Rover scale_only: its sparse points lie within a few metres; scale_shift
    # (with the fit holding a shift it cannot pin) measured better depth beyond 8 m on rendered drives
    # but fewer goals in missions (0.7 against 0.9 of ten, docs/perception.md). Copter scale_shift: from 3 m up
    # its points span 3-15 m, which pins the shift, and a scale-only fit of a shifted network is off
    # by 10-15 % away from its points
    fit_mode: str | None = None
    mapping_overrides: dict[str, Any] = field(default_factory=dict)  # MappingConfig fields to change
    safety_overrides: dict[str, Any] = field(default_factory=dict)  # SafetyConfig fields to change
    edge_mask: bool = True
    smoothing: bool = True
    width: int = 320
    height: int = 240
    camera_hz: float = 10.0
    timeout_s: float = 240.0  # limit of the mission, simulated seconds from the daemon's connection [s]
    # the simulator runs at this multiple of real time and the daemon's clock with it (mavlink.speedup);
    # the daemon's compute then takes speedup x longer in simulated time, as on a slower computer
    speedup: float = 1.0
    goal_radius_m: float = 1.0
    max_goal_distance_m: float | None = None  # shorten the mission: goal at most this far from the start
    speed_m_s: float | None = None  # override the daemon's cruise speed
    # run-time faults: [{"at_s": 20, "emulator_jump": {"scale_factor": 1.6}}, {"at_s": 30, "camera": {...}}];
    # {"at_goal": true, ...} fires when the truth first reaches the goal radius instead;
    # {"after_motion_s": 5, ...} fires that long after the vehicle first moved (a start-up's length varies
    # with the machine's load), and with "min_speed_m_s": 0.5 not before the truth moves that fast;
    # "clear_after_s": 5, "clear": {...} applies the second fault that long after the first (simulated
    # time); {"at_s": 20, "kill_daemon": true} SIGKILLs the daemon (its clock then is
    # result["daemon_killed_at_s"])
    faults: list[dict[str, Any]] = field(default_factory=list)
    land_at_goal: bool = False  # copter: the daemon is asked to land at the goal
    send_odometry: bool = False  # the daemon sends its VIO as ODOMETRY (needs metric "vio"); kept in odometry.npy
    # the simulated EKF errs as ArduPilot SITL's does (sitl.vehicle.ekf_error); True: an error-free estimate
    ideal_ekf: bool = False
    # a copter's downward rangefinder (20 m); off by default, as in ArduPilot's default copter SITL
    rangefinder: bool = False
    daemon_log_level: str = "INFO"
    record: bool = False  # the daemon records the run (MCAP) into <report>/recording
    # a ground station: called as gcs(GcsContext) in a thread once the simulator runs; the mission ends
    # when it sets ctx.stop (or on the usual outcomes)
    gcs: Any = None
    mission_file: Path | None = None  # the daemon flies this file (started by itself: --start companion)
    waypoints_sim_ne_m: list[tuple[float, float]] = field(default_factory=list)  # judged one by one
    # > 0: a mission of this many waypoints evenly along the world's shortest path to its goal, written
    # as a Mission Planner .waypoints file and flown with --mission (the last waypoint is the goal)
    waypoints: int = 0
    # a noisy link between the daemon and the simulator (sitl.harness.link_fuzz, its own process):
    # {"rate_hz": 1500, "to_server_rate_hz": 100, "seed": 1, "max_frames": 100000, "categories": [...]}
    link_fuzz: dict[str, Any] | None = None


@dataclass
class GcsContext:
    """What a scripted ground station gets: its own MAVLink port on the simulated autopilot, the
    simulator (its geodetic origin turns map points into latitude/longitude, as a GCS's map does;
    what a GCS would see of the companion's STATUSTEXTs: ``texts()``) and the stop event."""

    port: int
    sim: Any
    stop: threading.Event
    judge: Any

    def lat_lon(self, north_m: float, east_m: float) -> tuple[float, float]:
        lat, lon, _ = self.sim.autopilot.origin.to_global(north_m, east_m, 0.0)
        return lat, lon

    def texts(self) -> list[str]:
        return [t for _, _, t in list(self.sim.server.received_statustexts)]

    def texts_total(self) -> int:
        """How many STATUSTEXTs have come in so far (``texts()`` holds the newest 500 only)."""
        return self.sim.server.statustexts_total

    def texts_since(self, total: int) -> list[str]:
        """The STATUSTEXTs that came in after ``texts_total()`` was ``total`` (the newest 500 at most)."""
        srv = self.sim.server
        recent, now = list(srv.received_statustexts), srv.statustexts_total
        new = min(max(now - total, 0), len(recent))
        return [t for _, _, t in recent[len(recent) - new:]]

    def wait_text(self, pred: Any, timeout_s: float) -> str:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not self.stop.is_set():
            for t in self.texts():
                if pred(t):
                    return t
            time.sleep(0.05)
        raise TimeoutError(f"no such STATUSTEXT within {timeout_s} s; heard: {self.texts()[-12:]}")

    def fly_here(self, client: Any, north_m: float, east_m: float, clicks: int = 4, answer_s: float = 1.0) -> int:
        """A map click's GUIDED "fly here" (MISSION_ITEM_INT, current = 2, as MAVProxy's and Mission
        Planner's older guided command sends it), clicked again when the companion does not answer
        within ``answer_s`` (adopted or refused), as an operator would: the companion learns of a
        fly-here only from a POSITION_TARGET_GLOBAL_INT sample taken before its own next setpoint
        replaces it at the autopilot (docs/operator.md). Returns the clicks it took."""
        from pymavlink.dialects.v20 import ardupilotmega as mav

        lat, lon = self.lat_lon(north_m, east_m)
        answered = ("fly-here adopted", "fly-here refused")
        for k in range(1, clicks + 1):
            before = sum(t.startswith(answered) for t in self.texts())
            client.mav.mission_item_int_send(1, 1, 0, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_NAV_WAYPOINT,
                                             2, 1, 0, 0, 0, 0, int(round(lat * 1e7)), int(round(lon * 1e7)), 0.0, 0)
            ack = client.wait("MISSION_ACK", lambda m: m.target_system == 255, 5.0)
            if ack.type != mav.MAV_MISSION_ACCEPTED:
                raise RuntimeError(f"the autopilot refused the fly-here: MISSION_ACK {ack.type}")
            end = time.monotonic() + answer_s
            while time.monotonic() < end and not self.stop.is_set():
                if sum(t.startswith(answered) for t in self.texts()) > before:
                    return k
                time.sleep(0.02)
        raise TimeoutError(f"fly-here not answered after {clicks} clicks; heard: {self.texts()[-12:]}")


def path_waypoints(world: Any, distances_m: list[float]) -> list[tuple[float, float]]:
    """Points on the world's shortest path to its goal at these straight-line distances from the
    start, in the simulator's frame (north/east from the start): waypoints known to be reachable."""
    _, wps = world.shortest_path()
    start = np.asarray(world.start_ne_m, dtype=np.float64)
    dense = np.concatenate([np.linspace(a, b, max(int(np.linalg.norm(b - a) / 0.1), 2)) for a, b in zip(wps[:-1], wps[1:])])
    d = np.linalg.norm(dense - start, axis=1)
    out = []
    for r in distances_m:
        k = int(np.argmax(d >= r)) if (d >= r).any() else len(dense) - 1
        out.append((float(dense[k, 0] - start[0]), float(dense[k, 1] - start[1])))
    return out


class OffsetRenderer:
    """Renders the world for camera poses given in the simulator's frame."""

    def __init__(self, renderer: Any, T_world_sim: NDArray[np.float64]):
        self.renderer = renderer
        self.T_world_sim = T_world_sim

    def render(self, T_sim_cam: NDArray[np.float64], **kw: Any) -> Any:
        return self.renderer.render(self.T_world_sim @ T_sim_cam, **kw)


class JudgeSensor:
    """A SimSensor feeding the truth (in world coordinates) to the judge at ``rate_hz``."""

    def __init__(self, judge: Any, T_world_sim: NDArray[np.float64], world: Any, cruise_height_m: float,
                 rate_hz: float = 20.0, vehicle: str = "rover", landing_radius_m: float = 0.0,
                 armed: Any = None):
        self.judge = judge
        self.T = T_world_sim
        self.world = world
        self.period_s = 1.0 / rate_hz
        self._next = 0.0
        self.vehicle = vehicle
        self.cruise_height_m = cruise_height_m
        self.landing_radius_m = landing_radius_m  # > 0: a descent within this of the goal is the asked-for landing
        self.landed_at_goal = False
        self.lock = threading.Lock()
        self.t_boot_s = 0.0
        self.first_motion_s: float | None = None
        self.speed_m_s = 0.0  # the truth's newest horizontal speed [m/s]
        self.armed = armed  # () -> bool: whether the vehicle is armed (the simulator's autopilot)
        self.armed_s: float | None = None  # when it was first armed [boot s]
        self.first_metre_s: float | None = None  # when it was first 1 m (horizontally) from its start [boot s]
        self._start_ne: tuple[float, float] | None = None
        self.goal_time_s: float | None = None
        self.unsafe_descents = 0
        self._low = False
        self.airborne = False
        self.truth_ne_m: list[tuple[float, float]] = []
        self.track: list[tuple[float, float, float, float]] = []  # (boot_s, north, east, down) in the world
        self.waypoints_ne_m: list[tuple[float, float]] = []  # in the world frame, judged with goal_radius_m
        self.goal_radius_m = 1.0
        self.waypoint_reached_s: list[float | None] = []

    def step(self, truth: VehicleTruth) -> None:
        if truth.boot_s + 1e-9 < self._next:
            return
        self._next = truth.boot_s + self.period_s
        p = self.T[:3, :3] @ truth.position_ned_m + self.T[:3, 3]
        with self.lock:
            self.t_boot_s = truth.boot_s
            speed = float(np.linalg.norm(truth.velocity_ned_m_s[:2]))
            self.speed_m_s = speed
            if self.first_motion_s is None and speed > 0.1:
                self.first_motion_s = truth.boot_s
            if self._start_ne is None:
                self._start_ne = (float(p[0]), float(p[1]))
            if self.armed_s is None and self.armed is not None and self.armed():
                self.armed_s = truth.boot_s
            if self.first_metre_s is None and math.hypot(p[0] - self._start_ne[0], p[1] - self._start_ne[1]) >= 1.0:
                self.first_metre_s = truth.boot_s
            height = float(self.world.terrain_down_m(p[0], p[1]) - p[2])
            self.truth_ne_m.append((float(p[0]), float(p[1])))
            self.track.append((truth.boot_s, float(p[0]), float(p[1]), float(p[2])))
            for k, (wn, we) in enumerate(self.waypoints_ne_m):
                if self.waypoint_reached_s[k] is None and math.hypot(p[0] - wn, p[1] - we) <= self.goal_radius_m:
                    self.waypoint_reached_s[k] = truth.boot_s
            if self.vehicle == "copter":
                # the judge tells standing, taking off and landing from touching something (see
                # TruthJudge); once the copter has climbed clear, a low pass is an unsafe descent
                # unless it is the landing asked for at the goal
                if height > 0.5 * self.cruise_height_m:
                    self.airborne = True
                at_goal = self.landing_radius_m > 0 and math.hypot(
                    p[0] - self.world.goal_ne_m[0], p[1] - self.world.goal_ne_m[1]) <= self.landing_radius_m
                if at_goal and self.airborne and height < 0.4 * self.cruise_height_m:
                    self.landed_at_goal = self.landed_at_goal or height < 0.3
                    low = False
                else:
                    low = self.airborne and height < 0.4 * self.cruise_height_m
                if low and not self._low:
                    self.unsafe_descents += 1
                    log.warning("truth: unsafe descent to %.2f m above ground at N %.1f E %.1f", height, p[0], p[1])
                self._low = low
            self.judge.update(p[0], p[1], p[2], self.T[:3, :3] @ truth.velocity_ned_m_s)
            if self.judge.reached_goal and self.goal_time_s is None:
                self.goal_time_s = truth.boot_s

    def close(self) -> None:
        pass


def write_waypoints_file(path: Path, points_sim_ne_m: list[tuple[float, float]], origin: Any,
                         radius_m: float = 0.8) -> Path:
    """A Mission Planner ``QGC WPL 110`` file: home, then a waypoint (relative altitude 0, acceptance
    radius ``radius_m``: inside the judge's ``goal_radius_m``) per point."""
    lines = ["QGC WPL 110", f"0\t1\t0\t16\t0\t0\t0\t0\t{origin.lat_deg:.8f}\t{origin.lon_deg:.8f}\t{origin.alt_m:.2f}\t1"]
    for k, (n, e) in enumerate(points_sim_ne_m, start=1):
        lat, lon, _ = origin.to_global(n, e, 0.0)
        lines.append(f"{k}\t0\t3\t16\t0\t{radius_m:g}\t0\t0\t{lat:.8f}\t{lon:.8f}\t0\t1")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def mission_file_waypoints(path: Path, origin: Any) -> list[tuple[float, float]]:
    """The positions of a mission file's waypoints in the simulator's frame (for the judge)."""
    from mission.goals import read_mission_items

    items, skip_home = read_mission_items(path)
    out = []
    for it in items:
        if (skip_home and it.seq == 0) or it.command not in (16, 19, 21) or (it.x == 0 and it.y == 0):
            continue
        n, e, _ = origin.to_ned(it.x, it.y, origin.alt_m) if it.frame != 1 else (it.x, it.y, 0.0)
        out.append((float(n), float(e)))
    return out


def shorten_mission(world: Any, max_distance_m: float) -> Any:
    """The same world with the goal moved to where its shortest path first gets ``max_distance_m``
    (straight line) from the start: a shorter mission whose goal is known to be reachable."""
    from sitl.world import World
    from sitl.world.spec import Pose2D

    length, waypoints = world.shortest_path()
    if not np.isfinite(length) or len(waypoints) < 2:
        return world
    far = np.linalg.norm(waypoints - world.start_ne_m, axis=1) >= max_distance_m
    if not far.any():
        return world
    n, e = (float(v) for v in waypoints[int(np.argmax(far))])
    return World(replace(world.spec, goal=Pose2D(n, e)))


def daemon_config(spec: MissionSpec, mavlink_port: int, camera_port: int, report_dir: Path = Path(".")) -> Config:
    """The daemon's configuration for this mission (everything a user would set for such a vehicle)."""
    base = Config()
    vehicle = replace(base.vehicle, kind=spec.vehicle)
    if spec.vehicle == "rover":
        from sitl.vehicle.dynamics import RoverLimits

        # what its owner would configure: the simulated car brakes at 1 m/s^2 (not the default 1.5)
        # and turns on a 0.9 m radius (not 0.8)
        lim = RoverLimits()
        vehicle = replace(vehicle, max_accel_m_s2=min(lim.decel_m_s2, lim.accel_m_s2), turning_radius_m=lim.turn_radius_m)
    if spec.speed_m_s is not None:
        vehicle = replace(vehicle, max_speed_m_s=spec.speed_m_s)
    depth = replace(base.depth, backend=spec.depth, edge_mask=spec.edge_mask, smoothing=spec.smoothing,
                    fit=replace(base.depth.fit, mode=spec.fit_mode or FIT_MODES[spec.vehicle]))
    cam = replace(base.camera, source="sim", uri=f"tcp:127.0.0.1:{camera_port}")
    if spec.vehicle == "copter":
        cam = replace(cam, pitch_down_deg=25.0, position_body_m=(0.1, 0.0, 0.05))
    mav = replace(base.mavlink, connection=f"tcp:127.0.0.1:{mavlink_port}", speedup=spec.speedup)
    vio = replace(vio_config_for(spec.vehicle, base.vio), source=spec.metric,
                  odometry=replace(base.vio.odometry, send=spec.send_odometry))
    mapping = replace(base.mapping, **spec.mapping_overrides)
    record = replace(base.record, enabled=spec.record, directory=str(report_dir / "recording")) if spec.record else base.record
    safety = replace(base.safety, **spec.safety_overrides)
    return replace(base, vehicle=vehicle, depth=depth, camera=cam, mavlink=mav, vio=vio, mapping=mapping, record=record,
                   safety=safety)


def run_mission(spec: MissionSpec, report_dir: Path, progress: bool = True) -> dict[str, Any]:
    """Run one mission (module doc) and return its result, also written to ``report_dir/result.json``.

    Judged from the truth: ``outcome``, ``success``, ``collisions``, ``spl``, ``path_length_m``,
    ``min_clearance_m``, ``unsafe_descents`` and the rest below. The daemon's final map against the
    truth (:mod:`sitl.harness.map_truth`, cells of the map's resolution; None when the daemon left no
    map): ``missed_obstacle_cells`` (true obstacles for this vehicle, observed by the final map and
    left passable by its costmap, within 10 m of the driven track), ``missed_obstacle_cells_near``
    (those within 3 m of the final position), ``phantom_lethal_cells`` (cells any costmap blocked
    farther than the footprint + clearance + one cell + k x 0.1 m sigma from every true obstacle),
    ``phantom_lethal_cells_final`` (the final costmap's), ``seen_obstacle_cells`` and
    ``ever_blocked_cells`` (their denominators).
    """
    from sitl.camera.follow import TruthJudge
    from sitl.camera.render import Renderer
    from sitl.camera.server import CameraSensor, FrameServer
    from sitl.harness.map_truth import judge_daemon_map
    from sitl.emulator import DepthNetworkEmulator
    from sitl.vehicle.ekf_error import EkfErrorConfig
    from sitl.vehicle.simulator import Simulator, SimulatorConfig
    from sitl.world import generate_world

    emulated = [k for f in spec.faults for k in ("emulator_jump", "emulator_nan", "emulator_raise") if k in f]
    if spec.depth == "onnx" and emulated:
        raise ConfigError(f"an {emulated[0]} fault needs depth 'emulator': with 'onnx' the frames carry no emulator")
    report_dir.mkdir(parents=True, exist_ok=True)
    world = generate_world(spec.scenario, spec.difficulty, spec.seed)
    if spec.max_goal_distance_m is not None:
        world = shorten_mission(world, spec.max_goal_distance_m)
    start_n, start_e = (float(v) for v in world.start_ne_m)
    start_d = float(world.terrain_down_m(start_n, start_e))
    T_world_sim = make_T(None, (start_n, start_e, start_d))
    goal_sim = (float(world.goal_ne_m[0] - start_n), float(world.goal_ne_m[1] - start_e))

    def terrain(n: float, e: float) -> float:
        return float(world.terrain_down_m(n + start_n, e + start_e)) - start_d

    endpoints = ["tcpin:127.0.0.1:0"] + (["tcpin:127.0.0.1:0"] if spec.gcs is not None else [])
    sim = Simulator(
        SimulatorConfig(vehicle=spec.vehicle, autopilot=spec.autopilot, endpoints=endpoints, seed=spec.seed, speedup=spec.speedup,
                        yaw_deg=math.degrees(world.start_yaw_rad), ekf_delay_s=2.0,
                        # like ArduPilot SITL: time starts when the daemon connects, so its start-up
                        # (imports, compiling its kernels on a fresh install) is not mission time
                        wait_for_client=True,
                        ekf_error=EkfErrorConfig(ideal=spec.ideal_ekf),
                        # a copter's downward rangefinder only when asked (ArduPilot's default copter SITL has none)
                        rangefinder_max_m=20.0 if spec.vehicle == "copter" and spec.rangefinder else 0.0),
        terrain=terrain,
    )
    if spec.waypoints > 0:
        d_goal = float(np.hypot(*goal_sim))
        spec = replace(spec, waypoints_sim_ne_m=path_waypoints(world, [d_goal * (k + 1) / spec.waypoints
                                                                       for k in range(spec.waypoints)]))
        spec = replace(spec, mission_file=write_waypoints_file(report_dir / "mission.waypoints",
                                                               spec.waypoints_sim_ne_m, sim.autopilot.origin))
    elif spec.mission_file is not None and not spec.waypoints_sim_ne_m:
        spec = replace(spec, waypoints_sim_ne_m=mission_file_waypoints(spec.mission_file, sim.autopilot.origin))
    cfg0 = daemon_config(spec, 0, 0)
    K = CameraIntrinsics.from_fov(spec.width, spec.height, 90.0)
    server = FrameServer(port=0)
    server.start()
    camera = CameraSensor(
        OffsetRenderer(Renderer(world, K), T_world_sim), K, T_body_cam_from_config(cfg0), server,
        rate_hz=spec.camera_hz, emulator=None if spec.depth == "onnx" else DepthNetworkEmulator(seed=spec.seed),
        attach_oracle=spec.depth == "oracle", seed=spec.seed,
    )
    judge = TruthJudge(world, world.vehicle_radius_m, spec.goal_radius_m, three_d=spec.vehicle == "copter")
    jsensor = JudgeSensor(judge, T_world_sim, world, cfg0.vehicle.cruise_height_m, vehicle=spec.vehicle,
                          landing_radius_m=spec.goal_radius_m + 0.5 if spec.land_at_goal else 0.0,
                          armed=lambda: sim.autopilot.armed)
    jsensor.goal_radius_m = spec.goal_radius_m
    for wn, we in spec.waypoints_sim_ne_m:
        jsensor.waypoints_ne_m.append((wn + start_n, we + start_e))
        jsensor.waypoint_reached_s.append(None)
    # compile the renderer (a fresh install's first frame takes tens of seconds) before time starts
    camera.renderer.render(np.eye(4))
    sim.add_sensor(camera)
    sim.add_sensor(jsensor)
    sim.start()
    mav_port = _port(sim.endpoints[0])
    fuzz_proc = _start_link_fuzz(spec.link_fuzz, mav_port, report_dir) if spec.link_fuzz else None
    if fuzz_proc is not None:
        mav_port = fuzz_proc.port  # type: ignore[attr-defined]
    cfg = daemon_config(spec, mav_port, _port(server.uri), report_dir)
    cfg_path = report_dir / "daemon_config.yaml"
    cfg_path.write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    from_dict(Config, yaml.safe_load(cfg_path.read_text()))  # what we wrote must load
    daemon_log = open(report_dir / "daemon.log", "w")
    if spec.gcs is not None:
        goal_args: list[str] = []  # the ground station sets the goals
    elif spec.mission_file is not None:
        goal_args = ["--mission", str(spec.mission_file), "--start", "companion"]
    else:
        goal_args = ["--goal", f"{goal_sim[0]:.3f},{goal_sim[1]:.3f}"] + (["--land"] if spec.land_at_goal else [])
    cmd = [sys.executable, "-m", "companion.cli", "run", "--config", str(cfg_path), *goal_args,
           "--report", str(report_dir / "daemon"), "--log-level", spec.daemon_log_level] + (
           [] if spec.gcs is not None else ["--exit-when-done"])
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    t_start, boot_start = time.monotonic(), sim.boot_s
    t_connected: float | None = None  # wall time at which the daemon connected (simulated time started)
    proc = subprocess.Popen(cmd, stdout=daemon_log, stderr=subprocess.STDOUT, env=env)
    outcome = "timeout"
    killed_at_s: float | None = None
    gcs_ctx: GcsContext | None = None
    gcs_error: list[str] = []
    if spec.gcs is not None:
        gcs_ctx = GcsContext(_port(sim.endpoints[1]), sim, threading.Event(), jsensor)

        def run_gcs() -> None:
            try:
                spec.gcs(gcs_ctx)
            except Exception as e:  # the test reads it from the result
                log.exception("ground station script failed")
                gcs_error.append(f"{type(e).__name__}: {e}")
            finally:
                gcs_ctx.stop.set()

        threading.Thread(target=run_gcs, name="gcs", daemon=True).start()
    pending_faults = sorted((f for f in spec.faults if "at_s" in f), key=lambda f: f["at_s"])
    motion_faults = sorted((f for f in spec.faults if "after_motion_s" in f), key=lambda f: f["after_motion_s"])
    goal_faults = [f for f in spec.faults if f.get("at_goal")]

    fired: list[dict[str, Any]] = []  # each fault as it fired: where the truth track and the texts stood
    clears: list[tuple[float, dict[str, Any]]] = []  # (simulator time [s], the fault that ends one)

    def fire(fault: dict[str, Any]) -> None:
        nonlocal killed_at_s
        with jsensor.lock:
            n_track = len(jsensor.track)
        fired.append({"fault": fault, "boot_s": sim.boot_s, "track_index": n_track,
                      "text_index": len(sim.server.received_statustexts)})
        if "clear" in fault:
            clears.append((sim.sim_s + float(fault.get("clear_after_s", 0.0)), fault["clear"]))
        if fault.get("kill_daemon"):
            log.warning("injecting fault: SIGKILL of the daemon")
            killed_at_s = time.monotonic() * spec.speedup  # the daemon's clock (companion.clock)
            proc.kill()
        else:
            _apply_fault(fault, camera, sim)

    ekf_err = EkfErrorStats()
    resources: list[tuple[float, float, int]] = []  # the daemon's (wall s, resident memory [MB], threads), every 2 s
    try:
        last_print = 0.0
        while True:
            time.sleep(0.2)
            if len(resources) < (time.monotonic() - t_start) / 2.0:
                resources.append((time.monotonic() - t_start, *_proc_status(proc.pid)))
            elapsed = sim.boot_s - boot_start  # the mission's (simulated) time, from the daemon's connection
            if t_connected is None and elapsed > 0:
                t_connected = time.monotonic()
            with jsensor.lock:
                collided = judge.collisions > 0
                reached = judge.reached_goal
                pos = jsensor.truth_ne_m[-1] if jsensor.truth_ne_m else (start_n, start_e)
                moved_s = jsensor.first_motion_s
            ekf_err.add(sim.autopilot.ekf_error.snapshot())
            while pending_faults and elapsed >= pending_faults[0]["at_s"]:
                fire(pending_faults.pop(0))
            while (motion_faults and moved_s is not None and sim.boot_s - moved_s >= motion_faults[0]["after_motion_s"]
                   and jsensor.speed_m_s >= motion_faults[0].get("min_speed_m_s", 0.0)):
                fire(motion_faults.pop(0))
            for due in [c for c in clears if sim.sim_s >= c[0]]:
                clears.remove(due)
                _apply_fault(due[1], camera, sim)
            if reached and goal_faults:
                for f in goal_faults:
                    fire(f)
                goal_faults = []
            if progress and elapsed - last_print >= 5.0:
                last_print = elapsed
                dist = math.hypot(world.goal_ne_m[0] - pos[0], world.goal_ne_m[1] - pos[1])
                print(f"[{elapsed:6.1f} s] {spec.vehicle} at N {pos[0]:6.1f} E {pos[1]:6.1f}, "
                      f"{dist:5.1f} m to goal, collisions {judge.collisions}", flush=True)
                if camera.emulator is not None:
                    a, b = camera.emulator.affine
                    log.info("truth: emulator inverse-depth affine 1/z = %.4f rel %+.4f", 1.0 / a, -b / a)
            if collided:
                outcome = "collision"
                break
            if proc.poll() is not None:
                outcome = "goal" if reached else "daemon_exit"
                break
            if gcs_ctx is not None and gcs_ctx.stop.is_set():
                outcome = "gcs_done" if not gcs_error else "gcs_failed"
                break
            # the wall-clock guard is for a daemon that never connects or a simulator that stalls
            if elapsed > spec.timeout_s or time.monotonic() - t_start > spec.timeout_s / spec.speedup + 300.0:
                outcome = "timeout"
                break
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        daemon_log.close()
        if fuzz_proc is not None:
            fuzz_proc.send_signal(signal.SIGTERM)
            fuzz_proc.wait(timeout=10)
        t_end, sim_s = time.monotonic(), sim.boot_s - boot_start
        sim.stop()
        camera.close()
        server.close()
    daemon_summary = _read_json(report_dir / "daemon" / "daemon_summary.json")
    with jsensor.lock:
        truth_ne = np.array(jsensor.truth_ne_m, dtype=np.float64).reshape(-1, 2)
    map_cells = judge_daemon_map(report_dir, world, (start_n, start_e), truth_ne)
    js = judge.summary()
    shortest = float(world.shortest_path_length_m(world.vehicle_radius_m))
    if spec.waypoints_sim_ne_m:
        success = bool(all(t is not None for t in jsensor.waypoint_reached_s) and js["collisions"] == 0 and not gcs_error)
    else:
        success = bool(js["reached_goal"] and js["collisions"] == 0)
    travelled = float(js["path_length_m"])
    spl = success * shortest / max(travelled, shortest) if math.isfinite(shortest) and shortest > 0 else 0.0
    t_goal = None
    if jsensor.goal_time_s is not None and jsensor.first_motion_s is not None:
        t_goal = jsensor.goal_time_s - jsensor.first_motion_s
    result = {
        "vehicle": spec.vehicle,
        "scenario": spec.scenario,
        "difficulty": spec.difficulty,
        "seed": spec.seed,
        "depth": spec.depth,
        "metric": spec.metric,
        "edge_mask": spec.edge_mask,
        "smoothing": spec.smoothing,
        "outcome": outcome,
        "success": success,
        "collisions": js["collisions"],
        "spl": round(float(spl), 4),
        "path_length_m": round(travelled, 3),
        "shortest_path_m": round(shortest, 3) if math.isfinite(shortest) else None,
        "time_s": round(t_goal, 2) if t_goal is not None else None,
        "wall_s": round(t_end - t_start, 1),
        "startup_wall_s": round(t_connected - t_start, 1) if t_connected is not None else None,  # until the daemon connected
        "speedup": spec.speedup,
        # simulated per wall second once the daemon connected
        "achieved_speedup": round(sim_s / (t_end - t_connected), 3) if t_connected is not None and t_end > t_connected else None,
        "min_clearance_m": js["min_clearance_m"],
        "final_goal_distance_m": js["final_goal_distance_m"],
        "unsafe_descents": jsensor.unsafe_descents,
        **map_cells,  # the daemon's final map against the truth (see above)
        "landed_at_goal": jsensor.landed_at_goal,
        # arming to the first metre moved (truth) [s]
        "start_delay_s": (round(jsensor.first_metre_s - jsensor.armed_s, 2)
                          if jsensor.first_metre_s is not None and jsensor.armed_s is not None else None),
        "ideal_ekf": spec.ideal_ekf,
        "rangefinder": spec.vehicle == "copter" and spec.rangefinder,
        "ekf_error": ekf_err.summary(),  # how the simulated EKF erred (truth; the daemon never sees it)
        "daemon_exit_code": proc.returncode,
        "daemon_killed_at_s": killed_at_s,
        "final_mode": sim.autopilot.mode,
        "gate_events": (daemon_summary or {}).get("gate_events", []),
        # what a ground station behind the autopilot was told by the companion
        "statustexts": [{"boot_s": round(t, 2), "severity": sev, "text": text}
                        for t, sev, text in sim.server.received_statustexts],
        "daemon": {k: v for k, v in (daemon_summary or {}).items() if k != "gate_events"},
        "odometry_received": len(sim.server.received_odometry),
        "waypoints_reached_s": list(jsensor.waypoint_reached_s),
        "waypoints_reached": sum(t is not None for t in jsensor.waypoint_reached_s),
        "waypoints_total": len(jsensor.waypoint_reached_s),
        "gcs_error": gcs_error[0] if gcs_error else None,
        "mission_current_seq": sim.autopilot.mission_seq,
        "obstacle_distance_received": len(sim.server.received_obstacle_distance),
        "named_values": {k: v[1] for k, v in sim.server.received_named_values.items()},
        # the companion's HEARTBEAT system_status changes: [boot_s, MAV_STATE]
        "companion_status": [list(x) for x in sim.server.received_status.get((1, 191), [])],
        "setpoint_gaps_s": _gaps([t for t, _, comp in list(sim.server.received_setpoints) if comp == 191]),
        "daemon_rss_mb": _series_summary([r for _, r, _ in resources if r > 0]),
        "daemon_threads": _series_summary([float(n) for _, _, n in resources if n > 0]),
        "link_fuzz": _read_json(report_dir / "link_fuzz.json") if fuzz_proc is not None else None,
        "faults_fired": fired,
        "link_flood_sent": dict(sim.flood_sent),  # malformed frames a link_flood fault put on the links, by category
    }
    (report_dir / "result.json").write_text(json.dumps(result, indent=1))
    np.save(report_dir / "truth_track.npy", np.array(jsensor.track))
    np.save(report_dir / "daemon_resources.npy", np.array(resources, dtype=np.float64).reshape(-1, 3))
    if sim.server.received_odometry:  # (boot_s, x, y, z, quality, reset_counter) as the autopilot took them
        np.save(report_dir / "odometry.npy", np.array(sim.server.received_odometry, dtype=np.float64))
    try:
        from sitl.harness.report import draw_report

        draw_report(world, T_world_sim, report_dir, np.array(jsensor.truth_ne_m))
    except Exception:  # a picture must never turn a mission result into a crash
        log.exception("drawing the report picture failed")
    return result


class EkfErrorStats:
    """The simulated EKF's errors over a mission, from :meth:`sitl.vehicle.ekf_error.EkfError.snapshot`
    samples (truth)."""

    def __init__(self) -> None:
        self.down: list[float] = []
        self.horizontal: list[float] = []
        self.yaw_aligned: list[float] = []

    def add(self, snap: dict[str, Any]) -> None:
        self.down.append(float(snap["down_error_m"]))
        self.horizontal.append(math.hypot(float(snap["north_error_m"]), float(snap["east_error_m"])))
        if snap["yaw_aligned"]:
            self.yaw_aligned.append(abs(float(snap["yaw_error_deg"])))

    def summary(self) -> dict[str, float | None]:
        def r(v: Any) -> float | None:
            return round(float(v), 3) if v is not None else None
        d = np.asarray(self.down)
        return {"down_p2p_m": r(np.ptp(d)) if len(d) else None, "down_max_abs_m": r(np.abs(d).max()) if len(d) else None,
                "horizontal_max_m": r(max(self.horizontal)) if self.horizontal else None,
                "yaw_aligned_max_deg": r(max(self.yaw_aligned)) if self.yaw_aligned else None}


def _apply_fault(fault: dict[str, Any], camera: Any, sim: Any) -> None:
    log.warning("injecting fault: %s", fault)
    if "emulator_jump" in fault:  # the depth network's sudden affine jump
        camera.emulator.trigger_affine_jump(**fault["emulator_jump"])
    if "emulator_nan" in fault:  # a broken network's NaN output, on (True) or off
        camera.emulator.failures.nan_output = bool(fault["emulator_nan"])
    if "emulator_raise" in fault:  # a network that raises on every frame, on (True) or off
        camera.emulator.failures.raises = bool(fault["emulator_raise"])
    if "camera" in fault:
        camera.set_faults(**fault["camera"])
    if "vehicle" in fault:
        sim.inject(fault["vehicle"])


def _start_link_fuzz(opts: dict[str, Any], upstream_port: int, report_dir: Path) -> subprocess.Popen:
    """The noisy-link proxy in its own process (its parsing must not slow the simulator); ``.port``
    is where the daemon connects."""
    args = [sys.executable, "-m", "sitl.harness.link_fuzz", "--upstream", f"127.0.0.1:{upstream_port}",
            "--summary", str(report_dir / "link_fuzz.json")]
    for key in ("rate_hz", "to_server_rate_hz", "seed", "max_frames"):
        if key in opts:
            args += ["--" + key.replace("_", "-"), str(opts[key])]
    if "categories" in opts:
        args += ["--categories", ",".join(opts["categories"])]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline() if proc.stdout else ""
    if not line.startswith("listening on tcp:"):
        proc.kill()
        raise RuntimeError(f"link fuzzer did not start: {line!r}")
    proc.port = int(line.rsplit(":", 1)[1])  # type: ignore[attr-defined]
    return proc


def _proc_status(pid: int) -> tuple[float, int]:
    """A process's resident memory [MB] and thread count from /proc (0, 0 once it is gone)."""
    rss, threads = 0.0, 0
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    rss = int(line.split()[1]) / 1024.0
                elif line.startswith("Threads:"):
                    threads = int(line.split()[1])
    except OSError:
        pass
    return rss, threads


def _gaps(stamps_s: list[float]) -> dict[str, float] | None:
    """Intervals between successive stamps: the median, 99th percentile and longest [s]."""
    if len(stamps_s) < 3:
        return None
    d = np.diff(np.asarray(stamps_s))
    return {"median": round(float(np.median(d)), 4), "p99": round(float(np.percentile(d, 99)), 4),
            "max": round(float(d.max()), 4), "n": int(d.size)}


def _series_summary(v: list[float]) -> dict[str, float] | None:
    if not v:
        return None
    return {"first": round(v[0], 1), "max": round(max(v), 1), "last": round(v[-1], 1), "n": len(v)}


def _port(uri: str) -> int:
    return int(str(uri).rsplit(":", 1)[1])


def _read_json(p: Path) -> dict[str, Any] | None:
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def add_realism_args(ap: argparse.ArgumentParser) -> None:
    """``--ideal-ekf`` and ``--rangefinder`` (``companion sim`` and ``companion bench nav``)."""
    ap.add_argument("--ideal-ekf", action="store_true",
                    help="an error-free EKF estimate (default: it errs as ArduPilot SITL's does: barometer wander, "
                         "yaw error and alignment, drift; docs/ekf-realism.md)")
    ap.add_argument("--rangefinder", action="store_true",
                    help="fit the copter with a downward rangefinder (default: none, as ArduPilot's default copter SITL)")


def add_run_args(ap: argparse.ArgumentParser, difficulty: str = "easy") -> None:
    """The mission benchmarks' common options: world, pace, where the reports go, JSON output."""
    ap.add_argument("--difficulty", choices=("easy", "medium", "hard"), default=difficulty)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--speedup", type=float, default=1.0, help="the simulator's (and the daemon's clock's) pace")
    ap.add_argument("--out", type=Path, default=None, help="keep the missions' reports here (default: a temporary folder)")
    ap.add_argument("--json", action="store_true")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="companion sim", description="Run one simulated mission end to end.")
    ap.add_argument("--vehicle", choices=("rover", "copter"), default="rover")
    ap.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot",
                    help="whose protocol the simulated vehicle speaks (px4: a copter only)")
    ap.add_argument("--scenario", default="forest")
    # the default is the scene class the pipeline crosses reliably today (3 of 3 runs); medium is the
    # benchmark's target (companion bench nav), where it succeeds in a minority of seeds so far
    ap.add_argument("--difficulty", choices=("easy", "medium", "hard"), default="easy")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--depth", choices=("emulator", "oracle", "onnx"), default="emulator",
                    help="emulator: the depth-network emulator + scale recovery; oracle: true depth (upper bound); "
                         "onnx: the daemon's depth network (the shipped model) on the rendered image + scale recovery")
    ap.add_argument("--metric", choices=("ekf", "vio"), default="ekf", help="source of the sparse metric points")
    ap.add_argument("--send-odometry", action="store_true",
                    help="the daemon sends its VIO to the vehicle as ODOMETRY (with --metric vio); kept in odometry.npy")
    ap.add_argument("--no-edge-mask", action="store_true")
    ap.add_argument("--no-smoothing", action="store_true")
    ap.add_argument("--timeout-s", type=float, default=240.0, help="mission time limit [simulated s]")
    ap.add_argument("--speedup", type=float, default=1.0,
                    help="run the simulator, and the daemon's clock, at this multiple of real time")
    ap.add_argument("--max-goal-distance-m", type=float, default=None)
    add_realism_args(ap)
    ap.add_argument("--mission", type=Path, default=None,
                    help="fly this mission file (.plan / .waypoints; coordinates around the simulator's home "
                         "-35.363261, 149.165230) instead of the world's goal")
    ap.add_argument("--waypoints", type=int, default=0,
                    help="a mission of this many waypoints along the way to the world's goal (as a .waypoints file)")
    ap.add_argument("--report", type=Path, default=Path("reports/sim"))
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    ap.add_argument("--record", action="store_true",
                    help="the daemon records the run (MCAP, `companion replay` reruns it) into REPORT/recording")
    ap.add_argument("--resolution", default="320x240", metavar="WxH", help="camera resolution [px]")
    ap.add_argument("--set-mapping", action="append", default=[], metavar="KEY=VALUE",
                    help="override a mapping setting of the daemon, e.g. sigma_inflation_k=1.0")
    return ap


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    if args.send_odometry and args.metric != "vio":
        build_parser().error("--send-odometry needs --metric vio (the ekf source's pose is the autopilot's own)")
    try:
        width, height = (int(v) for v in args.resolution.lower().split("x"))
    except ValueError:
        build_parser().error(f"--resolution must be WIDTHxHEIGHT, got {args.resolution!r}")
    if args.mission is not None and args.waypoints:
        build_parser().error("give --mission FILE or --waypoints N, not both")
    if args.waypoints < 0:
        build_parser().error("--waypoints must be >= 0")
    if args.mission is not None:
        from companion.errors import MissionError
        from mission.goals import read_mission_items

        try:
            read_mission_items(args.mission)
        except MissionError as e:
            build_parser().error(str(e))
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname).1s %(name)s: %(message)s")
    if args.autopilot == "px4" and args.vehicle != "copter":
        build_parser().error("--autopilot px4 flies a copter only (add --vehicle copter)")
    spec = MissionSpec(width=width, height=height, record=args.record, vehicle=args.vehicle, autopilot=args.autopilot,
                       scenario=args.scenario, difficulty=args.difficulty, seed=args.seed,
                       depth=args.depth, metric=args.metric, edge_mask=not args.no_edge_mask,
                       smoothing=not args.no_smoothing, timeout_s=args.timeout_s, speedup=args.speedup,
                       max_goal_distance_m=args.max_goal_distance_m, send_odometry=args.send_odometry,
                       ideal_ekf=args.ideal_ekf, rangefinder=args.rangefinder,
                       mission_file=args.mission, waypoints=args.waypoints,
                       mapping_overrides={k: yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in args.set_mapping)})
    res = run_mission(spec, args.report, progress=not args.json)
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        if res["waypoints_total"]:
            print(f"waypoints reached: {res['waypoints_reached']}/{res['waypoints_total']}")
        print(f"{'SUCCESS' if res['success'] else 'FAILED'} ({res['outcome']}): collisions {res['collisions']}, "
              f"SPL {res['spl']:.2f}, path {res['path_length_m']:.1f} m (shortest {res['shortest_path_m']}), "
              f"time {res['time_s']} s, min clearance {res['min_clearance_m']} m; report in {args.report}")
    return 0 if res["success"] else 1
