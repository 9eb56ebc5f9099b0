"""``python -m sitl camera``: serve simulated camera frames, optionally following an external SITL.

    python -m sitl camera [--follow tcp:127.0.0.1:5762] --scenario forest --difficulty medium --seed 3
                          --port 5600 [--summary out.json] [--control-port 5601]

With ``--follow`` the camera rides on an external SITL vehicle (ArduPilot's or ``python -m sitl
vehicle``): its SIM_STATE truth is requested at ``--truth-rate-hz``, placed in the world (see
:mod:`sitl.camera.follow`), rendered at ``--rate-hz`` and served on ``--port`` with the depth-network
*emulator* output attached. The run is judged from the truth side and, on exit (SIGINT, SIGTERM, the
link closing or ``--duration-s``), a JSON summary is written (``collisions``, ``min_clearance_m``,
``path_length_m``, ``reached_goal``, ...). Without ``--follow`` the camera stands at the world's start.
Exit status: 0 on a clean end, 1 on a link error before any truth arrived, 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from companion.errors import CompanionError, LinkError
from companion.io import framestream as fs

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m sitl camera", description=__doc__.splitlines()[0])
    ap.add_argument("--follow", default=None, help="pymavlink connection of an external SITL, e.g. tcp:127.0.0.1:5762")
    ap.add_argument("--scenario", default="forest", help="scenario name, or a scenario YAML file")
    ap.add_argument("--difficulty", default="medium")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--host", default="127.0.0.1", help="frame server address")
    ap.add_argument("--port", type=int, default=5600, help="frame server port")
    ap.add_argument("--control-port", type=int, default=0, help="JSON fault-control port (0 = none)")
    ap.add_argument("--rate-hz", type=float, default=15.0, help="camera frame rate [Hz]")
    ap.add_argument("--truth-rate-hz", type=float, default=30.0, help="SIM_STATE rate requested [Hz]")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--hfov-deg", type=float, default=90.0)
    ap.add_argument("--pitch-down-deg", type=float, default=10.0, help="camera tilt below body x [deg]")
    ap.add_argument("--cam-position", type=float, nargs=3, default=(0.2, 0.0, -0.5), metavar=("X", "Y", "Z"),
                    help="optical centre in body FRD [m]")
    ap.add_argument("--encoding", choices=["bgr8", "jpeg"], default="bgr8")
    ap.add_argument("--no-emulator", action="store_true", help="do not attach the depth-network emulator output")
    ap.add_argument("--oracle", action="store_true", help="attach the ground-truth depth (upper-bound benchmarks only)")
    ap.add_argument("--origin", choices=["first", "home"], default="first",
                    help="local NED origin of the followed vehicle: its first fix or its HOME_POSITION")
    ap.add_argument("--altitude", choices=["auto", "terrain", "mavlink"], default="auto",
                    help="vertical placement: on our terrain (ground vehicles) or the SITL's altitude")
    ap.add_argument("--radius-m", type=float, default=None, help="footprint radius for judging (default: the world's)")
    ap.add_argument("--goal-radius-m", type=float, default=1.0, help="goal reached within this distance [m]")
    ap.add_argument("--link-timeout-s", type=float, default=5.0, help="end when no truth arrives for this long [s]")
    ap.add_argument("--duration-s", type=float, default=0.0, help="end after this long [s] (0 = until stopped)")
    ap.add_argument("--summary", type=Path, default=None, help="write the JSON summary here on exit")
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def _load_world(args: argparse.Namespace) -> Any:
    from sitl.world import SCENARIOS, generate_world, load_scenario

    if args.scenario in SCENARIOS:
        return generate_world(scenario=args.scenario, difficulty=args.difficulty, seed=args.seed)
    return load_scenario(args.scenario)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from companion.geometry import R_body_cam_forward, make_T
    from companion.types import CameraIntrinsics
    from sitl.camera.follow import SimStateFollower, TruthJudge, static_truth
    from sitl.camera.render import Renderer
    from sitl.camera.server import CameraControlServer, CameraSensor, FrameServer
    from sitl.emulator import DepthNetworkEmulator

    import numpy as np

    try:
        world = _load_world(args)
        K = CameraIntrinsics.from_fov(args.width, args.height, args.hfov_deg)
        T_body_cam = make_T(R_body_cam_forward(np.radians(args.pitch_down_deg)), args.cam_position)
        server = FrameServer(args.host, args.port).start()
    except (CompanionError, ValueError) as e:
        print(f"python -m sitl camera: error: {e}", file=sys.stderr)
        return 2
    sensor = CameraSensor(
        Renderer(world, K), K, T_body_cam, server, rate_hz=args.rate_hz,
        emulator=None if args.no_emulator else DepthNetworkEmulator(seed=args.seed),
        attach_oracle=args.oracle, encoding=fs.Encoding.JPEG if args.encoding == "jpeg" else fs.Encoding.BGR8,
        seed=args.seed,
    )
    control = CameraControlServer(sensor, args.host, args.control_port).start() if args.control_port else None
    stop = threading.Event()
    end_reason = ["stopped"]

    def on_signal(signum: int, _frame: Any) -> None:
        end_reason[0] = signal.Signals(signum).name
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
    print(f"camera serving {args.width}x{args.height} at {args.rate_hz:g} Hz on {server.uri}"
          + (f", control on {args.host}:{control.port}" if control else ""), flush=True)

    t_start = time.monotonic()
    rc = 0
    judge = None
    follower = None
    try:
        if args.follow:
            follower = SimStateFollower(args.follow, world, rate_hz=args.truth_rate_hz, origin=args.origin,
                                        altitude=args.altitude)
            try:
                follower.open()
            except LinkError as e:
                print(f"python -m sitl camera: error: {e}", file=sys.stderr)
                return 1
            radius = world.vehicle_radius_m if args.radius_m is None else args.radius_m
            judge = TruthJudge(world, radius, args.goal_radius_m, three_d=not follower.uses_terrain)
            last_truth_s = time.monotonic()
            while not stop.is_set():
                if args.duration_s and time.monotonic() - t_start >= args.duration_s:
                    end_reason[0] = "duration"
                    break
                try:
                    truth = follower.poll(timeout_s=0.2)
                except LinkError as e:
                    end_reason[0] = f"link ended: {e}"
                    break
                if truth is None:
                    if time.monotonic() - last_truth_s > args.link_timeout_s:
                        end_reason[0] = f"no SIM_STATE for {args.link_timeout_s:g} s"
                        break
                    continue
                last_truth_s = time.monotonic()
                p = truth.position_ned_m
                judge.update(float(p[0]), float(p[1]), float(p[2]), truth.velocity_ned_m_s)
                sensor.step(truth)
        else:
            period = 1.0 / args.rate_hz
            while not stop.is_set():
                now = time.monotonic() - t_start
                if args.duration_s and now >= args.duration_s:
                    end_reason[0] = "duration"
                    break
                sensor.step(static_truth(world, now))
                stop.wait(period / 2)
    finally:
        if follower is not None:
            follower.close()
        if control is not None:
            control.close()
        sensor.close()
        summary: dict[str, Any] = {
            "scenario": args.scenario, "difficulty": args.difficulty, "seed": args.seed,
            "follow": args.follow, "end_reason": end_reason[0],
            "duration_s": round(time.monotonic() - t_start, 3),
            "camera": asdict(sensor.stats),
        }
        if judge is not None:
            summary.update(judge.summary())
            if follower is not None and follower.state.origin is not None:
                o = follower.state.origin
                summary["origin"] = {"lat_deg": o.lat_deg, "lon_deg": o.lon_deg, "alt_m": o.alt_m}
        text = json.dumps(summary, indent=2)
        if args.summary is not None:
            args.summary.write_text(text + "\n")
        print(text, flush=True)
    return rc


if __name__ == "__main__":
    sys.exit(main())
