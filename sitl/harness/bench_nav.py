"""``companion bench nav``: many simulated missions, success rate and SPL (the paper's metrics).

Each seed is one full mission (:func:`sitl.harness.mission.run_mission`): the simulator and the
daemon as separate processes over loopback MAVLink, judged from the truth. SPL is success weighted
by shortest-path length / max(actual, shortest) (Anderson et al. 2018), with the shortest path from
the world's own collision-free grid planner for the vehicle's footprint.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from companion.run_stats import json_text
from sitl.harness.cluster import ClusterError, Task, add_cluster_args, mission_cores, run_tasks
from sitl.harness.mission import FIT_MODES, MissionSpec, add_realism_args, run_mission


def parse_seeds(text: str) -> list[int]:
    """``"1-20"``, ``"3"`` or ``"1,4,7-9"``."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    if not out:
        raise ValueError(f"no seeds in {text!r}")
    return out


# per mission, from the truth (sitl.harness.map_truth); None where the daemon left no map
MAP_CELL_KEYS = ("missed_obstacle_cells", "missed_obstacle_cells_near", "phantom_lethal_cells",
                 "phantom_lethal_cells_final")


def aggregate(results: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(results)
    ok = [r for r in results if r["success"]]
    ran = [r for r in results if not r.get("error")]
    times = [r["time_s"] for r in ok if r["time_s"] is not None]
    return {
        "missions": n,
        "success_rate": round(len(ok) / n, 4) if n else 0.0,
        "spl": round(sum(r["spl"] for r in results) / n, 4) if n else 0.0,
        "collisions": sum(r["collisions"] for r in ran),
        "unsafe_descents": sum(r["unsafe_descents"] for r in ran),
        # missions that failed twice (no worker could run them: their rows say why) and those run twice
        "errors": n - len(ran),
        "retried": sum(r.get("attempts", 1) > 1 for r in results),
        "mean_time_s": round(statistics.fmean(times), 2) if times else None,
        "spl_median": _median(r["spl"] for r in results),
        "time_s_median": _median(times),
        # arming to the first metre moved [s]
        "start_delay_s_median": _median(r.get("start_delay_s") for r in results),
        "start_delay_s_max": max((r["start_delay_s"] for r in results if r.get("start_delay_s") is not None), default=None),
        "wall_s_total": round(sum(r["wall_s"] for r in ran), 1),
        # simulated seconds per wall second, and what that cost: the daemon's camera-to-setpoint
        # latency on its (simulated) clock, against the latency its speed limit assumes
        "achieved_speedup_median": _median(r.get("achieved_speedup") for r in results),
        "latency_ms_median": _median(r.get("latency_ms_median") for r in results),
        # the compute budget (run_stats.compute_budget): missions whose latency kept within the speed
        # limit's budget less than WITHIN_BUDGET_MIN of the time ran starved; failures told apart
        "latency_within_budget_share_median": _median(r.get("latency_within_budget_share") for r in results),
        "starved_missions": sum(bool(r.get("starved")) for r in results),
        "failures_starved": sum(bool(r.get("starved")) and not r["success"] for r in ran),
        "failures_with_budget": sum(r.get("starved") is False and not r["success"] for r in ran),
        # per waypoint (missions of --waypoints N): the share of all waypoints reached
        "waypoint_success_rate": (round(sum(r.get("waypoints_reached") or 0 for r in results)
                                        / sum(r.get("waypoints_total") or 0 for r in results), 4)
                                  if any(r.get("waypoints_total") for r in results) else None),
        "outcomes": {o: sum(r["outcome"] == o for r in results) for o in sorted({r["outcome"] for r in results})},
        # the daemon's final map against the truth (sitl.harness.map_truth): totals over the missions
        # that left a map and their medians
        **{f"{k}{suffix}": fn(r.get(k) for r in results)
           for k in MAP_CELL_KEYS for suffix, fn in (("_total", _total), ("_median", _median))},
    }


ROW_KEYS = ("seed", "outcome", "success", "collisions", "spl", "path_length_m", "shortest_path_m", "time_s", "wall_s",
            "achieved_speedup", "min_clearance_m", "unsafe_descents", "start_delay_s", "daemon_exit_code",
            "waypoints_reached", "waypoints_total", *MAP_CELL_KEYS, "seen_obstacle_cells", "ever_blocked_cells")


# a mission whose camera-to-setpoint latency kept within the speed limit's budget less often than
# this ran on a starved machine: its outcome says more about the machine than about the code
WITHIN_BUDGET_MIN = 0.9


def nav_row(spec: MissionSpec, report_dir: Path) -> dict[str, Any]:
    """One seed's mission and its row (a task of :func:`sitl.harness.cluster.run_tasks`)."""
    r = run_mission(spec, report_dir, progress=False)
    budget = r["daemon"].get("compute_budget") or {}
    within = budget.get("latency_within_share")
    return {**{k: r[k] for k in ROW_KEYS}, "latency_ms_median": r["daemon"].get("latency_ms_median"),
            "latency_within_budget_share": within, "starved_step_share": budget.get("starved_step_share"),
            "starved": None if within is None else within < WITHIN_BUDGET_MIN}


def error_row(seed: int) -> dict[str, Any]:
    """The row of a seed whose mission failed twice (no outcome judged): not a success."""
    return {**dict.fromkeys(ROW_KEYS), "latency_ms_median": None, "latency_within_budget_share": None,
            "starved_step_share": None, "starved": None, "seed": seed, "outcome": "error", "success": False,
            "spl": 0.0}


def _total(values: Any) -> int | None:
    v = [x for x in values if x is not None]
    return sum(v) if v else None


def _median(values: Any) -> float | None:
    v = [x for x in values if x is not None]
    return round(statistics.median(v), 3) if v else None


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="companion bench nav", description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicle", choices=("rover", "copter"), default="rover")
    ap.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot",
                    help="whose protocol the simulated vehicle speaks (px4: a copter only)")
    ap.add_argument("--scenario", default="forest")
    ap.add_argument("--difficulty", choices=("easy", "medium", "hard"), default="medium")
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--depth", choices=("emulator", "oracle", "onnx"), default="emulator",
                    help="emulator = the real pipeline on the depth-network emulator; oracle = true depth (upper bound); "
                         "onnx = the real pipeline on the daemon's depth network (the shipped model)")
    ap.add_argument("--metric", choices=("ekf", "vio"), default="ekf")
    ap.add_argument("--no-edge-mask", action="store_true")
    ap.add_argument("--no-smoothing", action="store_true")
    ap.add_argument("--fit-mode", choices=("scale_shift", "scale_only"), default=None,
                    help="depth.fit.mode of the daemon (default: scale_only for a rover, scale_shift for a copter)")
    ap.add_argument("--timeout-s", type=float, default=240.0, help="mission time limit [simulated s]")
    ap.add_argument("--speedup", type=float, default=1.0,
                    help="simulated seconds per wall second (the daemon's clock runs with the simulator)")
    ap.add_argument("--max-goal-distance-m", type=float, default=None)
    add_realism_args(ap)
    ap.add_argument("--waypoints", type=int, default=0,
                    help="fly a mission of N waypoints along the way to each world's goal; success per waypoint too")
    ap.add_argument("--report", type=Path, default=Path("reports/bench-nav"))
    ap.add_argument("--json", action="store_true")
    add_cluster_args(ap)
    args = ap.parse_args(argv)
    if args.autopilot == "px4" and args.vehicle != "copter":
        ap.error("--autopilot px4 flies a copter only (add --vehicle copter)")
    specs = [MissionSpec(vehicle=args.vehicle, autopilot=args.autopilot, scenario=args.scenario, difficulty=args.difficulty,
                         seed=seed, depth=args.depth, metric=args.metric, edge_mask=not args.no_edge_mask,
                         smoothing=not args.no_smoothing, timeout_s=args.timeout_s, speedup=args.speedup,
                         max_goal_distance_m=args.max_goal_distance_m, fit_mode=args.fit_mode,
                         ideal_ekf=args.ideal_ekf, rangefinder=args.rangefinder, waypoints=max(args.waypoints, 0))
             for seed in parse_seeds(args.seeds)]
    report = args.report.resolve()
    tasks = [Task(nav_row, (spec, report / f"seed{spec.seed:03d}"), f"seed{spec.seed:03d}", error_row(spec.seed),
                  mission_cores(spec.speedup)) for spec in specs]

    def show(_: int, r: dict[str, Any]) -> None:
        if args.json:
            return
        if r.get("error"):
            print(f"seed {r['seed']}: error after {r['attempts']} attempts: {r['error']}", flush=True)
        else:
            print(f"seed {r['seed']}: {r['outcome']}, spl {r['spl']:.2f}, collisions {r['collisions']}, "
                  f"time {r['time_s']} s, start delay {r['start_delay_s']} s, missed obstacle cells "
                  f"{r.get('missed_obstacle_cells')} ({r.get('missed_obstacle_cells_near')} near), phantom lethal cells "
                  f"{r.get('phantom_lethal_cells')}, latency within budget {r.get('latency_within_budget_share')}"
                  f"{' (starved)' if r.get('starved') else ''} (wall {r['wall_s']} s)"
                  + (f", attempt {r['attempts']} after {r['first_error']}" if r["attempts"] > 1 else ""), flush=True)

    t0 = time.monotonic()
    try:
        results = run_tasks(tasks, args.cluster, args.workers, show)
    except ClusterError as e:
        ap.error(str(e))
    sweep_wall_s = round(time.monotonic() - t0, 1)
    out = {"vehicle": args.vehicle, "autopilot": args.autopilot, "difficulty": args.difficulty, "depth": args.depth, "metric": args.metric,
           "edge_mask": not args.no_edge_mask, "smoothing": not args.no_smoothing, "speedup": args.speedup,
           "fit_mode": args.fit_mode or FIT_MODES[args.vehicle], "ideal_ekf": args.ideal_ekf,
           "rangefinder": args.vehicle == "copter" and args.rangefinder, **aggregate(results),
           # where the missions ran and how long the whole sweep took (wall_s_total: the missions' own)
           "cluster": args.cluster, "workers": None if args.cluster else args.workers, "sweep_wall_s": sweep_wall_s,
           "per_seed": results}
    if args.json:
        print(json_text(out, indent=1))
    else:
        print(json_text({k: v for k, v in out.items() if k != "per_seed"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
