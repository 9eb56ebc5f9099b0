"""``python -m sitl world``: generate (or load) a scene, print its summary, draw its top view."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2

from companion.errors import CompanionError
from sitl.world import DIFFICULTIES, SCENARIOS, dump_scenario, generate_world, load_scenario
from sitl.world.draw import draw_top_view


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl world", description=__doc__)
    ap.add_argument("--scenario", default="forest", help=f"one of {list(SCENARIOS)}, or a scenario YAML file")
    ap.add_argument("--difficulty", default="medium", choices=DIFFICULTIES)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--png", type=Path, help="write the top view here")
    ap.add_argument("--px-per-m", type=float, default=10.0, help="top-view scale [px/m]")
    ap.add_argument("--no-path", action="store_true", help="do not draw the reference shortest path")
    ap.add_argument("--yaml", type=Path, help="write the scene as a scenario YAML file here")
    args = ap.parse_args(argv)
    try:
        if args.scenario in SCENARIOS:
            world = generate_world(args.scenario, args.difficulty, args.seed)
        else:
            world = load_scenario(args.scenario)
    except CompanionError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    length, path = world.shortest_path(world.vehicle_radius_m)
    info = world.summary()
    info["shortest_path_m"] = round(length, 2)
    print(json.dumps(info))
    if args.png:
        img = draw_top_view(world, px_per_m=args.px_per_m, path_ne_m=None if args.no_path else path)
        if not cv2.imwrite(str(args.png), img):
            print(f"error: cannot write {args.png}", file=sys.stderr)
            return 1
        print(f"top view written to {args.png}")
    if args.yaml:
        args.yaml.write_text(dump_scenario(world))
        print(f"scenario written to {args.yaml}")
    return 0
