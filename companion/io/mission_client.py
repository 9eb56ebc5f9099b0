"""The mission protocol and the ground station's GUIDED targets on a :class:`MavlinkLink`.

:class:`MissionClient` carries :class:`mission.protocol.MissionSync` (the transport-free client
state machine) over the link: it feeds it the autopilot's MISSION_COUNT / MISSION_ITEM_INT /
MISSION_ACK addressed to us (our own component id, so a GCS's transfers never receive our answers
nor we theirs), MISSION_CURRENT (plan ids), the parameters it asks for (PARAM_VALUE: the
waypoint radius a mission item leaves to the autopilot), and any MISSION_* traffic between the
autopilot and someone else that a routed link shows (to stay out of its way); it sends what the state machine
asks, at once from the receive thread for answers (a 3-item mission downloads in a few round
trips, not a few polls) and from :meth:`poll` for retries and new downloads.

:class:`GuidedTargetWatch` turns the autopilot's POSITION_TARGET_GLOBAL_INT (ArduPilot streams it
in GUIDED) into world-frame targets, so the daemon can tell a ground station's "fly here" from the
targets it sent itself.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import Any, Callable

from companion.errors import LinkError
from mission.items import MissionItem
from mission.protocol import MissionSync, Outgoing, SyncResult

log = logging.getLogger(__name__)

MISSION_MESSAGES = ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ACK", "MISSION_REQUEST_INT", "MISSION_REQUEST")
GLOBAL_FRAMES_AMSL = (0, 5)  # MAV_FRAME_GLOBAL(_INT): altitude above mean sea level
GLOBAL_FRAMES_RELATIVE = (3, 6)  # MAV_FRAME_GLOBAL_RELATIVE_ALT(_INT): above home
POSITION_IGNORE = 0b111  # type_mask bits 0-2: position ignored


def item_from_fields(f: dict[str, Any]) -> MissionItem:
    """A MISSION_ITEM_INT's fields as a :class:`MissionItem` (degrees in global frames, metres in
    local ones: MISSION_ITEM_INT carries local x/y as metres x 1e4)."""
    frame = int(f["frame"])
    scale = 1e-4 if frame in (1, 7, 8, 9) else 1e-7
    return MissionItem(int(f["seq"]), int(f["command"]), frame, float(f["param1"]), float(f["param2"]),
                       float(f["param3"]), float(f["param4"]), int(f["x"]) * scale, int(f["y"]) * scale,
                       float(f["z"]), int(f.get("mission_type", 0) or 0), int(f.get("current", 0)),
                       int(f.get("autocontinue", 1)))


class MissionClient:
    """See the module docstring. ``results()`` hands over finished downloads (any thread)."""

    def __init__(self, link: Any, sync: MissionSync | None = None) -> None:
        self.link = link
        self.sync = sync or MissionSync()
        self._lock = threading.Lock()
        self.mission_current: dict[str, int] = {}
        self.params: dict[str, float] = {}  # autopilot parameters seen (PARAM_VALUE), by name
        for t in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ACK"):
            link.add_message_listener(t, self._on_reply)
        link.add_message_listener("MISSION_CURRENT", self._on_current)
        link.add_message_listener("PARAM_VALUE", self._on_param)
        for t in MISSION_MESSAGES:
            link.add_message_listener(t, self._on_any, any_source=True)

    def _ours(self, f: dict[str, Any]) -> bool:
        return (f.get("target_system"), f.get("target_component")) == self.link.own_ids

    def _on_reply(self, f: dict[str, Any], now_s: float) -> None:
        if not self._ours(f):
            return  # the autopilot answering someone else (seen on a routed link): _on_any
        t = f["mavpackettype"]
        mtype = int(f.get("mission_type", 0) or 0)
        with self._lock:
            if t == "MISSION_COUNT":
                out = self.sync.on_count(mtype, int(f["count"]), now_s)
            elif t == "MISSION_ITEM_INT":
                out = self.sync.on_item(item_from_fields(f), now_s)
            else:
                out = self.sync.on_ack(mtype, int(f["type"]), now_s)
        self._send(out)

    def _on_any(self, f: dict[str, Any], now_s: float) -> None:
        """Mission traffic that is not ours: a GCS uploading or downloading through a routed link."""
        mine = self.link.own_ids
        if (f["_src_system"], f["_src_component"]) == mine or self._ours(f):
            return
        if (f.get("target_system"), f.get("target_component")) in ((0, 0), (None, None)):
            return
        with self._lock:
            self.sync.on_foreign_transfer(now_s)

    def _on_current(self, f: dict[str, Any], now_s: float) -> None:
        with self._lock:
            self.mission_current = {k: int(f.get(k, 0) or 0) for k in ("seq", "total", "mission_id", "fence_id")}
            self.sync.on_mission_current(self.mission_current["mission_id"], self.mission_current["fence_id"],
                                         self.mission_current["total"], now_s)

    def _on_param(self, f: dict[str, Any], now_s: float) -> None:
        name = f["param_id"]
        name = (name.decode("ascii", "replace") if isinstance(name, bytes) else str(name)).split("\x00", 1)[0]
        with self._lock:
            self.params[name] = float(f["param_value"])

    def request_params(self, names: tuple[str, ...]) -> None:
        """PARAM_REQUEST_READ by name (answers land in :attr:`params`; ArduPilot does not answer a
        name it does not have)."""
        for name in names:
            try:
                self.link.send_message("param_request_read", param_id=name.encode("ascii"), param_index=-1)
            except LinkError as e:
                log.warning("parameter %s not requested: %s", name, e)

    def poll(self, now_s: float) -> None:
        """Retries and new downloads (call a few times a second)."""
        with self._lock:
            out = self.sync.poll(now_s)
        self._send(out)

    def results(self) -> list[SyncResult]:
        with self._lock:
            return self.sync.pop_results()

    def _send(self, out: list[Outgoing]) -> None:
        for o in out:
            try:
                if o.kind == "request_list":
                    self.link.send_message("mission_request_list", mission_type=o.mission_type)
                elif o.kind == "request_int":
                    self.link.send_message("mission_request_int", seq=o.seq, mission_type=o.mission_type)
                else:
                    self.link.send_message("mission_ack", type=o.result, mission_type=o.mission_type)
            except LinkError as e:
                log.warning("mission protocol: %s not sent: %s", o.kind, e)

    def set_current(self, seq: int) -> None:
        """MISSION_SET_CURRENT: the GCS shows this item as the one being flown."""
        self.link.send_message("mission_set_current", seq=int(seq))


class GuidedTargetWatch:
    """The autopilot's current GUIDED destination (POSITION_TARGET_GLOBAL_INT) in the world frame.

    ``origin_ned`` converts latitude/longitude/altitude AMSL to world north/east/down (the EKF
    origin's, from the vehicle state); targets before the origin is known are dropped.
    ``on_target(north_m, east_m, down_m | None, stamp_s)`` is called on the receive thread.
    """

    def __init__(self, link: Any, to_ned: Callable[[float, float, float], tuple[float, float, float] | None],
                 on_target: Callable[[float, float, float | None, float], None]) -> None:
        self.to_ned = to_ned
        self.on_target = on_target
        link.add_message_listener("POSITION_TARGET_GLOBAL_INT", self._on_target)

    def _on_target(self, f: dict[str, Any], now_s: float) -> None:
        if int(f["type_mask"]) & POSITION_IGNORE == POSITION_IGNORE:
            return  # a velocity target: no destination
        lat, lon, alt = int(f["lat_int"]) * 1e-7, int(f["lon_int"]) * 1e-7, float(f["alt"])
        if not (math.isfinite(alt) and abs(lat) <= 90 and abs(lon) <= 180) or (lat == 0 and lon == 0):
            return
        frame = int(f["coordinate_frame"])
        ned = self.to_ned(lat, lon, alt if frame in GLOBAL_FRAMES_AMSL else math.nan)
        if ned is None:
            return
        n, e, d = ned
        self.on_target(n, e, d if math.isfinite(d) else None, now_s)
