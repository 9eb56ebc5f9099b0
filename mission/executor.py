"""The mission executor: a transport-free state machine from "link up" to "goal reached".

Each tick the daemon fills :class:`MissionInputs` from the vehicle state and the safety gate, and
asks :meth:`MissionExecutor.tick` for at most one :class:`Command` to issue (set a mode, arm, take
off, land). Streaming setpoints along the path is not a command: while ``executor.navigating`` is
true the daemon's control loop streams (through the gate); otherwise it streams nothing.

The autopilot's profile (:mod:`companion.io.autopilot_profile`, from the HEARTBEAT) names the
modes and the order: ArduPilot GUIDED, arm, take off, navigate; PX4 arm, take off (AUTO.TAKEOFF),
pre-stream setpoints for ``prestream_s`` (``executor.prestreaming``: the daemon streams a hold at
the current position), switch to OFFBOARD, navigate.

Rules it keeps (docs/operator.md is the operator's side of them):
- it never fights the operator: if the mode leaves the companion's own modes (GUIDED/LAND,
  OFFBOARD/AUTO.LAND) after we took control, the executor goes to ``OVERRIDDEN`` and issues
  nothing; back in the guided mode it resumes from the goal it was flying to;
- with ``start_by_operator`` it never sets GUIDED itself: the operator's switch to GUIDED starts
  the mission (it then arms and, for a copter, takes off, as ArduPilot's GUIDED takeoff would);
- a goal with ``loiter_s`` is held that long once reached (``LOITER``), then the next one follows;
- a landing is only commanded after the vehicle has hovered ``land_settle_s`` at the goal, while the
  gate allows descent there, and with the vehicle within ``land_tolerance_m`` of it; otherwise the
  vehicle holds near the goal and the refusal is reported; still refused ``land_refused_timeout_s``
  after it reached the goal, it stops waiting: it hands the vehicle over in ``land_refused_mode`` (LOITER: it holds there for the
  operator; RTL) and ends in ``NOT_LANDED``, saying what the landing needs (:data:`LANDING_NEEDS`);
- retries are rate-limited and bounded; running out of them ends in ``FAILED`` with the reason.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

from companion.io.autopilot_profile import AutopilotProfile, profile_for
from mission.goals import Goal

log = logging.getLogger(__name__)

# what the ground station is told when a copter stops waiting for its landing to be allowed
LANDING_NEEDS = "landing needs a scale-checked ground: fit a rangefinder or land manually"


class Phase(enum.Enum):
    WAIT_LINK = "wait_link"
    WAIT_EKF = "wait_ekf"
    IDLE = "idle"  # ready, but no goal yet: nothing is commanded
    GUIDED = "set_guided"
    ARM = "arm"
    TAKEOFF = "takeoff"
    NAVIGATE = "navigate"
    LOITER = "loiter"  # holding at a reached goal for its loiter_s
    LAND = "land"
    DONE = "done"
    HAND_OVER = "hand_over"  # the landing was refused too long: switching to land_refused_mode
    NOT_LANDED = "not_landed"  # ended at the goal without landing, handed over (see LANDING_NEEDS)
    OVERRIDDEN = "overridden"
    FAILED = "failed"


class CommandKind(enum.Enum):
    SET_MODE = "set_mode"
    ARM = "arm"
    TAKEOFF = "takeoff"
    LAND = "land"


@dataclass(frozen=True)
class Command:
    kind: CommandKind
    mode: str = ""  # SET_MODE: mode name
    altitude_m: float = 0.0  # TAKEOFF: height above home [m]


@dataclass(frozen=True)
class MissionInputs:
    now_s: float
    link_ok: bool
    ekf_ok: bool
    mode: str  # mode name, e.g. "GUIDED"
    armed: bool
    landed: bool
    position_ned_m: tuple[float, float, float] | None
    home_down_m: float = 0.0  # down of home in the world frame [m]
    allow_descent: bool = False  # the safety gate's verdict on descent


class MissionExecutor:
    def __init__(
        self,
        vehicle_kind: str,
        goals: list[Goal],
        cruise_height_m: float = 3.0,
        retry_interval_s: float = 2.0,
        max_retries: int = 10,
        land_settle_s: float = 2.0,
        land_tolerance_m: float = 0.4,
        profile: AutopilotProfile | None = None,
        land_refused_timeout_s: float = 0.0,
        land_refused_mode: str = "LOITER",
        start_by_operator: bool = False,
    ) -> None:
        if vehicle_kind not in ("rover", "copter"):
            raise ValueError(f"vehicle_kind must be rover or copter, got {vehicle_kind!r}")
        self.vehicle_kind = vehicle_kind
        self.profile = profile or profile_for(None, vehicle_kind)
        self._guided_asked_s: float | None = None  # when the pre-stream before the guided mode began
        self.goals = list(goals)
        self.goal_index = 0
        self.cruise_height_m = cruise_height_m
        self.retry_interval_s = retry_interval_s
        self.max_retries = max_retries
        self.phase = Phase.WAIT_LINK
        self.reason = ""
        self._last_issue_s = -1e9
        self._tries = 0
        self._took_control = False
        self._landing_refused = False
        self.land_settle_s = land_settle_s
        self.land_tolerance_m = land_tolerance_m
        self._at_goal_since_s: float | None = None
        self._land_commanded = False
        self.land_refused_timeout_s = land_refused_timeout_s  # 0: wait for ever
        self.land_refused_mode = land_refused_mode
        self.start_by_operator = start_by_operator
        self._reached: list[int] = []  # goal indices reached since the last pop_reached()

    # -- queries -----------------------------------------------------------------------------
    @property
    def goal(self) -> Goal | None:
        return self.goals[self.goal_index] if self.goal_index < len(self.goals) else None

    @property
    def navigating(self) -> bool:
        """True while the control loop should stream setpoints toward :attr:`goal`."""
        return self.phase is Phase.NAVIGATE

    @property
    def prestreaming(self) -> bool:
        """True while the daemon should stream a hold at the current position before the guided mode
        is asked for (PX4: OFFBOARD engages only with a live setpoint stream)."""
        return self.phase is Phase.GUIDED and self.profile.prestream_s > 0

    @property
    def hovering_at_goal(self) -> bool:
        """True while a copter waits at its goal to land (settling, or the landing refused): the control
        loop then holds it over the goal itself."""
        return self.phase is Phase.LAND and not self._land_commanded

    @property
    def hand_over_mode(self) -> str:
        """``land_refused_mode`` in the autopilot's own names (PX4: LOITER is AUTO.LOITER, RTL AUTO.RTL)."""
        if self.profile.name == "px4":
            return {"LOITER": "AUTO.LOITER", "RTL": "AUTO.RTL"}.get(self.land_refused_mode, self.land_refused_mode)
        return self.land_refused_mode

    @property
    def holding(self) -> bool:
        """True while the control loop should hold the vehicle where it is told (loitering at a goal)."""
        return self.phase is Phase.LOITER

    @property
    def finished(self) -> bool:
        """The mission has ended for good (an override is a pause: the operator may resume it)."""
        return self.phase in (Phase.DONE, Phase.NOT_LANDED, Phase.FAILED)

    def pop_reached(self) -> list[int]:
        """Indices of the goals reached since the last call (for progress reports)."""
        out, self._reached = self._reached, []
        return out

    @property
    def landing_refused(self) -> bool:
        return self._landing_refused

    # -- transitions -------------------------------------------------------------------------
    def _to(self, phase: Phase, reason: str = "") -> None:
        if phase is not self.phase:
            log.info("mission: %s -> %s%s", self.phase.value, phase.value, f" ({reason})" if reason else "")
        self.phase, self.reason = phase, reason
        self._tries = 0
        self._last_issue_s = -1e9

    def _issue(self, now_s: float, cmd: Command) -> Command | None:
        if now_s - self._last_issue_s < self.retry_interval_s:
            return None
        if self._tries >= self.max_retries:
            self._to(Phase.FAILED, f"{cmd.kind.value} not achieved after {self.max_retries} tries")
            return None
        self._tries += 1
        self._last_issue_s = now_s
        return cmd

    def _first_phase(self) -> Phase:
        """ArduPilot: the guided mode first; PX4: arm (and take off) first, OFFBOARD in the air."""
        return Phase.ARM if self.profile.takeoff_before_guided else Phase.GUIDED

    def add_goal(self, goal: Goal) -> None:
        """Append a goal (e.g. from a ground station); an idle executor starts on the next tick."""
        self.goals.append(goal)
        if self.phase is Phase.DONE:
            self._to(Phase.NAVIGATE if self._took_control else self._first_phase())

    def replace_goals(self, goals: list[Goal], start_index: int = 0) -> None:
        """A new mission (or a ground station's "fly here"): fly ``goals[start_index:]`` from now on.
        Flying, loitering or done, the executor navigates to the new goal at once; paused
        (OVERRIDDEN) it stays paused; before take-off it carries on starting. Empty: nothing to fly
        (a refused mission): the vehicle holds."""
        self.goals = list(goals)
        self.goal_index = min(max(start_index, 0), len(self.goals))
        self._at_goal_since_s = None
        self._landing_refused = False
        if self.phase in (Phase.NAVIGATE, Phase.LOITER, Phase.DONE):
            self._to(Phase.NAVIGATE if self.goal is not None else Phase.DONE,
                     "new goals" if self.goal is not None else "no goals")
        elif self.phase is Phase.IDLE and self.goal is not None:
            self._to(self._first_phase())

    def tick(self, inp: MissionInputs) -> Command | None:
        """Advance the state machine; return the one command to issue now, if any."""
        if self.phase in (Phase.FAILED, Phase.NOT_LANDED):
            return None
        prof = self.profile
        if self.phase is Phase.OVERRIDDEN:
            if inp.link_ok and inp.mode == prof.guided_mode:
                # back in the guided mode: resume where the mission was (airborne or driving: the goal
                # it was flying to; on the ground: arm / take off again)
                flying = inp.armed and (self.vehicle_kind == "rover" or not inp.landed)
                if self.goal is None:
                    self._to(Phase.DONE, "resumed with nothing left to fly")
                else:
                    self._to(Phase.NAVIGATE if flying else Phase.ARM, f"{inp.mode} again: resumed")
            return None
        if self.phase is Phase.HAND_OVER:
            mode = self.hand_over_mode
            if inp.link_ok and inp.mode == mode:
                self._to(Phase.NOT_LANDED, f"{LANDING_NEEDS} (left in {inp.mode})")
                return None
            return self._issue(inp.now_s, Command(CommandKind.SET_MODE, mode=mode))
        if self._took_control and inp.link_ok and inp.mode not in prof.own_modes:
            self._to(Phase.OVERRIDDEN, f"mode changed to {inp.mode} by someone else")
            return None
        if self.phase is Phase.DONE:
            return None
        if self.phase is Phase.WAIT_LINK:
            if inp.link_ok:
                self._to(Phase.WAIT_EKF)
            return None
        if not inp.link_ok:
            return None  # the gate holds on link loss; the state machine waits
        if self.phase is Phase.WAIT_EKF:
            if inp.ekf_ok and inp.position_ned_m is not None:
                self._to(self._first_phase() if self.goal is not None else Phase.IDLE)
            return None
        if self.phase is Phase.IDLE:
            if self.goal is not None:
                self._to(self._first_phase())
            return None
        if self.phase is Phase.GUIDED:
            if inp.mode == prof.guided_mode:
                self._took_control = True
                self._guided_asked_s = None
                self._to(Phase.NAVIGATE if prof.takeoff_before_guided else Phase.ARM)
                return None
            if self.start_by_operator:
                return None  # the operator's switch to the guided mode starts it
            if self._guided_asked_s is None:
                self._guided_asked_s = inp.now_s
            if inp.now_s - self._guided_asked_s < prof.prestream_s:
                return None  # the daemon streams a hold setpoint meanwhile
            return self._issue(inp.now_s, Command(CommandKind.SET_MODE, mode=prof.guided_mode))
        if self.phase is Phase.ARM:
            if inp.armed:
                airborne_needed = self.vehicle_kind == "copter"
                self._to(Phase.TAKEOFF if airborne_needed else Phase.NAVIGATE)
                return None
            return self._issue(inp.now_s, Command(CommandKind.ARM))
        assert inp.position_ned_m is not None
        height_m = inp.home_down_m - inp.position_ned_m[2]
        if self.phase is Phase.TAKEOFF:
            if not inp.armed:
                self._to(Phase.FAILED, "disarmed during takeoff")
                return None
            if height_m >= 0.9 * self.cruise_height_m:
                self._to(Phase.GUIDED if self.profile.takeoff_before_guided else Phase.NAVIGATE)
                self._guided_asked_s = inp.now_s  # the pre-stream starts now
                return None
            # one takeoff command; re-issued only if the vehicle has not left the ground
            if inp.landed or self._tries == 0:
                return self._issue(inp.now_s, Command(CommandKind.TAKEOFF, altitude_m=self.cruise_height_m))
            return None
        if self.phase is Phase.NAVIGATE:
            goal = self.goal
            assert goal is not None
            if goal.distance_m(inp.position_ned_m[0], inp.position_ned_m[1]) <= goal.acceptance_radius_m:
                if goal.land_at_goal and self.vehicle_kind == "copter":
                    self._to(Phase.LAND)
                    self._at_goal_since_s = inp.now_s
                    return None
                if goal.loiter_s > 0:
                    self._to(Phase.LOITER, f"holding {goal.loiter_s:g} s")
                    self._at_goal_since_s = inp.now_s
                    return None
                self._next_goal()
            return None
        if self.phase is Phase.LOITER:
            goal = self.goal
            if goal is None or self._at_goal_since_s is None or inp.now_s - self._at_goal_since_s >= goal.loiter_s:
                self._next_goal()
                if self.goal is not None:
                    self._to(Phase.NAVIGATE)
            return None
        if self.phase is Phase.LAND:
            goal = self.goal
            over_spot = goal is not None and goal.distance_m(inp.position_ned_m[0], inp.position_ned_m[1]) <= self.land_tolerance_m
            if inp.landed:
                self._reached.append(self.goal_index)
                self.goal_index += 1
                self._to(Phase.DONE, "landed at goal")
                return None
            if self._land_commanded:
                return None  # the autopilot is landing
            if self._at_goal_since_s is not None and inp.now_s - self._at_goal_since_s < self.land_settle_s:
                return None  # let the hover settle (and the gate judge the ground below) first
            if not inp.allow_descent:
                # hold at the goal; say why once, then keep asking the gate every tick
                if not self._landing_refused:
                    log.warning("mission: landing refused by the safety gate; holding at the goal")
                self._landing_refused = True
                waited = inp.now_s - (self._at_goal_since_s if self._at_goal_since_s is not None else inp.now_s)
                if self.land_refused_timeout_s > 0 and waited >= self.land_refused_timeout_s:
                    log.warning("mission: landing still refused %.0f s after reaching the goal: %s; handing over in %s",
                                waited, LANDING_NEEDS, self.hand_over_mode)
                    self._to(Phase.HAND_OVER, LANDING_NEEDS)
                    return self._issue(inp.now_s, Command(CommandKind.SET_MODE, mode=self.hand_over_mode))
                return None
            self._landing_refused = False
            if not over_spot:
                return None  # descent allowed at the goal: the daemon brings the vehicle over it first
            cmd = self._issue(inp.now_s, Command(CommandKind.LAND))
            self._land_commanded = self._land_commanded or cmd is not None
            return cmd
        return None

    def _next_goal(self) -> None:
        self._reached.append(self.goal_index)
        self.goal_index += 1
        self._at_goal_since_s = None
        if self.goal is None:
            self._to(Phase.DONE, "goal reached")

    def report_result(self, cmd: Command, ok: bool, detail: str = "") -> None:
        """Tell the executor how a command it issued went (for logging; progress is judged from state)."""
        if not ok:
            log.warning("mission: %s failed: %s", cmd.kind.value, detail)
            if cmd.kind is CommandKind.LAND:
                self._land_commanded = False  # ask again (rate-limited, bounded like every retry)
