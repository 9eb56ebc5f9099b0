"""``python -m sitl bench-render [--json]``: renderer frames per second (RGB + depth + labels).

A rover drives the first metres of a generated forest (default: medium, seed 0) with the default
camera mounting; each resolution renders ``--frames`` frames along that path, ``--runs`` times, and
the median run gives the figure. numba runs on ``--threads`` threads (default 2). Frames include
sensor noise; no motion blur. Also printed: CPU milliseconds per frame summed over the threads
(``cpu_ms_per_frame_*``) and the 1-minute load average, since wall-clock fps on a shared machine
also measures whatever else runs there.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np

from companion.geometry import R_from_euler, make_T


def _poses(world, n: int, height_m: float) -> list[np.ndarray]:  # type: ignore[no-untyped-def]
    s, g = world.start_ne_m, world.goal_ne_m
    u = (g - s) / np.linalg.norm(g - s)
    out = []
    for i in range(n):
        p = s + u * (0.3 * i)
        down = float(world.terrain_down_m(p[0], p[1])) - height_m
        yaw = world.start_yaw_rad + 0.15 * math.sin(0.2 * i)
        out.append(make_T(R_from_euler(0.0, 0.0, yaw), np.array([p[0], p[1], down])))
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl bench-render", description=__doc__)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--scenario", default="forest")
    ap.add_argument("--difficulty", default="medium")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=20, help="frames per run")
    ap.add_argument("--runs", type=int, default=5, help="runs per resolution (median reported)")
    ap.add_argument("--threads", type=int, default=2, help="numba threads")
    ap.add_argument("--copter", action="store_true", help="fly at 3 m instead of driving")
    args = ap.parse_args(argv)

    import numba

    from sitl.camera.render import CameraModel, Renderer
    from sitl.world import generate_world

    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    world = generate_world(args.scenario, args.difficulty, args.seed)
    poses = _poses(world, args.frames, 3.0 if args.copter else 0.3)
    result: dict[str, object] = {
        "scenario": world.spec.name,
        "primitives": int(len(world.cyl) + len(world.sph) + len(world.cap)),
        "threads": numba.get_num_threads(),
        "frames_per_run": args.frames,
        "runs": args.runs,
        "vehicle": "copter" if args.copter else "rover",
    }
    for w, h in ((320, 240), (640, 480)):
        cam = CameraModel(width=w, height=h)
        r = Renderer(world, cam.intrinsics())
        T_body_cam = cam.T_body_cam()
        t0 = time.perf_counter()
        r.render(poses[0] @ T_body_cam)  # compile / load the cache
        first_s = time.perf_counter() - t0
        rng = np.random.default_rng(0)
        fps_runs = []
        cpu_ms = []
        sky = []
        for _ in range(args.runs):
            t0 = time.perf_counter()
            c0 = time.process_time()
            for T in poses:
                out = r.render(T @ T_body_cam, rng=rng)
            fps_runs.append(len(poses) / (time.perf_counter() - t0))
            cpu_ms.append(1000.0 * (time.process_time() - c0) / len(poses))
            sky.append(float(np.isnan(out.depth_m).mean()))
        key = f"{w}x{h}"
        result[f"fps_{key}"] = round(float(np.median(fps_runs)), 1)
        result[f"fps_{key}_runs"] = [round(f, 1) for f in fps_runs]
        result[f"ms_per_frame_{key}"] = round(1000.0 / float(np.median(fps_runs)), 2)
        # CPU time of all threads per frame: on a shared machine, wall-clock fps also measures the others
        result[f"cpu_ms_per_frame_{key}"] = round(float(np.median(cpu_ms)), 2)
        result[f"first_frame_s_{key}"] = round(first_s, 3)
        result[f"sky_fraction_{key}"] = round(float(np.median(sky)), 3)
    result["load_average_1min"] = round(os.getloadavg()[0], 2)
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>24}: {v}")
    return 0
