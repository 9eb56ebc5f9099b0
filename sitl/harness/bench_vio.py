"""``companion bench vio``: VIO accuracy and cost on simulated rover and copter sequences.

Sequences come from :mod:`sitl.harness.vio_sequences` (analytic trajectories, simulator-like IMU
noise and bias random walk). ``synthetic`` (``runs``): the back end is fed landmarks projected into
a pinhole camera with pixel noise, ids kept. ``rendered`` (``runs_rendered``, when the camera
renderer is available): every frame is rendered in a meadow world and tracked by the front end, so
the tracks carry the front end's errors; landmark depth truth comes from the rendered depth.

Metrics (after aligning the estimate to the truth by yaw + translation, the 4 unobservable
degrees of freedom of VIO): ``ate_rmse_m``, ``ate_pct_of_distance``, ``rpe_m_per_10m``,
``scale_error_pct`` (length of the estimated path vs the true one), ``init_time_s``,
``landmark_depth_err_pct`` (median over all reported points of all frames), ``ms_per_frame``
of the front end and the back end (median, one thread).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.run_stats import json_text
from companion.types import ImuSample
from companion.vio.config import VioConfig, vio_config_for
from companion.vio.estimator import VioEstimator, VioOutput
from companion.vio.threads import limit_blas_threads
from sitl.harness.vio_sequences import ImuModel, Sequence, copter_trajectory, make_sequence, rover_trajectory


@dataclass
class RunResult:
    stamps: NDArray  # [M] frames with a pose
    frame_idx: NDArray  # [M] index into the sequence's frames
    p_est: NDArray  # [M, 3]
    R_est: NDArray  # [M, 3, 3]
    outputs: list[VioOutput]
    depth_rel_err: NDArray  # all reported points: |d - d_true| / d_true
    depth_nerr: NDArray  # (d - d_true) / sigma
    backend_ms: NDArray
    init_time_s: float
    backend_cpu_ms: NDArray


def run_sequence(seq: Sequence, cfg: VioConfig | None = None, stop_after_s: float | None = None) -> RunResult:
    """Feed the whole sequence (IMU up to each frame, then its tracks) through :class:`VioEstimator`."""
    cfg = cfg or VioConfig()
    est = VioEstimator(cfg, seq.intrinsics, seq.T_body_cam)
    j = 0
    n_imu = seq.imu_t.size
    stamps, fidx, ps, Rs, outs, rel, nerr, ms = [], [], [], [], [], [], [], []
    for f, t in enumerate(seq.cam_t):
        if stop_after_s is not None and t > stop_after_s:
            break
        while j < n_imu and seq.imu_t[j] <= t + 0.02:
            est.add_imu(ImuSample(float(seq.imu_t[j]), tuple(seq.imu_gyro[j]), tuple(seq.imu_accel[j])))
            j += 1
        ids, uv = seq.tracks[f]
        out = est.add_tracks(float(t), ids, uv)
        outs.append(out)
        ms.append(out.backend_ms)
        if out.pose is not None:
            stamps.append(t)
            fidx.append(f)
            ps.append(out.pose.T_world_body[:3, 3].copy())
            Rs.append(out.pose.T_world_body[:3, :3].copy())
            if len(out.points):
                lookup = {(float(a), float(b)): d for (a, b), d in zip(uv, seq.depths[f])}
                dt = np.array([lookup[(float(a), float(b))] for a, b in out.points.uv_px])
                rel.append(np.abs(out.points.depth_m - dt) / dt)
                nerr.append((out.points.depth_m - dt) / out.points.sigma_m)
    return RunResult(
        np.array(stamps), np.array(fidx, dtype=int), np.array(ps).reshape(-1, 3), np.array(Rs).reshape(-1, 3, 3), outs,
        np.concatenate(rel) if rel else np.zeros(0), np.concatenate(nerr) if nerr else np.zeros(0), np.array(ms),
        float(est.init_time_s) if est.init_time_s is not None else float("nan"),
        np.array([o.backend_cpu_ms for o in outs]),
    )


def depth_at_subpixel(depth_m: NDArray, uv_px: NDArray) -> NDArray[np.float64]:
    """True z-depth ``[N]`` [m] at sub-pixel positions ``uv_px`` ``[N, 2]`` of a rendered depth image
    (integer pixel centres): inverse depth interpolated bilinearly (exact on a plane, where z is not
    linear in the pixel but 1/z is); NaN where any of the four pixels sees sky.

    Rounding to the nearest pixel instead is wrong by up to half a pixel's depth step, which on
    ground seen at a grazing angle is several per cent (about 0.2 m a row at 5 m from a rover camera).
    """
    H, W = depth_m.shape
    u = np.clip(uv_px[:, 0], 0.0, W - 1.001)
    v = np.clip(uv_px[:, 1], 0.0, H - 1.001)
    j, i = u.astype(int), v.astype(int)
    b, a = u - j, v - i
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / depth_m.astype(np.float64)
        w = ((1 - a) * ((1 - b) * inv[i, j] + b * inv[i, j + 1]) + a * ((1 - b) * inv[i + 1, j] + b * inv[i + 1, j + 1]))
        return 1.0 / w


def run_rendered(seq: Sequence, world: object, cfg: VioConfig | None = None) -> RunResult:
    """Render every frame of ``seq`` in ``world``, track it with the front end, run the back end.

    Landmark depth truth comes from the rendered depth image at each reported (sub-)pixel
    (:func:`depth_at_subpixel`).
    """
    from companion.types import Frame
    from companion.vio.source import MetricOdometry
    from sitl.camera.render import Renderer

    cfg = cfg or VioConfig()
    rend = Renderer(world, seq.intrinsics)  # type: ignore[arg-type]
    mo = MetricOdometry(cfg, seq.intrinsics, seq.T_body_cam)
    j = 0
    stamps, fidx, ps, Rs, outs, rel, nerr, ms, cpu, fe = [], [], [], [], [], [], [], [], [], []
    depth_by_stamp: dict[float, NDArray] = {}
    frame_of_stamp = {float(t): f for f, t in enumerate(seq.cam_t)}
    for f, t in enumerate(seq.cam_t):
        while j < seq.imu_t.size and seq.imu_t[j] <= t + 0.02:
            mo.add_imu(ImuSample(float(seq.imu_t[j]), tuple(seq.imu_gyro[j]), tuple(seq.imu_accel[j])))
            j += 1
        img = rend.render(seq.T_world_body[f] @ seq.T_body_cam, rng=np.random.default_rng(f))
        depth_by_stamp[float(t)] = img.depth_m
        out = mo.add_frame(Frame(float(t), f, img.bgr, seq.intrinsics, seq.T_body_cam, source="render"))
        outs.append(out)
        ms.append(out.backend_ms)
        cpu.append(out.backend_cpu_ms)
        fe.append(mo.frontend_ms)
        if out.pose is not None:
            st = float(out.health.stamp_s)
            stamps.append(st)
            fidx.append(frame_of_stamp[st])
            ps.append(out.pose.T_world_body[:3, 3].copy())
            Rs.append(out.pose.T_world_body[:3, :3].copy())
            if len(out.points):
                dt = depth_at_subpixel(depth_by_stamp[st], out.points.uv_px)
                ok = np.isfinite(dt) & (dt > 0)
                rel.append(np.abs(out.points.depth_m[ok] - dt[ok]) / dt[ok])
                nerr.append((out.points.depth_m[ok] - dt[ok]) / out.points.sigma_m[ok])
        depth_by_stamp = {k: v for k, v in depth_by_stamp.items() if k > t - 1.0}
    est = mo.vio
    res = RunResult(
        np.array(stamps), np.array(fidx, dtype=int), np.array(ps).reshape(-1, 3), np.array(Rs).reshape(-1, 3, 3), outs,
        np.concatenate(rel) if rel else np.zeros(0), np.concatenate(nerr) if nerr else np.zeros(0), np.array(ms),
        float(est.init_time_s) if est.init_time_s is not None else float("nan"), np.array(cpu),
    )
    res.frontend_ms = np.array(fe)  # type: ignore[attr-defined]
    return res


def align_yaw_translation(p_est: NDArray, p_true: NDArray) -> tuple[NDArray, NDArray]:
    """Yaw rotation ``R`` and translation ``t`` minimising ``|R p_est + t - p_true|`` (gravity axis kept)."""
    me, mt = p_est.mean(axis=0), p_true.mean(axis=0)
    a, b = p_est[:, :2] - me[:2], p_true[:, :2] - mt[:2]
    H = a.T @ b
    yaw = np.arctan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return R, mt - R @ me


def metrics(seq: Sequence, res: RunResult) -> dict[str, object]:
    """ATE/RPE/scale/depth/timing figures of one run (see the module docstring)."""
    if res.p_est.shape[0] < 5:
        from collections import Counter

        common = Counter(r for o in res.outputs for r in o.health.reasons if "waiting" not in r).most_common(1)
        return {"initialised": 0.0, "reason": common[0][0] if common else "unknown"}  # type: ignore[dict-item]
    p_true = seq.T_world_body[res.frame_idx, :3, 3]
    R, t = align_yaw_translation(res.p_est, p_true)
    p_al = res.p_est @ R.T + t
    err = np.linalg.norm(p_al - p_true, axis=1)
    seg_true = np.linalg.norm(np.diff(p_true, axis=0), axis=1)
    seg_est = np.linalg.norm(np.diff(res.p_est, axis=0), axis=1)
    dist = float(seg_true.sum())
    # RPE over 10 m of travelled distance
    cum = np.concatenate([[0.0], np.cumsum(seg_true)])
    rpe = []
    for i in range(len(cum)):
        k = int(np.searchsorted(cum, cum[i] + 10.0))
        if k >= len(cum):
            break
        d_true = p_true[k] - p_true[i]
        d_est = p_al[k] - p_al[i]
        rpe.append(np.linalg.norm(d_est - d_true))
    ate = float(np.sqrt(np.mean(err**2)))
    return {
        "initialised": 1.0,
        "distance_m": dist,
        "ate_rmse_m": ate,
        "ate_pct_of_distance": 100.0 * ate / max(dist, 1e-9),
        "rpe_m_per_10m": float(np.median(rpe)) if rpe else float("nan"),
        "scale_error_pct": 100.0 * abs(seg_est.sum() / max(dist, 1e-9) - 1.0),
        "init_time_s": res.init_time_s - float(seq.cam_t[0]),
        "landmark_depth_err_pct": 100.0 * float(np.median(res.depth_rel_err)) if res.depth_rel_err.size else float("nan"),
        "landmark_depth_within_3sigma_pct": 100.0 * float(np.mean(np.abs(res.depth_nerr) < 3.0)) if res.depth_nerr.size else float("nan"),
        "backend_ms_per_frame": float(np.median(res.backend_ms)),
        "backend_ms_p95": float(np.percentile(res.backend_ms, 95)),
        "backend_cpu_ms_per_frame": float(np.median(res.backend_cpu_ms)),
        "backend_cpu_ms_p95": float(np.percentile(res.backend_cpu_ms, 95)),
    }


DEFAULT_SIZE = (640, 480)  # rendered VIO frames: the simulator's camera and the depth and pipeline benchmarks' size


def parse_size(text: str) -> tuple[int, int]:
    """``"640x480"`` -> ``(640, 480)``."""
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WxH, e.g. 640x480, got {text!r}") from None
    if w < 64 or h < 48:
        raise argparse.ArgumentTypeError(f"size must be at least 64x48, got {text!r}")
    return w, h


def _rendered_sequence(vehicle: str, imu_rate_hz: float, seed: int, duration_s: float | None = None,
                       size: tuple[int, int] = DEFAULT_SIZE):
    """(sequence, world) in a meadow world, frames ``size`` (width, height) with a 90 deg horizontal field of view.

    Rover: the simulator's rover and camera mounting (body on the ground, camera 0.5 m above it,
    0.2 m forward, pitched 10 deg down) driving :func:`rover_loop_trajectory` (speeding up, braking,
    turning, about 100 m in 50 s, inside the world) over the world's terrain. Copter: 6 m above the start, the figure-eight.
    """
    import dataclasses

    from companion.types import CameraIntrinsics
    from sitl.harness.vio_sequences import Trajectory, rover_loop_trajectory, terrain_following_trajectory
    from sitl.world.generate import generate_world

    world = generate_world("meadow", "easy", seed)
    K = CameraIntrinsics.from_fov(size[0], size[1], 90.0)
    n0, e0 = world.start_ne_m
    gd = float(world.terrain_down_m(n0, e0))
    if vehicle == "rover":
        T = duration_s or 50.0
        tr = terrain_following_trajectory(rover_loop_trajectory(start_ne_m=(n0, e0)), world.terrain_down_m, T)
        seq = make_sequence(tr, T, imu_rate_hz=imu_rate_hz, imu=ImuModel(), intrinsics=K,
                            cam_pitch_down_rad=np.radians(10.0), cam_position_body_m=(0.2, 0.0, -0.5),
                            seed=seed, max_tracks=1)
    else:
        tr = copter_trajectory(40.0)
        tr = Trajectory(dataclasses.replace(tr.pos, c=np.array([n0, e0, gd - 6.0])), tr.euler)
        seq = make_sequence(tr, duration_s or 40.0, imu_rate_hz=imu_rate_hz, imu=ImuModel(), intrinsics=K,
                            cam_pitch_down_rad=0.35, seed=seed, max_tracks=1)
    return seq, world


def _sequence(vehicle: str, imu_rate_hz: float, seed: int) -> Sequence:
    if vehicle == "rover":
        return make_sequence(rover_trajectory(100.0, 2.0), 50.0, imu_rate_hz=imu_rate_hz, imu=ImuModel(),
                             pixel_sigma_px=0.7, seed=seed, ground_down_m=0.6)
    return make_sequence(copter_trajectory(40.0), 40.0, imu_rate_hz=imu_rate_hz, imu=ImuModel(), pixel_sigma_px=0.7, seed=seed)


def time_frontend_on_rendered(n_frames: int = 40, seed: int = 0, size: tuple[int, int] = DEFAULT_SIZE) -> dict[str, object]:
    """Median front-end time [ms] on rendered forest frames along a forward drive (frames ``size``).

    The renderer lives in another part of the simulator; where it is missing this says so.
    """
    try:
        from sitl.camera.render import Renderer
        from sitl.world.generate import generate_world
    except ImportError as e:  # renderer not built in this tree
        return {"frontend_ms_per_frame": None, "frontend_timing": f"renderer unavailable: {e}"}
    from companion.geometry import R_body_cam_forward, invert, make_T, so3_exp
    from companion.types import CameraIntrinsics
    from companion.vio.frontend import FeatureTracker

    K = CameraIntrinsics.from_fov(size[0], size[1], 90.0)
    world = generate_world("forest", "medium", seed)
    rend = Renderer(world, K)
    T_bc = make_T(R_body_cam_forward(np.radians(10.0)), np.array([0.2, 0.0, -0.3]))
    tracker = FeatureTracker(K)
    times, cpu, tracked = [], [], []
    T_prev = None
    for k in range(n_frames):
        T_wb = make_T(so3_exp([0.0, 0.0, 0.01 * k]), np.array([0.2 * k, 0.01 * k * k, -0.8]))
        T_wc = T_wb @ T_bc
        img = rend.render(T_wc).bgr
        R_cur_prev = None if T_prev is None else (invert(T_wc) @ T_prev)[:3, :3]
        t0, c0 = time.perf_counter(), time.process_time()
        tr = tracker.track(img, R_cur_prev)
        times.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
        tracked.append(tr.n_tracked)
        T_prev = T_wc
    return {
        "frontend_ms_per_frame": float(np.median(times[1:])),
        "frontend_cpu_ms_per_frame": float(np.median(cpu[1:])),
        "frontend_timing": f"FeatureTracker on {n_frames} rendered {size[0]}x{size[1]} forest frames (tracks not fed to the back end)",
        "frontend_median_tracked": float(np.median(tracked[1:])),
    }


def _clean(v: object) -> object:
    if isinstance(v, float) and not np.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    return float(v) if isinstance(v, np.floating) else v


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="companion bench vio", description=__doc__.splitlines()[0])
    ap.add_argument("--vehicle", choices=["rover", "copter"], default="rover")
    ap.add_argument("--rates", default="40,200", help="IMU rates [Hz], comma separated")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--size", type=parse_size, default=f"{DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]}", metavar="WxH",
                    help="rendered frames' size (90 deg horizontal field of view); default %(default)s: "
                         "the simulator's camera; 320x240 is the earlier, coarser setting")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--no-frontend-timing", action="store_true", help="skip timing the front end on rendered frames")
    ap.add_argument("--frontend", choices=["auto", "rendered", "synthetic"], default="auto",
                    help="rendered: images from the simulator's renderer through the front end; "
                         "synthetic: projected landmark tracks; auto: rendered when the renderer is available")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    limit_blas_threads(1)
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:
        pass
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    modes = [args.frontend]
    if args.frontend == "auto":
        try:
            import sitl.camera.render  # noqa: F401
            import sitl.world.generate  # noqa: F401

            modes = ["synthetic", "rendered"]
        except ImportError:
            modes = ["synthetic"]
    w, h = args.size
    report: dict[str, object] = {"vehicle": args.vehicle, "frontend": modes[-1], "rendered_size": f"{w}x{h}"}
    for mode in modes:
        note = (f"{w}x{h} frames (90 deg hfov) rendered in a meadow world -> FeatureTracker -> estimator; depth truth from the renderer"
                if mode == "rendered" else "back end fed projected landmark tracks (0.7 px noise, ids kept)")
        key = "runs" if mode == modes[0] else f"runs_{mode}"
        report[key] = _run_mode(args, mode)
        report[f"{key}_frontend"] = note
    if not args.no_frontend_timing and "rendered" not in modes:
        report.update(time_frontend_on_rendered(size=args.size))
    report = _clean(report)  # type: ignore[assignment]
    if args.json:
        print(json_text(report, indent=2))
    else:
        for k, runs in report.items():  # type: ignore[union-attr]
            if isinstance(runs, dict):
                for r, m in runs.items():
                    print(k, r, " ".join(f"{a}={b:.3f}" if isinstance(b, float) else f"{a}={b}" for a, b in m.items()))
            else:
                print(k, runs)
    return 0


def _run_mode(args: argparse.Namespace, mode: str) -> dict[str, object]:
    runs: dict[str, object] = {}
    cfg = vio_config_for(args.vehicle)
    for rate in [float(r) for r in args.rates.split(",")]:
        t0 = time.perf_counter()
        if mode == "rendered":
            seq, world = _rendered_sequence(args.vehicle, rate, args.seed, size=args.size)
            res = run_rendered(seq, world, cfg)
        else:
            seq = _sequence(args.vehicle, rate, args.seed)
            res = run_sequence(seq, cfg)
        m = metrics(seq, res)
        if mode == "rendered":
            m["frontend_ms_per_frame"] = float(np.median(res.frontend_ms))  # type: ignore[attr-defined]
        m["window_frames"] = cfg.estimator.window_size
        m["wall_s"] = time.perf_counter() - t0
        runs[f"imu_{int(rate)}hz"] = m
    return runs


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
