"""``companion bench depth``: metric-depth quality on simulated sequences.

Pipeline per frame: world -> camera renderer (truth z-depth) -> relative inverse depth -> sparse
metric points -> :class:`companion.perception.pipeline.MetricDepthEstimator` (fit -> filter -> mask ->
sigma) -> scale checks. The estimator never sees the truth; the truth only scores it.

Relative inverse depth (``--backend``): ``emulator``, the depth-network *emulator* on the truth
(drifting affine, distance-growing error, edge smear, sky); ``onnx``, a depth network run by the
daemon's own runner on the rendered image (the shipped model unless ``--model PATH``). With ``onnx``
the emulator runs on the same sequences too, and ``side_by_side`` gives both backends' main figures;
where scikit-image is installed, ``middlebury`` gives the network's aligned figures on the real
Middlebury 2014 "Motorcycle" image (outside its training domain; figures only).

Sparse points: the VIO is not wired in here, so points are sampled the way a VIO would see them:
Shi-Tomasi corners of the rendered image, with the truth depth at the corner pixel, a depth error
that grows with distance (1-sigma ``0.015 + 0.004 z`` of z, as triangulation), and 10 % gross
outliers (x0.5-x2), all through the same :class:`~companion.types.SparsePoints` type.

Figures (medians/means over all frames after a 5-frame warm-up):

- ``aligned_abs_rel``, ``aligned_delta1``: the relative output itself after a per-frame least-squares
  affine alignment in inverse depth to the truth (pixels with truth within ``depth.max_range_m``):
  what the network (or emulator) knows, before any scale fit;
- ``abs_rel``, ``delta1`` (share with max(d/d*, d*/d) < 1.25), ``rmse_m``: valid output pixels with
  finite truth, the masked Kalman estimator (the daemon's own scale fit from the sparse points: what
  the map gets); ``abs_rel_by_filter`` compares Kalman, EMA (alpha 0.2)
  and no smoothing.
- ``scale_error_pct``: |median(d / d*) - 1| of the output, in percent (median over frames).
- ``phantom_rate_masked`` / ``_unmasked``: share of back-projected valid pixels (stride 4) lying in
  free space more than 0.3 m from any surface, with and without the edge mask;
  ``phantom_removed_pct`` = 1 - masked phantom count / unmasked phantom count;
  ``phantom_rate_truth`` is the same measure on the truth depth (the measure's own floor). Most
  remaining phantoms are the emulator's depth noise on far surfaces, which no mask removes; so the
  figures are also given for points within 6 m and for *mixed-depth* phantoms (``_mixed``: depth
  strictly between the nearest and farthest true surface within 9 px, i.e. the edge-smear wall).
- ``check_false_accept``: in a corruption suite where the sparse depths (and the VIO displacement)
  are scaled by a wrong factor, the number of frames whose depth scale error exceeds 10 % but whose
  scale consensus is HEALTHY; ``corrupted_frames_healthy`` counts every HEALTHY frame after the
  corruption started.
- ``stage_ms``: per stage (mask, fit, filter, sigma, total) at 640x480, one thread (OpenCV set to 1
  thread, numba kernels are serial), wall-clock medians over a replay of stored frames, plus
  ``cpu_total`` (median thread CPU time per frame: the one-core cost without preemption by other
  processes), ``wall_total_p25`` and ``best_of_runs`` (per-stage minimum: the uncontended cost); ``stage_ms_during_sequences`` is the same inside the sequence loop.
"""

from __future__ import annotations

import argparse
import logging
import math
import statistics
import sys
import time
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.geometry import R_from_euler, backproject_depth_image, make_T, transform_points
from companion.perception.config import DepthConfig
from companion.perception.pipeline import MetricDepthEstimator
from companion.run_stats import json_text
from companion.types import DepthMap, RelativeDepth, SparsePoints, Verdict
from sitl.camera.render import CameraModel, Renderer
from sitl.emulator import DepthNetworkEmulator, aligned_errors
from sitl.world import generate_world

log = logging.getLogger(__name__)

