"""``companion bench pipeline``: per-stage milliseconds of mapping and planning at 640x480.

Stages timed on one core: cloud (depth -> world points), ground (binning + ground split + hidden
ground), map (fusion into the rolling elevation map), costmap (traversability + inflation), plan
(A* + smoothing + turning check) and setpoint (carrot + speed limit). The scene is the simulator's
rendered forest when ``sitl.world`` / ``sitl.camera.render`` are importable, else an analytic
scene (sloped ground, boxes and a ditch) ray-cast here. ``latency_ms`` is the camera-to-setpoint
processing latency of a frame through the daemon's stage code (:func:`measure_latency`), with the
depth-network emulator and with a Depth Anything V2 Small-shaped network on the CPU.
``--depth-path`` instead times the per-frame depth path stage by stage (prior, edge mask, fit,
filter, metric depth + sigma, cloud) with its accuracy per range band (:func:`depth_path_benchmark`).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import statistics
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.geometry import R_body_cam_forward, R_from_euler, make_T
from companion.run_stats import json_text
from companion.types import CameraIntrinsics, DepthMap, SparsePoints
from companion.vehicle import VehicleConfig as VehicleConfigDefaults

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------
# analytic scene (ray-cast, exact): sloped ground plane, axis-aligned boxes, rectangular ditches
# --------------------------------------------------------------------------------------------
@dataclass
class AnalyticScene:
    """Ground elevation ``z0 + slope_n * north + slope_e * east`` [m] (elevation = -down).

    ``boxes``: (north_min, north_max, east_min, east_max, height_m) standing on the ground (their base
    sits 1 m below the ground so a sloped ground meets them). ``ditches``: (north_min, north_max,
    east_min, east_max, depth_m) pits with vertical walls and a flat floor ``depth_m`` below the ground
    level at their centre (flat ground recommended). Depth sigma = ``sigma0_m + sigma_k * z^2``.
    """

    z0_m: float = 0.0
    slope_n: float = 0.0
    slope_e: float = 0.0
    boxes: list[tuple[float, float, float, float, float]] = field(default_factory=list)
    ditches: list[tuple[float, float, float, float, float]] = field(default_factory=list)
    # (north_min, north_max, east_min, east_max, bottom_m, top_m): slabs floating above the ground (canopies)
    overhangs: list[tuple[float, float, float, float, float, float]] = field(default_factory=list)
    sigma0_m: float = 0.02
    sigma_k: float = 0.005
    max_range_m: float = 30.0

    def ground_elev(self, north_m: NDArray | float, east_m: NDArray | float) -> NDArray:
        return self.z0_m + self.slope_n * np.asarray(north_m) + self.slope_e * np.asarray(east_m)

    def raycast(self, o: NDArray, d: NDArray) -> NDArray[np.float64]:
        """Ray length ``t`` [m] to the first hit for origin ``o`` [3] and directions ``d`` [N, 3] (NED); inf = none."""
        on, oe, od = o
        dn, de, dd = d[:, 0], d[:, 1], d[:, 2]
        a, b, c = self.slope_n, self.slope_e, self.z0_m
        with np.errstate(divide="ignore", invalid="ignore"):
            den = -dd - a * dn - b * de
            t = (a * on + b * oe + c + od) / den
        t = np.where((t > 0) & np.isfinite(t), t, np.inf)
        for n0, n1, e0, e1, depth in self.ditches:
            pn, pe = on + t * dn, oe + t * de
            inside = np.isfinite(t) & (pn >= n0) & (pn <= n1) & (pe >= e0) & (pe <= e1)
            if not inside.any():
                continue
            floor = float(self.ground_elev((n0 + n1) / 2, (e0 + e1) / 2)) - depth
            with np.errstate(divide="ignore", invalid="ignore"):
                tf = (floor + od) / -dd
                # exit of the ray from the rectangle in north/east (slab method)
                tn = np.where(dn > 0, (n1 - on) / dn, np.where(dn < 0, (n0 - on) / dn, np.inf))
                te = np.where(de > 0, (e1 - oe) / de, np.where(de < 0, (e0 - oe) / de, np.inf))
            t_exit = np.minimum(tn, te)
            t_new = np.where(tf <= t_exit, tf, t_exit)
            t = np.where(inside, t_new, t)
        solids = []
        for n0, n1, e0, e1, height in self.boxes:
            base = float(self.ground_elev((n0 + n1) / 2, (e0 + e1) / 2)) - 1.0
            top = float(np.max(self.ground_elev(np.array([n0, n1, n0, n1]), np.array([e0, e0, e1, e1])))) + height
            solids.append((n0, n1, e0, e1, base, top))
        for n0, n1, e0, e1, bottom, top in self.overhangs:
            g = float(self.ground_elev((n0 + n1) / 2, (e0 + e1) / 2))
            solids.append((n0, n1, e0, e1, g + bottom, g + top))
        for n0, n1, e0, e1, base, top in solids:
            lo = np.array([n0, e0, -top])
            hi = np.array([n1, e1, -base])
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / d
                t1 = (lo - o) * inv
                t2 = (hi - o) * inv
            tmin = np.nanmax(np.minimum(t1, t2), axis=1)
            tmax = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (tmax >= np.maximum(tmin, 0.0)) & (tmin > 0)
            t = np.where(hit & (tmin < t), tmin, t)
        return t

    def depth_map(self, K: CameraIntrinsics, T_world_cam: NDArray, stamp_s: float = 0.0) -> DepthMap:
        """Exact z-depth of the scene seen by the camera, with the scene's sigma model; NaN beyond range."""
        u = np.arange(K.width, dtype=np.float64) - K.cx
        v = np.arange(K.height, dtype=np.float64) - K.cy
        rays_cam = np.stack(np.broadcast_arrays(u[None, :] / K.fx, v[:, None] / K.fy, 1.0), axis=-1).reshape(-1, 3)
        R = T_world_cam[:3, :3]
        d_world = rays_cam @ R.T
        norm = np.linalg.norm(d_world, axis=1, keepdims=True)
        t = self.raycast(T_world_cam[:3, 3], d_world / norm)
        z = (t / norm[:, 0]).reshape(K.height, K.width)  # ray length -> z-depth (rays have unit z)
        valid = np.isfinite(z) & (z <= self.max_range_m)
        depth = np.where(valid, z, np.nan).astype(np.float32)
        sigma = np.where(valid, self.sigma0_m + self.sigma_k * z * z, np.nan).astype(np.float32)
        return DepthMap(stamp_s, depth, sigma, valid, K, T_world_cam, "analytic")


