"""``companion bench ditch``: at what range a rover's map first flags a ditch, against the range its
speed limit assumes, per approach.

A rover drives straight at a ditch (``mapping.negative_obstacle_width_m`` wide, 0.8 m deep, flat
ground, an exact ray-cast scene) from 6 m, one camera frame per ``step_m`` (its cruise speed at the
camera's rate), with the daemon's camera mounting; each frame goes through the daemon's own depth
path (the depth-network emulator's relative depth, the scale fit on sparse points drawn from the
truth, the filter, the edge mask, the sigma) and its own map (:class:`~companion.mapping.mapper.Mapper`).
Per approach (lateral offsets and headings across the ditch):

- ``hidden_at_m``: the camera's horizontal distance to the ditch's near edge when a cell of the
  ditch on the rover's line (along its heading) first turns *negative* (hidden ground: the rover keeps able to stop
  before it) and ``lethal_at_m`` when one first blocks the path;
- ``assumed_m``: the range the speed limit lets the rover stop within (``companion.stages.sensing_range_m``),
  ``speed_m_s`` the speed the daemon's setpoint generator allows for it (its stop reserve kept:
  stop margin + footprint + clearance), ``stopping_m`` the distance the camera travels before the
  rover stands (latency x v + v^2 / 2a) plus the footprint's reach ahead of the camera;
- ``margin_m``: ``hidden_at_m - stopping_m``, what is left of the ground before the ditch when the
  rover stands (negative: it is in the ditch); ``reserve_kept_m``: ``hidden_at_m - assumed_m`` + the
  stop reserve, the part of the reserve the speed limit plans with that the ditch leaves (below the
  reserve: the limit assumed a range the ditch was not seen at).

``--depth true`` runs the exact depth instead (the map's own geometry, no network error).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from typing import Any

import numpy as np

from companion.run_stats import json_text

DITCH_DEPTH_M = 0.8
START_M = 6.0  # the camera's distance to the near edge at the first frame [m]
APPROACHES = ((0.0, 0.0), (0.4, 0.0), (-0.4, 0.0), (0.0, 10.0), (0.0, -10.0), (0.8, 5.0))  # (east [m], yaw [deg])


def approach(cfg: Any, width: int, height: int, east_m: float, yaw_deg: float, depth: str, seed: int,
             step_m: float) -> dict[str, Any]:
    """One straight approach (module doc)."""
    from companion.app import T_body_cam_from_config
    from companion.mapping.mapper import Mapper
    from companion.perception.pipeline import MetricDepthEstimator
    from companion.planning.setpoints import SetpointGenerator
    from companion.stages import sensing_range_m
    from companion.geometry.se3 import R_from_euler, make_T
    from companion.types import CameraIntrinsics, RelativeDepth
    from sitl.emulator import DepthNetworkEmulator
    from sitl.harness.bench_pipeline import AnalyticScene, truth_points

    w = cfg.mapping.negative_obstacle_width_m
    edge_n = 10.0
    scene = AnalyticScene(ditches=[(edge_n, edge_n + w, -4.0, 4.0, DITCH_DEPTH_M)])
    K = CameraIntrinsics.from_fov(width, height, 90.0)
    T_bc = T_body_cam_from_config(cfg)
    cam_fwd_m, cam_h = float(T_bc[0, 3]), -float(T_bc[2, 3])
    yaw = math.radians(yaw_deg)
    mapper = Mapper(cfg.mapping, cfg.vehicle, cfg.planning.clearance_m)
    est = MetricDepthEstimator(cfg.depth)
    emu = DepthNetworkEmulator(seed=seed)
    rng = np.random.default_rng(seed)
    a = cfg.vehicle.max_accel_m_s2
    hidden_at = lethal_at = None
    assumed: list[float] = []
    d = START_M
    k = 0
    while d > 0.2 and (hidden_at is None or lethal_at is None):
        # the camera d metres (along north) before the near edge
        cam_n = edge_n - d
        body_n, body_e = cam_n - cam_fwd_m * math.cos(yaw), east_m - cam_fwd_m * math.sin(yaw)
        T_wc = make_T(R_from_euler(0.0, 0.0, yaw), [body_n, body_e, 0.0]) @ T_bc
        truth = scene.depth_map(K, T_wc, stamp_s=0.1 * k)
        if depth == "true":
            dm = truth
        else:
            z = truth.depth_m
            pts = truth_points(z, rng, 0.1 * k, 150, 0.02, 0.0, cfg.depth.fit.min_depth_m, cfg.depth.max_range_m)
            dm = est.update(RelativeDepth(0.1 * k, emu.process(z), "emulator"), pts, T_wc, K)
        cm = mapper.update(dm, (body_n, body_e, 0.0))
        if k > 0:  # the first frame's range is no figure (the map is one frame old)
            assumed.append(sensing_range_m(cfg, dm, cam_h))
        # the ditch's cells on the rover's line (from the camera along its heading, across the ditch)
        t = np.linspace(d, d + w, 9) / math.cos(yaw)
        line = np.column_stack([cam_n + t * math.cos(yaw), east_m + t * math.sin(yaw)])
        along = d / math.cos(yaw)  # the camera's distance to the near edge along its heading
        ii, jj = zip(*(cm.cell_of(float(n), float(e)) for n, e in line))
        ii, jj = np.array(ii), np.array(jj)
        inside = (ii >= 0) & (ii < cm.grid.size) & (jj >= 0) & (jj < cm.grid.size)
        ii, jj = ii[inside], jj[inside]
        if hidden_at is None and (cm.negative[ii, jj].any() or np.isinf(cm.cost[ii, jj]).any()):
            hidden_at = round(along, 2)
        if lethal_at is None and (cm.clearance_m[ii, jj] < 0.5 * cm.grid.resolution_m).any():
            lethal_at = round(along, 2)
        d -= step_m
        k += 1
    r = statistics.median(assumed) if assumed else float("nan")
    gen = SetpointGenerator(cfg.planning, cfg.vehicle)
    speed = gen.speed_limit(r)
    reach = max(cfg.vehicle.footprint_radius_m - cam_fwd_m, 0.0)  # the body ahead of the camera
    stopping = cfg.planning.latency_s * speed + speed * speed / (2.0 * a) + reach
    return {"east_m": east_m, "yaw_deg": yaw_deg, "hidden_at_m": hidden_at, "lethal_at_m": lethal_at,
            "assumed_m": round(r, 2), "speed_m_s": round(speed, 2), "stopping_m": round(stopping, 2),
            "margin_m": None if hidden_at is None else round(hidden_at - stopping, 2),
            "reserve_kept_m": None if hidden_at is None else round(hidden_at - r + gen.stop_reserve_m, 2)}


def rover_config(decel_m_s2: float, edge_loss_deg: float | None = None) -> Any:
    """The daemon's rover configuration as the missions run it (scale-only fit); ``edge_loss_deg``
    sets ``mapping.hidden_edge_loss_deg`` (None: the default)."""
    from companion.config import Config

    cfg = Config()
    if edge_loss_deg is not None:
        cfg.mapping.hidden_edge_loss_deg = edge_loss_deg
    cfg.vehicle.kind = "rover"
    cfg.vehicle.max_accel_m_s2 = decel_m_s2
    cfg.depth.fit.mode = "scale_only"
    return cfg


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="companion bench ditch", description=__doc__.split("\n\n")[0])
    ap.add_argument("--depth", choices=("emulator", "true"), default="emulator")
    ap.add_argument("--resolution", default="320x240", help="WxH of the camera (the missions' 320x240)")
    ap.add_argument("--decel", type=float, default=1.0,
                    help="braking deceleration [m/s^2] (the simulated car's 1.0, as the missions configure it)")
    ap.add_argument("--step-m", type=float, default=0.12, help="distance between frames [m] (1.2 m/s at 10 Hz)")
    ap.add_argument("--edge-loss-deg", type=float, default=None,
                    help="mapping.hidden_edge_loss_deg of the speed limit's range model (default: the configuration's)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    try:
        width, height = (int(x) for x in a.resolution.lower().split("x"))
    except ValueError:
        ap.error(f"--resolution is WxH, got {a.resolution!r}")
    if not (a.decel > 0 and a.step_m > 0):
        ap.error("--decel and --step-m must be > 0")
    import cv2
    import numba

    from companion.planning.setpoints import SetpointGenerator

    cv2.setNumThreads(1)
    numba.set_num_threads(1)
    cfg = rover_config(a.decel, a.edge_loss_deg)
    try:
        cfg.mapping.validate()
    except ValueError as e:
        ap.error(f"--edge-loss-deg: {e}")
    rows = [approach(cfg, width, height, e, y, a.depth, a.seed + i, a.step_m) for i, (e, y) in enumerate(APPROACHES)]
    flagged = [r["hidden_at_m"] for r in rows if r["hidden_at_m"] is not None]
    out = {"depth": a.depth, "resolution": f"{width}x{height}", "ditch_width_m": cfg.mapping.negative_obstacle_width_m,
           "edge_loss_deg": cfg.mapping.hidden_edge_loss_deg,
           "ditch_depth_m": DITCH_DEPTH_M, "decel_m_s2": a.decel,
           "hidden_at_m_min": min(flagged) if flagged else None,
           "hidden_at_m_median": statistics.median(flagged) if flagged else None,
           "assumed_m_median": statistics.median(r["assumed_m"] for r in rows),
           "margin_m_min": min((r["margin_m"] for r in rows if r["margin_m"] is not None), default=None),
           "reserve_kept_m_min": min((r["reserve_kept_m"] for r in rows if r["reserve_kept_m"] is not None),
                                     default=None),
           "stop_reserve_m": SetpointGenerator(cfg.planning, cfg.vehicle).stop_reserve_m,
           "missed": sum(r["hidden_at_m"] is None for r in rows), "approaches": rows}
    print(json_text(out, indent=1 if a.json else None))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
