"""Mission storage and the MISSION_* transfer protocol, the way ArduPilot runs it.

Upload: MISSION_COUNT -> MISSION_REQUEST_INT(seq) ... MISSION_ITEM_INT ... -> MISSION_ACK.
Download: MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST_INT(seq) -> MISSION_ITEM_INT
(MISSION_REQUEST gets a float MISSION_ITEM) -> MISSION_ACK from the client. Item 0 of the plan is
home: whatever is uploaded as seq 0 is replaced by the current home when downloaded.
Fence and rally lists are stored but not acted on.

Each stored list has an opaque id (MISSION_CURRENT ``mission_id`` / ``fence_id`` /
``rally_points_id``, 0 when the list is empty), which changes with every upload or clear, as
ArduPilot's do. While an upload is in progress, other clients' downloads are refused with
MISSION_ACK DENIED (ArduPilot refuses to hand out a list it is receiving).
"""

from __future__ import annotations

import logging
import math
import zlib
from dataclasses import dataclass, replace
from typing import Any, Callable

log = logging.getLogger(__name__)

MAV_MISSION_ACCEPTED = 0
MAV_MISSION_ERROR = 1
MAV_MISSION_UNSUPPORTED_FRAME = 2
MAV_MISSION_NO_SPACE = 4
MAV_MISSION_INVALID_SEQUENCE = 13
MAV_MISSION_DENIED = 14
MAV_MISSION_OPERATION_CANCELLED = 15

MAX_ITEMS = 700  # items per list; larger uploads are refused with NO_SPACE
REQUEST_RETRY_S = 1.0  # resend a MISSION_REQUEST_INT after this long without an answer [s]
TRANSFER_TIMEOUT_S = 8.0  # abandon an upload after this long without progress [s]

NAV_WAYPOINT = 16
NAV_LOITER_TIME = 19
NAV_RETURN_TO_LAUNCH = 20
NAV_LAND = 21
NAV_TAKEOFF = 22
DO_CHANGE_SPEED = 178


