"""The companion's side of the MAVLink mission protocol, as transport-free state machines.

The companion is a *second client* of the autopilot's mission, beside the ground station: it only
ever downloads (MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT(seq) ->
MISSION_ITEM_INT ... -> MISSION_ACK), addressed from its own component id, so the autopilot's
answers go to it alone and a GCS's own transfer is never touched. ArduPilot refuses downloads
(MISSION_ACK DENIED) while an upload is in progress; the download then backs off and tries again.

- :class:`MissionDownload`: one download of one mission type (mission, fence, rally), each request
  retried ``retry_s`` after the last answer up to ``max_retries`` times; a truncated or refused
  transfer ends in ``failed`` with the reason. Items are kept only when all arrived.
- :class:`MissionSync`: keeps the companion's copies of the mission and the fence current: a
  download at start-up, and again whenever ArduPilot's MISSION_CURRENT ``mission_id`` /
  ``fence_id`` changes (the opaque ids of the stored plans; ArduPilot >= 4.5), or, for autopilots
  that leave them 0, when MISSION_CURRENT's ``total`` changes. A transfer another client runs
  (seen on a routed link, or a DENIED) defers ours until the link has been quiet ``quiet_s``.

Both take events (typed, with times) and return :class:`Outgoing` messages for the transport to
send (``companion.io.mission_client``); neither touches a socket or a clock of its own.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from mission.items import MissionItem

log = logging.getLogger(__name__)

MISSION_TYPE_MISSION = 0
MISSION_TYPE_FENCE = 1
MISSION_TYPE_RALLY = 2
MISSION_TYPE_NAMES = {0: "mission", 1: "fence", 2: "rally"}

MAV_MISSION_ACCEPTED = 0
MAV_MISSION_ERROR = 1
MAV_MISSION_INVALID_SEQUENCE = 13
MAV_MISSION_DENIED = 14
MAV_MISSION_OPERATION_CANCELLED = 15
MAV_MISSION_RESULT = {0: "ACCEPTED", 1: "ERROR", 2: "UNSUPPORTED_FRAME", 3: "UNSUPPORTED", 4: "NO_SPACE",
                      5: "INVALID", 13: "INVALID_SEQUENCE", 14: "DENIED", 15: "OPERATION_CANCELLED"}
MAX_ITEMS = 1000  # a MISSION_COUNT above this is refused as nonsense


@dataclass(frozen=True)
class Outgoing:
    """A message to send: ``kind`` "request_list", "request_int" (``seq``) or "ack" (``result``)."""

    kind: str
    mission_type: int
    seq: int = 0
    result: int = MAV_MISSION_ACCEPTED


class MissionDownload:
    """One download of ``mission_type``. Feed it ``on_count`` / ``on_item`` / ``on_ack`` and ``poll``;
    ``state`` is "count" (waiting for MISSION_COUNT), "items", "done" (``items`` complete) or "failed"
    (``error`` says why; ``busy`` when the autopilot refused because another transfer runs)."""

    def __init__(self, mission_type: int, now_s: float, retry_s: float = 1.0, max_retries: int = 5) -> None:
        if retry_s <= 0 or max_retries < 1:
            raise ValueError(f"retry_s must be > 0 and max_retries >= 1, got {retry_s}, {max_retries}")
        self.mission_type = mission_type
        self.retry_s = retry_s
        self.max_retries = max_retries
        self.state = "count"
        self.count = 0
        self.items: list[MissionItem] = []
        self.error = ""
        self.busy = False
        self._tries = 1
        self._last_s = now_s
        self.first = Outgoing("request_list", mission_type)  # what to send first

    @property
    def finished(self) -> bool:
        return self.state in ("done", "failed")

    def _fail(self, why: str, busy: bool = False) -> list[Outgoing]:
        self.state, self.error, self.busy = "failed", why, busy
        self.items = []
        return []

    def _next_request(self, now_s: float) -> Outgoing:
        self._tries, self._last_s = 1, now_s
        return Outgoing("request_int", self.mission_type, seq=len(self.items))

    def on_count(self, count: int, now_s: float) -> list[Outgoing]:
        if self.state != "count":
            return []  # a repeated MISSION_COUNT (our retried request crossed its answer)
        if not 0 <= count <= MAX_ITEMS:
            return self._fail(f"MISSION_COUNT {count} out of range")
        self.count = count
        if count == 0:
            self.state = "done"
            return [Outgoing("ack", self.mission_type)]
        self.state = "items"
        return [self._next_request(now_s)]

    def on_item(self, item: MissionItem, now_s: float) -> list[Outgoing]:
        if self.state != "items" or item.mission_type != self.mission_type:
            return []
        if item.seq != len(self.items):
            return []  # a late duplicate or out of order: the pending request is retried by poll
        self.items.append(item)
        if len(self.items) < self.count:
            return [self._next_request(now_s)]
        self.state = "done"
        return [Outgoing("ack", self.mission_type)]

    def on_ack(self, result: int, now_s: float) -> list[Outgoing]:
        """A MISSION_ACK from the autopilot during our download: it ended it (refused or cancelled)."""
        if self.finished:
            return []
        name = MAV_MISSION_RESULT.get(result, str(result))
        return self._fail(f"the autopilot answered {name}", busy=result == MAV_MISSION_DENIED)

    def poll(self, now_s: float) -> list[Outgoing]:
        """Re-send the pending request after ``retry_s`` without an answer; give up after the last try."""
        if self.finished or now_s - self._last_s < self.retry_s:
            return []
        what = "MISSION_COUNT" if self.state == "count" else f"item {len(self.items)} of {self.count}"
        if self._tries >= self.max_retries:
            return self._fail(f"no {what} after {self.max_retries} requests")
        self._tries += 1
        self._last_s = now_s
        if self.state == "count":
            return [Outgoing("request_list", self.mission_type)]
        return [Outgoing("request_int", self.mission_type, seq=len(self.items))]


@dataclass(frozen=True)
class SyncResult:
    """A finished download: ``items`` (None when it failed, ``error`` says why)."""

    mission_type: int
    items: tuple[MissionItem, ...] | None
    error: str = ""
    plan_id: int = 0  # the autopilot's id of the plan downloaded (MISSION_CURRENT), 0 unknown


@dataclass
class _Want:
    stale: bool = True  # a download is needed
    seen: object = None  # the plan's version last seen on MISSION_CURRENT (its id, or ("total", n) without ids)
    got: object = None  # the version of the last completed download (None: unknown)


class MissionSync:
    """Keeps the mission and fence copies current; see the module docstring."""

    def __init__(self, types: tuple[int, ...] = (MISSION_TYPE_MISSION, MISSION_TYPE_FENCE), retry_s: float = 1.0,
                 max_retries: int = 5, quiet_s: float = 2.0, backoff_s: float = 3.0) -> None:
        self.types = types
        self.retry_s = retry_s
        self.max_retries = max_retries
        self.quiet_s = quiet_s
        self.backoff_s = backoff_s
        self._want = {t: _Want() for t in types}
        self._active: MissionDownload | None = None
        self._active_version: object = None  # the plan version the running download fetches (None unknown)
        self._foreign_s = -1e9
        self._not_before_s = -1e9
        self._results: list[SyncResult] = []
        self.downloads = 0  # started, for reports
        self.failures = 0

    @property
    def busy(self) -> bool:
        return self._active is not None

    def request(self, mission_type: int | None = None) -> None:
        """Download (again) one type, or all, at the next poll."""
        for t, w in self._want.items():
            if mission_type is None or t == mission_type:
                w.stale = True

    def on_mission_current(self, mission_id: int, fence_id: int, total: int, now_s: float) -> None:
        """MISSION_CURRENT: a plan version (its id; without ids, the mission's item count) other than
        the one last downloaded makes a copy stale; a change during our own download of that type
        abandons it (a new upload replaced the plan)."""
        for t, pid in ((MISSION_TYPE_MISSION, mission_id), (MISSION_TYPE_FENCE, fence_id)):
            w = self._want.get(t)
            key: object = pid if pid else (("total", total) if t == MISSION_TYPE_MISSION else None)
            if w is None or key is None:
                continue
            w.seen = key
            d = self._active
            if d is not None and d.mission_type == t:
                if self._active_version is None:
                    self._active_version = key
                elif key != self._active_version:
                    log.info("the autopilot's %s changed during our download: starting again", MISSION_TYPE_NAMES[t])
                    self._active = None
                    w.stale = True
            elif key != w.got and not w.stale:
                log.info("the autopilot's %s changed (%s): downloading it again", MISSION_TYPE_NAMES[t], key)
                w.stale = True

    def on_foreign_transfer(self, now_s: float) -> None:
        """Another client's MISSION_* traffic with the autopilot: stay out of its way for a while."""
        self._foreign_s = now_s

    def on_count(self, mission_type: int, count: int, now_s: float) -> list[Outgoing]:
        d = self._active
        return self._after(d.on_count(count, now_s), now_s) if d is not None and d.mission_type == mission_type else []

    def on_item(self, item: MissionItem, now_s: float) -> list[Outgoing]:
        d = self._active
        return self._after(d.on_item(item, now_s), now_s) if d is not None else []

    def on_ack(self, mission_type: int, result: int, now_s: float) -> list[Outgoing]:
        d = self._active
        if d is None or d.mission_type != mission_type:
            return []
        out = d.on_ack(result, now_s)
        if d.busy:
            self._foreign_s = now_s  # someone else's upload: back off, quietly
        return self._after(out, now_s)

    def poll(self, now_s: float) -> list[Outgoing]:
        """Retries of the running download, or the start of the next one that is due."""
        d = self._active
        if d is not None:
            return self._after(d.poll(now_s), now_s)
        if now_s - self._foreign_s < self.quiet_s or now_s < self._not_before_s:
            return []
        for t in self.types:
            w = self._want[t]
            if w.stale:
                w.stale = False
                self._active = MissionDownload(t, now_s, self.retry_s, self.max_retries)
                self._active_version = w.seen
                self.downloads += 1
                return [self._active.first]
        return []

    def _after(self, out: list[Outgoing], now_s: float) -> list[Outgoing]:
        d = self._active
        if d is None or not d.finished:
            return out
        self._active = None
        w = self._want[d.mission_type]
        if d.state == "done":
            w.got = self._active_version
            pid = self._active_version if isinstance(self._active_version, int) else 0
            self._results.append(SyncResult(d.mission_type, tuple(d.items), plan_id=pid))
        elif d.busy:
            w.stale = True  # the GCS is uploading: the id will change; try again once it is quiet
        else:
            self.failures += 1
            w.stale = True
            self._not_before_s = now_s + self.backoff_s
            self._results.append(SyncResult(d.mission_type, None, d.error))
        return out

    def pop_results(self) -> list[SyncResult]:
        out, self._results = self._results, []
        return out