BODY_HEIGHT_M = 0.35  # body origin above the ground [m]
PHANTOM_M = 0.3  # a point farther than this from every surface, in free space, is a phantom [m]
FPS_HZ = 10.0
SPEED_M_S = 1.0
VIO_WINDOW_FRAMES = 20


@dataclass
class Pose:
    T_world_body: NDArray[np.float64]
    T_world_cam: NDArray[np.float64]


def levelled_body_pose(world, north_m: float, east_m: float, yaw_rad: float,  # type: ignore[no-untyped-def]
                       height_m: float = BODY_HEIGHT_M) -> NDArray[np.float64]:
    """``T_world_body`` of a body at (north, east) heading ``yaw_rad``, levelled on the terrain slope
    (roll and pitch from the terrain 0.5 m ahead, behind and to each side), ``height_m`` above it."""
    n, e = north_m, east_m
    fwd = np.array([math.cos(yaw_rad), math.sin(yaw_rad)])
    lat = np.array([-math.sin(yaw_rad), math.cos(yaw_rad)])
    d_f = world.terrain_down_m(n + 0.5 * fwd[0], e + 0.5 * fwd[1])
    d_b = world.terrain_down_m(n - 0.5 * fwd[0], e - 0.5 * fwd[1])
    d_r = world.terrain_down_m(n + 0.5 * lat[0], e + 0.5 * lat[1])
    d_l = world.terrain_down_m(n - 0.5 * lat[0], e - 0.5 * lat[1])
    pitch = math.atan2(d_b - d_f, 1.0)  # uphill (down decreasing ahead) = nose up
    roll = math.atan2(d_r - d_l, 1.0)
    R = R_from_euler(roll, pitch, yaw_rad)
    d = world.terrain_down_m(n, e)
    return make_T(R, np.array([n, e, d]) + R @ np.array([0.0, 0.0, -height_m]))


def rover_poses(world, cam: CameraModel, n_frames: int, start_offset_m: float = 0.0) -> list[Pose]:  # type: ignore[no-untyped-def]
    """Poses along the world's reference path at SPEED_M_S, body levelled on the terrain slope."""
    _, path = world.shortest_path()
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s_cum = np.concatenate([[0.0], np.cumsum(seg)])
    T_body_cam = cam.T_body_cam()
    out = []
    for k in range(n_frames):
        s = min(start_offset_m + k * SPEED_M_S / FPS_HZ, s_cum[-1] - 1.0)
        n = float(np.interp(s, s_cum, path[:, 0]))
        e = float(np.interp(s, s_cum, path[:, 1]))
        n2 = float(np.interp(s + 1.0, s_cum, path[:, 0]))
        e2 = float(np.interp(s + 1.0, s_cum, path[:, 1]))
        T_wb = levelled_body_pose(world, n, e, math.atan2(e2 - e, n2 - n))
        out.append(Pose(T_wb, T_wb @ T_body_cam))
    return out


def vio_like_points(bgr: NDArray, depth_m: NDArray, rng: np.random.Generator, stamp_s: float,
                    factor: float = 1.0, n_max: int = 300, outlier_share: float = 0.1) -> SparsePoints:
    """Sparse metric points at Shi-Tomasi corners with triangulation-like noise and gross outliers."""
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    c = cv2.goodFeaturesToTrack(grey, n_max, 0.01, 10)
    if c is None:
        return SparsePoints(stamp_s, np.zeros((0, 2)), np.zeros(0), np.zeros(0), "bench-vio-like")
    uv = c.reshape(-1, 2).astype(np.float64)
    r = np.clip(np.round(uv[:, 1]).astype(int), 0, depth_m.shape[0] - 1)
    q = np.clip(np.round(uv[:, 0]).astype(int), 0, depth_m.shape[1] - 1)
    z = depth_m[r, q].astype(np.float64)
    ok = np.isfinite(z) & (z > 0.3) & (z < 30.0)
    uv, z = uv[ok], z[ok]
    sig_rel = 0.015 + 0.004 * z
    zm = z * (1.0 + sig_rel * rng.standard_normal(len(z)))
    out = rng.random(len(z)) < outlier_share
    zm[out] = z[out] * rng.uniform(0.5, 2.0, int(out.sum()))
    zm *= factor
    return SparsePoints(stamp_s, uv, zm, sig_rel * z * factor, "bench-vio-like")