def camera_pose(north_m: float, east_m: float, height_m: float, yaw_rad: float = 0.0,
                pitch_down_rad: float = math.radians(15.0), ground_elev_m: float = 0.0) -> NDArray[np.float64]:
    """``T_world_cam`` of a forward camera ``height_m`` above ``ground_elev_m``, looking along ``yaw_rad``."""
    T_world_body = make_T(R_from_euler(0.0, 0.0, yaw_rad), [north_m, east_m, -(ground_elev_m + height_m)])
    T_body_cam = make_T(R_body_cam_forward(pitch_down_rad))
    return T_world_body @ T_body_cam


# --------------------------------------------------------------------------------------------
# the benchmark
# --------------------------------------------------------------------------------------------
STAGES = ("cloud", "ground", "map", "costmap", "plan", "setpoint")
MAPPING_STAGES = ("cloud", "ground", "map", "costmap", "plan")  # the <= 8 ms budget of the issue


@dataclass
class PipelineBenchResult:
    """Per-stage milliseconds of mapping and planning (median / p90 over the timed frames)."""

    scene: str
    vehicle: str
    width: int
    height: int
    frames: int
    stages_ms: dict[str, dict[str, float]]
    total_ms: dict[str, float]
    points_per_frame: float
    path_found_fraction: float
    stages_cpu_ms: dict[str, dict[str, float]] = field(default_factory=dict)  # thread CPU time, immune to load

    def to_dict(self) -> dict[str, object]:
        return {
            "scene": self.scene, "vehicle": self.vehicle, "resolution": f"{self.width}x{self.height}",
            "frames": self.frames, "stages_ms": self.stages_ms, "stages_cpu_ms": self.stages_cpu_ms,
            "total_ms": self.total_ms,
            "mapping_plan_total_ms": self.total_ms.get("mapping_plan_median"),
            "points_per_frame": self.points_per_frame, "path_found_fraction": self.path_found_fraction,
        }


def _sigma_model(depth_m: NDArray, sigma0_m: float = 0.02, k: float = 0.005) -> NDArray[np.float32]:
    return (sigma0_m + k * depth_m * depth_m).astype(np.float32)


def _along_path(wp: NDArray, s_m: float) -> tuple[NDArray, float]:
    """North/east and heading [rad] at arc length ``s_m`` along the polyline ``wp`` (clamped short of its end)."""
    seg = np.diff(wp, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*seg.T))])
    s = min(s_m, cum[-1] - 0.1)
    i = int(min(np.searchsorted(cum, s, side="right") - 1, len(seg) - 1))
    p = wp[i] + seg[i] * (s - cum[i]) / max(cum[i + 1] - cum[i], 1e-9)
    return p, math.atan2(seg[i][1], seg[i][0])


def _forest_frames(n_frames: int, seed: int, difficulty: str, K: CameraIntrinsics, kind: str):
    """(poses, depth maps, goal) along the world's shortest path at 0.1 m spacing (rendered depth)."""
    from sitl.camera.render import CameraModel, Renderer
    from sitl.world import generate_world

    world = generate_world("forest", difficulty, seed)
    cam = CameraModel(width=K.width, height=K.height)
    K = cam.intrinsics()
    renderer = Renderer(world, K, max_range_m=30.0)
    length, wp = world.shortest_path(resolution_m=0.2)
    if not math.isfinite(length) or len(wp) < 2:
        raise RuntimeError("forest world has no path")
    T_body_cam = cam.T_body_cam()
    out = []
    for k in range(n_frames):
        p, yaw = _along_path(wp, 2.0 + 0.1 * k)
        ground_down = float(world.terrain_down_m(p[0], p[1]))
        height = 3.0 if kind == "copter" else 0.1
        T_world_body = make_T(R_from_euler(0.0, 0.0, yaw), [p[0], p[1], ground_down - height])
        T = T_world_body @ T_body_cam
        r = renderer.render(T, noise_sigma=0.0)
        d = r.depth_m
        valid = np.isfinite(d) & (d > 0)
        out.append((T_world_body, DepthMap(0.1 * k, np.where(valid, d, np.nan).astype(np.float32),
                                           np.where(valid, _sigma_model(d), np.nan).astype(np.float32), valid, K,
                                           T, "rendered")))
    return out, (float(world.goal_ne_m[0]), float(world.goal_ne_m[1])), K


def _analytic_frames(n_frames: int, K: CameraIntrinsics, kind: str):
    rng = np.random.default_rng(3)
    boxes = []
    for _ in range(40):
        n, e = rng.uniform(3, 30), rng.uniform(-10, 10)
        s = rng.uniform(0.3, 1.0)
        boxes.append((n, n + s, e, e + s, float(rng.uniform(0.3, 2.5))))
    scene = AnalyticScene(slope_n=0.05, boxes=boxes, ditches=[(12.0, 13.0, 2.0, 6.0, 0.8)])
    out = []
    for k in range(n_frames):
        north = 0.1 * k
        height = 3.5 if kind == "copter" else 0.6
        g = float(scene.ground_elev(north, 0.0))
        T_world_body = make_T(np.eye(3), [north, 0.0, -(g + height - 0.5)])
        T = camera_pose(north, 0.0, height, 0.0, math.radians(10.0), g)
        out.append((T_world_body, scene.depth_map(K, T, 0.1 * k)))
    return out, (40.0, 0.0), K


