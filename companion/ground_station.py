"""The daemon's side of the ground station: goals from the operator, what the operator is told.

Wires :class:`mission.operator.OperatorProtocol` (the convention, transport-free) to the link:
- goals: a mission file (``companion run --mission FILE``) or the autopilot's mission and fence
  (:class:`companion.io.mission_client.MissionClient`, downloaded beside the GCS and again after
  each upload), converted by :func:`mission.items.plan_from_items` once the EKF origin is known;
  a GCS's "fly here" seen in POSITION_TARGET_GLOBAL_INT
  (:class:`companion.io.mission_client.GuidedTargetWatch`): a target the companion did not send
  (not near one of its own recent position targets, nor at the vehicle) is adopted within one
  control period, or refused (inside an obstacle, outside the fence) and the vehicle holds;
- the fence: cells it forbids are lethal in every costmap (inflated by the vehicle's radius), and
  no position target outside it is ever sent (the control loop holds instead);
- what the GCS sees: STATUSTEXTs of the operator protocol, MISSION_SET_CURRENT, HEARTBEAT
  system_status (STANDBY waiting, ACTIVE flying a goal, CRITICAL while the gate holds one), and
  the health values and OBSTACLE_DISTANCE of :mod:`companion.io.telemetry_out`.

Threads: targets arrive on the link's receive thread and are queued; everything else runs in the
daemon's mission stage (:meth:`tick`) and control loop (:meth:`poll_targets`, :meth:`note_sent`,
:meth:`setpoint_allowed`).
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.errors import LinkError, MissionError
from companion.geometry.geodetic import GeoOrigin
from mission.executor import MissionExecutor
from mission.fence import Fence, fence_from_items
from mission.items import MissionContext, plan_from_items
from mission.operator import OperatorProtocol

log = logging.getLogger(__name__)

MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL = 3, 4, 5
OWN_TARGET_KEEP_S = 3.0  # how long a sent position target may still come back as the autopilot's [s]


def fence_costmap(cm: Any, fence: Fence, radius_m: float) -> Any:
    """``cm`` with every cell whose centre lies within ``radius_m`` of a place the fence forbids made
    lethal (cost inf, clearance 0): the planner then keeps the whole vehicle inside the fence."""
    from scipy.ndimage import binary_dilation

    g = cm.grid
    idx = np.arange(g.size, dtype=np.float64)
    north = (g.origin_i + idx + 0.5)[:, None] * g.resolution_m
    east = (g.origin_j + idx + 0.5)[None, :] * g.resolution_m
    forbidden = ~fence.allowed_mask(north, east)
    if not forbidden.any():
        return cm
    r = int(math.ceil(radius_m / g.resolution_m))
    if r > 0:
        yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
        forbidden = binary_dilation(forbidden, structure=(yy * yy + xx * xx) <= r * r)
    cost = np.where(forbidden, np.float32(np.inf), cm.cost).astype(np.float32)
    clearance = np.where(forbidden, np.float32(0.0), cm.clearance_m).astype(np.float32)
    stop = np.where(forbidden, np.float32(0.0), cm.stop_clearance_m).astype(np.float32)
    return replace(cm, cost=cost, clearance_m=clearance, stop_clearance_m=stop)


class GroundStation:
    def __init__(self, cfg: Any, executor: MissionExecutor, mission_file: Path | None = None,
                 autopilot_mission: bool | None = None) -> None:
        self.cfg = cfg
        self.mcfg = cfg.mission
        self.executor = executor
        self.operator = OperatorProtocol(executor, self.mcfg.own_target_tol_m, self.mcfg.blocked_report_s)
        self.mission_file = mission_file
        self.autopilot_mission = self.mcfg.autopilot_mission if autopilot_mission is None else autopilot_mission
        self.fence: Fence | None = None
        self.link: Any = None
        self.client: Any = None
        self._file_pending = mission_file is not None
        self._targets: deque[tuple[float, float, float | None, float]] = deque(maxlen=8)
        self._targets_lock = threading.Lock()
        self._sent: deque[tuple[float, float, float]] = deque(maxlen=200)  # (stamp_s, north, east) we sent
        self._origin: GeoOrigin | None = None
        self._status = -1
        self._health_next_s = -math.inf
        self._mission_items: list[Any] | None = None  # the autopilot's mission last taken (without home)

    # -- start -------------------------------------------------------------------------------
    def start(self, link: Any) -> None:
        from companion.io.mission_client import GuidedTargetWatch, MissionClient
        from mission.protocol import MISSION_TYPE_FENCE, MISSION_TYPE_MISSION, MissionSync

        self.link = link
        types = ((MISSION_TYPE_MISSION,) if self.autopilot_mission else ()) + ((MISSION_TYPE_FENCE,) if self.mcfg.fence else ())
        if types:
            self.client = MissionClient(link, MissionSync(types, self.mcfg.download_retry_s, self.mcfg.download_retries))
            self.client.request_params(("WP_RADIUS",) if self.cfg.vehicle.kind == "rover" else ("WPNAV_RADIUS",))
        if self.mcfg.fly_here:
            GuidedTargetWatch(link, self._to_ned, self._on_target)

    def _to_ned(self, lat: float, lon: float, alt_amsl: float) -> tuple[float, float, float] | None:
        o = self._origin
        if o is None:
            return None
        n, e, d = o.to_ned(lat, lon, alt_amsl if math.isfinite(alt_amsl) else o.alt_m)
        return n, e, d if math.isfinite(alt_amsl) else math.nan

    def _on_target(self, n: float, e: float, d: float | None, stamp_s: float) -> None:
        with self._targets_lock:
            self._targets.append((n, e, d, stamp_s))

    # -- the mission stage ----------------------------------------------------------------------
    def context(self, st: Any) -> MissionContext | None:
        """What the conversion needs; None until the EKF origin is known."""
        if st.origin is None:
            return None
        kind = self.cfg.vehicle.kind
        params = self.client.params if self.client is not None else {}
        radius = params.get("WP_RADIUS") if kind == "rover" else (params["WPNAV_RADIUS"] / 100.0 if "WPNAV_RADIUS" in params else None)
        return MissionContext(GeoOrigin(st.origin.lat_deg, st.origin.lon_deg, st.origin.alt_m), kind, st.home_ned_m,
                              default_radius_m=radius if radius and radius > 0 else self.cfg.planning.goal_tolerance_m * 2,
                              max_speed_m_s=self.cfg.vehicle.max_speed_m_s, max_range_m=self.mcfg.max_range_m,
                              cruise_height_m=self.cfg.vehicle.cruise_height_m)

    def tick(self, now_s: float, st: Any, planner_failing: bool, gate_holds: bool) -> None:
        """Mission downloads and files, progress texts, system status (the mission stage, 5 Hz)."""
        from mission.goals import load_mission_file
        from mission.protocol import MISSION_TYPE_FENCE, MISSION_TYPE_MISSION

        ctx = self.context(st)
        if ctx is not None:
            self._origin = ctx.origin
        if self._file_pending and ctx is not None:
            self._file_pending = False
            try:
                self.operator.load(load_mission_file(self.mission_file, ctx), Path(self.mission_file).name)
            except MissionError as e:
                self.operator.refuse(e, str(self.mission_file))
        if self.client is not None and ctx is not None:
            self.client.poll(now_s)
            for r in self.client.results():
                if r.items is None:
                    self.operator.texts.append((4, f"mission download failed: {r.error}"))
                    log.warning("%s download failed: %s", "fence" if r.mission_type == MISSION_TYPE_FENCE else "mission", r.error)
                    continue
                if r.mission_type == MISSION_TYPE_FENCE:
                    self._take_fence(list(r.items), ctx)
                elif r.mission_type == MISSION_TYPE_MISSION and self.mission_file is None:
                    self._take_mission(list(r.items), ctx)
        self.operator.tick(now_s, st.mode, planner_failing, st.reboot_count)
        self._flush()
        self._update_status(gate_holds)

    def _take_mission(self, items: list[Any], ctx: MissionContext) -> None:
        body = [it for it in items if it.seq != 0]
        if body == self._mission_items:
            return  # the same mission again (a check after start-up, a fence change): nothing to do
        self._mission_items = body
        if not body:
            if self.operator.plan is not None:
                self.operator.refuse("the autopilot's mission was cleared", "autopilot")
            return
        try:
            plan = plan_from_items(items, ctx, skip_home=True, source="autopilot")
        except MissionError as e:
            self.operator.refuse(e, "autopilot")
            return
        current = self.client.mission_current.get("seq") if self.client is not None else None
        self.operator.load(plan, "autopilot", current)

    def _take_fence(self, items: list[Any], ctx: MissionContext) -> None:
        try:
            fence = fence_from_items(items, ctx.origin)
        except MissionError as e:
            self.fence = None
            self.operator.refuse(f"fence unusable: {e}", "fence")
            return
        self.fence = None if fence.empty else fence
        if self.fence is not None:
            self.operator.texts.append((6, f"fence: {fence.item_count} items, planning inside it"))

    def _flush(self) -> None:
        texts, self.operator.texts = self.operator.texts, []
        cur, self.operator.set_current = self.operator.set_current, []
        try:
            for sev, text in texts:
                self.link.statustext(text, severity=sev)
            for seq in cur:
                if self.client is not None:
                    self.client.set_current(seq)
        except LinkError as e:
            log.warning("ground station not told: %s", e)

    def _update_status(self, gate_holds: bool) -> None:
        ex = self.executor
        active = ex.navigating or ex.holding or ex.hovering_at_goal
        status = (MAV_STATE_CRITICAL if gate_holds else MAV_STATE_ACTIVE) if active else MAV_STATE_STANDBY
        if status != self._status:
            self._status = status
            self.link.set_system_status(status)

    # -- the control loop -------------------------------------------------------------------------
    def note_sent(self, stamp_s: float, position_ned_m: Any) -> None:
        """A position target the companion sent (its own, when the autopilot streams it back)."""
        self._sent.append((stamp_s, float(position_ned_m[0]), float(position_ned_m[1])))

    def _is_own(self, n: float, e: float, now_s: float, st: Any) -> bool:
        tol = self.mcfg.own_target_tol_m
        p = st.position_ned_m
        if p is not None and math.hypot(n - p[0], e - p[1]) <= max(2.0 * tol, 2.0):
            return True  # the autopilot's own hold or takeoff target where the vehicle is
        return any(now_s - t <= OWN_TARGET_KEEP_S and math.hypot(n - sn, e - se) <= tol for t, sn, se in self._sent)

    def poll_targets(self, now_s: float, st: Any, costmap: Any) -> None:
        """Adopt or refuse a GCS's "fly here" (every control period)."""
        with self._targets_lock:
            targets = list(self._targets)
            self._targets.clear()
        if not targets or st.mode != "GUIDED":
            return
        n, e, d, _ = targets[-1]
        if self._is_own(n, e, now_s, st) or self.operator.is_fly_here(n, e):
            return
        self.operator.fly_here(n, e, d, lambda a, b: self.why_not(a, b, costmap))
        self._flush()

    def why_not(self, north_m: float, east_m: float, costmap: Any) -> str:
        """Why a goal cannot be flown to ("" when it can): the fence, or an obstacle the map knows."""
        if self.fence is not None:
            why = self.fence.why_not(north_m, east_m)
            if why:
                return f"goal {why}"
        if costmap is not None:
            i, j = costmap.cell_of(north_m, east_m)
            if costmap.grid.contains(i, j) and not math.isfinite(float(costmap.cost[i, j])) and not costmap.unknown[i, j]:
                return "goal inside an obstacle"
        return ""

    def setpoint_allowed(self, position_ned_m: Any) -> bool:
        return self.fence is None or self.fence.allows(float(position_ned_m[0]), float(position_ned_m[1]))

    def apply_fence(self, cm: Any) -> Any:
        if self.fence is None:
            return cm
        return fence_costmap(cm, self.fence, self.cfg.vehicle.footprint_radius_m)

    # -- what the GCS graphs and sees (the ground-station stage, ~10 Hz) ----------------------------
    def send_telemetry(self, now_s: float, st: Any, yaw_rad: float, costmap: Any, depth_stamp_s: float | None,
                       scale_rel_sigma: float | None, speed_limit_m_s: float) -> None:
        """OBSTACLE_DISTANCE from the newest costmap (every call), and at ``mission.health_hz`` the
        NAMED_VALUE_FLOATs ``scale_sig`` (relative 1-sigma of the metric scale), ``obst_m``
        (nearest obstacle [m], -1 none within range), ``depth_age`` [s] and ``spd_lim`` [m/s]."""
        from companion.io.telemetry_out import send_named_value, send_obstacle_distance
        from companion.mapping.proximity import sector_distances_m

        boot_ms = int(now_s * 1000)
        max_range = min(self.cfg.mapping.max_range_m, self.cfg.mapping.size_m / 2.0)
        nearest = math.nan
        try:
            if costmap is not None and st.position_ned_m is not None:
                d = sector_distances_m(costmap, (st.position_ned_m[0], st.position_ned_m[1]), yaw_rad, max_range)
                finite = d[np.isfinite(d)]
                nearest = float(finite.min()) if finite.size else -1.0
                if self.mcfg.obstacle_distance_hz > 0:
                    send_obstacle_distance(self.link, d, self.cfg.mapping.min_range_m, max_range, int(now_s * 1e6))
            if self.mcfg.health_hz > 0 and now_s >= self._health_next_s:
                self._health_next_s = now_s + 1.0 / self.mcfg.health_hz
                age = now_s - depth_stamp_s if depth_stamp_s is not None else math.nan
                for name, value in (("scale_sig", scale_rel_sigma if scale_rel_sigma is not None else math.nan),
                                    ("obst_m", nearest), ("depth_age", age), ("spd_lim", speed_limit_m_s)):
                    send_named_value(self.link, name, value, boot_ms)
        except LinkError as e:
            log.debug("ground-station telemetry not sent: %s", e)
