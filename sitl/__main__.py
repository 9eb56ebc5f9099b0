"""``python -m sitl COMMAND ...``: the simulator's entry points, dispatched to modules with ``main(argv)``."""

from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "vehicle": ("sitl.vehicle.main", "a simulated MAVLink vehicle (rover or copter) that speaks like ArduPilot"),
    "world": ("sitl.world.cli", "generate a scene and draw its top view"),
    "camera": ("sitl.camera.cli", "serve simulated camera frames, optionally following an external SITL"),
    "bench-render": ("sitl.camera.bench", "renderer frames per second"),
    "mission": ("sitl.harness.mission", "a whole mission: vehicle + world + camera + the daemon, judged from the truth"),
    "bench": ("sitl.harness.bench", "simulation benchmarks: depth, vio, nav, pipeline"),
    "train-depth": ("sitl.depthnet.train", "render a data set and train the small depth network (needs torch)"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        print("usage: python -m sitl COMMAND [ARGS...]\n\ncommands:")
        for name, (_, text) in COMMANDS.items():
            print(f"  {name:<13} {text}")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    module = importlib.import_module(COMMANDS[argv[0]][0])
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
