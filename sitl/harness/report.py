"""The picture of a mission report: the world from above with what the daemon mapped and did."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.mapping.grid import GridSpec


def _px_fn(world: Any, px_per_m: float, margin_m: float):
    (nmin, emin), (nmax, emax) = world.bounds_ne_m
    nmax += margin_m
    emin -= margin_m

    def px(n: float, e: float) -> tuple[int, int]:
        return int(round((e - emin) * px_per_m)), int(round((nmax - n) * px_per_m))

    return px


def _depth_panel(depth_m: NDArray | None, frame: NDArray | None, height_px: int) -> NDArray[np.uint8] | None:
    tiles = []
    if frame is not None:
        tiles.append(frame if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
    if depth_m is not None:
        d = np.asarray(depth_m, dtype=np.float32)
        ok = np.isfinite(d)
        scaled = np.zeros(d.shape, np.uint8)
        if ok.any():
            scaled[ok] = np.clip(255.0 * (1.0 - np.clip(d[ok], 0, 20) / 20.0), 0, 255).astype(np.uint8)
        col = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
        col[~ok] = 0
        tiles.append(col)
    if not tiles:
        return None
    w = max(t.shape[1] for t in tiles)
    panel = np.vstack([cv2.copyMakeBorder(t, 0, 4, 0, w - t.shape[1], cv2.BORDER_CONSTANT) for t in tiles])
    s = min(1.0, height_px / panel.shape[0])
    return cv2.resize(panel, (int(panel.shape[1] * s), int(panel.shape[0] * s)))


def draw_report(world: Any, T_world_sim: NDArray, report_dir: Path, truth_ne_m: NDArray, px_per_m: float = 10.0) -> Path:
    """Write ``report.png``: terrain and obstacles (truth), every cell the daemon's costmaps blocked
    during the mission (pale red), its last costmap's blocked cells (red), a planned path every 2 s
    (faint cyan), its last planned path (cyan), its own estimate of where it drove (magenta), the true path (yellow),
    and the last camera frame with its metric depth (near = red, far = blue, invalid = black)."""
    from sitl.world.draw import draw_top_view

    margin = 3.0
    img = draw_top_view(world, px_per_m, margin, truth_ne_m if len(truth_ne_m) > 1 else None)
    px = _px_fn(world, px_per_m, margin)
    off = np.asarray(T_world_sim[:2, 3], dtype=np.float64)
    dm_path = report_dir / "daemon" / "daemon_map.npz"
    depth = frame = None
    if dm_path.is_file():
        z = np.load(dm_path)
        if "ever_blocked_ne_m" in z and len(z["ever_blocked_ne_m"]):
            overlay = img.copy()
            half = max(1, int(0.5 * float(z["map_resolution_m"]) * px_per_m))
            for n, e in z["ever_blocked_ne_m"] + off:
                u, v = px(n, e)
                cv2.rectangle(overlay, (u - half, v - half), (u + half, v + half), (160, 160, 255), -1)
            img = cv2.addWeighted(overlay, 0.35, img, 0.65, 0)
        if "paths_ne_m" in z:
            q = z["paths_ne_m"]
            breaks = np.flatnonzero(np.isnan(q[:, 0]))
            overlay = img.copy()
            for seg in np.split(q, breaks):
                seg = seg[np.isfinite(seg[:, 0])]
                if len(seg) > 1:
                    cv2.polylines(overlay, [np.array([px(*(p + off)) for p in seg], np.int32)], False,
                                  (200, 200, 0), 1, cv2.LINE_AA)
            img = cv2.addWeighted(overlay, 0.5, img, 0.5, 0)
        if "costmap_blocked" in z and "costmap_origin_ij" in z:
            blocked = z["costmap_blocked"]
            oi, oj = (int(v) for v in z["costmap_origin_ij"])
            g = GridSpec(oi, oj, blocked.shape[0], float(z["map_resolution_m"]))
            overlay = img.copy()
            ii, jj = np.nonzero(blocked)
            if len(ii):
                ne = g.centres_ne(np.stack([ii, jj], 1)) + off
                half = max(1, int(0.5 * g.resolution_m * px_per_m))
                for n, e in ne:
                    u, v = px(n, e)
                    cv2.rectangle(overlay, (u - half, v - half), (u + half, v + half), (0, 0, 255), -1)
            img = cv2.addWeighted(overlay, 0.45, img, 0.55, 0)
        if "path_ne_m" in z and len(z["path_ne_m"]) > 1:
            pts = np.array([px(*(p + off)) for p in z["path_ne_m"]], np.int32)
            cv2.polylines(img, [pts], False, (255, 255, 0), 2, cv2.LINE_AA)
        if "driven_ne_m" in z and len(z["driven_ne_m"]) > 1:
            pts = np.array([px(*(p[1:3] + off)) for p in z["driven_ne_m"][::5]], np.int32)
            cv2.polylines(img, [pts], False, (255, 0, 255), 1, cv2.LINE_AA)
        depth = z["depth_m"] if "depth_m" in z else None
        frame = z["frame_bgr"] if "frame_bgr" in z else None
    panel = _depth_panel(depth, frame, img.shape[0])
    if panel is not None:
        pad = np.zeros((img.shape[0], panel.shape[1] + 6, 3), np.uint8)
        pad[: panel.shape[0], 6:] = panel
        img = np.hstack([img, pad])
    out = report_dir / "report.png"
    cv2.imwrite(str(out), img)
    return out
