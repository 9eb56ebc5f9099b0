"""Bridge a late control loop on an autopilot that needs a live setpoint stream (PX4's OFFBOARD).

PX4 leaves OFFBOARD for its failsafe (COM_OF_LOSS_T, 1 s by default; then COM_OBL_RC_ACT: Hold,
Land or Return) as soon as setpoints stop. On a starved computer the daemon's control loop once
fell silent for more than a second with the link alive, and PX4 took the vehicle from the companion
(docs/px4.md). :class:`HoldKeepalive` runs beside the loop: once the loop has sent nothing for
``after_s``, it sends a position hold where the vehicle is now (zero velocity, its current yaw),
never the loop's last moving setpoint, every ``period_s``; and only until ``max_s`` after the loop's
last setpoint. A short stall costs a pause in place; a dead loop still ends the stream, so PX4's
failsafe (and the service's watchdog) take over as they should.
"""

from __future__ import annotations

import logging
import threading
from typing import Callable

from companion import clock
from companion.types import Setpoint

log = logging.getLogger(__name__)


class HoldKeepalive:
    """See the module docstring. ``hold(now_s)`` makes the hold setpoint (None: no position known,
    nothing sent); ``send`` sends it. The loop calls :meth:`sent` after each setpoint it sent and
    :meth:`stand_down` when it stops commanding on purpose (an override, the mission's end)."""

    def __init__(self, hold: Callable[[float], Setpoint | None], send: Callable[[Setpoint], None],
                 period_s: float, after_s: float, max_s: float) -> None:
        if not 0 < period_s <= after_s < max_s:
            raise ValueError(f"keepalive needs 0 < period_s <= after_s < max_s, got {period_s}, {after_s}, {max_s}")
        self.hold, self.send = hold, send
        self.period_s, self.after_s, self.max_s = period_s, after_s, max_s
        self.holds_sent = 0  # holds sent in the loop's place
        self.episodes = 0  # stalls bridged (or begun)
        self._last: float | None = None
        self._bridging = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hold-keepalive", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def sent(self, now_s: float) -> None:
        with self._lock:
            self._last = now_s
            if self._bridging:
                self._bridging = False
                log.info("control loop back after a stall: %d hold setpoints sent in its place", self.holds_sent)

    def stand_down(self) -> None:
        with self._lock:
            self._last = None
            self._bridging = False

    def step(self, now_s: float) -> bool:
        """One check (the thread's body, callable directly): True when a hold was sent."""
        with self._lock:
            last = self._last
            if last is None or not self.after_s <= now_s - last < self.max_s:
                return False
            if not self._bridging:
                self._bridging = True
                self.episodes += 1
                log.warning("control loop silent for %.2f s: holding in place for it (at most %.1f s)",
                            now_s - last, self.max_s)
        sp = self.hold(now_s)
        if sp is None:
            return False
        try:
            self.send(sp)
        except Exception as e:  # noqa: BLE001 - the keepalive must never die of a send error
            log.warning("keepalive hold not sent: %s", e)
            return False
        self.holds_sent += 1
        return True

    def _run(self) -> None:
        while not clock.wait(self._stop, self.period_s):
            self.step(clock.now())
