"""The daemon's run statistics and the report it writes when it stops.

:class:`Stats` is what the stages count and time while the daemon runs, every series bounded (a
daemon runs for hours; its memory must not grow with the run's length). :func:`write_report` writes
``daemon_map.npz`` (the map, costmap, track and paths, the newest depth and frame, for the run
report's picture) and ``daemon_summary.json`` (counts, timings, gate events, link counters).
"""

from __future__ import annotations

import json
import math
import time
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from numpy.typing import NDArray

from companion import clock

STAGE_SAMPLES = 2000  # per-stage timings kept at the start and at the end of a run
# a stage step that ran on a core for less than this share of its wall time waited for one: the
# machine, not the code, set its latency then
STARVED_CPU_SHARE = 0.67


def json_text(obj: Any, indent: int | None = None) -> str:
    """``obj`` as strict JSON: NaN and infinities (a figure not measured) become null, numpy scalars
    plain numbers (``json.dumps`` would write NaN, which JSON readers refuse)."""
    def clean(x: Any) -> Any:
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple, np.ndarray)):
            return [clean(v) for v in x]
        if isinstance(x, np.generic):
            x = x.item()
        if isinstance(x, float) and not math.isfinite(x):
            return None
        return x
    return json.dumps(clean(obj), indent=indent, allow_nan=False)


@dataclass
class Stats:
    frames: int = 0
    depth_maps: int = 0
    depth_maps_unmapped: int = 0  # not fused: their scale verdict was "failed"
    depth_maps_without_odometry: int = 0  # fitted without the frame's metric points (they came too late)
    frames_not_tracked: int = 0  # fell out of the odometry's queue (it was that far behind)
    frames_tracked_only: int = 0  # tracked by the odometry's front end, not solved (newer frames waited)
    control_period_ms: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))  # control loop, tick to tick
    estimate_jumps: int = 0  # jumps of the EKF's estimate (each restarted the map)
    # metric points the dense depth contradicted and that were written into it (depth.point_overlay)
    overlay_near_points: int = 0
    overlay_far_points: int = 0
    overlay_frames: int = 0  # depth maps with at least one
    plans: int = 0
    plan_failures: int = 0
    setpoints: int = 0
    holds: int = 0
    # bounded, every one: the daemon runs for hours (a soak's memory must not grow with its length);
    # the report's track and paths are the last hour's
    latency_ms: deque[float] = field(default_factory=lambda: deque(maxlen=10_000))  # camera capture -> first setpoint from it
    stage_ms: dict[str, deque[float]] = field(default_factory=dict)  # the newest STAGE_SAMPLES of each stage
    stage_ms_first: dict[str, list[float]] = field(default_factory=dict)  # the first STAGE_SAMPLES (start against end)
    gate_events: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=5_000))
    driven_ne_m: deque[tuple[float, float, float]] = field(default_factory=lambda: deque(maxlen=36_000))
    paths_ne_m: deque[NDArray[np.float64]] = field(default_factory=lambda: deque(maxlen=1_800))  # one every PATH_RECORD_S

    # per stage step: its thread's CPU time / its wall time (1 = it never waited for a core)
    cpu_share: dict[str, deque[float]] = field(default_factory=dict)

    def add_cpu_share(self, name: str, wall_s: float, cpu_s: float) -> None:
        """One step of a stage: ``wall_s`` on the wall (not the daemon's clock: a simulator's speedup
        does not slow the machine) and ``cpu_s`` on its thread (``time.thread_time``)."""
        if wall_s > 1e-4:
            self.cpu_share.setdefault(name, deque(maxlen=10_000)).append(min(cpu_s / wall_s, 1.0))

    @contextmanager
    def cpu_share_of(self, name: str) -> Iterator[None]:
        """Time the step inside the ``with`` block for :meth:`add_cpu_share`."""
        w0, c0 = time.perf_counter(), time.thread_time()
        yield
        self.add_cpu_share(name, time.perf_counter() - w0, time.thread_time() - c0)

    def add_ms(self, name: str, ms: float) -> None:
        self.stage_ms.setdefault(name, deque(maxlen=STAGE_SAMPLES)).append(ms)
        first = self.stage_ms_first.setdefault(name, [])
        if len(first) < STAGE_SAMPLES:
            first.append(ms)


