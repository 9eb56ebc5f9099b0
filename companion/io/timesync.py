"""Clock offset between the autopilot's boot clock and the companion's monotonic clock.

MAVLink TIMESYNC rounds: we send ``tc1 = 0, ts1 = t1`` (our monotonic time [ns]); the autopilot
answers ``tc1 = its boot time [ns], ts1 = t1`` and we receive the answer at ``t4``. Assuming the
two legs take equally long::

    offset = tc1 - (t1 + t4) / 2        # boot clock minus companion clock [ns]
    rtt    = t4 - t1                    # the error of ``offset`` is at most rtt / 2

Rounds with the smallest round-trip time carry the least queueing delay, so the estimate is the
offset of the minimum-RTT round among the most recent ``window`` rounds (a sliding window keeps
up with the slow drift of the autopilot's crystal).

The offsets of the rounds in the window also give the *rate* of the autopilot's clock against ours
(:meth:`TimeSync.rate_ratio`, the least-squares slope of offset over time, plus one). A crystal is
off by parts per million; a ratio away from 1 by per cent means the two clocks do not run at the
same speed at all (a simulator at a speedup the daemon was not told of), and every age the daemon
judges is then wrong: the safety gate holds on it.

Until a round has been answered (or when replaying a log, where our requests are not recorded),
:meth:`TimeSync.observe_arrival` gives a fallback: each message stamped on the boot clock bounds
the offset from above (``boot - arrival <= offset`` up to the transport latency), so the running
minimum of ``arrival - boot`` is the lower envelope of the one-way delay. It is biased by the
smallest transport latency and is reported as such (``source == "arrival"``).

Pure functions first, the small stateful class after. Not thread-safe by itself: the link calls
it under its own lock.
"""

from __future__ import annotations

import collections
import logging
from dataclasses import dataclass

from companion.errors import ContractError

log = logging.getLogger(__name__)

FAST_ROUNDS = 5  # rounds asked for at FAST_PERIOD_S after a start or a reset, then at the configured period
FAST_PERIOD_S = 0.1  # [s]
# a sample the offset maps further than this from its arrival is not taken at the mapped time (the
# offset is stale: the autopilot's clock stepped and the step is not confirmed yet); its arrival time stands in [s]
MAX_STAMP_SKEW_S = 2.0


def round_offset_ns(t1_ns: int, tc1_ns: int, t4_ns: int) -> tuple[int, int]:
    """Offset (boot minus companion) [ns] and round-trip time [ns] of one answered round.

    Raises :class:`ContractError` when the round is impossible (answer before request).
    """
    rtt = t4_ns - t1_ns
    if rtt < 0:
        raise ContractError(f"TIMESYNC answer received before its request: t1={t1_ns} ns, t4={t4_ns} ns")
    # offset = tc1 - (t1 + t4) / 2
    return tc1_ns - (t1_ns + t4_ns) // 2, rtt


def min_rtt_offset_ns(rounds: list[tuple[int, int]]) -> tuple[int, int]:
    """The ``(offset_ns, rtt_ns)`` with the smallest RTT among ``rounds`` (non-empty)."""
    if not rounds:
        raise ContractError("min_rtt_offset_ns needs at least one round, got none")
    return min(rounds, key=lambda r: r[1])


@dataclass(frozen=True)
class TimeSyncStatus:
    """Snapshot of the estimate. ``source``: "timesync", "arrival" (fallback) or "none"."""

    offset_s: float  # boot clock minus companion clock [s]
    rtt_s: float  # round-trip time of the round the estimate comes from [s] (nan for arrival)
    rounds: int  # answered rounds in the window
    source: str

    @property
    def ok(self) -> bool:
        return self.source == "timesync"


