"""The operator's protocol: when the companion flies, what it tells the ground station, and how a
mission, a new mission or a "fly here" becomes the executor's goals. Transport-free: the daemon
feeds it the vehicle's mode, mission downloads and GUIDED targets, and sends what it returns
(STATUSTEXTs, MISSION_SET_CURRENT). docs/operator.md is the operator's description of it.

The convention:
- the companion commands only while the vehicle is in GUIDED (``may_command``); any other mode
  the operator (or a failsafe) picks is an override: the control loop stops commanding in the same
  control period, and the companion says so once; back in GUIDED it resumes from the current item;
- a mission (the autopilot's, downloaded; or a file) is converted and checked as a whole before it
  is flown (:func:`mission.items.plan_from_items`); a refused one is named in a STATUSTEXT and
  nothing of it is flown (the vehicle holds: a refused *new* mission also drops the old one, which
  the autopilot no longer has);
- progress: "WP 3/7 reached" and MISSION_SET_CURRENT to the next item, so the GCS shows it;
  "WP 4/7 blocked: no route, holding" once per episode while the planner finds no way;
- a GUIDED destination the companion did not send (a GCS's "fly here") is flown instead of the
  goals, if the fence and the map allow it there; otherwise it is refused with the reason and the
  vehicle holds. Mid-mission it is a detour: the companion holds at the point it reached, and the
  next entry into GUIDED (after any other mode, as ArduPilot's AUTO resumes after a "fly here")
  resumes the mission at the waypoint it had left.
"""

from __future__ import annotations

import logging
import math
from typing import Callable

from companion.errors import MissionError
from mission.executor import MissionExecutor, Phase
from mission.goals import Goal
from mission.items import MissionPlan

log = logging.getLogger(__name__)

SEV_ERROR, SEV_WARNING, SEV_NOTICE, SEV_INFO = 3, 4, 5, 6
COMMANDING_MODES = ("GUIDED",)  # LAND is the autopilot's own once commanded: the companion only watches