def depth_errors(dm: DepthMap, truth: NDArray, max_m: float) -> dict[str, float] | None:
    t = truth.astype(np.float64)
    ok = dm.valid & np.isfinite(t) & (t > 0) & (t <= max_m)
    if ok.sum() < 100:
        return None
    d, g = dm.depth_m[ok].astype(np.float64), t[ok]
    ratio = d / g
    return {
        "abs_rel": float(np.mean(np.abs(d - g) / g)),
        "delta1": float(np.mean(np.maximum(ratio, 1.0 / ratio) < 1.25)),
        "rmse_m": float(np.sqrt(np.mean((d - g) ** 2))),
        "scale_error_pct": float(abs(np.median(ratio) - 1.0) * 100.0),
        "valid_fraction": float(dm.valid.mean()),
    }


RANGE_BANDS_M = ((0.0, 5.0), (5.0, 10.0), (10.0, 20.0))  # true z-depth bands of the range figures [m]


def band_sums(dm: DepthMap, truth: NDArray,
              bands_m: tuple[tuple[float, float], ...] = RANGE_BANDS_M) -> dict[str, list[float]]:
    """Per true-depth band ``"lo-hi"``: [pixels, sum of |d - d*| / d*, pixels with max(d/d*, d*/d) < 1.25]
    over the valid output pixels with finite truth in (lo, hi] m (add frames up, then :func:`band_figures`)."""
    t = truth.astype(np.float64)
    ok = dm.valid & np.isfinite(t) & (t > 0)
    d, g = dm.depth_m[ok].astype(np.float64), t[ok]
    out = {}
    for lo, hi in bands_m:
        m = (g > lo) & (g <= hi)
        dd, gg = d[m], g[m]
        ratio = dd / gg
        out[f"{lo:g}-{hi:g}"] = [float(m.sum()), float(np.sum(np.abs(dd - gg) / gg)),
                                 float(np.sum(np.maximum(ratio, 1.0 / ratio) < 1.25))]
    return out


def add_band_sums(acc: dict[str, list[float]], sums: dict[str, list[float]]) -> None:
    for k, v in sums.items():
        acc[k] = [a + b for a, b in zip(acc.get(k, [0.0, 0.0, 0.0]), v)]