def run_benchmark(frames: int = 40, warmup: int = 5, scene: str = "auto", seed: int = 1, difficulty: str = "medium",
                  vehicle_kind: str = "rover") -> PipelineBenchResult:
    """Time the mapping and planning stages on ``frames`` frames after ``warmup`` untimed ones."""
    import cv2
    import numba

    from companion.errors import PlanningError
    from companion.mapping.config import MappingConfig
    from companion.mapping.costmap import build_costmap
    from companion.mapping.elevation_map import ElevationMap
    from companion.mapping.traversability import assess
    from companion.planning.config import PlanningConfig
    from companion.planning.planner import Planner
    from companion.planning.setpoints import SetpointGenerator, trusted_range_m
    from companion.vehicle import VehicleConfig

    cv2.setNumThreads(1)
    numba.set_num_threads(1)
    K = CameraIntrinsics.from_fov(640, 480, 90.0)
    n_total = frames + warmup
    used = scene
    data = None
    if scene in ("auto", "forest"):
        try:
            data = _forest_frames(n_total, seed, difficulty, K, vehicle_kind)
            used = f"forest-{difficulty}-seed{seed}"
        except ImportError as e:
            if scene == "forest":
                raise
            log.info("renderer not available (%s); using the analytic scene", e)
    if data is None:
        data = _analytic_frames(n_total, K, vehicle_kind)
        used = "analytic"
    seq, goal_ne, K = data
    vehicle = VehicleConfig(kind=vehicle_kind)  # type: ignore[arg-type]
    mcfg, pcfg = MappingConfig(), PlanningConfig()
    T0 = seq[0][0]
    emap = ElevationMap(mcfg, float(T0[0, 3]), float(T0[1, 3]), vehicle)
    planner = Planner(pcfg, vehicle)
    gen = SetpointGenerator(pcfg, vehicle)
    times: dict[str, list[float]] = {s: [] for s in STAGES}
    cpu: dict[str, list[float]] = {s: [] for s in STAGES}
    npts: list[int] = []
    found = 0
    for k, (T_wb, dm) in enumerate(seq):
        pos = (float(T_wb[0, 3]), float(T_wb[1, 3]), float(T_wb[2, 3]))
        t = [time.perf_counter()]
        c = [time.thread_time()]
        cloud = emap.cloud(dm)
        t.append(time.perf_counter())
        c.append(time.thread_time())
        emap.recenter(pos[0], pos[1])
        seg = emap.segment_cloud(cloud)
        t.append(time.perf_counter())
        c.append(time.thread_time())
        emap.fuse(seg, dm.stamp_s)
        t.append(time.perf_counter())
        c.append(time.thread_time())
        trav = assess(emap, vehicle, (pos[0], pos[1]))
        cm = build_costmap(trav, dm.stamp_s, vehicle.footprint_radius_m, pcfg.clearance_m, mcfg.sigma_inflation_k,
                           mcfg.inflation_decay_m, mcfg.inflation_weight, stop_before_hidden=vehicle.kind == "rover")
        t.append(time.perf_counter())
        c.append(time.thread_time())
        try:
            res = planner.plan(cm, pos, goal_ne, dm.stamp_s)
            ok = True
        except PlanningError as e:
            log.debug("frame %d: %s", k, e)
            ok = False
        t.append(time.perf_counter())
        c.append(time.thread_time())
        if ok:
            gen.step(res.path, pos, dm.stamp_s, trusted_range_m(dm, pcfg.trusted_sigma_m))
        t.append(time.perf_counter())
        c.append(time.thread_time())
        if k >= warmup:
            for s, a, b in zip(STAGES, t[:-1], t[1:]):
                times[s].append((b - a) * 1e3)
            for s, a, b in zip(STAGES, c[:-1], c[1:]):
                cpu[s].append((b - a) * 1e3)
            npts.append(len(cloud))
            found += int(ok)

    def stats(v: list[float]) -> dict[str, float]:
        return {"median": round(statistics.median(v), 3), "p90": round(float(np.percentile(v, 90)), 3)}

    totals = [sum(times[s][i] for s in MAPPING_STAGES) for i in range(frames)]
    cpu_totals = [sum(cpu[s][i] for s in MAPPING_STAGES) for i in range(frames)]
    all_totals = [sum(times[s][i] for s in STAGES) for i in range(frames)]
    return PipelineBenchResult(
        used, vehicle_kind, K.width, K.height, frames, {s: stats(v) for s, v in times.items()},
        {"mapping_plan_median": round(statistics.median(totals), 3),
         "mapping_plan_p90": round(float(np.percentile(totals, 90)), 3),
         "all_stages_median": round(statistics.median(all_totals), 3),
         "mapping_plan_cpu_median": round(statistics.median(cpu_totals), 3)},
        float(statistics.median(npts)), found / frames,
        stages_cpu_ms={s: stats(v) for s, v in cpu.items()})


LATENCY_STAGES = ("odometry", "network", "metric", "checks", "mapping", "plan", "setpoint")


