"""Concurrency plumbing for the daemon: latest-value slots, supervised stage threads, sd_notify and
systemd's watchdog.

Stages never wait on each other's work: each publishes its newest output into a :class:`Latest`
slot stamped with the *capture* time of the data it came from, and consumers read whatever is
newest. A slow or hung stage therefore shows up as stale stamps (judged by the safety gate) and as
a missed heartbeat (judged by :class:`Stage`), never as a blocked setpoint stream. The one wait
between stages is bounded: a consumer that needs the output computed from one particular capture
looks it up by stamp in a :class:`Recent` mailbox and goes on without it after a deadline.
"""

from __future__ import annotations

import logging
import math
import os
import socket
import threading
import time
from dataclasses import dataclass
from typing import Callable, Generic, TypeVar

from companion import clock

log = logging.getLogger(__name__)

T = TypeVar("T")


@dataclass(frozen=True)
class Stamped(Generic[T]):
    value: T
    stamp_s: float  # capture time of the data the value was computed from [s, companion.clock]
    seq: int


class Latest(Generic[T]):
    """A thread-safe single-value mailbox: writers replace, readers take the newest."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Stamped[T] | None = None
        self._seq = 0

    def put(self, value: T, stamp_s: float) -> None:
        with self._cond:
            self._seq += 1
            self._item = Stamped(value, stamp_s, self._seq)
            self._cond.notify_all()

    def get(self) -> Stamped[T] | None:
        with self._cond:
            return self._item

    def wait_newer(self, seq: int, timeout_s: float) -> Stamped[T] | None:
        """The newest item with ``seq`` greater than the given one, or None after ``timeout_s``."""
        deadline = clock.now() + timeout_s
        with self._cond:
            while self._item is None or self._item.seq <= seq:
                remaining = deadline - clock.now()
                if remaining <= 0:
                    return None
                self._cond.wait(clock.wall_s(remaining))
            return self._item


class Recent(Generic[T]):
    """A thread-safe mailbox of the last ``maxlen`` values, looked up by their stamp.

    For a consumer that needs the output computed *from a given capture* (the metric points of the
    frame whose depth it is fitting) while the producer may already have moved on to later ones.
    """

    def __init__(self, maxlen: int = 32) -> None:
        if maxlen < 1:
            raise ValueError(f"maxlen must be >= 1, got {maxlen}")
        self._cond = threading.Condition()
        self._items: dict[float, T] = {}
        self._maxlen = maxlen
        self._newest = -math.inf

    def put(self, value: T, stamp_s: float) -> None:
        with self._cond:
            self._items[stamp_s] = value
            self._newest = max(self._newest, stamp_s)
            while len(self._items) > self._maxlen:
                del self._items[min(self._items)]
            self._cond.notify_all()

    def wait_for(self, stamp_s: float, timeout_s: float) -> T | None:
        """The value stamped ``stamp_s``; None once a later stamp has come without it (the producer
        skipped it) or after ``timeout_s``."""
        deadline = clock.now() + timeout_s
        with self._cond:
            while stamp_s not in self._items and self._newest < stamp_s:
                remaining = deadline - clock.now()
                if remaining <= 0:
                    return None
                self._cond.wait(clock.wall_s(remaining))
            return self._items.get(stamp_s)


class Stage:
    """A supervised worker thread calling ``step()`` until stopped.

    ``step`` returns normally after each unit of work (it should block at most ``period_s`` or on
    a slot's ``wait_newer`` with a timeout). An exception in ``step`` is logged with its traceback,
    counted, stored in :attr:`last_error` and the stage continues after a short pause: the safety
    gate sees the stage as unhealthy through :meth:`healthy` and holds the vehicle.
    """

    def __init__(self, name: str, step: Callable[[], None], period_s: float = 0.0, hang_timeout_s: float = 2.0):
        self.name = name
        self._step = step
        self.period_s = period_s
        self.hang_timeout_s = hang_timeout_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"stage-{name}", daemon=True)
        self.last_beat_s = clock.now()
        self.last_step_ms = 0.0
        self.errors = 0
        self.last_error = ""
        self._error_active = False

    def start(self) -> "Stage":
        self._thread.start()
        return self

    def request_stop(self) -> None:
        """Ask the stage to stop after its current step, without waiting for it."""
        self._stop.set()

    def stop(self, join_timeout_s: float = 2.0) -> None:
        self.request_stop()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(join_timeout_s)

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def healthy(self, now_s: float | None = None) -> tuple[bool, str]:
        """(ok, reason): not ok if the last step raised or no step finished within the hang timeout."""
        now_s = clock.now() if now_s is None else now_s
        if self._error_active:
            return False, f"{self.name} failed: {self.last_error}"
        age = now_s - self.last_beat_s
        if age > self.hang_timeout_s:
            return False, f"{self.name} hung for {age:.1f} s"
        return True, ""

    def _run(self) -> None:
        while not self._stop.is_set():
            t0 = clock.now()
            try:
                self._step()
                self._error_active = False
            except Exception as e:  # the supervised boundary: report, let the gate hold, carry on
                self.errors += 1
                self.last_error = f"{type(e).__name__}: {e}"
                if not self._error_active:
                    log.exception("stage %s raised", self.name)
                self._error_active = True
                clock.wait(self._stop, 0.2)
            t1 = clock.now()
            self.last_beat_s = t1
            self.last_step_ms = (t1 - t0) * 1e3
            if self.period_s > 0:
                clock.wait(self._stop, self.period_s - (t1 - t0))


def sd_notify(message: str) -> bool:
    """Send a message (``READY=1``, ``WATCHDOG=1``, ``STATUS=...``) to systemd if it supervises us."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return False
    if addr.startswith("@"):
        addr = "\0" + addr[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.connect(addr)
            s.sendall(message.encode())
        return True
    except OSError as e:
        log.warning("sd_notify(%s) failed: %s", message, e)
        return False


class SystemdWatchdog:
    """Pets systemd's watchdog: ``WATCHDOG=1`` at half the interval systemd asks for.

    systemd passes ``WatchdogSec=`` as ``WATCHDOG_USEC`` (and ``WATCHDOG_PID``, the process it
    watches); without them, or when they name another process, :meth:`pet` does nothing. Call
    :meth:`pet` from the loop whose liveness it vouches for (the control loop): a loop that hangs
    stops the pets, and systemd kills and restarts the service. The interval is on the wall clock
    (systemd's), never on a simulator's sped-up clock.
    """

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self.interval_s: float | None = None
        usec, pid = env.get("WATCHDOG_USEC", ""), env.get("WATCHDOG_PID", "")
        if not usec or (pid and pid != str(os.getpid())):
            return
        try:
            value = int(usec)
            if value <= 0:
                raise ValueError
        except ValueError:
            log.error("WATCHDOG_USEC=%r is not a positive integer: not petting systemd's watchdog", usec)
            return
        self.interval_s = value / 2e6
        self._last_s = -math.inf
        log.info("systemd watchdog: %.3g s, petted every %.3g s", value / 1e6, self.interval_s)

    def pet(self) -> bool:
        """Send ``WATCHDOG=1`` when half the watchdog interval has passed since the last one."""
        if self.interval_s is None:
            return False
        now = time.monotonic()
        if now - self._last_s < self.interval_s:
            return False
        self._last_s = now
        return sd_notify("WATCHDOG=1")
