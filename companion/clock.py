"""The daemon's one clock: monotonic seconds that may run faster than the wall clock.

On a vehicle the clock is ``time.monotonic``. A simulator run faster than real time (ArduPilot
SITL's ``--speedup``, or ``companion sim --speedup``) runs the autopilot's clock at ``speedup``
times the wall clock, and the daemon's clock must run at the same rate (``mavlink.speedup``):
every rate, period, timeout and age in the daemon is then in simulated seconds, so the setpoint
stream keeps its rate, the safety gate judges freshness as it would on the vehicle, and the
MAVLink TIMESYNC offset stays constant. What does not speed up is the computer: a stage that takes
30 ms of CPU takes ``speedup`` x 30 ms of simulated time, as on a slower computer, so the latencies
the daemon is judged on are conservative, never flattered.

Everything in the daemon that reads the time or waits for a while goes through this module:
``now()`` for stamps and ages, ``wait(event, s)`` / ``wall_s(s)`` for timeouts handed to
``threading``. Compute times measured with ``time.perf_counter`` stay in wall milliseconds (they
are the computer's cost, not the mission's time). The speed is set once, at start-up, before
any thread reads the clock.
"""

from __future__ import annotations

import threading
import time

_speedup = 1.0


def set_speedup(speedup: float) -> None:
    """Run the clock at ``speedup`` x the wall clock (1 on a vehicle). Set it before anything reads it."""
    global _speedup
    if not (isinstance(speedup, (int, float)) and 0.0 < speedup <= 100.0):
        raise ValueError(f"speedup must be in (0, 100], got {speedup!r}")
    _speedup = float(speedup)


def speedup() -> float:
    return _speedup


def now() -> float:
    """The daemon's monotonic time [s]."""
    return time.monotonic() * _speedup


def now_ns() -> int:
    """The daemon's monotonic time [ns] (TIMESYNC)."""
    return int(time.monotonic_ns() * _speedup) if _speedup != 1.0 else time.monotonic_ns()


def wall_s(duration_s: float) -> float:
    """A duration on the daemon's clock [s] as wall seconds, for a ``threading`` timeout."""
    return max(0.0, duration_s) / _speedup


def wait(event: threading.Event, duration_s: float) -> bool:
    """``event.wait`` for ``duration_s`` of the daemon's clock; True if the event was set."""
    return event.wait(wall_s(duration_s))
