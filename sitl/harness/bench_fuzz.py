"""``companion bench fuzz``: whole missions with fuzzed MAVLink in the daemon's link.

The daemon talks to the built-in simulator through :mod:`sitl.harness.link_fuzz` (a proxy in its
own process) that injects ``--frames`` fuzzed frames at ``--rate-hz`` towards the daemon (every
category) and a tenth of that rate towards the simulator, interleaved with the live stream. One
mission without fuzz (the same proxy, nothing injected) runs first as the baseline. Per mission:
the outcome, collisions, the daemon's control-loop period (median, p99, max, its own clock), the
companion setpoints' intervals at the autopilot, the daemon's resident memory, reboots the daemon
believed it saw, and the accounting: every ``absurd`` and ``replayed`` frame must be rejected with
a counted reason (``accounted`` = rejected / injected, 1.0 when the daemon read all it was sent).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

from companion.run_stats import json_text
from sitl.harness.mission import MissionSpec, add_run_args, run_mission

REJECTED_CATEGORIES = ("absurd", "replayed")  # well-formed frames from the autopilot's ids that must be refused


def summarise(res: dict[str, Any]) -> dict[str, Any]:
    daemon = res.get("daemon") or {}
    link = daemon.get("link") or {}
    fuzz = res.get("link_fuzz") or {}
    to_client = (fuzz.get("injected") or {}).get("to_client", {})
    must_reject = sum(to_client.get(c, 0) for c in REJECTED_CATEGORIES)
    rejected = sum((link.get("rejected") or {}).values())
    return {
        "outcome": res["outcome"],
        "success": res["success"],
        "collisions": res["collisions"],
        "time_s": res["time_s"],
        "control_period_ms": daemon.get("control_period_ms"),
        "setpoint_gaps_s": res.get("setpoint_gaps_s"),
        "daemon_rss_mb": res.get("daemon_rss_mb"),
        "injected_to_daemon": sum(to_client.values()),
        "injected_to_simulator": sum((fuzz.get("injected") or {}).get("to_server", {}).values()),
        "genuine_forwarded": fuzz.get("forwarded"),
        "daemon_bad_data": link.get("bad_data"),
        "daemon_foreign_messages": link.get("foreign_messages"),
        "daemon_rejected": rejected,
        "must_reject": must_reject,
        "accounted": round(rejected / must_reject, 4) if must_reject else None,
        "daemon_reboots_seen": link.get("reboots"),
    }


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="companion bench fuzz", description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicle", choices=("rover", "copter"), default="rover")
    ap.add_argument("--frames", type=int, default=100_000, help="fuzzed frames in all (both directions)")
    ap.add_argument("--rate-hz", type=float, nargs="+", default=[1000.0],
                    help="fuzzed frames a second towards the daemon, one mission per rate")
    ap.add_argument("--timeout-s", type=float, default=240.0)
    add_run_args(ap, "easy")
    a = ap.parse_args(argv)
    out = a.out or Path(tempfile.mkdtemp(prefix="bench_fuzz_"))
    runs: dict[str, Any] = {}
    for rate in [0.0, *a.rate_hz]:
        fuzz = {"rate_hz": rate, "to_server_rate_hz": rate / 10.0, "seed": a.seed, "max_frames": a.frames if rate else 0}
        spec = MissionSpec(vehicle=a.vehicle, difficulty=a.difficulty, seed=a.seed, timeout_s=a.timeout_s,
                           speedup=a.speedup, link_fuzz=fuzz)
        name = "baseline" if rate == 0 else f"{rate:g}_hz"
        runs[name] = summarise(run_mission(spec, out / name, progress=not a.json))
        if not a.json:
            print(name, json.dumps(runs[name]), flush=True)
    report = {"vehicle": a.vehicle, "difficulty": a.difficulty, "seed": a.seed, "frames": a.frames, "runs": runs}
    print(json_text(report, indent=1) if a.json else f"reports in {out}")
    return 0