class TimeSync:
    """Sliding-window min-RTT estimate of the boot-clock offset, with an arrival-time fallback.

    Parameters: ``window`` rounds kept; answers with an RTT above ``max_rtt_s`` are dropped (they
    say little about the offset); requests unanswered after ``max_rtt_s`` are forgotten.
    """

    def __init__(self, window: int = 16, max_rtt_s: float = 0.5) -> None:
        if window < 1 or not max_rtt_s > 0:
            raise ContractError(f"TimeSync needs window >= 1 and max_rtt_s > 0, got {window}, {max_rtt_s}")
        self.window = window
        self.max_rtt_ns = int(max_rtt_s * 1e9)
        self._rounds: collections.deque[tuple[int, int]] = collections.deque(maxlen=window)
        self._round_t_ns: collections.deque[int] = collections.deque(maxlen=window)  # our time of each round
        self._pending: dict[int, int] = {}  # ts1 we sent -> ts1 (set semantics, bounded below)
        self._arrival_min_ns: int | None = None  # min over messages of (arrival - boot) [ns]

    def reset(self) -> None:
        """Forget everything (the autopilot rebooted: its boot clock restarted)."""
        self._rounds.clear()
        self._round_t_ns.clear()
        self._pending.clear()
        self._arrival_min_ns = None

    def make_request(self, now_ns: int) -> int:
        """Register a request sent at ``now_ns``; returns the ``ts1`` to put in the TIMESYNC."""
        for ts in [t for t in self._pending if now_ns - t > self.max_rtt_ns]:
            del self._pending[ts]
        self._pending[now_ns] = now_ns
        return now_ns

    def is_ours(self, ts1_ns: int) -> bool:
        """True if ``ts1_ns`` echoes a request of ours still awaiting its answer."""
        return ts1_ns in self._pending

    def handle_reply(self, tc1_ns: int, ts1_ns: int, now_ns: int) -> bool:
        """Feed one TIMESYNC answer (``tc1 != 0``); True if it was ours and was used."""
        if ts1_ns not in self._pending:
            return False  # somebody else's round, or a stale/duplicate answer
        del self._pending[ts1_ns]
        if tc1_ns <= 0:
            return False
        offset, rtt = round_offset_ns(ts1_ns, tc1_ns, now_ns)
        if rtt > self.max_rtt_ns:
            log.debug("TIMESYNC round dropped: rtt %.1f ms > %.1f ms", rtt * 1e-6, self.max_rtt_ns * 1e-6)
            return False
        self._rounds.append((offset, rtt))
        self._round_t_ns.append(now_ns)
        return True

    def rate_ratio(self, min_rounds: int = 5, min_span_s: float = 3.0) -> float | None:
        """Autopilot clock seconds per companion clock second, from the window's rounds (least-squares
        slope of their offsets); None until ``min_rounds`` rounds span ``min_span_s`` and 100 times
        their largest round-trip time (a round's offset is off by up to half its RTT, so the slope
        is then good to about 1 %, also on a slow telemetry radio)."""
        if len(self._rounds) < min_rounds:
            return None
        t = [x * 1e-9 for x in self._round_t_ns]
        if t[-1] - t[0] < max(min_span_s, 100.0 * max(r for _, r in self._rounds) * 1e-9):
            return None
        off = [o * 1e-9 for o, _ in self._rounds]
        tm, om = sum(t) / len(t), sum(off) / len(off)
        stt = sum((a - tm) ** 2 for a in t)
        return 1.0 + sum((a - tm) * (b - om) for a, b in zip(t, off)) / stt

    def observe_arrival(self, boot_ns: int, now_ns: int) -> None:
        """Fallback evidence: a message stamped ``boot_ns`` on the boot clock arrived at ``now_ns``."""
        d = now_ns - boot_ns
        if self._arrival_min_ns is None or d < self._arrival_min_ns:
            self._arrival_min_ns = d

    def status(self) -> TimeSyncStatus:
        if self._rounds:
            offset, rtt = min_rtt_offset_ns(list(self._rounds))
            return TimeSyncStatus(offset * 1e-9, rtt * 1e-9, len(self._rounds), "timesync")
        if self._arrival_min_ns is not None:
            return TimeSyncStatus(-self._arrival_min_ns * 1e-9, float("nan"), 0, "arrival")
        return TimeSyncStatus(float("nan"), float("nan"), 0, "none")

    def offset_s(self) -> float | None:
        """Boot clock minus companion clock [s], or None when nothing is known yet."""
        st = self.status()
        return None if st.source == "none" else st.offset_s

    def boot_to_local_s(self, boot_s: float) -> float | None:
        """Autopilot boot time [s] -> companion monotonic time [s] (None when unknown)."""
        off = self.offset_s()
        return None if off is None else boot_s - off

    def local_to_boot_s(self, local_s: float) -> float | None:
        """Companion monotonic time [s] -> autopilot boot time [s] (None when unknown)."""
        off = self.offset_s()
        return None if off is None else local_s + off