@dataclass(frozen=True)
class MissionItem:
    """One mission item as MISSION_ITEM_INT carries it (x/y: degrees x 1e7 for global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = 0

    @property
    def lat_deg(self) -> float:
        return self.x * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.y * 1e-7


def item_from_msg(msg: Any) -> MissionItem:
    """MissionItem from a MISSION_ITEM_INT or (float lat/lon) MISSION_ITEM message."""
    if msg.get_type() == "MISSION_ITEM":
        x, y = int(round(msg.x * 1e7)), int(round(msg.y * 1e7))
    else:
        x, y = int(msg.x), int(msg.y)
    return MissionItem(
        int(msg.seq), int(msg.frame), int(msg.command), int(msg.current), int(msg.autocontinue),
        float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4), x, y, float(msg.z),
        int(getattr(msg, "mission_type", 0) or 0),
    )


@dataclass
class _Upload:
    link: Any
    sysid: int
    compid: int
    mission_type: int
    count: int
    items: list[MissionItem]
    next_seq: int
    last_progress_s: float
    last_request_s: float


class MissionProtocol:
    """Stores the lists and runs transfers. ``send(link, msg_builder_name, **fields)`` is the
    server's way of sending a message on one link; ``home_item()`` gives the current home item.

    ``on_mission_changed`` is called after a successful upload or clear of the main mission.
    """

    def __init__(self, send: Callable[..., None], home_item: Callable[[], MissionItem]) -> None:
        self._send = send
        self._home_item = home_item
        self.lists: dict[int, list[MissionItem]] = {0: [], 1: [], 2: []}
        self.plan_ids: dict[int, int] = {0: 0, 1: 0, 2: 0}
        self._uploads = 0
        self._upload: _Upload | None = None
        self.on_mission_changed: Callable[[], None] | None = None

    # -- queries used by AUTO --
    def mission(self) -> list[MissionItem]:
        """The main mission including item 0 (home)."""
        items = self.lists[0]
        if not items:
            return []
        return [self._home_item()] + items[1:]

    def count(self, mission_type: int = 0) -> int:
        if mission_type == 0:
            return len(self.lists[0]) if self.lists[0] else 1
        return len(self.lists.get(mission_type, []))

    def _stored(self, mtype: int, items: list[MissionItem]) -> None:
        """Keep a new list, give it a new id, tell AUTO when the main mission changed."""
        self.lists[mtype] = items
        self._uploads += 1
        self.plan_ids[mtype] = (zlib.crc32(repr((self._uploads, items)).encode()) or 1) if items else 0
        if mtype == 0 and self.on_mission_changed:
            self.on_mission_changed()

    def _refused_while_uploading(self, link: Any, msg: Any, mtype: int) -> bool:
        up = self._upload
        if up is None or (up.link is link and (up.sysid, up.compid) == (msg.get_srcSystem(), msg.get_srcComponent())):
            return False
        self._ack(link, msg, MAV_MISSION_DENIED, mtype)
        return True

    # -- protocol --
    def handle(self, link: Any, msg: Any, now_s: float) -> None:
        t = msg.get_type()
        mtype = int(getattr(msg, "mission_type", 0) or 0)
        if mtype not in self.lists:
            self._ack(link, msg, MAV_MISSION_ERROR, mtype)
            return
        if t == "MISSION_COUNT":
            self._start_upload(link, msg, mtype, now_s)
        elif t in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._item(link, msg, now_s)
        elif t == "MISSION_REQUEST_LIST":
            if self._refused_while_uploading(link, msg, mtype):
                return
            self._send(link, "mission_count", target_system=msg.get_srcSystem(), target_component=msg.get_srcComponent(),
                       count=self.count(mtype), mission_type=mtype)
        elif t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if self._refused_while_uploading(link, msg, mtype):
                return
            self._download_item(link, msg, mtype, as_int=(t == "MISSION_REQUEST_INT"))
        elif t == "MISSION_CLEAR_ALL":
            self._ack(link, msg, MAV_MISSION_ACCEPTED, mtype)
            self._stored(mtype, [])
        elif t == "MISSION_ACK":
            log.debug("mission ack from %d/%d: %d", msg.get_srcSystem(), msg.get_srcComponent(), msg.type)

    def poll(self, now_s: float) -> None:
        """Resend a pending request, or abandon a stalled upload."""
        up = self._upload
        if up is None:
            return
        if now_s - up.last_progress_s > TRANSFER_TIMEOUT_S:
            log.warning("mission upload abandoned at item %d of %d (no answer for %.1f s)", up.next_seq, up.count, TRANSFER_TIMEOUT_S)
            self._send(up.link, "mission_ack", target_system=up.sysid, target_component=up.compid,
                       type=MAV_MISSION_OPERATION_CANCELLED, mission_type=up.mission_type)
            self._upload = None
        elif now_s - up.last_request_s > REQUEST_RETRY_S:
            self._request(up, now_s)

    def _ack(self, link: Any, msg: Any, result: int, mtype: int) -> None:
        self._send(link, "mission_ack", target_system=msg.get_srcSystem(), target_component=msg.get_srcComponent(),
                   type=result, mission_type=mtype)

    def _request(self, up: _Upload, now_s: float) -> None:
        up.last_request_s = now_s
        self._send(up.link, "mission_request_int", target_system=up.sysid, target_component=up.compid,
                   seq=up.next_seq, mission_type=up.mission_type)

    def _start_upload(self, link: Any, msg: Any, mtype: int, now_s: float) -> None:
        count = int(msg.count)
        if count > MAX_ITEMS:
            log.warning("mission upload of %d items refused (max %d)", count, MAX_ITEMS)
            self._ack(link, msg, MAV_MISSION_NO_SPACE, mtype)
            return
        if count == 0:
            self._ack(link, msg, MAV_MISSION_ACCEPTED, mtype)
            self._stored(mtype, [])
            return
        self._upload = _Upload(link, msg.get_srcSystem(), msg.get_srcComponent(), mtype, count, [], 0, now_s, 0.0)
        self._request(self._upload, now_s)

    def _item(self, link: Any, msg: Any, now_s: float) -> None:
        up = self._upload
        if up is None or up.link is not link:
            log.info("mission item %s without an upload in progress: ignored", getattr(msg, "seq", "?"))
            return
        item = item_from_msg(msg)
        if item.seq != up.next_seq:
            log.info("mission item seq %d out of order (expected %d): re-requesting", item.seq, up.next_seq)
            self._request(up, now_s)
            return
        if not all(math.isfinite(v) for v in (item.z,)) and item.command in (NAV_WAYPOINT, NAV_TAKEOFF, NAV_LOITER_TIME):
            self._send(link, "mission_ack", target_system=up.sysid, target_component=up.compid,
                       type=MAV_MISSION_ERROR, mission_type=up.mission_type)
            self._upload = None
            return
        up.items.append(replace(item, mission_type=up.mission_type))
        up.next_seq += 1
        up.last_progress_s = now_s
        if up.next_seq < up.count:
            self._request(up, now_s)
            return
        self._upload = None
        self._send(link, "mission_ack", target_system=up.sysid, target_component=up.compid,
                   type=MAV_MISSION_ACCEPTED, mission_type=up.mission_type)
        log.info("mission type %d uploaded: %d items", up.mission_type, up.count)
        self._stored(up.mission_type, up.items)

    def _download_item(self, link: Any, msg: Any, mtype: int, as_int: bool) -> None:
        seq = int(msg.seq)
        items = self.mission() if mtype == 0 else self.lists[mtype]
        if mtype == 0 and not items:
            items = [self._home_item()]
        if not 0 <= seq < len(items):
            self._ack(link, msg, MAV_MISSION_INVALID_SEQUENCE, mtype)
            return
        it = items[seq]
        fields = dict(target_system=msg.get_srcSystem(), target_component=msg.get_srcComponent(), seq=seq,
                      frame=it.frame, command=it.command, current=it.current, autocontinue=it.autocontinue,
                      param1=it.param1, param2=it.param2, param3=it.param3, param4=it.param4, z=it.z, mission_type=mtype)
        if as_int:
            self._send(link, "mission_item_int", x=it.x, y=it.y, **fields)
        else:
            self._send(link, "mission_item", x=it.x * 1e-7, y=it.y * 1e-7, **fields)