class OperatorProtocol:
    """See the module docstring. ``texts`` and ``set_current`` are drained by the daemon."""

    def __init__(self, executor: MissionExecutor, own_target_tol_m: float = 1.0, blocked_after_s: float = 3.0) -> None:
        self.executor = executor
        self.own_target_tol_m = own_target_tol_m
        self.blocked_after_s = blocked_after_s
        self.texts: list[tuple[int, str]] = []
        self.set_current: list[int] = []  # mission items to report as current (MISSION_SET_CURRENT)
        self.plan: MissionPlan | None = None
        self.source = ""
        self._mode: str | None = None
        self._reboots = 0
        self._blocked_since: float | None = None
        self._blocked_told = False
        self._fly_here: tuple[float, float] | None = None
        self._refused_target: tuple[float, float] | None = None
        self._report_items = False
        self._resume: tuple[list[Goal], int] | None = None  # the mission a fly-here left: goals, index

    # -- queries ---------------------------------------------------------------------------
    @staticmethod
    def may_command(mode: str | None) -> bool:
        """The control loop may send setpoints only in these modes (checked every control period)."""
        return mode in COMMANDING_MODES

    def _say(self, severity: int, text: str) -> None:
        log.log(logging.WARNING if severity <= SEV_WARNING else logging.INFO, "operator: %s", text)
        self.texts.append((severity, text))

    def _label(self, index: int) -> str:
        goals = self.executor.goals
        if self._fly_here is not None:
            return "fly-here"
        return f"WP {index + 1}/{len(goals)}"

    # -- missions ----------------------------------------------------------------------------
    def load(self, plan: MissionPlan, source: str, current_item: int | None = None) -> None:
        """Fly ``plan`` from its goal for ``current_item`` (the autopilot's current item; None or
        an item before the first goal: from the start)."""
        start = 0
        if current_item is not None:
            for i, g in enumerate(plan.goals):
                if g.item_seq is not None and g.item_seq >= current_item:
                    start = i
                    break
        replacing = self.plan is not None
        self.plan, self.source, self._fly_here, self._resume = plan, source, None, None
        # only the autopilot's own mission has item numbers worth showing on the GCS
        self._report_items = source == "autopilot"
        self.executor.replace_goals(list(plan.goals), start)
        for note in plan.notes:
            self._say(SEV_NOTICE, note)
        start_text = "" if self.may_command(self._mode) else "; GUIDED to start"
        self._say(SEV_INFO, f"{'new ' if replacing else ''}mission: {len(plan.goals)} WP from {source}"
                            f"{f', from WP {start + 1}' if start else ''}{start_text}")

    def refuse(self, error: MissionError | str, source: str) -> None:
        """A mission that cannot be flown: say why, fly none of it (the vehicle holds)."""
        had = self.plan is not None or bool(self.executor.goals)
        self.plan, self.source, self._fly_here, self._resume = None, source, None, None
        self.executor.replace_goals([])
        self._say(SEV_ERROR, f"mission refused: {error}" + ("; holding" if had else ""))

    def fly_here(self, north_m: float, east_m: float, down_m: float | None, why_not: Callable[[float, float], str]) -> bool:
        """A GUIDED destination that is not the companion's own. Adopted (True) unless ``why_not``
        (the fence, the map) gives a reason; then refused, said once per target, and False."""
        reason = why_not(north_m, east_m)
        if reason:
            if self._refused_target is None or math.hypot(north_m - self._refused_target[0],
                                                          east_m - self._refused_target[1]) > self.own_target_tol_m:
                self._say(SEV_WARNING, f"fly-here refused: {reason}; holding")
            self._refused_target = (north_m, east_m)
            return False
        self._refused_target = None
        cur = self.executor.goal
        radius = cur.acceptance_radius_m if cur is not None else 1.0
        if self._fly_here is None and self.plan is not None and cur is not None:
            self._resume = (list(self.executor.goals), self.executor.goal_index)
        self._fly_here = (north_m, east_m)
        self.executor.replace_goals([Goal(north_m, east_m, down_m, radius)])
        self._say(SEV_INFO, f"fly-here adopted: {north_m:.1f} N {east_m:.1f} E, planning around obstacles")
        return True

    def is_fly_here(self, north_m: float, east_m: float) -> bool:
        """True for the fly-here target being flown (or refused) already: the autopilot keeps
        streaming it until the companion's next setpoint replaces it."""
        for p in (self._fly_here, self._refused_target):
            if p is not None and math.hypot(north_m - p[0], east_m - p[1]) <= self.own_target_tol_m:
                return True
        return False

    # -- every mission tick ------------------------------------------------------------------
    def tick(self, now_s: float, mode: str | None, planner_failing: bool, reboots: int = 0) -> None:
        """``reboots``: the autopilot reboots seen so far (its restart leaves it disarmed in its own
        default mode: the companion never takes it back by itself; the operator's GUIDED does)."""
        ex = self.executor
        if reboots > self._reboots:
            self._reboots = reboots
            self._say(SEV_WARNING, "autopilot rebooted: companion stopped; GUIDED resumes")
        if mode != self._mode:
            if self._mode is not None and ex.phase is not Phase.WAIT_LINK:
                if self.may_command(mode) and self._resume is not None and ex.goal is None:
                    goals, index = self._resume  # back in GUIDED after a fly-here it reached
                    self._resume, self._fly_here = None, None
                    ex.replace_goals(goals, index)
                    self._say(SEV_INFO, f"GUIDED: mission resumed, companion flying {self._label(index)}")
                elif self.may_command(mode) and ex.goal is not None:
                    self._say(SEV_INFO, f"GUIDED: companion flying {self._label(ex.goal_index)}")
                elif self.may_command(self._mode) and mode not in ("LAND",):
                    self._say(SEV_NOTICE, f"{mode}: override, companion stopped commanding")
            self._mode = mode
        for i in ex.pop_reached():
            g = ex.goals[i] if i < len(ex.goals) else None
            self._say(SEV_INFO, f"{self._label(i)} reached")
            nxt = ex.goals[i + 1] if i + 1 < len(ex.goals) else None
            if nxt is not None and nxt.item_seq is not None and self._fly_here is None and self._report_items:
                self.set_current.append(nxt.item_seq)
            elif g is not None and nxt is None and self._fly_here is None and self.plan is not None:
                self._say(SEV_INFO, "mission complete, holding")
            elif nxt is None and self._fly_here is not None and self._resume is not None:
                goals, index = self._resume
                self._say(SEV_NOTICE, f"holding; another mode, then GUIDED, resumes WP {index + 1}/{len(goals)}")
        if ex.navigating and planner_failing:
            if self._blocked_since is None:
                self._blocked_since = now_s
            if not self._blocked_told and now_s - self._blocked_since >= self.blocked_after_s:
                self._blocked_told = True
                self._say(SEV_WARNING, f"{self._label(ex.goal_index)} blocked: no route, holding")
        else:
            self._blocked_since = None
            self._blocked_told = False

    def with_speed(self, goal: Goal | None, limit_m_s: float) -> float:
        """The speed limit for ``goal`` (its DO_CHANGE_SPEED, never above the gate's ``limit_m_s``)."""
        if goal is None or goal.speed_m_s is None:
            return limit_m_s
        return min(limit_m_s, goal.speed_m_s)

