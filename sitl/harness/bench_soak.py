"""``companion bench soak``: one daemon driven goal after goal for ``--minutes``, as an operator would.

A scripted ground station (pymavlink, on the simulated autopilot's second port) switches to GUIDED
and sends "fly here" (MISSION_ITEM_INT, current=2) to the world's goal, then back to the start,
then to the goal again, each leg as soon as the companion says "fly-here reached" (or after
``--leg-timeout-s``). Reported: legs sent and reached, collisions, the daemon's resident memory and
thread count over time (first, max, last, and the growth per hour of a line fitted to the second
half), its stage latencies at the start and at the end of the run, its control-loop period, whether
the machine gave it its compute (``compute_budget``, :func:`companion.run_stats.compute_budget`), and
any stall (a control-loop tick or a setpoint interval at the autopilot over 1 s).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.run_stats import json_text
from sitl.harness.cluster import ClusterError, Task, add_cluster_args, mission_cores, run_tasks
from sitl.harness.mission import GcsContext, MissionSpec, add_run_args, run_mission

GUIDED = {"rover": 15, "copter": 4}


def soak_gcs(legs_ne_m: list[tuple[float, float]], minutes: float, leg_timeout_s: float, log: list[dict[str, Any]],
             vehicle: str) -> Any:
    """The ground-station script: fly here to each of ``legs_ne_m`` in turn until ``minutes`` are up."""
    from sitl.vehicle.testing import MavClient

    def gcs(ctx: GcsContext) -> None:
        c = MavClient(f"tcp:127.0.0.1:{ctx.port}")
        ctx.wait_text(lambda t: t == "companion: started", 180.0)
        if c.set_mode(GUIDED[vehicle]) != 0:
            raise RuntimeError("the autopilot refused GUIDED")
        c.wait_ekf_ready(60.0)
        c.arm(30.0)  # as an operator does before "fly here": GUIDED, arm, click on the map
        end = time.monotonic() + 60.0 * minutes
        k = 0
        while time.monotonic() < end and not ctx.stop.is_set():
            n, e = legs_ne_m[k % len(legs_ne_m)]
            # counted on the total: the simulator keeps the newest 500 texts only, and an hour's
            # gate changes fill it (the first hour-long soak took 10 of 55 reached legs for timeouts)
            before = ctx.texts_total()
            t0 = time.monotonic()
            try:
                clicks = ctx.fly_here(c, n, e)
            except TimeoutError:
                clicks = None
            reached = False
            while time.monotonic() - t0 < leg_timeout_s and not ctx.stop.is_set():
                if "fly-here reached" in ctx.texts_since(before):
                    reached = True
                    break
                time.sleep(0.2)
            log.append({"leg": k, "target_ne_m": [round(n, 2), round(e, 2)], "clicks": clicks, "reached": reached,
                        "wall_s": round(time.monotonic() - t0, 1)})
            k += 1
        c.close()

    return gcs


def _growth_per_hour(series: np.ndarray, col: int) -> float | None:
    """Slope of a line fitted to the second half of the run (after the start-up's allocations) [unit/h]."""
    if series.shape[0] < 10:
        return None
    half = series[series.shape[0] // 2 :]
    return round(float(np.polyfit(half[:, 0], half[:, col], 1)[0]) * 3600.0, 2)


def run_soak(vehicle: str, minutes: float, out: Path, seed: int = 1, difficulty: str = "easy",
             leg_timeout_s: float = 180.0, speedup: float = 1.0) -> dict[str, Any]:
    from sitl.world import generate_world

    world = generate_world("forest", difficulty, seed)
    goal = (float(world.goal_ne_m[0] - world.start_ne_m[0]), float(world.goal_ne_m[1] - world.start_ne_m[1]))
    legs: list[dict[str, Any]] = []
    spec = MissionSpec(vehicle=vehicle, difficulty=difficulty, seed=seed, speedup=speedup,
                       timeout_s=60.0 * minutes + leg_timeout_s + 120.0,
                       gcs=soak_gcs([goal, (0.0, 0.0)], minutes, leg_timeout_s, legs, vehicle))
    res = run_mission(spec, out, progress=False)
    daemon = res.get("daemon") or {}
    resources = np.load(out / "daemon_resources.npy")
    resources = resources[resources[:, 1] > 0]
    period = daemon.get("control_period_ms") or {}
    gaps = res.get("setpoint_gaps_s") or {}
    return {
        "vehicle": vehicle, "minutes": minutes, "difficulty": difficulty, "seed": seed,
        "outcome": res["outcome"], "gcs_error": res["gcs_error"], "collisions": res["collisions"],
        "legs_sent": len(legs), "legs_reached": sum(leg["reached"] for leg in legs),
        "fly_here_first_click_adopted": sum(leg["clicks"] == 1 for leg in legs),
        "leg_wall_s_median": float(np.median([leg["wall_s"] for leg in legs if leg["reached"]])) if any(
            leg["reached"] for leg in legs) else None,
        "rss_mb": res.get("daemon_rss_mb"), "rss_mb_per_hour": _growth_per_hour(resources, 1),
        "threads": res.get("daemon_threads"), "threads_per_hour": _growth_per_hour(resources, 2),
        "stage_ms_start": daemon.get("stage_ms_first_median"), "stage_ms_end": daemon.get("stage_ms_median"),
        "control_period_ms": period, "setpoint_gaps_s": gaps, "compute_budget": daemon.get("compute_budget"),
        "stalls": {"control_tick_over_1s": (period.get("max") or 0.0) > 1000.0,
                   "setpoint_gap_over_1s": (gaps.get("max") or 0.0) > 1.0},
        "legs": legs,
    }


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="companion bench soak", description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicle", choices=("rover", "copter"), nargs="+", default=["rover"])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--leg-timeout-s", type=float, default=180.0)
    add_run_args(ap, "easy")
    add_cluster_args(ap)
    a = ap.parse_args(argv)
    out = (a.out or Path(tempfile.mkdtemp(prefix="bench_soak_"))).resolve()
    tasks = [Task(run_soak, (v, a.minutes, out / v, a.seed, a.difficulty, a.leg_timeout_s, a.speedup), f"soak-{v}",
                  {"vehicle": v, "minutes": a.minutes, "outcome": "error"}, mission_cores(a.speedup)) for v in a.vehicle]
    try:
        report = dict(zip(a.vehicle, run_tasks(tasks, a.cluster, a.workers)))
    except ClusterError as e:
        ap.error(str(e))
    if a.json:
        print(json_text(report, indent=1))
    else:
        for v, r in report.items():
            print(v, json.dumps({k: x for k, x in r.items() if k != "legs"}))
        print(f"reports in {out}")
    return 0