def compute_budget(stats: Stats, latency_budget_ms: float) -> dict[str, Any]:
    """Whether the machine gave the daemon its compute (``daemon_summary.json``'s ``compute_budget``):
    the share of camera-to-setpoint latencies within ``latency_budget_ms`` (what the speed limit
    assumes, ``planning.latency_s``), and per stage the median share of its wall time its thread ran
    on a core, with the share of steps that waited for one (``STARVED_CPU_SHARE``). A mission that
    failed with a low ``latency_within_share`` and many starved steps failed on a starved machine."""
    lat = np.asarray(stats.latency_ms, dtype=np.float64)
    steps = [np.asarray(v, dtype=np.float64) for v in stats.cpu_share.values() if v]
    allv = np.concatenate(steps) if steps else np.zeros(0)
    return {
        "latency_budget_ms": latency_budget_ms,
        "latency_within_share": round(float(np.mean(lat <= latency_budget_ms)), 4) if lat.size else None,
        "cpu_share_median": {k: round(float(np.median(v)), 3) for k, v in stats.cpu_share.items() if v},
        "starved_step_share": round(float(np.mean(allv < STARVED_CPU_SHARE)), 4) if allv.size else None,
    }


def write_report(d: Path, stats: Stats, executor: Any, fault: str, out: Any, mapper: Any = None, blocked: Any = None,
                 last_frame: Any = None, link_state: Any = None, keepalive: Any = None,
                 latency_budget_ms: float = math.nan) -> None:
    """``daemon_map.npz`` and ``daemon_summary.json`` into ``d`` (see the module docstring)."""
    d.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, Any] = {}
    em = mapper.map if mapper is not None else None
    if em is not None:
        for name in ("elevation", "ground", "count"):
            if hasattr(em, name):
                arrays[f"map_{name}"] = np.asarray(getattr(em, name))
        g = em.grid
        arrays["map_origin_ij"] = np.array([g.origin_i, g.origin_j])
        arrays["map_resolution_m"] = np.array(g.resolution_m)
    cm = out.costmap.get()
    if cm is not None:
        arrays["costmap_blocked"] = ~np.isfinite(np.asarray(cm.value.cost))
        arrays["costmap_origin_ij"] = np.array([cm.value.grid.origin_i, cm.value.grid.origin_j])
    if blocked is not None:
        arrays["ever_blocked_ne_m"] = blocked.flagged_ne()
    p = out.path.get()
    if p is not None:
        arrays["path_ne_m"] = p.value.waypoints_ne_m
    if stats.driven_ne_m:
        arrays["driven_ne_m"] = np.array(stats.driven_ne_m)
    if stats.paths_ne_m:  # one [N, 2] array, paths separated by a NaN row
        nan = np.full((1, 2), np.nan)
        arrays["paths_ne_m"] = np.concatenate([q for p in stats.paths_ne_m for q in (p, nan)])
    dep = out.depth.get()
    if dep is not None:
        arrays["depth_m"] = dep.value.depth_m
    if last_frame is not None:
        arrays["frame_bgr"] = last_frame.image
    np.savez_compressed(d / "daemon_map.npz", **arrays)
    summary = {
        "phase": executor.phase.value,
        "reason": executor.reason,
        "fault": fault,
        "frames": stats.frames,
        "depth_maps": stats.depth_maps,
        "depth_maps_unmapped": stats.depth_maps_unmapped,
        "depth_maps_without_odometry": stats.depth_maps_without_odometry,
        "frames_not_tracked": stats.frames_not_tracked,
        "frames_tracked_only": stats.frames_tracked_only,
        "estimate_jumps": stats.estimate_jumps,
        "point_overlay": {"near_points": stats.overlay_near_points, "far_points": stats.overlay_far_points,
                          "frames": stats.overlay_frames},
        "plans": stats.plans,
        "plan_failures": stats.plan_failures,
        "setpoints": stats.setpoints,
        "holds": stats.holds,
        # milliseconds on the daemon's clock: at a simulator's speedup K, K x the wall's
        "clock_speedup": clock.speedup(),
        "latency_ms_median": float(np.median(stats.latency_ms)) if stats.latency_ms else None,
        "stage_ms_median": {k: float(np.median(v)) for k, v in stats.stage_ms.items() if v},  # the newest
        "stage_ms_first_median": {k: float(np.median(v)) for k, v in stats.stage_ms_first.items() if v},
        "control_period_ms": ({q: round(float(np.percentile(stats.control_period_ms, p)), 2)
                               for q, p in (("median", 50), ("p99", 99), ("max", 100))}
                              if stats.control_period_ms else None),
        "compute_budget": compute_budget(stats, latency_budget_ms),
        "gate_events": list(stats.gate_events),
        "landing_refused": executor.landing_refused,
    }
    if link_state is not None:  # what the link dropped: unparsable bytes, other systems, rejected values
        st = link_state
        summary["link"] = {"bad_data": st.bad_data, "foreign_messages": st.foreign_messages,
                           "rejected": dict(st.rejected), "reboots": st.reboot_count, "clock_jumps": st.clock_jumps}
    if keepalive is not None:  # PX4: control-loop stalls bridged with hold setpoints
        summary["keepalive"] = {"episodes": keepalive.episodes, "holds_sent": keepalive.holds_sent}
    (d / "daemon_summary.json").write_text(json.dumps(summary, indent=1))
