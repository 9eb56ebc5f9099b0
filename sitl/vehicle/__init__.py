"""A simulated MAVLink vehicle (rover or copter) that speaks the way ArduPilot does.

Use :class:`sitl.vehicle.simulator.Simulator` in-process (``start()`` runs it in a background thread)
or ``python -m sitl vehicle ...`` as a process. Parts:

- ``dynamics``: rover kinematic car and copter point mass with attitude lag, over a terrain callback
- ``imu``: accelerometer/gyro white noise and bias random walk
- ``params``: the parameter table per vehicle (ArduPilot names and units)
- ``autopilot``: modes, arming, EKF start-up phases, GUIDED targets, takeoff/land/RTL, AUTO missions
- ``mission``: mission storage and the MISSION_* transfer protocol
- ``links``: tcpin/udpout/udpin endpoints, one MAVLink channel per client
- ``mavlink_server``: message handling, stream scheduling per channel, commands and acks
- ``faults``: fault injection state and the line-based JSON control socket
"""

from typing import Any

__all__ = ["Simulator", "SimulatorConfig"]


def __getattr__(name: str) -> Any:
    # lazy, so that importing a submodule does not pull in pymavlink and the sockets layer
    if name in __all__:
        from sitl.vehicle import simulator

        return getattr(simulator, name)
    raise AttributeError(name)
