"""``python -m sitl vehicle``: run a simulated ArduPilot-like rover or copter."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from companion.errors import CompanionError
from sitl.vehicle.ekf_error import EkfErrorConfig
from sitl.vehicle.simulator import DEFAULT_HOME, Simulator, SimulatorConfig


def _home(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"--home must be LAT,LON,ALT (degrees, degrees, metres AMSL), got {text!r}")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--home must be three numbers, got {text!r}") from None
    return lat, lon, alt


def _control(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    try:
        return (host or "127.0.0.1"), int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--control must be [HOST:]PORT, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sitl vehicle", description="A simulated MAVLink vehicle that behaves like ArduPilot.")
    p.add_argument("--vehicle", choices=("rover", "copter"), default="copter")
    p.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot",
                   help="whose protocol the vehicle speaks (px4: a copter only)")
    p.add_argument("--px4-streams", choices=("onboard", "normal"), default="onboard",
                   help="PX4: default streams of a MAVLink instance in this mode (onboard: the companion port)")
    p.add_argument("--mavlink", action="append", metavar="ENDPOINT",
                   help="tcpin:HOST:PORT, udpout:HOST:PORT, udpin:HOST:PORT or pty:PATH (a pseudo-terminal linked at PATH, as a UART); "
                        "repeat for several (default tcpin:127.0.0.1:5760)")
    p.add_argument("--speedup", type=float, default=1.0, help="real-time factor")
    p.add_argument("--lockstep", action="store_true", help="run as fast as possible (deterministic per seed)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--home", type=_home, default=DEFAULT_HOME, metavar="LAT,LON,ALT")
    p.add_argument("--ekf-delay-s", type=float, default=3.0, help="boot to EKF ready [s] (ArduPilot SITL: about 40)")
    p.add_argument("--control", type=_control, default=None, metavar="[HOST:]PORT", help="fault-injection control socket")
    p.add_argument("--wait-for-client", action="store_true", help="start time when the first client connects (as ArduPilot SITL)")
    p.add_argument("--yaw-deg", type=float, default=0.0, help="initial heading [deg]")
    p.add_argument("--ideal-ekf", action="store_true",
                   help="an error-free EKF estimate (default: it errs as ArduPilot SITL's does, see docs/ekf-realism.md)")
    p.add_argument("--rangefinder-max-m", type=float, default=0.0,
                   help="fit a downward rangefinder reading up to this range [m] (default 0: none, as ArduPilot's default SITL)")
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper(), logging.INFO), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg = SimulatorConfig(vehicle=args.vehicle, autopilot=args.autopilot, px4_streams=args.px4_streams, endpoints=args.mavlink or ["tcpin:127.0.0.1:5760"], speedup=args.speedup, lockstep=args.lockstep,
                          seed=args.seed, home=args.home, ekf_delay_s=args.ekf_delay_s, control=args.control, yaw_deg=args.yaw_deg,
                          wait_for_client=args.wait_for_client, ekf_error=EkfErrorConfig(ideal=args.ideal_ekf),
                          rangefinder_max_m=args.rangefinder_max_m)
    try:
        sim = Simulator(cfg)
        sim.open()
    except CompanionError as exc:
        print(f"sitl vehicle: {exc}", file=sys.stderr)
        return 2
    done = threading.Event()

    def _stop(signum: int, _frame: object) -> None:
        done.set()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    print(f"{cfg.vehicle} on {' '.join(sim.endpoints)}" + (f" control {sim.control_port}" if sim.control_port else ""), flush=True)
    sim.start()
    while not done.wait(0.5):
        if sim.error is not None:
            sim.stop()
            print(f"sitl vehicle: simulator failed: {sim.error}", file=sys.stderr)
            return 1
    sim.stop()
    return 0
