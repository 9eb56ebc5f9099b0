"""The ``companion`` command line.

Each subcommand lives in its own module exposing ``main(argv: list[str]) -> int``; this file only
dispatches, so starting one command never imports the others. Commands that need the simulator
(``sim`` and the simulation benchmarks) run ``python -m sitl ...`` as a separate process: the
daemon package never imports the simulator.
"""

from __future__ import annotations

import importlib
import subprocess
import sys

# name -> (module with main(argv), one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("companion.app", "run the daemon against an autopilot (simulator, ArduPilot SITL or a real vehicle)"),
    "inspect": ("companion.io.inspect", "connect to a MAVLink link or .tlog and report what it provides"),
    "calibrate": ("companion.io.calibrate", "write a camera calibration file from chessboard images"),
    "config": ("companion.config", "print the effective configuration (a file's, or the defaults)"),
    "preflight": ("companion.preflight.cli", "check link, IMU, EKF, TIMESYNC, camera, model, mounting, disk and clock before a flight"),
    "replay": ("companion.record.replay", "rerun perception, mapping, planning and the gate on a recording; report differences"),
}
# name -> (arguments for `python -m sitl`, one-line help)
SIM_COMMANDS: dict[str, tuple[list[str], str]] = {
    "sim": (["mission"], "run a whole simulated mission: simulator + daemon over loopback MAVLink"),
}
# bench name -> (module with main(argv) or None for simulator benchmarks, help)
BENCHES: dict[str, tuple[str | None, str]] = {
    "depth-model": ("companion.perception.bench_model", "latency of the ONNX depth runner (DAv2-Small-shaped net, or the shipped one)"),
    "depth": (None, "metric depth quality on simulated sequences (emulator or network -> fit -> filter -> mask)"),
    "vio": (None, "VIO accuracy and cost on simulated rover/copter sequences"),
    "nav": (None, "navigation success / SPL over many simulated missions"),
    "pipeline": (None, "per-stage milliseconds and camera-to-setpoint latency"),
    "fuzz": (None, "missions with fuzzed MAVLink in the daemon's link: safety, control period, memory, accounting"),
    "soak": (None, "one daemon driven goal after goal for an hour: memory, threads, latency start against end, stalls"),
    "faults": (None, "the fault matrix: one mission per fault, time to hold and to stop, reason sent, recovery"),
    "ditch": (None, "the range at which a rover's map first flags a ditch, against the range its speed limit assumes"),
}


def _usage() -> str:
    lines = ["usage: companion COMMAND [ARGS...]", "", "commands:"]
    for name, (_, text) in {**COMMANDS, **SIM_COMMANDS}.items():
        lines.append(f"  {name:<12} {text}")
    lines.append(f"  {'bench':<12} benchmarks: companion bench NAME [--json]")
    for name, (_, text) in BENCHES.items():
        lines.append(f"    {name:<12} {text}")
    return "\n".join(lines)


def _run_sitl(args: list[str]) -> int:
    return subprocess.call([sys.executable, "-m", "sitl", *args])


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if argv else 2
    if argv[0] == "--version":
        from companion import __version__

        print(__version__)
        return 0
    cmd, rest = argv[0], argv[1:]
    if cmd in COMMANDS:
        module = importlib.import_module(COMMANDS[cmd][0])
        return int(module.main(rest) or 0)
    if cmd in SIM_COMMANDS:
        return _run_sitl(SIM_COMMANDS[cmd][0] + rest)
    if cmd == "bench":
        if not rest or rest[0] not in BENCHES:
            print(_usage(), file=sys.stderr)
            print(f"\ncompanion bench: name one of {list(BENCHES)}", file=sys.stderr)
            return 2
        target, _ = BENCHES[rest[0]]
        if target is None:
            return _run_sitl(["bench", *rest])
        return int(importlib.import_module(target).main(rest[1:]) or 0)
    print(_usage(), file=sys.stderr)
    print(f"\ncompanion: unknown command {cmd!r}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