def measure_latency(depth: str = "emulator", frames: int = 20, warmup: int = 3, seed: int = 1,
                    difficulty: str = "medium", width: int = 640, height: int = 480,
                    model_input_hw: tuple[int, int] = (308, 406), cache_dir: object = None,
                    record_dir: str | None = None, camera_hz: float = 10.0) -> dict[str, object]:
    """Camera-to-setpoint processing latency of one frame through the daemon's own stage code.

    A rover drives the forest's shortest path (rendered frames 0.1 m apart; the true pose stands in
    for the autopilot's EKF). Each frame goes, in order and on this thread, through what the daemon's
    stages do with it: the metric odometry (EKF triangulation front end), the depth network
    (``emulator``: the simulator's depth-network emulator output, attached to the frame as the
    simulator's camera does, costing the daemon nothing; ``dav2-small``: a Depth Anything V2
    Small-shaped network with random weights through onnxruntime on the CPU; ``shipped``: the
    network shipped in the package, on the CPU, one thread), scale recovery, the
    scale checks, cloud + ground + map + costmap, the plan and the setpoint. ``latency_ms`` is the
    sum per frame (median, p90); ``setpoints`` counts the timed frames that ended in one. The daemon
    runs the odometry on a stage of its own, concurrently with the network: with a core for each,
    its critical path is ``latency_concurrent_ms`` (the larger of the two, then the rest). The daemon adds waits this does not: the telemetry sample after the
    capture (half the position period on average) and the next control tick (half the setpoint
    period); missions measure those too (``latency_ms`` in the daemon summary).

    ``record_dir``: the daemon's recorder (``record.*`` defaults) records every frame into that
    directory as the daemon's stages would: ``record`` is then the stages' own cost of handing it
    the data, and ``recorder`` gives its writer thread's CPU per frame and the size of a minute at
    ``camera_hz`` (without the MAVLink stream and the control ticks, which missions add).
    """
    import cv2
    import numba
    from dataclasses import replace

    from sitl.camera.render import CameraModel, Renderer
    from sitl.harness.mission import FIT_MODES
    from sitl.emulator import DepthNetworkEmulator
    from sitl.world import generate_world

    from companion.app import EMULATOR_ATTACHMENT, EmulatorBackend, OnnxBackend
    from companion.config import Config
    from companion.mapping.mapper import Mapper
    from companion.record.recorder import Recorder
    from companion.stages import MappingInputs, PerceptionInputs, build_stages, map_and_plan, perceive
    from companion.types import Frame, Pose
    from companion.vio.config import VioConfig
    from companion.vio.source import MetricOdometry

    cv2.setNumThreads(1)
    numba.set_num_threads(1)
    if depth == "emulator":
        backend = EmulatorBackend()
        note = "depth-network emulator (simulation; the network's own cost is not in it)"
    elif depth == "dav2-small":
        from companion.io.onnx_model import OnnxDepthModel
        from companion.perception.bench_model import cached_dav2_small

        path, n_params = cached_dav2_small(model_input_hw, cache_dir, quiet=True)  # type: ignore[arg-type]
        model = OnnxDepthModel(path, model_input_hw, ("CPU",))
        backend = OnnxBackend(model)  # type: ignore[assignment]
        note = (f"Depth Anything V2 Small-shaped network ({n_params / 1e6:.1f} M parameters, random weights), "
                f"input {model_input_hw[0]}x{model_input_hw[1]}, onnxruntime {model.provider}")
    elif depth == "shipped":
        from companion.io.onnx_model import OnnxDepthModel
        from companion.perception.model import SHIPPED_MODEL_HW, SHIPPED_MODEL_PATH

        model = OnnxDepthModel(SHIPPED_MODEL_PATH, SHIPPED_MODEL_HW, ("CPU",), intra_op_threads=1)
        backend = OnnxBackend(model)  # type: ignore[assignment]
        note = (f"the shipped network {SHIPPED_MODEL_PATH.name}, input {SHIPPED_MODEL_HW[0]}x{SHIPPED_MODEL_HW[1]}, "
                f"onnxruntime {model.provider}, 1 thread")
    else:
        raise ValueError(f"depth must be 'emulator', 'dav2-small' or 'shipped', got {depth!r}")
    world = generate_world("forest", difficulty, seed)
    cam = CameraModel(width=width, height=height)
    K = cam.intrinsics()
    renderer = Renderer(world, K, max_range_m=30.0)
    _, wp = world.shortest_path(resolution_m=0.2)
    T_body_cam = cam.T_body_cam()
    base = Config()
    cfg = replace(base, vehicle=replace(base.vehicle, kind="rover"),
                  depth=replace(base.depth, fit=replace(base.depth.fit, mode=FIT_MODES["rover"])))
    st = build_stages(cfg, backend)  # the daemon's own stage objects, its map centred on the start
    st.mapper = Mapper(cfg.mapping, cfg.vehicle, cfg.planning.clearance_m, float(wp[0][0]), float(wp[0][1]))
    odometry = MetricOdometry(VioConfig(source="ekf"), K, T_body_cam)  # the missions' metric points
    emulator = DepthNetworkEmulator(seed=seed)
    mount_h = -float(T_body_cam[2, 3])
    goal = (float(world.goal_ne_m[0]), float(world.goal_ne_m[1]))
    recorder = None
    if record_dir is not None:
        recorder = Recorder(replace(cfg.record, enabled=True, directory=record_dir, min_free_mb=0.0), "")
    stage_names = LATENCY_STAGES + (("record",) if recorder is not None else ())
    times: dict[str, list[float]] = {name: [] for name in stage_names}
    totals: list[float] = []
    concurrent: list[float] = []
    setpoints = 0
    cm = None
    for k in range(warmup + frames):
        p, yaw = _along_path(wp, 2.0 + 0.1 * k)
        T_wb = make_T(R_from_euler(0.0, 0.0, yaw), [p[0], p[1], float(world.terrain_down_m(p[0], p[1]))])
        T_wc = T_wb @ T_body_cam
        r = renderer.render(T_wc, noise_sigma=0.0)
        stamp = 0.1 * k
        # what the simulator's camera hands over (the emulator's output rides along as an attachment)
        frame = Frame(stamp, k, r.bgr, K, T_body_cam, "sim",
                      {EMULATOR_ATTACHMENT: emulator.process(r.depth_m)} if depth == "emulator" else {})
        pos = (float(T_wb[0, 3]), float(T_wb[1, 3]), float(T_wb[2, 3]))
        t = [time.perf_counter()]
        vo = odometry.add_frame(frame, Pose(stamp, T_wb, np.eye(6) * 1e-4, source="ekf"), ekf_healthy=True)
        t.append(time.perf_counter())
        rel = backend.infer(frame)
        t.append(time.perf_counter())
        # as the daemon: the prior and the ground-plane check against the latest costmap
        inp = PerceptionInputs(frame, T_wb, rel, vo.points, mount_h, True, None, None, cm)
        res = perceive(cfg, st.estimator, inp)
        t.append(t[-1] + (res.ms["ground_prior"] + res.ms["depth"]) * 1e-3)  # metric
        t.append(time.perf_counter())  # checks
        minp = MappingInputs(res.depth, pos, res.consensus, goal, mount_h)
        mres = map_and_plan(cfg, st.mapper, st.planner, minp)
        if mres.costmap is not None:
            cm = mres.costmap
        t.append(t[-1] + mres.ms.get("map_costmap", 0.0) * 1e-3)  # mapping
        t.append(time.perf_counter())  # plan
        path = mres.path
        if path is not None:
            st.setpoints.step(path, pos, stamp, mres.trusted_range_m, yaw, costmap=cm)
        t.append(time.perf_counter())
        if recorder is not None:  # what the daemon's stage threads hand the recorder for this frame
            recorder.frame(frame)
            recorder.perception(inp, res, True, cm.stamp_s if cm is not None else None, st.estimator.status)
            recorder.mapping(minp, mres)
            t.append(time.perf_counter())
        if k >= warmup:
            for name, a, b in zip(stage_names, t[:-1], t[1:]):
                times[name].append((b - a) * 1e3)
            totals.append((t[-1] - t[0]) * 1e3)
            concurrent.append((max(t[1] - t[0], t[2] - t[1]) + t[-1] - t[2]) * 1e3)
            setpoints += int(path is not None)
    rec_out: dict[str, object] = {}
    if recorder is not None:
        recorder.close()
        n = warmup + frames
        rec_out = {"writer_cpu_ms_per_frame": round(1e3 * recorder.writer_cpu_s / n, 2),
                   "bytes_per_frame": round(recorder.bytes_written / n),
                   "mb_per_min": round(recorder.bytes_written / n * camera_hz * 60 / 2**20, 1),
                   "camera_hz": camera_hz, "input_depth": cfg.record.input_depth, "dropped": recorder.dropped}
    return {"depth": depth, "note": note, "resolution": f"{width}x{height}", "frames": frames, "setpoints": setpoints,
            **({"recorder": rec_out} if rec_out else {}),
            "latency_ms": round(statistics.median(totals), 1),
            "latency_p90_ms": round(float(np.percentile(totals, 90)), 1),
            "latency_concurrent_ms": round(statistics.median(concurrent), 1),
            "stages_ms": {name: round(statistics.median(v), 2) for name, v in times.items()}}


DEPTH_PATH_STAGES = ("prior", "mask", "fit", "filter", "sigma", "cloud")
DEPTH_PATH_POSES = ("level", "terrain")