def band_figures(acc: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    """``{band: {"abs_rel", "delta1", "pixels"}}`` pooled over the pixels :func:`add_band_sums` added."""
    return {k: {"abs_rel": round(s / n, 4) if n else math.nan, "delta1": round(d / n, 4) if n else math.nan,
                "pixels": int(n)} for k, (n, s, d) in acc.items()}


def phantoms(world, depth_m: NDArray, valid: NDArray, K, T_world_cam: NDArray,  # type: ignore[no-untyped-def]
             bands: dict[str, NDArray] | None = None, stride: int = 4, near_m: float = 6.0) -> dict[str, int]:
    """Phantom counts of the back-projected valid pixels on a ``stride`` grid.

    Returns counts ``{"": phantoms, "_n": points, "_near": ..., "_near_n": ...}`` (near: z <= ``near_m``)
    plus the same for each named pixel mask in ``bands`` (e.g. the band around true depth edges).
    """
    pts, idx = backproject_depth_image(K, depth_m, valid, stride=stride)
    out: dict[str, int] = {}
    if len(pts) == 0:
        return out
    pw = transform_points(T_world_cam, pts.astype(np.float64))
    ph = world.is_free(pw) & (world.distance_to_surface_m(pw) > PHANTOM_M)
    sel = {"": np.ones(len(pts), bool), "_near": pts[:, 2] <= near_m}
    for name, m in (bands or {}).items():
        if isinstance(m, tuple):  # (local truth min, local truth max): "mixed" = strictly between two surfaces
            lo, hi = m[0].reshape(-1)[idx], m[1].reshape(-1)[idx]
            z = pts[:, 2]
            sel["_" + name] = (hi > 1.5 * lo) & (z > lo + PHANTOM_M) & (z < hi - PHANTOM_M)
        else:
            sel["_" + name] = np.asarray(m).reshape(-1)[idx]
    for name, m in sel.items():
        out[name] = int((ph & m).sum())
        out[name + "_n"] = int(m.sum())
    return out


def _add_phantoms(acc: dict, key: str, counts: dict[str, int]) -> None:
    for suffix, v in counts.items():
        acc[key + suffix] = acc.get(key + suffix, 0) + v


def truth_local_range(truth_m: NDArray, radius_px: int = 9) -> tuple[NDArray, NDArray]:
    """(min, max) of the true depth in a (2r+1)^2 window; sky counts as 1000 m. A point whose depth is
    strictly between the two, where they differ by more than x1.5, sits *between* two surfaces: the
    mixed-depth phantom that edge smear produces."""
    z = np.where(np.isfinite(truth_m) & (truth_m > 0), truth_m, 1000.0).astype(np.float32)
    k = np.ones((2 * radius_px + 1, 2 * radius_px + 1), np.uint8)
    return cv2.erode(z, k), cv2.dilate(z, k)


def run_sequence(scenario: str, seed: int, n_frames: int, cfg: DepthConfig, corruption: float | None,
                 corrupt_from: int, warmup: int, stats: dict, model=None,  # type: ignore[no-untyped-def]
                 camera_wh: tuple[int, int] = (640, 480)) -> None:
    """One sequence; ``model`` (an OnnxDepthModel) runs on the rendered image, else the emulator on the truth."""
    world = generate_world(scenario, "medium", seed)
    cam = CameraModel(width=camera_wh[0], height=camera_wh[1])
    K = cam.intrinsics()
    rend = Renderer(world, K)
    emu = DepthNetworkEmulator(seed=seed)
    rng = np.random.default_rng(1000 + seed)
    poses = rover_poses(world, cam, n_frames)
    mount_h = BODY_HEIGHT_M - float(cam.position_body_m[2])  # camera above the ground along body z [m]
    suite = "clean" if corruption is None else "corrupt"
    ests = {"kalman": MetricDepthEstimator(cfg)}
    if suite == "clean":
        cfg_nomask = DepthConfig(**{**cfg.__dict__, "edge_mask": False})
        cfg_ema = DepthConfig(**{**cfg.__dict__})
        cfg_ema.filter = type(cfg.filter)(**{**cfg.filter.__dict__, "kind": "ema"})
        cfg_raw = DepthConfig(**{**cfg.__dict__, "smoothing": False})
        ests.update({"unmasked": MetricDepthEstimator(cfg_nomask), "ema": MetricDepthEstimator(cfg_ema),
                     "none": MetricDepthEstimator(cfg_raw)})
    true_pos = [p.T_world_body[:3, 3] for p in poses]
    for k, pose in enumerate(poses):
        stamp = k / FPS_HZ
        ro = rend.render(pose.T_world_cam, rng=rng)
        rel = model.predict(ro.bgr, stamp) if model is not None else \
            RelativeDepth(stamp, emu.process(ro.depth_m), "emulator")
        if suite == "clean" and k >= warmup:
            stats["clean"]["aligned"].append(aligned_errors(rel.inv_depth, ro.depth_m, cfg.max_range_m))
        factor = corruption if (corruption is not None and k >= corrupt_from) else 1.0
        pts = vio_like_points(ro.bgr, ro.depth_m, rng, stamp, factor)
        vio_d = ekf_d = None
        if k >= VIO_WINDOW_FRAMES:
            d_true = true_pos[k] - true_pos[k - VIO_WINDOW_FRAMES]
            ekf_d = d_true + 0.03 * rng.standard_normal(3)  # GPS-aided EKF, 3 cm per axis over the window
            vio_d = factor * d_true + 0.02 * rng.standard_normal(3)
        band = truth_local_range(ro.depth_m) if suite == "clean" else None
        for name, est in ests.items():
            dm = est.update(rel, pts, pose.T_world_cam, K)
            if k < warmup:
                continue
            if name == "kalman":
                cons = est.check_scale(dm, mounting_height_m=mount_h, vio_displacement_m=vio_d,
                                       ekf_displacement_m=ekf_d, ekf_healthy=True, include_vio=True)
                err = depth_errors(dm, ro.depth_m, cfg.max_range_m)
                stats[suite]["verdicts"].append(cons.verdict.value)
                if suite == "clean":
                    stats["stage_ms"].append(dict(est.status.stage_ms))
                    if err:
                        stats["clean"]["errors"].append(err)
                    _add_phantoms(stats["phantom"], "masked",
                                  phantoms(world, dm.depth_m, dm.valid, K, pose.T_world_cam, {"mixed": band}))
                    tv = np.isfinite(ro.depth_m) & (ro.depth_m <= cfg.max_range_m)
                    _add_phantoms(stats["phantom"], "truth", phantoms(world, ro.depth_m, tv, K, pose.T_world_cam))
                elif k >= corrupt_from:
                    scale_err = err["scale_error_pct"] if err else 0.0
                    healthy = cons.verdict is Verdict.HEALTHY
                    stats["corrupt"]["frames"] += 1
                    stats["corrupt"]["healthy"] += int(healthy)
                    stats["corrupt"]["false_accept"] += int(healthy and scale_err > 10.0)
                    stats["corrupt"]["bad_scale_frames"] += int(scale_err > 10.0)
            elif name == "unmasked":
                _add_phantoms(stats["phantom"], "unmasked",
                              phantoms(world, dm.depth_m, dm.valid, K, pose.T_world_cam, {"mixed": band}))
            if suite == "clean":
                err = depth_errors(dm, ro.depth_m, cfg.max_range_m)
                if err:
                    stats["by_filter"].setdefault(name, []).append(err["abs_rel"])


def time_stages(cfg: DepthConfig, n_frames: int = 5, repeats: int = 20) -> dict[str, float]:
    """Median per-stage milliseconds of the estimator at 640x480, replaying a few stored frames."""
    world = generate_world("forest", "medium", 0)
    cam = CameraModel()
    K = cam.intrinsics()
    rend = Renderer(world, K)
    emu = DepthNetworkEmulator(seed=0)
    rng = np.random.default_rng(0)
    frames = []
    for k, pose in enumerate(rover_poses(world, cam, n_frames)):
        ro = rend.render(pose.T_world_cam, rng=rng)
        frames.append((RelativeDepth(k / FPS_HZ, emu.process(ro.depth_m), "emulator"),
                       vio_like_points(ro.bgr, ro.depth_m, rng, k / FPS_HZ), pose.T_world_cam))
    est = MetricDepthEstimator(cfg)
    samples: list[dict[str, float]] = []
    cpu: list[float] = []
    for r in range(repeats):
        for k, (rel, pts, T) in enumerate(frames):
            stamp = (r * n_frames + k) / FPS_HZ
            c0 = time.thread_time()
            est.update(RelativeDepth(stamp, rel.inv_depth, rel.source), pts, T, K)
            c1 = time.thread_time()
            if r > 0:  # the first pass compiles / warms caches
                samples.append(dict(est.status.stage_ms))
                cpu.append((c1 - c0) * 1e3)
    out = {key: round(statistics.median(s[key] for s in samples), 3) for key in samples[0]}
    # wall-clock stages include time this process was preempted on a shared machine; the thread's
    # CPU time per frame is the one-core cost itself
    out["cpu_total"] = round(statistics.median(cpu), 3)
    out["wall_total_p25"] = round(float(np.percentile([s["total"] for s in samples], 25)), 3)
    out["best_of_runs"] = {key: round(min(s[key] for s in samples), 3) for key in samples[0]}
    return out


def run_backend(args: argparse.Namespace, cfg: DepthConfig, model, camera_wh: tuple[int, int]) -> dict:  # type: ignore[no-untyped-def]
    """Every clean and corrupted sequence with one backend (``model`` None: the emulator); the figures."""
    warmup = 5
    stats: dict = {"clean": {"errors": [], "verdicts": [], "aligned": []},
                   "corrupt": {"verdicts": [], "frames": 0, "healthy": 0, "false_accept": 0, "bad_scale_frames": 0},
                   "stage_ms": [], "by_filter": {}, "phantom": {}}
    scen = [s for s in args.scenarios.split(",") if s]
    for sc in scen:
        for seed in range(args.seeds):
            run_sequence(sc, seed, args.frames, cfg, None, 0, warmup, stats, model, camera_wh)
            # corruption suite: a VIO scale failure mid-run (x1.5, x0.65) and one from the start (x1.3)
            for factor, start in ((1.5, args.frames // 3), (0.65, args.frames // 3), (1.3, 0)):
                run_sequence(sc, seed, args.frames, cfg, factor, start, 0 if start == 0 else warmup, stats, model,
                             camera_wh)
    errs = stats["clean"]["errors"]
    aligned = stats["clean"]["aligned"]
    ph = stats["phantom"]

    def med(key: str) -> float:
        return round(statistics.median(e[key] for e in errs), 4) if errs else math.nan

    def mean(key: str, of: list | None = None) -> float:
        of = errs if of is None else of
        return round(statistics.fmean(e[key] for e in of), 4) if of else math.nan

    stage_seq = {k: round(statistics.median(s[k] for s in stats["stage_ms"]), 3) for k in stats["stage_ms"][0]} \
        if stats["stage_ms"] else {}
    rate = lambda a, n: round(a / n, 5) if n else math.nan  # noqa: E731
    verdicts = stats["clean"]["verdicts"]

    def removed(suffix: str) -> float:
        m, u = ph.get("masked" + suffix, 0), ph.get("unmasked" + suffix, 0)
        return round(100.0 * (1.0 - m / u), 1) if u else math.nan
    return {
        "backend": "emulator" if model is None else f"onnx:{model.path.name}",
        "sequences": len(scen) * args.seeds, "frames_per_sequence": args.frames,
        "resolution": f"{camera_wh[0]}x{camera_wh[1]}",
        "aligned_abs_rel": mean("abs_rel", aligned), "aligned_delta1": mean("delta1", aligned),
        "abs_rel": mean("abs_rel"), "abs_rel_median": med("abs_rel"), "delta1": mean("delta1"),
        "rmse_m": mean("rmse_m"), "scale_error_pct": med("scale_error_pct"),
        "valid_fraction": mean("valid_fraction"),
        "abs_rel_by_filter": {k: round(statistics.fmean(v), 4) for k, v in stats["by_filter"].items()},
        "phantom_rate_masked": rate(ph.get("masked", 0), ph.get("masked_n", 0)),
        "phantom_rate_unmasked": rate(ph.get("unmasked", 0), ph.get("unmasked_n", 0)),
        "phantom_removed_pct": removed(""),
        "phantom_rate_truth": rate(ph.get("truth", 0), ph.get("truth_n", 0)),
        "phantom_rate_masked_within_6m": rate(ph.get("masked_near", 0), ph.get("masked_near_n", 0)),
        "phantom_rate_unmasked_within_6m": rate(ph.get("unmasked_near", 0), ph.get("unmasked_near_n", 0)),
        "phantom_removed_within_6m_pct": removed("_near"),
        "phantom_rate_masked_mixed": rate(ph.get("masked_mixed", 0), ph.get("masked_n", 0)),
        "phantom_rate_unmasked_mixed": rate(ph.get("unmasked_mixed", 0), ph.get("unmasked_n", 0)),
        "phantom_removed_mixed_pct": removed("_mixed"),
        "phantom_share_mixed_unmasked": rate(ph.get("unmasked_mixed", 0), ph.get("unmasked", 0)),
        "check_false_accept": stats["corrupt"]["false_accept"],
        "corrupted_frames": stats["corrupt"]["frames"],
        "corrupted_frames_bad_scale": stats["corrupt"]["bad_scale_frames"],
        "corrupted_frames_healthy": stats["corrupt"]["healthy"],
        "clean_verdicts": {v.value: verdicts.count(v.value) for v in Verdict},
        "stage_ms_during_sequences": stage_seq,
    }


# Middlebury 2014 "Motorcycle" as scikit-image ships it (the full pair down-sampled by 4): the published
# calibration (cam0 f = 3979.911 px, doffs = 124.343 px, baseline 193.001 mm) scaled by 1/4, the
# baseline unchanged: z = baseline * f / (disparity + doffs)
MIDDLEBURY_F_PX = 3979.911 / 4
MIDDLEBURY_DOFFS_PX = 124.343 / 4
MIDDLEBURY_BASELINE_M = 0.193001
MIDDLEBURY_CXY_PX = (311.193, 254.877)


def middlebury_motorcycle() -> tuple[NDArray[np.uint8], NDArray[np.float64]]:
    """The left image (RGB uint8 ``[500, 741, 3]``) and its true z-depth [m] (NaN where unknown).
    ImportError without scikit-image."""
    from skimage import data as skimage_data

    left, _, disp = skimage_data.stereo_motorcycle()
    z = MIDDLEBURY_BASELINE_M * MIDDLEBURY_F_PX / (disp.astype(np.float64) + MIDDLEBURY_DOFFS_PX)
    z[~np.isfinite(disp)] = np.nan
    return left, z


def middlebury_figures(model) -> dict:  # type: ignore[no-untyped-def]
    """The network's AbsRel / delta1 after affine alignment on the Middlebury image (no bound: a
    real indoor scene, far outside the simulated worlds it was trained on)."""
    try:
        left, z = middlebury_motorcycle()
    except ImportError:
        return {"skipped": "scikit-image is not installed (it ships the Middlebury image)"}
    inv = model.predict(cv2.cvtColor(left, cv2.COLOR_RGB2BGR), 0.0).inv_depth
    e = aligned_errors(inv, z, max_depth_m=100.0)
    return {"aligned_abs_rel": round(e["abs_rel"], 4), "aligned_delta1": round(e["delta1"], 4)}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="companion bench depth", description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40, help="frames per sequence (10 Hz)")
    ap.add_argument("--seeds", type=int, default=2, help="worlds per scenario")
    ap.add_argument("--scenarios", default="forest,meadow")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--backend", choices=("emulator", "onnx"), default="emulator",
                    help="relative depth from the emulator, or from the depth network (with the emulator side by side)")
    ap.add_argument("--model", default="shipped", help="onnx: an ONNX file, or 'shipped' (the packaged model)")
    ap.add_argument("--resolution", default="640x480", help="camera WIDTHxHEIGHT")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    cv2.setNumThreads(1)
    cfg = DepthConfig()
    try:
        w, h = (int(v) for v in args.resolution.lower().split("x"))
        if w < 64 or h < 48:
            raise ValueError
    except ValueError:
        print(f"companion bench depth: --resolution must be WIDTHxHEIGHT (at least 64x48), got {args.resolution!r}",
              file=sys.stderr)
        return 2
    model = None
    if args.backend == "onnx":
        from companion.errors import CompanionError
        from companion.io.onnx_model import load_depth_model

        try:  # the daemon's loader, one thread as on the benchmark's other stages
            cfg.model = replace(cfg.model, providers=("CPU",), intra_op_threads=1)
            model = load_depth_model(cfg, None if args.model == "shipped" else args.model)
        except CompanionError as e:
            print(f"companion bench depth: {e}", file=sys.stderr)
            return 2
    t0 = time.perf_counter()
    result = run_backend(args, cfg, model, (w, h))
    if model is not None:
        emu = run_backend(args, cfg, None, (w, h))
        keys = ("aligned_abs_rel", "aligned_delta1", "abs_rel", "delta1", "rmse_m", "scale_error_pct",
                "valid_fraction", "phantom_rate_masked", "phantom_rate_masked_within_6m", "check_false_accept",
                "corrupted_frames_healthy")
        result["side_by_side"] = {"onnx": {k: result[k] for k in keys}, "emulator": {k: emu[k] for k in keys}}
        result["middlebury"] = middlebury_figures(model)
    result["stage_ms"] = time_stages(cfg)
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    if args.json:
        print(json_text(result))
    else:
        for k, v in result.items():
            print(f"{k:>28}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
