"""A simulated MAVLink vehicle (rover or copter) that speaks the way ArduPilot does.

Process: ``python -m sitl vehicle --vehicle copter --mavlink tcpin:127.0.0.1:5760
[--mavlink udpout:127.0.0.1:14550 ...] [--speedup X | --lockstep] [--seed N] [--home LAT,LON,ALT]
[--ekf-delay-s S] [--control [HOST:]PORT] [--wait-for-client]``. It prints one line
``<vehicle> on <bound endpoints> [control <port>]`` and runs until SIGINT/SIGTERM (exit 0).

In-process (tests, harnesses)::

    from sitl.vehicle import Simulator, SimulatorConfig
    sim = Simulator(SimulatorConfig(vehicle="copter", endpoints=["tcpin:127.0.0.1:0"], speedup=5.0),
                    terrain=None)               # or terrain_down_m(north_m, east_m) -> down_m
    sim.add_sensor(camera)                      # camera.step(truth: VehicleTruth) after every step
    sim.start()                                 # background thread; sim.endpoints has real ports
    sim.truth()                                 # VehicleTruth snapshot (local NED of the home point)
    sim.inject({"fault": "link_loss", "duration_s": 3})   # see sitl.vehicle.faults
    sim.stop()

or with no sockets and no thread: ``sim.run_for(seconds)`` / ``sim.run_until(pred, max_s)``,
commanding ``sim.autopilot`` directly. ``sitl.vehicle.testing`` has a small pymavlink client for
tests; ``python -m sitl.vehicle.bench`` measures the simulator's speed.

Parts:

- ``dynamics``: rover kinematic car and copter point mass with attitude lag, over a terrain callback
- ``imu``: accelerometer/gyro white noise and bias random walk
- ``params``: the parameter table per vehicle (ArduPilot names and units)
- ``guidance``: SET_POSITION_TARGET_* frames and type_mask rules, tracking laws
- ``autopilot``: modes, arming, EKF start-up phases, GUIDED targets, takeoff/land/RTL, AUTO missions
- ``mission``: mission storage and the MISSION_* transfer protocol
- ``links``: tcpin/udpout/udpin endpoints, one MAVLink channel per client
- ``mavlink_server``: message handling, stream scheduling per channel, commands and acks
- ``faults``: fault injection state and the line-based JSON control socket
- ``simulator``: the fixed-step loop, pacing/lockstep, sensors, threads
"""

from typing import Any

__all__ = ["Simulator", "SimulatorConfig"]


def __getattr__(name: str) -> Any:
    # lazy, so that importing a submodule does not pull in pymavlink and the sockets layer
    if name in __all__:
        from sitl.vehicle import simulator

        return getattr(simulator, name)
    raise AttributeError(name)