def truth_points(truth_m: NDArray, rng: np.random.Generator, stamp_s: float, n_points: int, noise_rel: float,
                 outlier_share: float, min_m: float, max_m: float) -> SparsePoints:
    """``n_points`` sparse metric points at random pixels (without repeats) whose true depth is within
    ``[min_m, max_m]``, with multiplicative noise ``noise_rel`` and a share of gross outliers (x0.5-x2)."""
    cand = np.flatnonzero(np.isfinite(truth_m) & (truth_m >= min_m) & (truth_m <= max_m))
    pick = rng.choice(cand, size=min(n_points, cand.size), replace=False)
    z = truth_m.reshape(-1)[pick].astype(np.float64)
    zm = z * (1.0 + noise_rel * rng.standard_normal(z.size))
    bad = rng.random(z.size) < outlier_share
    zm[bad] = z[bad] * rng.uniform(0.5, 2.0, int(bad.sum()))
    w = truth_m.shape[1]
    uv = np.stack([pick % w, pick // w], axis=1).astype(np.float64)
    return SparsePoints(stamp_s, uv, zm, noise_rel * zm, "bench-truth")


def depth_path_benchmark(frames: int = 30, warmup: int = 5, seed: int = 1, difficulty: str = "medium",
                         n_points: int = 150, noise_rel: float = 0.02, outlier_share: float = 0.15,
                         spacing_m: float = 0.5, fit_mode: str | None = None, pose: str = "level",
                         prior_drop: float | None = None,
                         save_npz: str | None = None) -> dict[str, object]:
    """The daemon's per-frame depth path, stage by stage, on one thread at 640x480.

    A rover stands at ``frames + warmup`` points ``spacing_m`` apart along a forest's shortest path, its
    body origin on the ground; ``pose`` "level": the body level, heading along the path (as
    :func:`_forest_frames`: the ground ahead rises and falls against the body's plane, as for a rover on
    a flat patch facing a slope), "terrain": the body levelled on the terrain under it. Each frame is
    rendered, the depth-network emulator gives its relative depth (in sequence, so its affine drifts as
    it does in a run), and ``n_points`` sparse metric points are drawn (seeded) at random pixels whose
    true depth is within the fit's range, with ``noise_rel`` 1-sigma relative noise and
    ``outlier_share`` gross outliers (x0.5-x2). Each frame then goes through what the daemon's
    perception stage does with it, in its order: the ground prior
    (:func:`companion.stages.ground_prior`), the edge mask, fit, filter and metric depth + sigma
    (:class:`MetricDepthEstimator`), then the cloud the mapping stage lifts (``ElevationMap.cloud``);
    the rest of mapping runs untimed so the next frame's prior sees a map. The flat-ground points
    (masked where the map says the ground is not level) are made only when the fit needs them, so their
    cost is in ``fit`` on those frames (``prior_used_fraction``). The mapped-ground rays the ground-
    plane check is judged against (:func:`companion.stages.ground_reference`, with the level mask where
    nothing is mapped at the wheels) are timed beside the path as ``check_reference_ms``: the checks'
    input, not the depth's.

    Per stage: wall-clock median / p90 and thread CPU median [ms]; ``total`` the whole path per frame.
    Accuracy: AbsRel and delta1 of the metric depth against the truth per range band, pooled over the
    timed frames' valid pixels, with the prior (the daemon) and without it (an estimator fed the same
    frames' sparse points only). ``fit_mode`` overrides ``depth.fit.mode``, ``prior_drop``
    ``depth.fit.prior_drop_scale_sigma_rel``; ``save_npz``: the prior-on metric depth and sigma of every
    timed frame (to compare code versions).
    """
    import cv2
    import numba
    from dataclasses import replace

    from sitl.camera.render import CameraModel, Renderer
    from sitl.emulator import DepthNetworkEmulator
    from sitl.harness.bench_depth import add_band_sums, band_figures, band_sums, levelled_body_pose
    from sitl.world import generate_world

    from companion.config import Config
    from companion.mapping.mapper import Mapper
    from companion.perception.pipeline import MetricDepthEstimator
    from companion.stages import ground_prior, ground_reference
    from companion.types import Frame, RelativeDepth

    cv2.setNumThreads(1)
    numba.set_num_threads(1)
    base = Config()
    fit_cfg = base.depth.fit if fit_mode is None else replace(base.depth.fit, mode=fit_mode)
    if prior_drop is not None:
        fit_cfg = replace(fit_cfg, prior_drop_scale_sigma_rel=prior_drop)
    depth_cfg = replace(base.depth, fit=fit_cfg)
    cfg = replace(base, vehicle=replace(base.vehicle, kind="rover"), depth=depth_cfg)
    world = generate_world("forest", difficulty, seed)
    cam = CameraModel(width=640, height=480)
    K = cam.intrinsics()
    renderer = Renderer(world, K, max_range_m=30.0)
    _, wp = world.shortest_path(resolution_m=0.2)
    T_body_cam = cam.T_body_cam()
    mount_h = -float(T_body_cam[2, 3])  # the body origin on the ground (camera_height_on_ground_m)
    emulator = DepthNetworkEmulator(seed=seed)
    rng = np.random.default_rng(seed)
    lo_m, hi_m = cfg.depth.fit.min_depth_m, cfg.depth.max_range_m
    seq = []
    for k in range(warmup + frames):
        p, yaw = _along_path(wp, 2.0 + spacing_m * k)
        if pose == "terrain":
            T_wb = levelled_body_pose(world, float(p[0]), float(p[1]), yaw, height_m=0.0)
        else:
            T_wb = make_T(R_from_euler(0.0, 0.0, yaw), [p[0], p[1], float(world.terrain_down_m(p[0], p[1]))])
        r = renderer.render(T_wb @ T_body_cam, noise_sigma=0.0)
        truth = r.depth_m
        stamp = 0.1 * k
        rel = RelativeDepth(stamp, emulator.process(truth), "emulator")
        pts = truth_points(truth, rng, stamp, n_points, noise_rel, outlier_share, lo_m, hi_m)
        seq.append((Frame(stamp, k, r.bgr, K, T_body_cam, "sim"), T_wb, rel, pts, truth))
    est_on = MetricDepthEstimator(cfg.depth)
    est_off = MetricDepthEstimator(cfg.depth)
    mapper = Mapper(cfg.mapping, cfg.vehicle, cfg.planning.clearance_m, float(wp[0][0]), float(wp[0][1]))
    wall: dict[str, list[float]] = {s: [] for s in DEPTH_PATH_STAGES + ("total",)}
    cpu: dict[str, list[float]] = {s: [] for s in DEPTH_PATH_STAGES + ("total",)}
    ref_wall: list[float] = []
    ref_cpu: list[float] = []
    acc_on: dict[str, list[float]] = {}
    acc_off: dict[str, list[float]] = {}
    prior_points: list[int] = []
    prior_used = 0
    saved: dict[str, list[NDArray]] = {"depth_m": [], "sigma_m": []}
    cm = None
    for k, (frame, T_wb, rel, pts, truth) in enumerate(seq):
        T_wc = T_wb @ T_body_cam
        t0, c0 = time.perf_counter(), time.thread_time()
        gp = ground_prior(cfg, frame, T_wb, pts, mount_h, cm, None)
        t1, c1 = time.perf_counter(), time.thread_time()
        dm = est_on.update(rel, gp.points, T_wc, K, prior=gp.prior_points)
        t2, c2 = time.perf_counter(), time.thread_time()
        cloud = mapper.map.cloud(dm)
        t3, c3 = time.perf_counter(), time.thread_time()
        st = est_on.status
        t4, c4 = time.perf_counter(), time.thread_time()
        if ground_reference(cfg, frame, T_wb, mount_h, cm, None).mapped is None:
            gp.level_mask()  # as perceive(): the check's pixels where nothing is mapped at the wheels
        t5, c5 = time.perf_counter(), time.thread_time()
        pos = (float(T_wb[0, 3]), float(T_wb[1, 3]), float(T_wb[2, 3]))
        if st.usable:
            cm = mapper.update(dm, pos)  # the mapping stage's rest, untimed: the next frame's map
        dm_off = est_off.update(rel, pts, T_wc, K)
        if k < warmup:
            continue
        for name, w, c in (("prior", t1 - t0, c1 - c0), ("cloud", t3 - t2, c3 - c2), ("total", t3 - t0, c3 - c0)):
            wall[name].append(w * 1e3)
            cpu[name].append(c * 1e3)
        for name in ("mask", "fit", "filter", "sigma"):
            wall[name].append(st.stage_ms[name])
            cpu[name].append(st.stage_cpu_ms[name])
        ref_wall.append((t5 - t4) * 1e3)
        ref_cpu.append((c5 - c4) * 1e3)
        prior_used += int(st.prior_used)
        if st.prior_used:
            prior_points.append(len(gp.prior_points() or ()))
        add_band_sums(acc_on, band_sums(dm, truth))
        add_band_sums(acc_off, band_sums(dm_off, truth))
        if save_npz:
            saved["depth_m"].append(dm.depth_m)
            saved["sigma_m"].append(dm.sigma_m)
        del cloud
    if save_npz:
        np.savez_compressed(save_npz, **{k: np.stack(v) for k, v in saved.items()})

    def stats(v: list[float]) -> dict[str, float]:
        return {"median": round(statistics.median(v), 3), "p90": round(float(np.percentile(v, 90)), 3)}

    return {"scene": f"forest-{difficulty}-seed{seed}", "resolution": f"{K.width}x{K.height}", "frames": frames,
            "pose": pose, "fit_mode": cfg.depth.fit.mode,
            "prior_drop_scale_sigma_rel": fit_cfg.prior_drop_scale_sigma_rel, "sparse_points": n_points, "noise_rel": noise_rel,
            "outlier_share": outlier_share,
            "prior_points_median": statistics.median(prior_points) if prior_points else 0,
            "prior_used_fraction": round(prior_used / frames, 3),
            "stages_ms": {s: stats(v) for s, v in wall.items()},
            "stages_cpu_ms": {s: round(statistics.median(v), 3) for s, v in cpu.items()},
            "check_reference_ms": {**stats(ref_wall), "cpu_median": round(statistics.median(ref_cpu), 3)},
            "bands_prior": band_figures(acc_on), "bands_no_prior": band_figures(acc_off)}


def kinematic_loop(seed: int, vehicle_kind: str = "rover", difficulty: str = "medium",
                   max_time_s: float = 120.0, dt_s: float = 0.1, max_step_m: float = 0.15,
                   depth: str = "oracle", width: int = 320, height: int = 240,
                   mapping_overrides: dict[str, object] | None = None,
                   depth_overrides: dict[str, object] | None = None,
                   trace: list[tuple[float, float, float, float]] | None = None) -> dict[str, object]:
    """One forest mission with an ideal vehicle (unicycle resting on the terrain: turns at <= 1.5
    rad/s towards the setpoint velocity, no MAVLink, no latency, true pose).

    ``depth``: ``oracle`` (rendered truth, nominal sigma: a bound for mapping + planning alone) or
    ``emulator`` (the depth-network emulator's relative depth through the daemon's scale recovery,
    with ~150 truth-sampled metric points of 3 % noise standing in for the EKF triangulation, plus
    the flat-ground prior the daemon adds on the ground). Not the product's navigation benchmark
    (``companion bench nav`` is): a fast, deterministic probe of mapping + planning. Returns
    ``success``, ``spl``, ``path_length_m``, ``shortest_m``, ``collisions`` (steps in collision),
    ``min_clearance_m``, ``time_s``. ``trace``, when given, gets (time, north, east, yaw) per step.
    """
    from sitl.camera.render import CameraModel, Renderer
    from sitl.world import generate_world

    from companion.errors import PlanningError
    from companion.mapping.config import MappingConfig
    from companion.mapping.mapper import Mapper
    from companion.planning.config import PlanningConfig
    from companion.planning.planner import Planner
    from companion.planning.setpoints import ROVER_MASK_VEL_YAW, SetpointGenerator, trusted_range_m
    from companion.vehicle import VehicleConfig

    from dataclasses import replace

    from companion.perception.config import DepthConfig
    from sitl.harness.mission import FIT_MODES
    from companion.perception.ground_prior import flat_ground_points
    from companion.perception.pipeline import MetricDepthEstimator
    from companion.types import RelativeDepth
    from sitl.emulator import DepthNetworkEmulator
    from sitl.vehicle.dynamics import terrain_frame

    if depth not in ("oracle", "emulator"):
        raise ValueError(f"depth must be 'oracle' or 'emulator', got {depth!r}")
    w = generate_world("forest", difficulty, seed)
    cam = CameraModel(width=width, height=height)
    K = cam.intrinsics()
    renderer = Renderer(w, K, max_range_m=30.0)
    v = VehicleConfig(kind=vehicle_kind, footprint_radius_m=max(0.35, w.vehicle_radius_m), max_step_m=max_step_m)  # type: ignore[arg-type]
    pc = PlanningConfig()
    mapper = Mapper(replace(MappingConfig(), **(mapping_overrides or {})), v, pc.clearance_m,
                    float(w.start_ne_m[0]), float(w.start_ne_m[1]))
    dcfg = replace(DepthConfig(), **(depth_overrides or {}))  # e.g. {"edge_mask": False} for an ablation
    estimator = MetricDepthEstimator(replace(dcfg, fit=replace(dcfg.fit, mode=FIT_MODES[vehicle_kind])))
    emulator = DepthNetworkEmulator(seed=seed)
    rng = np.random.default_rng(seed)
    T_body_cam = cam.T_body_cam()
    planner = Planner(pc, v)
    gen = SetpointGenerator(pc, v)
    pos = np.array([w.start_ne_m[0], w.start_ne_m[1], 0.0])
    yaw = float(w.start_yaw_rad)
    goal = (float(w.goal_ne_m[0]), float(w.goal_ne_m[1]))
    fly_h = v.cruise_height_m if vehicle_kind == "copter" else 0.1
    path = None
    dist, coll, min_clr, k = 0.0, 0, math.inf, 0
    for k in range(int(max_time_s / dt_s)):
        now = k * dt_s
        gd = float(w.terrain_down_m(pos[0], pos[1]))
        pos[2] = gd - fly_h
        R_wb = terrain_frame(w.terrain_down_m, float(pos[0]), float(pos[1]), yaw) if vehicle_kind == "rover" \
            else R_from_euler(0.0, 0.0, yaw)
        T = make_T(R_wb, pos) @ T_body_cam
        d = renderer.render(T, noise_sigma=0.0).depth_m
        ok = np.isfinite(d) & (d > 0)
        if depth == "oracle":
            dm = DepthMap(now, np.where(ok, d, np.nan).astype(np.float32),
                          np.where(ok, _sigma_model(d), np.nan).astype(np.float32), ok, K, T, "oracle")
        else:
            rr, cc = np.nonzero(ok & (d < 12.0))
            pick = rng.choice(len(rr), size=min(150, len(rr)), replace=False) if len(rr) else np.zeros(0, int)
            z = d[rr[pick], cc[pick]].astype(np.float64)
            sig = 0.03 * z
            pts = SparsePoints(now, np.stack([cc[pick], rr[pick]], 1).astype(np.float64),
                               z * (1.0 + 0.03 * rng.standard_normal(len(z))), sig, "truth-sampled")
            prior = flat_ground_points(K, T_body_cam[:3, :3], -float(T_body_cam[2, 3]), now) \
                if vehicle_kind == "rover" else None
            dm = estimator.update(RelativeDepth(now, emulator.process(d), "emulator"), pts, T, K, prior=prior)
        cm = mapper.update(dm, (float(pos[0]), float(pos[1]), float(pos[2])))
        if planner.due(now) or path is None:
            try:
                path = planner.plan(cm, (float(pos[0]), float(pos[1]), float(pos[2])), goal, now).path
            except PlanningError:
                path = None
        if path is None:
            continue
        # no costmap: the unicycle turns on the spot, so the car's sharp-turn arcs do not apply to it
        sp = gen.step(path, (float(pos[0]), float(pos[1]), float(pos[2])), now, trusted_range_m(dm, pc.trusted_sigma_m),
                      yaw)
        vel = np.array(sp.velocity_ned_m_s[:2])
        if vehicle_kind == "rover" and sp.type_mask == ROVER_MASK_VEL_YAW and vel[0] < 0:
            # ArduPilot's reading of a velocity+yaw target with vx < 0: back up, holding the yaw
            step = float(np.hypot(*vel)) * dt_s
            pos[:2] -= step * np.array([math.cos(yaw), math.sin(yaw)])
            dist += step
        elif float(np.hypot(*vel)) > 1e-3:
            dy = (math.atan2(vel[1], vel[0]) - yaw + math.pi) % (2 * math.pi) - math.pi
            yaw += float(np.clip(dy, -1.5 * dt_s, 1.5 * dt_s))
            step = float(np.hypot(*vel)) * max(math.cos(dy), 0.0) * dt_s
            pos[:2] += step * np.array([math.cos(yaw), math.sin(yaw)])
            dist += step
        if trace is not None:
            trace.append((now, float(pos[0]), float(pos[1]), yaw))
        down = None if vehicle_kind == "rover" else gd - fly_h
        min_clr = min(min_clr, float(w.clearance_m(pos[0], pos[1], down)))
        coll += int(bool(w.collides(pos[0], pos[1], 0.3, down)))
        if math.hypot(pos[0] - goal[0], pos[1] - goal[1]) < 1.0:
            break
    shortest = float(w.shortest_path_length_m())
    success = math.hypot(pos[0] - goal[0], pos[1] - goal[1]) < 1.0 and coll == 0
    return {"seed": seed, "vehicle": vehicle_kind, "success": success,
            "spl": round(float(success) * shortest / max(dist, shortest), 3), "path_length_m": round(dist, 2),
            "shortest_m": round(shortest, 2), "collisions": coll, "min_clearance_m": round(min_clr, 3),
            "time_s": round(k * dt_s, 1)}


def _seed_range(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out.extend(range(int(a), int(b or a) + 1))
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="companion bench pipeline", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON")
    ap.add_argument("--frames", type=int, default=None, help="timed frames (default 40; --depth-path 30)")
    ap.add_argument("--warmup", type=int, default=5, help="untimed frames first (JIT, caches)")
    ap.add_argument("--scene", choices=("auto", "forest", "analytic"), default="auto")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--difficulty", default="medium")
    ap.add_argument("--vehicle", choices=("rover", "copter"), default="rover")
    ap.add_argument("--latency-frames", type=int, default=20,
                    help="frames timed through the daemon's whole chain per depth source (0: skip the latency)")
    ap.add_argument("--max-step-m", type=float, default=VehicleConfigDefaults.max_step_m,
                    help="rover step limit for the oracle loop [m]")
    ap.add_argument("--kinematic-seeds", default=None, metavar="N-M",
                    help="instead: kinematic missions on these forest seeds (a fast probe of mapping+planning)")
    ap.add_argument("--loop-depth", choices=("oracle", "emulator"), default="oracle",
                    help="depth of the kinematic missions: true depth, or the emulator through scale recovery")
    ap.add_argument("--no-edge-mask", action="store_true", help="kinematic missions: ablate the depth-edge mask")
    ap.add_argument("--no-smoothing", action="store_true", help="kinematic missions: ablate the temporal scale filter")
    ap.add_argument("--resolution", default="640x480", metavar="WxH", help="camera resolution of the latency chain")
    ap.add_argument("--record", metavar="DIR", default=None,
                    help="also time the emulator chain with the daemon's recorder on, recording into DIR")
    ap.add_argument("--depth-path", action="store_true",
                    help="instead: the per-frame depth path stage by stage (prior, mask, fit, filter, sigma, "
                         "cloud) on rendered frames with emulator depth, and its accuracy per range band")
    ap.add_argument("--fit-mode", choices=("scale_shift", "scale_only"), default=None,
                    help="--depth-path: depth.fit.mode (default: the daemon's)")
    ap.add_argument("--pose", choices=DEPTH_PATH_POSES, default="level",
                    help="--depth-path: the rover body level (as the mapping frames), or levelled on the terrain")
    ap.add_argument("--sparse-points", type=int, default=150,
                    help="--depth-path: sparse metric points a frame (from the truth, 2 %% noise, 15 %% outliers)")
    ap.add_argument("--prior-drop", type=float, default=None, metavar="SIGMA_REL",
                    help="--depth-path: depth.fit.prior_drop_scale_sigma_rel (default: the daemon's; 0.05 drops "
                         "the flat-ground prior once the sparse points pin the scale)")
    ap.add_argument("--save-npz", metavar="FILE", default=None,
                    help="--depth-path: save the metric depth and sigma of the timed frames (to compare code versions)")
    a = ap.parse_args(argv)
    try:
        width, height = (int(v) for v in a.resolution.lower().split("x"))
    except ValueError:
        ap.error(f"--resolution must be WIDTHxHEIGHT, got {a.resolution!r}")
    if a.kinematic_seeds:
        overrides = {"edge_mask": not a.no_edge_mask, "smoothing": not a.no_smoothing}
        runs = [kinematic_loop(s, a.vehicle, a.difficulty, max_step_m=a.max_step_m, depth=a.loop_depth,
                               depth_overrides=overrides)
                for s in _seed_range(a.kinematic_seeds)]
        summary = {"depth": a.loop_depth, "vehicle_model": "kinematic unicycle (no MAVLink), true pose", **overrides,
                   "success_rate": sum(bool(r["success"]) for r in runs) / len(runs),
                   "spl": round(sum(float(r["spl"]) for r in runs) / len(runs), 3),  # type: ignore[arg-type]
                   "collisions": sum(int(r["collisions"]) for r in runs), "runs": runs}  # type: ignore[call-overload]
        if a.json:
            print(json_text(summary, indent=2))
        else:
            for r in runs:
                print(r)
            print(f"success_rate {summary['success_rate']:.2f}  spl {summary['spl']:.3f}  collisions {summary['collisions']}")
        return 0
    if a.frames is None:
        a.frames = 30 if a.depth_path else 40
    if a.frames < 1 or a.warmup < 0:
        ap.error("--frames must be >= 1 and --warmup >= 0")
    if a.depth_path:
        d = depth_path_benchmark(a.frames, a.warmup, a.seed, a.difficulty, n_points=a.sparse_points,
                                 fit_mode=a.fit_mode, pose=a.pose, prior_drop=a.prior_drop,
                                 save_npz=a.save_npz)
        if a.json:
            print(json_text(d, indent=2))
            return 0
        print(f"depth path, {d['scene']}, {d['resolution']}, {d['frames']} frames, one thread, pose {d['pose']}, "
              f"fit {d['fit_mode']}, "
              f"{d['sparse_points']} sparse points (the prior's {d['prior_points_median']:.0f} in the fit in "
              f"{100 * d['prior_used_fraction']:.0f} % of frames), pid {os.getpid()}")  # type: ignore[operator]
        for s, v in d["stages_ms"].items():  # type: ignore[union-attr]
            print(f"  {s:<7} median {v['median']:7.3f} ms   p90 {v['p90']:7.3f} ms"
                  f"   (cpu median {d['stages_cpu_ms'][s]:7.3f} ms)")  # type: ignore[index]
        ref = d["check_reference_ms"]
        print(f"  (beside the path: the ground-plane check's mapped-ground rays median "
              f"{ref['median']:.3f} ms, cpu {ref['cpu_median']:.3f} ms)")  # type: ignore[index]
        for name in ("bands_prior", "bands_no_prior"):
            print(f"  {name[6:].replace('_', ' '):<9} " + "   ".join(
                f"{b} m: AbsRel {f['abs_rel']:.3f} delta1 {f['delta1']:.3f}"
                for b, f in d[name].items()))  # type: ignore[union-attr]
        return 0
    r = run_benchmark(a.frames, a.warmup, a.scene, a.seed, a.difficulty, a.vehicle)
    latency: dict[str, dict[str, object]] = {}
    if a.latency_frames > 0:
        from companion.errors import CompanionError

        runs = [("emulator", "emulator", None), ("dav2-small", "dav2-small", None), ("shipped", "shipped", None)]
        if a.record is not None:
            runs.insert(1, ("emulator+record", "emulator", a.record))
        for name, src, rec_dir in runs:
            try:
                latency[name] = measure_latency(src, a.latency_frames, seed=a.seed, difficulty=a.difficulty,
                                                width=width, height=height, record_dir=rec_dir)
            except (CompanionError, ImportError) as e:  # no renderer, or no network without the bench extra
                latency[name] = {"depth": src, "latency_ms": None, "note": str(e)}
    out = {**r.to_dict(), "latency_ms": {k: v["latency_ms"] for k, v in latency.items()}, "latency": latency}
    if a.json:
        print(json_text(out, indent=2))
    else:
        print(f"pipeline benchmark, {r.scene}, {r.vehicle}, {r.width}x{r.height}, {r.frames} frames, "
              f"{r.points_per_frame:.0f} points/frame, pid {os.getpid()}")
        for s in STAGES:
            print(f"  {s:<9} median {r.stages_ms[s]['median']:7.3f} ms   p90 {r.stages_ms[s]['p90']:7.3f} ms"
                  f"   (cpu median {r.stages_cpu_ms[s]['median']:7.3f} ms)")
        print(f"  cloud+ground+map+costmap+plan: median {r.total_ms['mapping_plan_median']:.3f} ms, "
              f"p90 {r.total_ms['mapping_plan_p90']:.3f} ms, cpu median {r.total_ms['mapping_plan_cpu_median']:.3f} ms; path found in {100 * r.path_found_fraction:.0f} % of frames")
        for src, v in latency.items():
            print(f"  camera-to-setpoint latency, {src}: {v['latency_ms']} ms median, "
                  f"{v.get('latency_concurrent_ms')} ms with the odometry beside the network ({v['note']})")
            if v.get("stages_ms"):
                print("    " + ", ".join(f"{k} {ms:.1f}" for k, ms in v["stages_ms"].items()) + " ms")
            if v.get("recorder"):
                print(f"    recorder: {v['recorder']}")
    return 0
