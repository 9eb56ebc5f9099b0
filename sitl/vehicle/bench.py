"""Simulator speed: simulated seconds per wall second in lockstep, without clients and with one
client streaming IMU + attitude + position. ``python -m sitl.vehicle.bench [--json]``."""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

from sitl.vehicle.simulator import Simulator, SimulatorConfig


def _no_client(vehicle: str, sim_s: float) -> float:
    sim = Simulator(SimulatorConfig(vehicle=vehicle, endpoints=[], ekf_delay_s=1.0))
    sim.run_for(1.1)
    sim.autopilot.set_mode(4 if vehicle == "copter" else 15)
    sim.autopilot.arm(True)
    if vehicle == "copter":
        sim.autopilot.takeoff(5.0)
    t = time.perf_counter()
    sim.run_for(sim_s)
    return sim_s / (time.perf_counter() - t)


def _with_client(vehicle: str, sim_s: float) -> float:
    from pymavlink import mavutil

    from sitl.vehicle.testing import tcp_port

    sim = Simulator(SimulatorConfig(vehicle=vehicle, endpoints=["tcpin:127.0.0.1:0"], ekf_delay_s=1.0))
    sim.open()
    conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp_port(sim)}", source_system=255, source_component=190)
    imu_hz = 40 if vehicle == "rover" else 200
    for mid, hz in ((27, imu_hz), (30, 50), (32, 20), (33, 10)):
        conn.mav.command_long_send(1, 1, 511, 0, mid, 1e6 / hz, 0, 0, 0, 0, 0)
    sim.run_for(0.1)  # the requests are handled at step boundaries
    t = time.perf_counter()
    sim.run_for(sim_s)
    dt = time.perf_counter() - t
    conn.close()
    sim.stop()
    return sim_s / dt


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl.vehicle.bench")
    p.add_argument("--json", action="store_true")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    out = {}
    for vehicle in ("rover", "copter"):
        out[f"{vehicle}_lockstep_x_realtime"] = statistics.median(_no_client(vehicle, 10.0) for _ in range(args.repeats))
        out[f"{vehicle}_lockstep_x_realtime_streaming"] = statistics.median(_with_client(vehicle, 5.0) for _ in range(args.repeats))
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:<40} {v:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
